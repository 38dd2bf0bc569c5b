"""Compare cache compressors on one clip: memory, speed and drift from the unbounded (exact) stream.

    python examples/compare_compressors.py video.mp4 --model converted/streamvggt --budget 50000 --max-frames 64

Every compressor streams the same frames; the table reports the peak cache memory, frames/s, and how far depth and
camera centres move away from the ``compressor="none"`` stream (median relative depth difference, mean camera
centre distance, in the model's up-to-scale units). Works with any local model folder; no network.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from streamcache_vggt import StreamingReconstructionPipeline, StreamVGGTModel, open_frame_source
from streamcache_vggt.hub.loading import autocast_context, parse_dtype, resolve_device

COMPRESSORS = ("none", "evict", "merge", "hybrid")


def camera_centres(extrinsics: np.ndarray) -> np.ndarray:
    """``[S, 3, 4]`` camera-from-world -> ``[S, 3]`` camera centres ``-R^T t``."""
    rotation, translation = extrinsics[:, :, :3], extrinsics[:, :, 3:]
    return (-np.swapaxes(rotation, 1, 2) @ translation)[..., 0]


def run(pipe, frames, device, dtype, **options) -> dict:
    peak, started = 0, time.perf_counter()
    depth, extrinsics = [], []
    with autocast_context(device, dtype):
        for result in pipe(iter(frames), **options):
            depth.append(result["depth"])
            extrinsics.append(result["extrinsics"])
            peak = max(peak, pipe.session.cache.memory_bytes())
    elapsed = time.perf_counter() - started
    return {"depth": np.stack(depth), "extrinsics": np.stack(extrinsics), "peak": peak, "fps": len(depth) / elapsed}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input", help="video file, image folder or glob pattern")
    parser.add_argument("--model", required=True, help="local converted model folder")
    parser.add_argument("--budget", type=int, default=50_000, help="token budget of the bounded compressors")
    parser.add_argument("--compressors", default=",".join(COMPRESSORS), help="comma-separated list")
    parser.add_argument("--stride", type=int, default=1)
    parser.add_argument("--max-frames", type=int, default=64, help="frames held in memory for the comparison")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--dtype", default="float32")
    args = parser.parse_args(argv)

    device, dtype = resolve_device(args.device), parse_dtype(args.dtype)
    model = StreamVGGTModel.from_pretrained(args.model).to(device).eval()
    pipe = StreamingReconstructionPipeline(model=model, device=device)
    # Decode once: every compressor sees exactly the same frames.
    frames = list(open_frame_source(args.input, stride=args.stride, max_frames=args.max_frames))
    names = [name.strip() for name in args.compressors.split(",") if name.strip()]

    reference = run(pipe, frames, device, dtype, compressor="none")
    print(f"{len(frames)} frames, budget {args.budget} tokens\n")
    print("| compressor | peak cache MiB | frames/s | median rel. depth diff | mean camera centre diff |")
    print("|---|---:|---:|---:|---:|")
    for name in names:
        result = reference if name == "none" else run(pipe, frames, device, dtype, compressor=name, budget=args.budget)
        depth_diff = np.median(np.abs(result["depth"] - reference["depth"]) / np.maximum(reference["depth"], 1e-6))
        centre_diff = np.linalg.norm(
            camera_centres(result["extrinsics"]) - camera_centres(reference["extrinsics"]), axis=-1
        ).mean()
        print(f"| {name} | {result['peak'] / 2**20:.2f} | {result['fps']:.2f} | {depth_diff:.4f} | {centre_diff:.4f} |")


if __name__ == "__main__":
    main()
