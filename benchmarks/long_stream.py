"""Long streams under a token budget: latency, cache bytes and RSS stay flat with every compressor but ``none``.

A tiny model streams >= 1000 frames of a moving texture with a budget of a few frames per global layer.
Prints, for ``none``, ``evict``, ``merge`` and ``hybrid``: per-frame latency (median of the ``--window``
frames before each checkpoint), cache bytes and process RSS at frames 50, 100, 250, 500, 1000, then the late/early
latency ratio (frame 1000 vs frame 100) and hybrid's time relative to evict. The streams run in lockstep (frame i
of every compressor in turn) so that timings are comparable. Seeded, CPU.

    python benchmarks/long_stream.py --frames 1000 --budget-frames 8
"""

from __future__ import annotations

import argparse
import statistics

import torch
from _common import Timer, moving_texture_stream, rss_bytes, tiny_model

CHECKPOINTS = (50, 100, 250, 500, 1000)


def run_lockstep(model, compressors: list[str], args) -> dict:
    """Stream the same frames through one stream per compressor, frame by frame in turn, so that machine noise
    (other processes, frequency scaling) hits every compressor alike and the timings are comparable."""
    tokens_per_frame = model.config.patch_start_idx + (args.height // 14) * (args.width // 14)
    budget = model.config.depth * args.budget_frames * tokens_per_frame
    streams, timers, results = {}, {}, {}
    for name in compressors:
        frames = moving_texture_stream(args.frames, args.height, args.width)
        streams[name] = model.stream(frames, compressor=name, budget=budget, camera_budget=16 * args.budget_frames)
        timers[name] = Timer()
        results[name] = {"rows": {}, "budget": budget}
    for index in range(1, args.frames + 1):
        for name in compressors:
            with timers[name]:
                output = next(streams[name])
            if index in CHECKPOINTS or index == args.frames:
                cache = output.cache
                results[name]["rows"][index] = (
                    timers[name].median_around(index, window=args.window),
                    cache.memory_bytes(),
                    sum(cache.stored_tokens()),
                    rss_bytes(),
                )
    for name in compressors:
        steady = timers[name].times[100:]
        results[name]["median_steady_ms"] = 1000 * statistics.median(steady) if steady else float("nan")
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--height", type=int, default=112)
    parser.add_argument("--width", type=int, default=140)
    parser.add_argument("--budget-frames", type=int, default=8, help="budget per layer, in frames")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--compressors", default="none,evict,merge,hybrid")
    parser.add_argument("--window", type=int, default=50, help="frames in each checkpoint's latency median")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = tiny_model()
    results = run_lockstep(model, args.compressors.split(","), args)
    first = next(iter(results.values()))
    print(
        f"tiny fixture model, {args.height}x{args.width} frames, budget {first['budget']} tokens "
        f"({args.budget_frames} frames per layer), {args.frames} frames, {args.threads} thread(s)\n"
    )
    print("| compressor | frame | latency ms | cache bytes | stored tokens (all layers) | RSS MB |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, result in results.items():
        for frame, (latency, cache_bytes, stored, rss) in sorted(result["rows"].items()):
            print(f"| {name} | {frame} | {latency:.2f} | {cache_bytes:,} | {stored} | {rss / 2**20:.0f} |")
    print()
    print(
        "| compressor | late/early latency (frame 1000 / frame 100) | cache bytes constant after frame 50 "
        "| median ms/frame after frame 100 |"
    )
    print("|---|---:|---|---:|")
    for name, result in results.items():
        rows = result["rows"]
        last = max(rows)
        ratio = rows[last][0] / rows[100][0] if 100 in rows else float("nan")
        constant = len({rows[f][1] for f in rows if f >= 50}) == 1
        print(f"| {name} | {ratio:.3f} | {constant} | {result['median_steady_ms']:.2f} |")
    if "hybrid" in results and "evict" in results:
        relative = results["hybrid"]["median_steady_ms"] / results["evict"]["median_steady_ms"]
        print(f"\nhybrid / evict median per-frame time after frame 100: {relative:.3f}")


if __name__ == "__main__":
    main()
