"""Streaming point tracking keeps bounded memory: tracker bytes and latency over a long stream.

The tracker holds the query frame's pyramid plus a ring of ``track_window - 1`` recent frames, so its memory is
constant however long the stream. Seeded, CPU; the model cache is bounded too (compressor ``evict``).

    python benchmarks/track_stream.py --frames 300 --window 8
"""

from __future__ import annotations

import argparse

import torch
from _common import Timer, moving_texture_stream, rss_bytes, tiny_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--window", type=int, default=8)
    parser.add_argument("--points", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    generator = torch.Generator().manual_seed(0)
    model = tiny_model(enable_track=True)
    height, width = 42, 56
    queries = torch.rand(1, args.points, 2, generator=generator) * torch.tensor([width - 1.0, height - 1.0])
    budget = model.config.depth * 8 * 17
    session = model.new_session(compressor="evict", budget=budget, camera_budget=128, track_window=args.window)
    stream = model.stream(moving_texture_stream(args.frames, height, width), query_points=queries, session=session)
    timer = Timer()
    print(f"tiny fixture model with track head, {height}x{width} frames, {args.points} query points, "
          f"track_window {args.window}, {args.threads} thread(s)\n")
    print("| frame | latency ms | tracker bytes | cache bytes | RSS MB |")
    print("|---:|---:|---:|---:|---:|")
    for index in range(1, args.frames + 1):
        with timer:
            output = next(stream)
        if index in (10, 50, 100, 200, 300, 500, 1000) or index == args.frames:
            cache = output.cache
            print(f"| {index} | {timer.median_around(index):.2f} | {session.tracker.cached_bytes:,} | "
                  f"{cache.memory_bytes():,} | {rss_bytes() / 2**20:.0f} |")


if __name__ == "__main__":
    main()
