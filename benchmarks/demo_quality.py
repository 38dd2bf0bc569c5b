"""Is the demo model any good? Held-out synthetic rooms, streamed with the default cache, against scene-blind baselines.

For each held-out seed (never used in training: training scenes have seeds < `HELD_OUT_SEED_BASE`), a sequence
of ``--frames`` frames is rendered with the demo model's training distribution (varied rooms, ``--path-frames``
frames per camera path) and streamed frame by frame through the model with its default (bounded) cache. Baselines
computed on the same sequences (`training.evaluation`):

- depth: a constant depth per frame equal to that frame's GT median (scale-aligned like the prediction);
- pose: a straight, non-rotating camera path with constant spacing (Sim(3)-aligned like the prediction).

The bar (issue 11): mean depth AbsRel, ATE and RPE-rotation each <= 0.7 x the baseline's. Sim(3) alignment can
hide a degenerate trajectory by stretching it, so the table also gives the Sim(3) scale that aligned the predicted
path and the one that aligned the predicted depth (median ratio); ``scale consistency`` is their ratio (1 = the
trajectory is at the depth's scale, i.e. not stretched).

Run: ``python benchmarks/demo_quality.py [--model demo] [--seeds 5] [--first-seed N] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

BAR = 0.7
# Seeds of this benchmark: a block of the held-out range not used by the training-time evaluation (which uses
# HELD_OUT_SEED_BASE + 0..k) nor by `streamcache-vggt demo` (HELD_OUT_SEED_BASE + 2026).
SEED_OFFSET = 1000


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="demo", help="'demo' (the shipped model), a folder or a checkpoint")
    parser.add_argument("--seeds", type=int, default=5, help="number of held-out sequences")
    parser.add_argument("--first-seed", type=int, help="seed of the first sequence (default: the reported block, "
                        "HELD_OUT_SEED_BASE + 1000; checkpoint selection uses another block, e.g. 1003000)")
    parser.add_argument("--frames", type=int, default=32, help="frames per sequence")
    parser.add_argument("--path-frames", type=int, default=40, help="frames per camera path (the demo's training)")
    parser.add_argument("--height", type=int, default=70)
    parser.add_argument("--width", type=int, default=98)
    parser.add_argument("--batch", action="store_true", help="one frame-causal batch forward instead of streaming")
    parser.add_argument("--json", help="write the results here")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    from streamcache_vggt.hub.loading import load_model
    from streamcache_vggt.training.evaluation import (
        HELD_OUT_SEED_BASE,
        SequenceSpec,
        baseline_predictions,
        evaluate_predictions,
        held_out_sequences,
        predict_sequence,
    )

    args = parse_args(argv)
    first = HELD_OUT_SEED_BASE + SEED_OFFSET if args.first_seed is None else args.first_seed
    if first < HELD_OUT_SEED_BASE:
        print(f"error: --first-seed must be >= {HELD_OUT_SEED_BASE} (held-out scenes; training uses lower seeds)",
              file=sys.stderr)
        return 2
    torch.manual_seed(0)
    model = load_model(args.model, device="cpu")
    spec = SequenceSpec(num_frames=args.frames, height=args.height, width=args.width, path_frames=args.path_frames)
    seeds = [first + k for k in range(args.seeds)]
    started = time.perf_counter()
    rows = []
    for sequence in held_out_sequences(seeds, spec):
        prediction = predict_sequence(model, sequence, streaming=not args.batch)
        model_metrics = evaluate_predictions(prediction, sequence)
        base_metrics = evaluate_predictions(baseline_predictions(sequence), sequence)
        valid = sequence.depths > 0
        depth_scale = float(np.median(sequence.depths[valid]) / np.median(prediction["depth"][valid]))
        model_metrics["depth_scale"] = depth_scale
        model_metrics["scale_consistency"] = model_metrics["sim3_scale"] / depth_scale
        rows.append({"seed": sequence.seed, "model": model_metrics, "baseline": base_metrics})
    elapsed = time.perf_counter() - started

    keys = (("abs_rel", "AbsRel"), ("ate", "ATE"), ("rpe_rot_deg", "RPE-rot"))
    header = f"{'seed':>8} | " + " | ".join(f"{name:>7} {'base':>7} {'ratio':>5}" for _, name in keys)
    print(f"model {args.model!r}, {len(rows)} held-out sequences x {args.frames} frames "
          f"({'batch causal' if args.batch else 'streamed, default cache: ' + model.config.cache_config.compressor}), "
          f"{args.height}x{args.width}, path_frames {args.path_frames}; {elapsed:.1f} s")
    print(header + " | sim3 s / depth s")
    print("-" * len(header) + "-" * 20)
    for row in rows:
        cells = " | ".join(
            f"{row['model'][key]:>7.4f} {row['baseline'][key]:>7.4f} {row['model'][key] / row['baseline'][key]:>5.2f}"
            for key, _ in keys
        )
        print(f"{row['seed']:>8} | {cells} | {row['model']['scale_consistency']:>6.2f}")
    mean = {key: float(np.mean([row["model"][key] for row in rows])) for key, _ in keys}
    base = {key: float(np.mean([row["baseline"][key] for row in rows])) for key, _ in keys}
    ratio = {key: mean[key] / base[key] for key, _ in keys}
    consistency = float(np.mean([row["model"]["scale_consistency"] for row in rows]))
    cells = " | ".join(f"{mean[key]:>7.4f} {base[key]:>7.4f} {ratio[key]:>5.2f}" for key, _ in keys)
    print(f"{'mean':>8} | {cells} | {consistency:>6.2f}")
    passed = {key: ratio[key] <= BAR for key, _ in keys}
    verdict = ", ".join(f"{name} {'PASS' if passed[key] else 'FAIL'} ({ratio[key]:.2f})" for key, name in keys)
    print(f"bar: each ratio <= {BAR}: {verdict}")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"model": args.model, "frames": args.frames, "path_frames": args.path_frames, "rows": rows,
                       "mean": mean, "baseline": base, "ratio": ratio, "passed": passed}, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
