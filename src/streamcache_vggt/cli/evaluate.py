"""Run a benchmark: stream each sequence of a dataset through the model and write per-sequence JSON plus a
Markdown table (per-sequence rows, mean row, peak cache memory, FPS). Resumable; shards sequences across processes
under `accelerate launch --multi_gpu --num_processes N -m streamcache_vggt.cli.main eval ...` (CPU-only machines
too) or torchrun.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from .arguments import LazyHelp, add_threads_argument, positive_int

HELP = "evaluate a model on a benchmark dataset (evaluate --help lists them)"

def _resolution(value: str) -> tuple[int, int]:
    parts = value.lower().split("x")
    if len(parts) != 2 or not all(part.isdigit() and int(part) > 0 for part in parts):
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 518x392, got {value!r}")
    return int(parts[0]), int(parts[1])


def _crop_size(value: str) -> int | str:
    return "full" if value.lower() in ("full", "none") else positive_int(value)


def _key_value(value: str) -> tuple[str, Any]:
    key, separator, raw = value.partition("=")
    if not separator or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {value!r}")
    try:
        parsed = json.loads(raw)  # numbers, booleans, null, lists; anything else stays a string
    except json.JSONDecodeError:
        parsed = raw
    return key.strip(), parsed


def _dataset_help() -> str:
    from ..eval.registry import dataset_names  # the one dataset table

    return f"registry name: {dataset_names()}"


def _policy_help() -> str:
    from ..hub.policy_choices import policy_help  # the registered compressors (plug-ins included) and the presets

    return f"memory policy: {policy_help()} (default: the model's); a preset sets every cache option as upstream"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help=LazyHelp("registry name", _dataset_help))
    parser.add_argument("--root", help="dataset root folder (not needed for synthetic)")
    parser.add_argument(
        "--model", required=True, help="save_pretrained folder, Hub repo id or official checkpoint file"
    )
    parser.add_argument("--out", default=None, help="output folder (default: eval-results/<dataset>)")
    parser.add_argument("--compressor", metavar="POLICY", help=LazyHelp("memory policy", _policy_help))
    parser.add_argument(
        "--budget", type=positive_int, help="cache token budget, a preset's total_budget (default: the model's)"
    )
    parser.add_argument(
        "--cache-option", action="append", type=_key_value, default=[], metavar="KEY=VALUE",
        help="further StreamCacheConfig field, e.g. camera_cache_mode=reference (repeatable)",
    )  # fmt: skip
    parser.add_argument("--frames", type=positive_int, help="frame cap per sequence (the loader's max_frames)")
    parser.add_argument("--stride", type=positive_int, help="frame stride (the loader's stride, kf_every)")
    parser.add_argument(
        "--dataset-option", action="append", type=_key_value, default=[], metavar="KEY=VALUE",
        help="further loader argument, e.g. depth_file=raw or split=all (repeatable)",
    )  # fmt: skip
    parser.add_argument("--metrics", help="comma-separated metric groups: recon, depth, pose (default: the dataset's)")
    parser.add_argument("--resolution", type=_resolution, help="loader crop-resize WxH (default: from the model)")
    parser.add_argument("--crop-size", type=_crop_size, help="central crop for recon metrics, or 'full' (default: 224)")
    parser.add_argument("--recon-alignment", choices=("median", "umeyama"), help="coarse recon alignment")
    parser.add_argument("--recon-frame", choices=("first_camera", "world"), default="first_camera")
    parser.add_argument("--recon-backend", choices=("open3d", "numpy"), default="open3d", help="ICP / normals")
    parser.add_argument("--depth-alignment", choices=("scale", "scale&shift", "metric"), default="scale")
    parser.add_argument("--device", help="override the accelerate device (single-process runs)")
    add_threads_argument(parser)
    parser.add_argument(
        "--dtype",
        default="float32",
        help="compute dtype (the weights cast once): float32, bfloat16, float16 or auto (bfloat16 "
        "where the device has fast bf16, else float32; printed)",
    )
    parser.add_argument("--overwrite", action="store_true", help="re-evaluate sequences already in the output")


def run(args: argparse.Namespace) -> int:
    from streamcache_vggt.eval.run import EvaluationConfig, run_evaluation

    config = EvaluationConfig(
        dataset=args.dataset,
        root=args.root,
        model=args.model,
        out_dir=args.out or f"eval-results/{args.dataset.lower()}",
        compressor=args.compressor,
        budget=args.budget,
        cache_options=dict(args.cache_option),
        frames=args.frames,
        stride=args.stride,
        dataset_options=dict(args.dataset_option),
        metrics=None if args.metrics is None else tuple(part.strip() for part in args.metrics.split(",") if part),
        resolution=args.resolution,
        crop_size=args.crop_size,
        recon_alignment=args.recon_alignment,
        recon_frame=args.recon_frame,
        recon_backend=args.recon_backend,
        depth_alignment=args.depth_alignment,
        dtype=args.dtype,
        device=args.device,
        overwrite=args.overwrite,
    )
    result = run_evaluation(config)
    if result.table:  # main process only; the other ranks stay quiet
        print(result.table, end="")
        print(
            f"{len(result.evaluated)} evaluated, {len(result.skipped)} skipped, {len(result.failed)} failed; "
            f"results in {result.out_dir}"
        )
        for name, message in result.failed.items():
            print(f"streamcache-vggt eval: {name} failed: {message}", file=sys.stderr)
    return 1 if result.failed else 0
