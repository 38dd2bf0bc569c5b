"""What bf16 costs per module: each head in bf16 against the float32 run, on the demo model and a real-size model.

Variants (each a one-time cast of the float32 weights, `precision.cast_for_inference`-style, no autocast):
``aggregator`` (the aggregator in bf16, every head float32), ``+depth`` / ``+point`` / ``+camera`` (that head in
bf16 too), ``chosen`` (what `cast_for_inference` does: everything but `precision.FLOAT32_MODULES`) and ``autocast``
(the old path: float32 weights, the aggregator under autocast, the heads float32).

- ``--model demo`` (or a folder): held-out synthetic rooms (`training.evaluation`, the seeds of
  benchmarks/demo_quality.py), streamed with the model's default cache; per variant the depth AbsRel, ATE and RPE-rot
  against ground truth, their change against float32, the pose change against float32 (rotation angle, degrees,
  mean and max over frames) and the point-map error (mean |p - p_fp32| / mean |p_fp32|).
- ``--size vggt-1b`` (or ``mid``): the random-weight model of benchmarks/throughput.py streaming its moving texture
  for ``--frames`` frames; no ground truth, so only the changes against float32.

The budget (docs/performance.md): depth AbsRel within 1 % relative of float32's, pose within 0.1 degree of
float32's (mean over frames), point-map error below 1 %. A variant "fits" when it is within all three.

    python benchmarks/precision_budget.py --model demo --seeds 5
    python benchmarks/precision_budget.py --size vggt-1b --frames 2
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

BUDGET = {"abs_rel_change": 0.01, "pose_deg": 0.1, "point_error": 0.01}
VARIANTS = {
    "float32": (),
    "aggregator": ("aggregator",),
    "+depth": ("aggregator", "depth_head"),
    "+point": ("aggregator", "point_head"),
    "+camera": ("aggregator", "camera_head"),
    "chosen": None,  # cast_for_inference
    "autocast": "autocast",
}


def cast_variant(model, variant, dtype: torch.dtype):
    from streamcache_vggt.precision import cast_for_inference, prepare_for_inference

    modules = VARIANTS[variant]
    if modules is None:
        return cast_for_inference(model, dtype)
    if modules != "autocast":
        for name in modules:
            getattr(model, name).to(dtype)
    return prepare_for_inference(model)


def stream_outputs(model, frames: torch.Tensor, autocast: bool, dtype: torch.dtype) -> dict[str, np.ndarray]:
    """Stream ``frames [S, 3, H, W]``: depth ``[S, H, W]``, points ``[S, H, W, 3]``, cam-from-world ``[S, 3, 4]``."""
    context = torch.autocast(model.device.type, dtype=dtype) if autocast else torch.autocast("cpu", enabled=False)
    depths, points, extrinsics = [], [], []
    with torch.inference_mode(), context:
        for output in model.stream(frames.unsqueeze(1)):
            depths.append(output.depth[0, 0, ..., 0].float())
            points.append(output.world_points[0, 0].float())
            extrinsics.append(output.extrinsics[0, 0].float())
    return {
        "depth": torch.stack(depths).numpy(),
        "points": torch.stack(points).numpy(),
        "extrinsics": torch.stack(extrinsics).double().numpy(),
    }


def changes(run: dict, reference: dict) -> dict[str, float]:
    """Pose change (degrees: rotation angle; mean and max over frames), point-map and depth errors vs float32."""
    # ||R1 - R2||_F = 2 sqrt(2) sin(angle / 2): well conditioned at small angles, where arccos of the trace is not.
    distance = np.linalg.norm(run["extrinsics"][:, :, :3] - reference["extrinsics"][:, :, :3], axis=(1, 2))
    angles = np.degrees(2 * np.arcsin(np.clip(distance / (2 * math.sqrt(2)), 0.0, 1.0)))
    point_error = np.abs(run["points"] - reference["points"]).mean() / np.abs(reference["points"]).mean()
    depth_error = np.abs(run["depth"] - reference["depth"]).mean() / np.abs(reference["depth"]).mean()
    return {
        "pose_deg": float(angles.mean()),
        "pose_deg_max": float(angles.max()),
        "point_error": float(point_error),
        "depth_error": float(depth_error),
    }


def demo_rows(args) -> list[dict]:
    from streamcache_vggt.hub.loading import load_model
    from streamcache_vggt.training.evaluation import (
        HELD_OUT_SEED_BASE,
        SequenceSpec,
        evaluate_predictions,
        held_out_sequences,
    )

    spec = SequenceSpec(num_frames=args.frames or 32)
    seeds = [HELD_OUT_SEED_BASE + 1000 + k for k in range(args.seeds)]  # demo_quality.py's block
    sequences = held_out_sequences(seeds, spec)
    runs: dict[str, list[dict]] = {}
    for variant in VARIANTS:
        model = cast_variant(load_model(args.model, device=args.device), variant, args.dtype)
        runs[variant] = []
        for sequence in sequences:
            frames = torch.from_numpy(sequence.images_float).permute(0, 3, 1, 2).to(model.device)
            outputs = stream_outputs(model, frames, variant == "autocast", args.dtype)
            cam2world = np.linalg.inv(
                np.concatenate([outputs["extrinsics"], np.tile([[[0, 0, 0, 1.0]]], (len(frames), 1, 1))], axis=1)
            )
            metrics = evaluate_predictions({"depth": outputs["depth"], "cam2world": cam2world}, sequence)
            runs[variant].append({"outputs": outputs, "metrics": metrics})
    return summarise(runs, with_ground_truth=True)


def random_rows(args) -> list[dict]:
    sys.path.insert(0, str(Path(__file__).parent))
    import throughput

    width, height = throughput.DEFAULT_RESOLUTION[args.size]
    frames = torch.cat(list(throughput.moving_texture(args.frames or 2, height, width)))
    runs = {}
    for variant in VARIANTS:
        torch.manual_seed(0)
        model = cast_variant(throughput.build_model(args.size, torch.device(args.device), seed=0), variant, args.dtype)
        runs[variant] = [{"outputs": stream_outputs(model, frames.to(model.device), variant == "autocast", args.dtype)}]
        del model
    return summarise(runs, with_ground_truth=False)


def summarise(runs: dict[str, list[dict]], with_ground_truth: bool) -> list[dict]:
    reference = runs["float32"]
    rows = []
    for variant, sequences in runs.items():
        per_sequence = [changes(run["outputs"], ref["outputs"]) for run, ref in zip(sequences, reference)]
        row = {"variant": variant, **{key: float(np.mean([c[key] for c in per_sequence])) for key in per_sequence[0]}}
        row["pose_deg_max"] = float(max(c["pose_deg_max"] for c in per_sequence))
        if with_ground_truth:
            for key in ("abs_rel", "ate", "rpe_rot_deg"):
                row[key] = float(np.mean([run["metrics"][key] for run in sequences]))
            row["abs_rel_change"] = abs(row["abs_rel"] / rows[0]["abs_rel"] - 1) if rows else 0.0
        fits = row["pose_deg"] <= BUDGET["pose_deg"] and row["point_error"] <= BUDGET["point_error"]
        if with_ground_truth:
            fits = fits and row["abs_rel_change"] <= BUDGET["abs_rel_change"]
        row["fits"] = bool(fits)
        rows.append(row)
    return rows


def markdown(rows: list[dict], title: str) -> str:
    gt = "abs_rel" in rows[0]
    header = (
        "| variant | "
        + ("AbsRel | AbsRel change | ATE | RPE-rot deg | " if gt else "")
        + ("pose change deg (mean / max) | point-map error | depth change | within budget |")
    )
    lines = [title, "", header, "|" + "---|" * (header.count("|") - 1)]
    for row in rows:
        cells = [row["variant"]]
        if gt:
            cells += [
                f"{row['abs_rel']:.5f}",
                f"{100 * row['abs_rel_change']:.2f} %",
                f"{row['ate']:.5f}",
                f"{row['rpe_rot_deg']:.4f}",
            ]
        cells += [
            f"{row['pose_deg']:.4f} / {row['pose_deg_max']:.4f}",
            f"{100 * row['point_error']:.3f} %",
            f"{100 * row['depth_error']:.3f} %",
            "yes" if row["fits"] else "no",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--model", help="'demo' (default), a folder or a checkpoint: held-out synthetic rooms")
    source.add_argument("--size", choices=("tiny", "mid", "vggt-1b"), help="a random-weight model (throughput.py)")
    parser.add_argument("--seeds", type=int, default=5, help="held-out sequences (--model)")
    parser.add_argument("--frames", type=int, help="frames per sequence (default: 32 for --model, 2 for --size)")
    parser.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float16"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--json", type=Path, help="write the rows here")
    args = parser.parse_args(argv)
    args.dtype = getattr(torch, args.dtype)
    if args.size is None and args.model is None:
        args.model = "demo"
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = demo_rows(args) if args.model is not None else random_rows(args)
    what = f"model {args.model!r}, {args.seeds} held-out rooms" if args.model else f"random {args.size}"
    budget = ", ".join(f"{key} <= {value:g}" for key, value in BUDGET.items())
    print(markdown(rows, f"{what}, {args.frames or (32 if args.model else 2)} frames, {args.dtype}; budget: {budget}"))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=lambda value: None if math.isnan(value) else value))
    return 0


if __name__ == "__main__":
    sys.exit(main())
