"""Reconstruct a video or image folder with a local model and export it (PLY, GLB, COLMAP, depth, poses).

    python examples/export_reconstruction.py video.mp4 --model converted/streamvggt --out out/ --formats ply,glb,colmap

The library calls behind ``streamcache-vggt reconstruct``, spelled out: stream with the pipeline, collect the
per-frame results into a `Reconstruction`, export. Works with any local model folder; no network.
"""

from __future__ import annotations

import argparse

import numpy as np

from streamcache_vggt import StreamingReconstructionPipeline, StreamVGGTModel
from streamcache_vggt.exports import Reconstruction, export_reconstruction
from streamcache_vggt.loading import resolve_device

FIELDS = ("depth", "depth_conf", "world_points", "world_points_conf", "extrinsics", "intrinsics")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input", help="video file, image folder or glob pattern")
    parser.add_argument("--model", required=True, help="local converted model folder")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--formats", default="ply,glb,colmap,depth,poses")
    parser.add_argument("--conf-threshold", default="50%", help="percentile ('50%%') or absolute value ('3.0')")
    parser.add_argument("--voxel-size", type=float, help="PLY voxel downsampling (model units)")
    parser.add_argument("--compressor", help="none, evict, merge or hybrid (default: the model's)")
    parser.add_argument("--budget", type=int)
    parser.add_argument("--max-frames", type=int)
    parser.add_argument("--device", default="auto")
    args = parser.parse_args(argv)

    device = resolve_device(args.device)
    model = StreamVGGTModel.from_pretrained(args.model).to(device).eval()
    pipe = StreamingReconstructionPipeline(model=model, device=device)
    options = {name: value for name, value in (("compressor", args.compressor), ("budget", args.budget)) if value}

    results = list(pipe(args.input, max_frames=args.max_frames, **options))
    # Stack the per-frame dicts into one [B=1, S, ...] output, the layout `Reconstruction.from_outputs` reads.
    outputs = {name: np.stack([result[name] for result in results])[None] for name in FIELDS}
    timestamps = [result["timestamp"] for result in results]
    recon = Reconstruction.from_outputs(
        outputs,
        np.stack([result["image"] for result in results]),
        frame_names=[result["name"] for result in results],
        timestamps=None if None in timestamps else timestamps,
    )
    threshold = args.conf_threshold if args.conf_threshold.endswith("%") else float(args.conf_threshold)
    per_format = {"ply": {"voxel_size": args.voxel_size}} if args.voxel_size and "ply" in args.formats else None
    files = export_reconstruction(recon, args.out, formats=args.formats, conf_threshold=threshold, options=per_format)
    print(f"{recon.num_frames} frames ({recon.width}x{recon.height}) -> {len(files)} files in {args.out}")
    for path in files[:20]:
        print(f"  {path}")
    if len(files) > 20:
        print(f"  ... and {len(files) - 20} more")


if __name__ == "__main__":
    main()
