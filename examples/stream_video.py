"""Stream a video (or an image folder) through a local model and print what happens frame by frame.

    python examples/stream_video.py video.mp4 --model converted/streamvggt --compressor hybrid --budget 100000

Works with any local model folder written by ``save_pretrained`` / ``streamcache-vggt convert``; no network.
"""

from __future__ import annotations

import argparse
import time

import torch

from streamcache_vggt import StreamingReconstructionPipeline, StreamVGGTModel
from streamcache_vggt.hub.loading import resolve_device, resolve_dtype
from streamcache_vggt.precision import cast_for_inference


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input", help="video file, image folder or glob pattern")
    parser.add_argument("--model", required=True, help="local converted model folder")
    parser.add_argument("--compressor", help="none, evict, merge or hybrid (default: the model's)")
    parser.add_argument("--budget", type=int, help="cache budget in tokens (default: the model's)")
    parser.add_argument("--stride", type=int, default=1)
    parser.add_argument("--max-frames", type=int)
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda, npu:0, mps, ...")
    parser.add_argument("--dtype", default="float32", help="float32, bfloat16, float16 or auto (the weights cast once)")
    args = parser.parse_args(argv)

    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    # One cast: the camera head stays float32 (`precision.FLOAT32_MODULES`), no weight is cast again per frame.
    model = cast_for_inference(StreamVGGTModel.from_pretrained(args.model).to(device).eval(), dtype)
    pipe = StreamingReconstructionPipeline(model=model, device=device)
    options = {name: value for name, value in (("compressor", args.compressor), ("budget", args.budget)) if value}

    print("frame  name                      cache MiB  stored tokens/layer  median depth  camera centre")
    started = time.perf_counter()
    count = 0
    for result in pipe(args.input, stride=args.stride, max_frames=args.max_frames, **options):
        cache = pipe.session.cache
        extrinsics = torch.as_tensor(result["extrinsics"])
        rotation, translation = extrinsics[:, :3], extrinsics[:, 3]
        centre = (-rotation.T @ translation).tolist()  # camera centre in the world (first camera) frame
        stored = cache.stored_tokens()
        print(
            f"{result['frame_index']:5d}  {str(result['name']):24s}  {cache.memory_bytes() / 2**20:9.2f}  "
            f"{sum(stored) / len(stored):19.0f}  {float(torch.as_tensor(result['depth']).median()):12.4f}  "
            f"({centre[0]:+.3f}, {centre[1]:+.3f}, {centre[2]:+.3f})"
        )
        count += 1
    elapsed = time.perf_counter() - started
    print(f"{count} frames in {elapsed:.2f} s ({count / max(elapsed, 1e-9):.2f} frames/s), compressor "
          f"{pipe.session.cache_config.compressor}, budget {pipe.session.cache_config.budget}")


if __name__ == "__main__":
    main()
