"""Reconstruct a video or image folder with a local model and export it (PLY, GLB, COLMAP, depth, poses).

    python examples/export_reconstruction.py video.mp4 --model converted/streamvggt --out out/ --formats ply,glb,colmap

The library calls behind ``streamcache-vggt reconstruct``, spelled out: stream with the pipeline and hand every
per-frame result to a `StreamingExport`, which writes the per-frame files at once and builds the whole-scene files
(point cloud, GLB, COLMAP model, ...) from them at the end, so memory does not grow with the video. Works with any
local model folder; no network. (For predictions already in memory, `Reconstruction` + `export_reconstruction`
write the same files.)
"""

from __future__ import annotations

import argparse

from streamcache_vggt import StreamingReconstructionPipeline, StreamVGGTModel
from streamcache_vggt.exports import StreamingExport
from streamcache_vggt.hub.loading import resolve_device


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input", help="video file, image folder or glob pattern")
    parser.add_argument("--model", required=True, help="local converted model folder")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--formats", default="ply,glb,colmap,depth,poses")
    parser.add_argument("--conf-threshold", default="50%", help="percentile ('50%%') or absolute value ('3.0')")
    parser.add_argument("--voxel-size", type=float, help="PLY voxel downsampling (model units)")
    parser.add_argument("--max-points", type=int, default=1_000_000, help="cap of the PLY / GLB point clouds")
    parser.add_argument("--compressor", help="none, evict, merge or hybrid (default: the model's)")
    parser.add_argument("--budget", type=int)
    parser.add_argument("--max-frames", type=int)
    parser.add_argument("--device", default="auto")
    args = parser.parse_args(argv)

    device = resolve_device(args.device)
    model = StreamVGGTModel.from_pretrained(args.model).to(device).eval()
    pipe = StreamingReconstructionPipeline(model=model, device=device)
    options = {name: value for name, value in (("compressor", args.compressor), ("budget", args.budget)) if value}

    threshold = args.conf_threshold if args.conf_threshold.endswith("%") else float(args.conf_threshold)
    formats = args.formats.split(",")
    per_format = {}
    if "ply" in formats:
        per_format["ply"] = {"voxel_size": args.voxel_size, "max_points": args.max_points}
    if "glb" in formats:
        per_format["glb"] = {"max_points": args.max_points}
    export = StreamingExport(args.out, formats=formats, conf_threshold=threshold, options=per_format)
    export.start()
    height = width = 0
    for result in pipe(args.input, max_frames=args.max_frames, **options):
        export.add_frame(result)  # depth maps, trajectory line, point chunk: written now
        height, width = result["image"].shape[:2]
    outcome = export.finish()  # point cloud, GLB, COLMAP, depth PNGs, poses.json: built from the files
    print(f"{outcome.frames} frames ({width}x{height}) -> {len(outcome.files)} files in {args.out}")
    for name, message in outcome.failures.items():
        print(f"  the {name} export failed: {message}")
    for path in outcome.files[:20]:
        print(f"  {path}")
    if len(outcome.files) > 20:
        print(f"  ... and {len(outcome.files) - 20} more")


if __name__ == "__main__":
    main()
