"""Offline demo: render a held-out synthetic room, reconstruct it with the shipped demo model, compare with GT.

Example: ``streamcache-vggt demo --out demo_out/``. The sequence (a seed the demo model never saw in training) is
streamed through the ``streaming-3d-reconstruction`` pipeline with the model's default bounded cache (progress
bar), the usual exports are written (point cloud, poses, depth maps), plus ``demo.png``: RGB | predicted depth |
GT depth for a few frames, and the camera path seen from above (prediction Sim(3)-aligned to GT). The metrics
against ground truth, and those of scene-blind baselines, are printed and saved as ``metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .arguments import add_threads_argument

HELP = "render a held-out synthetic room, reconstruct it with the demo model (offline) and compare with GT"
DEFAULT_EXPORTS = "ply,poses,depth"
# The demo's default scene: a held-out seed (training scenes use seeds below `HELD_OUT_SEED_BASE`).
DEFAULT_SEED_OFFSET = 2026


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--model", default="demo", help="model to run (default: the shipped demo model)")
    parser.add_argument("--seed", type=int, help="scene seed (default: a held-out seed the demo model never saw)")
    parser.add_argument("--frames", type=int, default=32, help="frames to stream (default 32)")
    parser.add_argument(
        "--compressor",
        metavar="POLICY",
        help="memory policy: a registered compressor or an upstream preset, as reconstruct --compressor takes it "
        "(default: the model's, a bounded hybrid cache)",
    )
    parser.add_argument("--budget", type=int, help="cache budget in tokens (default: the model's)")
    parser.add_argument("--export", default=DEFAULT_EXPORTS, help=f"export formats (default {DEFAULT_EXPORTS})")
    parser.add_argument("--device", default="cpu", help="cpu (default), cuda:0, ...")
    add_threads_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except ImportError as error:  # scipy (renderer, metrics) or an export dependency is missing
        print(f"streamcache-vggt demo: error: {error}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..exports import Reconstruction, export_reconstruction, parse_formats
    from ..hub.loading import load_model, resolve_device
    from ..image_processing_streamvggt import StreamVGGTImageProcessor
    from ..pipeline_streamvggt import StreamingReconstructionPipeline
    from ..training.demo_sheet import write_demo_sheet
    from ..training.evaluation import (
        HELD_OUT_SEED_BASE,
        SequenceSpec,
        baseline_predictions,
        evaluate_predictions,
        held_out_sequences,
    )

    if args.frames < 2:
        raise ValueError(f"--frames must be >= 2 (poses need two frames), got {args.frames}")
    formats = parse_formats(args.export)
    seed = HELD_OUT_SEED_BASE + DEFAULT_SEED_OFFSET if args.seed is None else args.seed
    if args.seed is not None and args.seed < HELD_OUT_SEED_BASE:
        print(f"note: seed {args.seed} is in the training range (< {HELD_OUT_SEED_BASE}); not a held-out scene")
    if args.compressor is not None:
        from ..hub.policy_choices import check_policy

        check_policy(args.compressor)  # before the model loads: one line naming every choice
    device = resolve_device(args.device)
    model = load_model(args.model, device=device)
    config = model.config
    # The demo model's input size: its patch-embed width, and a height of 5/7 of it (multiple of the patch size).
    width = config.img_size
    height = max(config.patch_size, round(width * 5 / 7 / config.patch_size) * config.patch_size)
    spec = SequenceSpec(num_frames=args.frames, height=height, width=width)
    sequence = held_out_sequences([seed], spec)[0]

    processor = StreamVGGTImageProcessor.from_model_config(config)
    pipe = StreamingReconstructionPipeline(model=model, image_processor=processor, device=device)
    from ..hub.policy_choices import model_budget, policy_options

    cache_options = (
        {} if args.budget is None else {"budget": args.budget}
    ) if args.compressor is None else policy_options(args.compressor, args.budget, model_budget(model))
    fields = ("depth", "depth_conf", "world_points", "world_points_conf", "extrinsics", "intrinsics")
    collected: dict[str, list] = {name: [] for name in (*fields, "image")}
    bar = None
    if not args.no_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(sequence), unit="frame", desc="demo", dynamic_ncols=True)
    started = time.perf_counter()
    try:
        # An iterator, not a list: the pipeline returns a list for a list input (transformers' rule) only once every
        # frame is done, and the bar would then jump from 0 to the end. An iterator yields each frame as it is done.
        for result in pipe(iter(sequence.images), **cache_options):
            for name in collected:
                collected[name].append(result[name])
            if bar is not None:
                bar.update(1)
                bar.set_postfix(cache=f"{pipe.session.cache.memory_bytes() / 2**20:.2f} MiB", refresh=False)  # type: ignore[union-attr]
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - started
    session = pipe.session
    assert session is not None  # set by the pipeline's first frame
    stacked = {name: np.stack(collected[name])[None] for name in fields}
    if stacked["depth"].shape[2:4] != sequence.depths.shape[1:]:
        raise ValueError(
            f"the model saw {stacked['depth'].shape[2:4]} frames but the scene is {sequence.depths.shape[1:]}; "
            "the demo needs a model whose input size matches its rendering (img_size multiple of 7 patches)"
        )
    # the exports' default names (frame_<index:06d>, docs/exports.md), as every other command writes them
    recon = Reconstruction.from_outputs(stacked, np.stack(collected["image"]))
    out_dir = Path(args.out)
    files = export_reconstruction(recon, out_dir, formats=formats)

    extrinsics = stacked["extrinsics"][0].astype(np.float64)
    poses = np.tile(np.eye(4), (len(sequence), 1, 1))
    poses[:, :3, :4] = extrinsics
    depth = stacked["depth"][0]
    prediction = {"depth": depth[..., 0] if depth.ndim == 4 else depth, "cam2world": np.linalg.inv(poses)}
    metrics = evaluate_predictions(prediction, sequence)
    baseline = evaluate_predictions(baseline_predictions(sequence), sequence)
    sheet = write_demo_sheet(sequence, prediction, out_dir / "demo.png")
    report = {"seed": seed, "frames": len(sequence), "image_size": [height, width], "model": metrics,
              "baseline": baseline, "seconds": elapsed, "compressor": session.cache_config.compressor,
              "budget": session.cache_config.budget}
    (out_dir / "metrics.json").write_text(json.dumps(report, indent=2))

    print(f"reconstructed {len(sequence)} frames of held-out scene {seed} ({height}x{width}) in {elapsed:.1f} s "
          f"with {args.model!r} (cache: {report['compressor']}, budget {report['budget']} tokens)")
    print(f"{'metric':<26}{'model':>10}{'baseline':>10}{'ratio':>8}")
    names = (("depth AbsRel (scale-aligned)", "abs_rel"), ("depth delta<1.25", "delta_1_25"),
             ("ATE (Sim(3)-aligned)", "ate"), ("RPE rotation (deg)", "rpe_rot_deg"), ("RPE translation", "rpe_trans"))
    for label, key in names:
        ratio = metrics[key] / baseline[key] if baseline[key] else float("nan")
        print(f"{label:<26}{metrics[key]:>10.4f}{baseline[key]:>10.4f}{ratio:>8.2f}")
    print("baselines: constant per-frame depth (its GT median); straight, non-rotating, evenly spaced camera path")
    print(f"wrote {len(files) + 2} files under {out_dir} (demo.png: {sheet.name}, metrics.json)")
    return 0
