"""Developer check: the `ovggt` / `infinitevggt` presets against the upstream code itself, on any setting.

The fixtures under ``tests/fixtures/policies_tiny`` pin one sequence, one budget and one policy setting. This tool
repeats what made them on settings of your choosing: it builds the ``parity_tiny`` model (its weights, or a seeded
perturbation of them loaded into both sides), streams a seeded random sequence through the upstream code's own
``inference`` loop, imported from ``--upstream-src`` (a checkout of the commit the fixture README names; nothing of
it is copied into the package), and through ``upstream_cache_config(...)`` + ``model(frame, session=...)``, and
compares after every frame:

* every output (pose, depth, points, confidences) within the fixtures' ``1e-4 * max(1, max|ref|)``;
* the per-layer budgets (global and camera) and the identity of every token each global layer and head holds
  (``frame * tokens_per_frame + token``), exactly;
* the camera trunk's entries (``frame * iterations + iteration``), exactly, up to the first frame whose camera
  ``torch.topk`` had an exact score tie at the keep/evict boundary (upstream's CPU topk breaks those ties with no
  index rule, the preset toward the older entry: ``docs/cache.md``, "Ties in the camera trunk"). The pose is
  compared up to that frame too; with ``coverage`` anchors, whose decisions read the pose, so is everything else.

It prints a table and exits with status 1 on a mismatch, 3 when the upstream code itself raised (the frames before
are compared: upstream crashes where a protected prefix outgrows a shrunken cache, the preset keeps the prefix). It
is not a test: the tests never need upstream code.

    git --git-dir=<mirror of VAISR/OVGGT> archive e58ab59 src | tar -x -C /tmp/upstream-ovggt
    python benchmarks/upstream_parity.py --upstream ovggt --upstream-src /tmp/upstream-ovggt --seed 3 \\
        --total-budget 340 --camera-budget 384 --anchor-interval 4

Upstream runs on CPU as it is (its ``torch.cuda.amp.autocast(enabled=False)`` and ``torch.cuda.empty_cache()`` are
no-ops there). The only shims, applied here at import time and never to the package: ``einops`` (imported by the
track head, which no run here calls) is replaced by an empty module when it is not installed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from _common import FIXTURES, moving_texture_stream
from _upstream_side import OUTPUTS, PACKAGES, UpstreamRecorder, run_upstream
from safetensors.torch import load_file


def parse_arguments(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--upstream", choices=sorted(PACKAGES), required=True)
    parser.add_argument("--upstream-src", type=Path, required=True, help="checkout holding src/<package>")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random sequence")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--speed", type=float, default=2.0, help="camera motion of the sequence, pixels per frame")
    parser.add_argument("--weights-seed", type=int, default=None, help="perturb the parity_tiny weights with it")
    parser.add_argument("--rng-seed", type=int, default=0, help="torch.manual_seed before each side's run")
    parser.add_argument("--total-budget", type=int, default=272)
    parser.add_argument("--camera-budget", type=int, default=256)
    parser.add_argument("--eviction-strategy", default="repr_shift_spatial")
    parser.add_argument("--spatial-alpha", type=float, default=0.5)
    parser.add_argument("--importance-weight", type=float, default=0.5)
    parser.add_argument("--intra-frame-keep-ratio", type=float, default=1.0)
    parser.add_argument("--history-anchor-strategy", default="fixed_interval")
    parser.add_argument("--anchor-interval", type=int, default=5)
    parser.add_argument("--max-anchors", type=int, default=3)
    parser.add_argument("--anchor-keep-ratio", type=float, default=0.25)
    parser.add_argument("--coverage-threshold", type=float, default=0.2)
    return parser.parse_args(argv)


def upstream_arguments(args: argparse.Namespace) -> dict:
    """The preset's arguments by their upstream names (the constructor's and `inference`'s)."""
    if args.upstream == "infinitevggt":
        return {"total_budget": args.total_budget}
    return {
        "total_budget": args.total_budget,
        "camera_budget": args.camera_budget,
        "eviction_strategy": args.eviction_strategy,
        "spatial_alpha": args.spatial_alpha,
        "importance_weight": args.importance_weight,
        "intra_frame_keep_ratio": args.intra_frame_keep_ratio,
        "history_anchor_strategy": args.history_anchor_strategy,
        "anchor_interval": args.anchor_interval,
        "max_anchors": args.max_anchors,
        "anchor_keep_ratio": args.anchor_keep_ratio,
        "coverage_threshold": args.coverage_threshold,
    }


def tiny_weights(seed: int | None) -> dict[str, torch.Tensor]:
    """The parity_tiny weights (official layout), or each float tensor moved by half its spread of seeded noise: a
    different random model of the same shape, whose layer scales and norms keep their scale."""
    weights = load_file(FIXTURES / "weights.safetensors")
    if seed is None:
        return weights
    generator = torch.Generator().manual_seed(seed)
    out = {}
    for name, tensor in sorted(weights.items()):
        if tensor.is_floating_point() and tensor.numel() > 1:
            spread = tensor.std().item() or 0.02
            tensor = tensor + 0.5 * spread * torch.randn(tensor.shape, generator=generator)
        out[name] = tensor
    return out


def random_sequence(args: argparse.Namespace, height: int, width: int) -> torch.Tensor:
    frames = list(moving_texture_stream(args.frames, height, width, seed=args.seed, speed=args.speed))
    return torch.stack(frames, dim=1)  # [1, S, 3, H, W]


# --- our side ------------------------------------------------------------------------------------------------------


def run_ours(args, cfg, weights, images) -> tuple[list[dict], list[int]]:
    sys.path.insert(0, str(FIXTURES.parents[1]))
    from conftest import config_from_fixture  # noqa: E402  (benchmarks are scripts, not package code)

    from streamcache_vggt import convert_official_checkpoint, upstream_cache_config

    model = convert_official_checkpoint(weights, config=config_from_fixture(cfg)).eval()
    session = model.new_session(upstream_cache_config(args.upstream, **upstream_arguments(args)))
    cache = session.cache
    frames = []
    torch.manual_seed(args.rng_seed)
    with torch.no_grad():
        for index in range(images.shape[1]):
            out = model(images[:, index : index + 1], session=session)
            camera = cache.camera
            frames.append(
                {
                    "outputs": {name: getattr(out, name)[:, 0].clone() for name in OUTPUTS},
                    "global_ids": [cache.token_identities(layer)[0] for layer in range(len(cache.layers))],
                    "camera_ids": (
                        [camera.token_identities(layer)[0] for layer in range(len(camera.layers))]
                        if hasattr(camera, "token_identities")
                        else None
                    ),
                    "camera_counts": camera.stored_tokens(),
                    "global_budgets": list(cache.budgets.budgets) if cache.compressor.bounded else None,
                    "camera_budgets": list(getattr(camera, "layer_budgets", None) or []) or None,
                }
            )
    interval = cache.cache_config.prefix_anchor_interval
    if cache.prefix_anchors is not None:
        anchors = list(cache.prefix_anchors.registered_frames)
    else:  # fixed interval: every interval-th frame registers (FIFO beyond the cap)
        anchors = list(range(interval, images.shape[1], interval)) if interval > 0 else []
    return frames, anchors


# --- comparison ----------------------------------------------------------------------------------------------------


def _mark(index: int, ok: bool, limit: int) -> str:
    """A check's cell: judged before ``limit``; past it (a boundary tie) shown, not judged, as either order is
    upstream's."""
    if index < limit:
        return "equal" if ok else "DIFFERENT"
    return "tied: equal" if ok else "tied: differ"


def compare(args, recorder: UpstreamRecorder, ours: list[dict], our_anchors: list[int]) -> int:
    theirs = recorder.frames
    frames = len(theirs)
    if recorder.crash is not None:
        print(f"UPSTREAM CRASHED at {recorder.crash} (the preset streamed every frame); comparing the frames before")
    camera_tie = min(recorder.ties["camera"], default=frames)
    global_tie = min(recorder.ties["global"], default=frames)
    coverage = args.upstream == "ovggt" and args.history_anchor_strategy == "coverage"
    pose_scope = min(camera_tie, global_tie)  # the pose reads the camera trunk's kept entries and the tokens
    scope = min(global_tie, camera_tie if coverage else frames)  # coverage anchors read the pose
    tolerance = {
        name: 1e-4 * max(1.0, max(f["outputs"][key].abs().max().item() for f in theirs))
        for name, key in OUTPUTS.items()
    }
    print(f"upstream {args.upstream}: {json.dumps(upstream_arguments(args))}")
    print(
        f"sequence seed {args.seed}, {frames} frames, speed {args.speed}, weights "
        f"{'parity_tiny' if args.weights_seed is None else f'parity_tiny + noise seed {args.weights_seed}'}"
    )
    print(
        f"boundary ties: global frames {sorted(recorder.ties['global'])}, camera frames "
        f"{sorted(recorder.ties['camera'])}; compared: pose and camera ids on frames < {pose_scope}, "
        f"the rest on frames < {scope}"
    )
    header = (
        f"{'frame':>5} | {'worst err/tol':>13} | {'global budgets':>14} | {'global ids':>12} | "
        f"{'camera budgets':>14} | {'camera ids':>12} | counts (global)"
    )
    print(header)
    print("-" * len(header))
    failures = []
    worst = dict.fromkeys(OUTPUTS, 0.0)
    for index in range(frames):
        mine, ref = ours[index], theirs[index]
        errors, tied_errors = {}, {}
        for name, key in OUTPUTS.items():
            diff = (mine["outputs"][name].float() - ref["outputs"][key]).abs().max().item() / tolerance[name]
            if index >= (pose_scope if name == "pose_enc" else scope):
                tied_errors[name] = diff
                continue
            errors[name] = diff
            worst[name] = max(worst[name], diff)
        global_ids = all(
            a.shape == b.shape and torch.equal(a, b) for a, b in zip(mine["global_ids"], ref["global_ids"])
        )
        camera_ids = (
            all(a.shape == b.shape and torch.equal(a, b) for a, b in zip(mine["camera_ids"], ref["camera_ids"]))
            if mine["camera_ids"] is not None
            else mine["camera_counts"] == [entry.shape[-1] for entry in ref["camera_ids"]]
        )
        global_budgets = mine["global_budgets"] == ref["global_budgets"] or ref["global_budgets"] is None
        camera_budgets = (
            args.upstream != "ovggt"
            or mine["camera_budgets"] == ref["camera_budgets"]
            or (ref["camera_budgets"] is None)
        )
        checks = {
            "outputs": all(value <= 1.0 for value in errors.values()),
            "global ids": global_ids or index >= scope,
            "global budgets": global_budgets or index >= scope,
            "camera ids": camera_ids or index >= pose_scope,
            "camera budgets": camera_budgets or index >= pose_scope,
        }
        failures += [f"frame {index}: {name}" for name, ok in checks.items() if not ok]
        counts = [entry.shape[-1] for entry in ref["global_ids"]]
        tied = f" (tied: {', '.join(f'{k} {v:.2e}' for k, v in tied_errors.items())})" if tied_errors else ""
        print(
            f"{index:>5} | {max(errors.values(), default=float('nan')):>13.3e} | "
            f"{_mark(index, global_budgets, scope):>14} | {_mark(index, global_ids, scope):>12} | "
            f"{_mark(index, camera_budgets, pose_scope):>14} | {_mark(index, camera_ids, pose_scope):>12} | "
            f"{counts}{tied}"
        )
    judged = [frame for frame in recorder.anchor_frames if frame < pose_scope]
    anchors_equal = judged == [frame for frame in our_anchors if frame < pose_scope]
    print(
        f"history anchors registered: upstream {recorder.anchor_frames}, preset {our_anchors} "
        f"({'equal' if anchors_equal else 'DIFFERENT'} on frames < {pose_scope})"
    )
    if not anchors_equal:
        failures.append("history anchor registrations")
    print("worst err/tol per output: " + ", ".join(f"{name} {value:.3e}" for name, value in worst.items()))
    if failures:
        print(f"MISMATCH ({len(failures)}): " + "; ".join(failures[:20]))
        return 1
    print(
        f"PARITY: every compared output within 1e-4*max(1,max|ref|), every budget and kept identity exact "
        f"(pose and camera ids on {pose_scope} of {frames} frames, the rest on {scope})"
    )
    return 3 if recorder.crash is not None else 0


def main(argv: list[str] | None = None) -> int:
    args = parse_arguments(argv)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True, warn_only=True)
    cfg = json.loads((FIXTURES / "config.json").read_text())
    height, width = cfg["inputs"]["height"], cfg["inputs"]["width"]
    weights = tiny_weights(args.weights_seed)
    images = random_sequence(args, height, width)
    ours, our_anchors = run_ours(
        args, cfg, weights, images
    )  # first: a refused setting stops before the upstream import
    recorder = run_upstream(args, cfg, weights, images)
    return compare(args, recorder, ours, our_anchors)


if __name__ == "__main__":
    sys.exit(main())
