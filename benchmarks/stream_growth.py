"""Per-frame latency and cache size of *uncompressed* streaming (compressor ``none``).

Both grow linearly with the number of frames seen: this is the problem the compressors solve. Seeded, CPU.

    python benchmarks/stream_growth.py --frames 200
"""

from __future__ import annotations

import argparse

import torch
from _common import Timer, moving_texture_stream, rss_bytes, tiny_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--height", type=int, default=112)
    parser.add_argument("--width", type=int, default=140)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = tiny_model()
    checkpoints = sorted({c for c in (10, 25, 50, 100, 150, 200, 500, 1000) if c <= args.frames} | {args.frames})
    timer = Timer()
    rows = []
    frames = moving_texture_stream(args.frames, args.height, args.width)
    stream = model.stream(frames, compressor="none")
    for index in range(1, args.frames + 1):
        with timer:
            output = next(stream)
        if index in checkpoints:
            cache = output.cache
            rows.append(
                (index, timer.median_around(index), cache.stored_tokens()[0], cache.memory_bytes(), rss_bytes())
            )
    print(
        f"tiny fixture model, {args.height}x{args.width} frames, P = {cache.tokens_per_frame} tokens/frame, "
        f"{len(cache.layers)} global layers, compressor none, {args.threads} thread(s)\n"
    )
    print("| frames | latency ms (median of last 10) | stored tokens / layer | cache bytes | process RSS MB |")
    print("|---:|---:|---:|---:|---:|")
    for frame, latency, tokens, cache_bytes, rss in rows:
        print(f"| {frame} | {latency:.2f} | {tokens} | {cache_bytes:,} | {rss / 2**20:.0f} |")


if __name__ == "__main__":
    main()
