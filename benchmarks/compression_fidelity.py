"""How far each compressor's predictions drift from the uncompressed stream (same model, same frames).

Relative errors ``||x_c - x_none|| / ||x_none||`` over the whole stream for depth, world points and the pose
encoding, at several budgets: the project's own proxy for reconstruction quality until real weights are run.
Seeded, CPU.

    python benchmarks/compression_fidelity.py --frames 120 --budgets 4,8,16
"""

from __future__ import annotations

import argparse

import torch
from _common import moving_texture_stream, tiny_model

FIELDS = ("depth", "world_points", "pose_enc")


def collect(model, args, **options) -> dict[str, torch.Tensor]:
    frames = moving_texture_stream(args.frames, args.height, args.width, speed=args.speed)
    outputs = list(model.stream(frames, **options))
    return {name: torch.cat([getattr(o, name) for o in outputs], dim=1) for name in FIELDS}


def relative_error(mine: torch.Tensor, reference: torch.Tensor) -> float:
    return float((mine - reference).norm() / reference.norm())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--height", type=int, default=112)
    parser.add_argument("--width", type=int, default=140)
    parser.add_argument("--speed", type=float, default=3.0)
    parser.add_argument("--budgets", default="4,8,16", help="budgets per layer, in frames")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = tiny_model()
    tokens_per_frame = model.config.patch_start_idx + (args.height // 14) * (args.width // 14)
    reference = collect(model, args, compressor="none")
    print(f"tiny fixture model, {args.frames} frames of {args.height}x{args.width}, P = {tokens_per_frame}; "
          "relative error vs compressor none (anchors: defaults, min interval 100)\n")
    print("| budget (frames/layer) | compressor | scorer | depth | world points | pose enc |")
    print("|---:|---|---|---:|---:|---:|")
    for budget_frames in (int(b) for b in args.budgets.split(",")):
        budget = model.config.depth * budget_frames * tokens_per_frame
        for compressor, scorer in (("evict", "ffn"), ("evict", "clces"), ("merge", "clces"), ("hybrid", "clces")):
            # Camera caches: the same number of frames as the global layers, plus room for frame 0 and the anchors.
            camera_budget = 16 * (budget_frames + model.config.cache_config.anchor_max + 1)
            result = collect(model, args, compressor=compressor, scorer=scorer, budget=budget,
                             camera_budget=camera_budget)
            errors = [relative_error(result[name], reference[name]) for name in FIELDS]
            print(f"| {budget_frames} | {compressor} | {scorer} | " + " | ".join(f"{e:.4f}" for e in errors) + " |")


if __name__ == "__main__":
    main()
