"""Reconstruct a video, an image folder or a glob of images frame by frame and export the result.

Example: ``streamcache-vggt reconstruct video.mp4 --model lch01/StreamVGGT --out out/ --export ply,poses``.
Frames are decoded lazily and streamed through the ``streaming-3d-reconstruction`` pipeline with a bounded KV cache
(``--compressor`` / ``--budget``); the predictions are exported at the end (``--export``).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

from .arguments import positive_int

HELP = "stream a video / image folder through a (Stream)VGGT model and export point clouds, cameras and depth"
DEFAULT_EXPORTS = "ply,poses"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="a video file, an image folder, or a quoted glob pattern of images")
    parser.add_argument(
        "--model",
        required=True,
        help="a converted folder, a Hub repo in this package's format, or an official checkpoint (Hub repo id such as "
        "lch01/StreamVGGT or facebook/VGGT-1B, or a local .pt/.pth/.safetensors file; converted once and cached)",
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--compressor", help="cache compressor: none, evict, merge or hybrid (default: the model's)")
    parser.add_argument("--budget", type=int, help="cache budget in tokens, summed over the global layers")
    parser.add_argument("--stride", type=int, default=1, help="use every N-th frame (default 1)")
    parser.add_argument("--start", type=int, default=0, help="index of the first frame to use (default 0)")
    parser.add_argument("--max-frames", type=int, help="stop after this many frames")
    parser.add_argument(
        "--device", default="auto", help="auto (default: the available accelerator, else cpu), cpu, cuda:0, npu:0, mps"
    )
    parser.add_argument(
        "--dtype",
        default="float32",
        choices=("float32", "bfloat16", "float16"),
        help="float32 (default), or bfloat16 / float16: the aggregator runs under autocast, the heads stay fp32",
    )
    parser.add_argument(
        "--conf-threshold",
        default="50%",
        help="confidence threshold of exported points: a percentile like '50%%' (default) or an absolute value "
        "like 3.0 (1.0 keeps every point)",
    )
    parser.add_argument(
        "--export",
        default=DEFAULT_EXPORTS,
        help=f"comma-separated formats among ply, glb, colmap, depth, poses, or 'all' (default {DEFAULT_EXPORTS})",
    )
    parser.add_argument("--mode", default="crop", choices=("crop", "pad"), help="preprocessing mode (default crop)")
    parser.add_argument(
        "--size",
        type=positive_int,
        help="model input size: frame width (crop) or square side (pad) in pixels, a multiple of the model's patch "
        "size (default: the model's img_size, 518 for VGGT-1B)",
    )
    parser.add_argument("--on-error", default="raise", choices=("raise", "skip"), help="unreadable image in a folder")
    parser.add_argument("--rerun", metavar="FILE.rrd", help="log every frame to a Rerun recording (needs rerun-sdk)")
    parser.add_argument("--config", help="official checkpoint's architecture: JSON file or object (default VGGT-1B)")
    parser.add_argument("--revision", help="Hub revision of --model")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def parse_conf_threshold(value: str | None) -> float | str | None:
    """``"50%"`` stays a percentile string, ``"3"`` becomes ``3.0``, ``"none"`` keeps every point."""
    if value is None or value.strip().lower() == "none":
        return None
    text = value.strip()
    if text.endswith("%"):
        return text
    try:
        return float(text)
    except ValueError:
        raise ValueError(
            f"--conf-threshold must be a percentile like '50%' or a number like 3.0, got {value!r}"
        ) from None


def input_size(size: int | None, config) -> int:
    """``--size`` checked against the model (default: its ``img_size``)."""
    if size is None:
        return config.img_size
    patch = config.patch_size
    if size % patch:
        lower, upper = max(patch, size // patch * patch), (size // patch + 1) * patch
        raise ValueError(
            f"--size {size} is not a multiple of the model's patch size {patch}; use e.g. {lower} or {upper}"
        )
    return size


def format_bytes(count: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if count < 1024 or unit == "GiB":
            return f"{count:.1f} {unit}" if unit != "B" else f"{int(count)} B"
        count /= 1024
    return f"{count:.1f} GiB"


def _summarise_files(files: list[Path], out_dir: Path) -> list[str]:
    """One line per top-level output: a file, or a folder with its file count."""
    counts: Counter[str] = Counter()
    for file in files:
        relative = Path(file).resolve().relative_to(out_dir.resolve())
        counts[relative.parts[0] + ("/" if len(relative.parts) > 1 else "")] += 1
    return [f"{name} ({count} files)" if name.endswith("/") else name for name, count in counts.items()]


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except ImportError as error:  # an optional dependency (PyAV, trimesh, pycolmap, rerun-sdk) is missing
        print(f"streamcache-vggt reconstruct: error: {error}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..exports import Reconstruction, export_reconstruction, parse_formats
    from ..frame_sources import open_frame_source
    from ..image_processing_streamvggt import StreamVGGTImageProcessor
    from ..loading import autocast_context, load_model, parse_dtype, resolve_device
    from ..pipeline_streamvggt import StreamingReconstructionPipeline
    from .arguments import load_config_argument

    # Validate everything cheap before loading the model.
    formats = parse_formats(args.export)
    conf_threshold = parse_conf_threshold(args.conf_threshold)
    device, dtype = resolve_device(args.device), parse_dtype(args.dtype)
    source = open_frame_source(
        args.input, stride=args.stride, start=args.start, max_frames=args.max_frames, on_error=args.on_error
    )
    cache_options = {name: getattr(args, name) for name in ("compressor", "budget") if getattr(args, name) is not None}
    if args.rerun:
        from .live_view import require_rerun

        require_rerun()  # fail before the (possibly long) model load

    model = load_model(args.model, device=device, config=load_config_argument(args.config), revision=args.revision)
    size = input_size(args.size, model.config)
    processor = StreamVGGTImageProcessor.from_model_config(model.config, mode=args.mode, target_size=size)
    pipe = StreamingReconstructionPipeline(model=model, image_processor=processor, device=device)
    recorder = None
    if args.rerun:
        from .live_view import RerunRecorder

        recorder = RerunRecorder(args.rerun, conf_threshold=conf_threshold)

    fields = ("depth", "depth_conf", "world_points", "world_points_conf", "extrinsics", "intrinsics")
    collected: dict[str, list] = {name: [] for name in (*fields, "image", "name", "timestamp")}
    peak_cache_bytes = 0
    bar = None
    if not args.no_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=source.num_frames, unit="frame", desc="reconstruct", dynamic_ncols=True)
    started = time.perf_counter()
    try:
        with autocast_context(device, dtype):
            for result in pipe(source, **cache_options):
                missing = [name for name in fields if result[name] is None]
                if missing:
                    raise ValueError(
                        f"the model has no {missing} output; reconstruct needs the camera, depth and point heads"
                    )
                for name in collected:
                    collected[name].append(result[name])
                cache_bytes = pipe.session.cache.memory_bytes()  # type: ignore[union-attr]  # open after a frame
                peak_cache_bytes = max(peak_cache_bytes, cache_bytes)
                if recorder is not None:
                    recorder.log_frame(result)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(cache=format_bytes(cache_bytes), refresh=False)
    finally:
        if bar is not None:
            bar.close()
        if recorder is not None:
            recorder.close()
    elapsed = time.perf_counter() - started
    frames = len(collected["depth"])

    timestamps = None if any(t is None for t in collected["timestamp"]) else collected["timestamp"]
    # One "output" holding the whole stream as [B=1, S, ...], the layout `Reconstruction.from_outputs` reads.
    stacked = {name: np.stack(collected[name])[None] for name in fields}
    recon = Reconstruction.from_outputs(
        stacked, np.stack(collected["image"]), frame_names=collected["name"], timestamps=timestamps
    )
    out_dir = Path(args.out)
    files = export_reconstruction(recon, out_dir, formats=formats, conf_threshold=conf_threshold)

    compressor = pipe.session.cache_config.compressor  # type: ignore[union-attr]  # open after a frame
    print(
        f"reconstructed {frames} frames in {elapsed:.2f} s ({frames / max(elapsed, 1e-9):.2f} frames/s mean) on "
        f"{device.type}, {args.dtype}, compressor {compressor}"
    )
    print(f"peak cache memory: {format_bytes(peak_cache_bytes)}")
    print(f"wrote {len(files)} files under {out_dir}:")
    for line in _summarise_files(files, out_dir):
        print(f"  {line}")
    if recorder is not None:
        print(f"  Rerun recording: {args.rerun}")
    return 0
