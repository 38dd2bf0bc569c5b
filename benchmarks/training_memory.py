"""Peak memory of one training step with and without gradient checkpointing (CPU, peak RSS of a fresh process).

Each configuration runs in its own child process: build a ``training.preset_config`` model, render a batch of
synthetic clips, then run one training step (forward with labels, backward). The step's memory is the growth of the
process's peak resident set size (``ru_maxrss``) during the step over the RSS after setup: the activations kept
for the backward pass, the backward's temporaries, the gradients and the allocator's caching (an upper bound of
the live tensors at the peak). The gradients of the two modes are compared too: checkpointing recomputes, it must
not change them. Step times are of one step in a fresh process and are only indicative on a loaded machine.

Run: ``python benchmarks/training_memory.py [--preset tiny] [--image-size 140 196] [--frames 8] [--batch 2]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--image-size", type=int, nargs=2, default=(140, 196), metavar=("H", "W"))
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--child", choices=("off", "on"), help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def child(args) -> None:
    import resource

    import torch

    from streamcache_vggt import StreamVGGTModel
    from streamcache_vggt.training import SyntheticClipDataset, collate_clips, preset_config

    torch.manual_seed(0)
    height, width = args.image_size
    model = StreamVGGTModel(preset_config(args.preset, width, causal=True, loss_point_weight=1.0))
    if args.child == "on":
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    model.train()
    data = SyntheticClipDataset(args.batch, clip_frames=args.frames, image_size=(height, width), seed=7)
    batch = collate_clips([data[i] for i in range(args.batch)])

    def step() -> torch.Tensor:
        loss = model(batch["pixel_values"], labels=batch["labels"]).loss
        loss.backward()
        return loss.detach()

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    started = time.perf_counter()
    loss = step()
    elapsed = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    grad_norm = torch.sqrt(sum((p.grad.double() ** 2).sum() for p in model.parameters() if p.grad is not None))
    print(json.dumps({"mode": args.child, "baseline_rss": before, "peak_rss": after, "step_bytes": after - before,
                      "seconds": elapsed, "loss": float(loss), "grad_norm": float(grad_norm)}))


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.child:
        child(args)
        return 0
    common = ["--preset", args.preset, "--image-size", *map(str, args.image_size), "--frames", str(args.frames),
              "--batch", str(args.batch)]
    results = {}
    for mode in ("off", "on"):
        completed = subprocess.run([sys.executable, __file__, *common, "--child", mode], check=True,
                                   capture_output=True, text=True, env={**os.environ})
        results[mode] = json.loads(completed.stdout.strip().splitlines()[-1])
    height, width = args.image_size
    print(f"one training step, preset {args.preset!r}, batch {args.batch} x {args.frames} frames of {height}x{width} "
          f"(CPU, {os.environ.get('OMP_NUM_THREADS', 'default')} threads)")
    print(f"{'checkpointing':>13} | {'step MiB':>8} | {'peak RSS MiB':>12} | {'step s':>6} | loss")
    for mode, row in results.items():
        print(f"{mode:>13} | {row['step_bytes'] / 2**20:>8.1f} | {row['peak_rss'] / 2**20:>12.1f} | "
              f"{row['seconds']:>6.2f} | {row['loss']:.6f}")
    saved = 1 - results["on"]["step_bytes"] / max(results["off"]["step_bytes"], 1)
    same = abs(results["on"]["grad_norm"] - results["off"]["grad_norm"]) <= 1e-4 * results["off"]["grad_norm"]
    print(f"checkpointing saves {saved:.0%} of the step's memory, costs "
          f"{results['on']['seconds'] / results['off']['seconds']:.2f}x the time; same gradients: {same}")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"args": vars(args), "results": results, "saved": saved}, handle, indent=2)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
