"""Cache fidelity against ground truth: the seed paper's ablations on long leave-and-revisit sequences.

:func:`run_fidelity` streams every long sequence (:mod:`.long_sequences`) through a model once per cache setting —
``none``, ``evict`` / ``hybrid`` with the FFN and CLCES scorers, ``merge``, the OVGGT configuration, at several
budgets, plus the paper's sweeps (``merge_ratio``, ``clces_lambda``, ``clces_window``, DAP on / off, budget
allocation), a camera-cache budget study and the policy comparison (the memory policies by name — ``none``,
``window``, the ``infinitevggt`` / ``ovggt`` presets, ``evict``, ``merge``, ``hybrid`` — at equal budgets) — and
scores each run against the ground truth:

* video depth: Abs Rel and δ < 1.25 after one median-free L1 scale per video (the evaluation protocol's ``scale``);
* camera pose: ATE (Sim(3)-aligned RMSE), RPE translation and rotation (consecutive frames);
* 3D reconstruction: Acc / Comp / NC of the point-head cloud after a Umeyama Sim(3) and ICP (every
  ``recon_stride``-th frame, every ``pixel_stride``-th pixel, to keep the KD-trees small);

each over all frames and over the **revisit frames** (the same alignment, fitted on the whole sequence, restricted
to them), plus the relative change against ``none`` and the drift of the raw outputs from ``none``'s. With
``attention_recall`` the full-cache run also replays every bounded setting (:mod:`.attention_recall`).

Budgets are in frames per layer (see `fidelity_config`).

Sequences are sharded over the processes of an ``accelerate`` launch exactly as the evaluation runner shards
datasets (``pending[round * world_size + rank]``, gathered after every round); the main process writes
``sequences/<name>.json``, ``results.json``, ``results.md`` and the PNG plots into ``out_dir``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from ..configuration_streamvggt import DEFAULT_CAMERA_FRAMES, StreamCacheConfig
from .attention_recall import AttentionRecall
from .distributed import gather as _gather
from .distributed import process_state as _process_state
from .fidelity_config import (
    _DRIFT_FIELDS,
    _METRICS,
    _SWEEP_BASE,
    CAMERA_GROUP,
    DEFAULT_POLICIES,
    MAIN_METHODS,
    POLICY_GROUP,
    SWEEPS,
    FidelityConfig,
    FidelityResult,
    Variant,
    _camera_caches,
    budget_tokens,
    build_variants,
    default_image_size,
)
from .fidelity_report import format_tables, write_plots
from .long_sequences import LongSequence, make_long_sequence
from .metrics import align_trajectory, depth_metrics, evaluate_reconstruction, evaluate_trajectory, evaluate_video_depth
from .results import jsonable as _jsonable
from .results import write_json as _write_json
from .sequence import cam2world_from_extrinsics

__all__ = [
    "CAMERA_GROUP",
    "DEFAULT_POLICIES",
    "MAIN_METHODS",
    "POLICY_GROUP",
    "SWEEPS",
    "FidelityConfig",
    "FidelityResult",
    "Variant",
    "budget_tokens",
    "build_variants",
    "format_tables",
    "run_fidelity",
    "write_plots",
]

logger = logging.getLogger(__name__)

# -- One sequence -----------------------------------------------------------------------------------------------------


def _frames(images: np.ndarray, device: torch.device, dtype: torch.dtype) -> Iterator[torch.Tensor]:
    for image in images:
        yield torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).to(device=device, dtype=dtype) / 255.0


def _stream(model, sequence: LongSequence, options: Mapping[str, Any], recall: AttentionRecall | None = None):
    """Stream a sequence with the given cache options; host arrays of the predictions."""
    depth, points, extrinsics, pose_enc = [], [], [], []
    peak_bytes = 0
    start = time.perf_counter()
    for output in model.stream(_frames(sequence.images, model.device, model.dtype), **options):
        if recall is not None:
            recall.after_frame(output)
        depth.append(output.depth[0, 0, ..., 0].float().cpu().numpy())
        points.append(output.world_points[0, 0].float().cpu().numpy())
        extrinsics.append(output.extrinsics[0, 0].float().cpu().numpy())
        pose_enc.append(output.pose_enc[0, 0].float().cpu().numpy())
        peak_bytes = max(peak_bytes, int(output.cache.memory_bytes()))
    return {
        "depth": np.stack(depth),
        "world_points": np.stack(points),
        "extrinsics": np.stack(extrinsics).astype(np.float64),
        "pose_enc": np.stack(pose_enc),
        "seconds": time.perf_counter() - start,
        "peak_cache_bytes": peak_bytes,
    }


def _subsampled_recon(prediction, sequence: LongSequence, frames: np.ndarray, pixel_stride: int, backend: str):
    if frames.size < 2:
        return {key: None for key in ("acc", "comp", "nc")}
    stride = pixel_stride
    scale = np.diag([1.0 / stride, 1.0 / stride, 1.0])
    result = evaluate_reconstruction(
        prediction["world_points"][frames, ::stride, ::stride],
        sequence.depths[frames, ::stride, ::stride],
        scale @ sequence.intrinsics[frames],
        sequence.cam2world[frames],
        alignment="umeyama",
        crop_size=None,
        backend=cast(Any, backend),
    )
    return {key: float(result[key]) for key in ("acc", "comp", "nc")}


def score_run(prediction: Mapping[str, Any], sequence: LongSequence, config: FidelityConfig) -> dict[str, Any]:
    """Metrics of one run against the ground truth: ``overall``, ``revisit`` and ``per_frame`` curves."""
    gt_depth = sequence.depths.astype(np.float64)
    valid = gt_depth > 0
    video = evaluate_video_depth(prediction["depth"], gt_depth, mode="scale", max_depth=None)
    scale = video["alignment"]["s"]
    aligned_depth = scale * prediction["depth"].astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        relative = np.where(valid, np.abs(aligned_depth - gt_depth) / np.where(valid, gt_depth, 1.0), 0.0)
    valid_per_frame = np.maximum(valid.reshape(len(sequence), -1).sum(1), 1)
    per_frame_abs_rel = relative.reshape(len(sequence), -1).sum(1) / valid_per_frame

    pred_c2w = cam2world_from_extrinsics(prediction["extrinsics"])
    pose = evaluate_trajectory(pred_c2w, sequence.cam2world)
    aligned, _ = align_trajectory(pred_c2w, sequence.cam2world)
    position_error = np.linalg.norm(aligned[:, :3, 3] - sequence.cam2world[:, :3, 3], axis=1)
    gt_relative = np.linalg.inv(sequence.cam2world[:-1]) @ sequence.cam2world[1:]
    pred_relative = np.linalg.inv(aligned[:-1]) @ aligned[1:]
    step_error = np.linalg.inv(gt_relative) @ pred_relative
    from scipy.spatial.transform import Rotation

    step_trans = np.linalg.norm(step_error[:, :3, 3], axis=1)
    step_rot = np.degrees(np.linalg.norm(Rotation.from_matrix(step_error[:, :3, :3]).as_rotvec(), axis=1))

    all_frames = np.arange(0, len(sequence), config.recon_stride)
    overall = {
        "Abs Rel": video["Abs Rel"],
        "δ < 1.25": video["δ < 1.25"],
        "ATE": pose["ATE"],
        "RPE_trans": pose["RPE_trans"],
        "RPE_rot_deg": pose["RPE_rot_deg"],
    }
    overall |= _subsampled_recon(prediction, sequence, all_frames, config.pixel_stride, config.recon_backend)

    revisit_frames = np.flatnonzero(sequence.revisit)
    revisit: dict[str, float | None] = {key: None for key in _METRICS}
    if revisit_frames.size:
        mask = np.zeros_like(valid)
        mask[revisit_frames] = valid[revisit_frames]
        if mask.any():
            depth_revisit = depth_metrics(aligned_depth[mask], gt_depth[mask])
            revisit["Abs Rel"], revisit["δ < 1.25"] = depth_revisit["Abs Rel"], depth_revisit["δ < 1.25"]
        revisit["ATE"] = float(np.sqrt(np.mean(position_error[revisit_frames] ** 2)))
        pairs = revisit_frames[revisit_frames >= 1] - 1  # the step into each revisit frame
        if pairs.size:
            revisit["RPE_trans"] = float(np.sqrt(np.mean(step_trans[pairs] ** 2)))
            revisit["RPE_rot_deg"] = float(np.sqrt(np.mean(step_rot[pairs] ** 2)))
        recon_frames = revisit_frames[:: config.recon_stride]
        revisit |= _subsampled_recon(prediction, sequence, recon_frames, config.pixel_stride, config.recon_backend)
    return {
        "overall": overall,
        "revisit": revisit,
        "per_frame": {"abs_rel": per_frame_abs_rel.tolist(), "position_error": position_error.tolist()},
        "seconds": prediction["seconds"],
        "fps": len(sequence) / prediction["seconds"] if prediction["seconds"] > 0 else None,
        "peak_cache_bytes": prediction["peak_cache_bytes"],
    }


def _relative_drift(mine: Mapping[str, np.ndarray], reference: Mapping[str, np.ndarray]) -> dict[str, float]:
    drift = {}
    for name in _DRIFT_FIELDS:
        denominator = float(np.linalg.norm(reference[name]))
        drift[name] = float(np.linalg.norm(mine[name] - reference[name]) / max(denominator, 1e-30))
    return drift


def _resolved_options(model, variant: Variant, grid: tuple[int, int], num_frames: int) -> dict[str, Any]:
    """Cache overrides of a variant for ``model``: its options plus ``budget`` / ``camera_budget`` in tokens.

    A policy-comparison row's budget comes from the model's cache settings, the same total for every policy; a
    preset's options are the preset's at that budget (`policy_choices.policy_options`)."""
    from ..hub.policy_choices import policy_options
    from ..stream_loop import resolve_cache_config

    options = dict(variant.options)
    if variant.group == POLICY_GROUP:
        if variant.budget_frames is None:
            return options
        total = budget_tokens(model.config.cache_config, model.config.depth, variant.budget_frames, grid,
                              model.config.patch_start_idx)
        return policy_options(variant.preset, total) if variant.preset else options | {"budget": total}
    resolved = resolve_cache_config(model.config.cache_config, None, **options)
    if variant.budget_frames is not None:
        options["budget"] = budget_tokens(
            resolved, model.config.depth, variant.budget_frames, grid, model.config.patch_start_idx
        )
    if variant.camera_frames is not None:
        caches, entries = _camera_caches(model.config, resolved)
        options["camera_budget"] = caches * entries * variant.camera_frames
    return options


def _signature(model, options: Mapping[str, Any]) -> str:
    """The full resolved cache setting of ``options``: rows that resolve alike are streamed once."""
    from ..stream_loop import resolve_cache_config

    resolved = resolve_cache_config(model.config.cache_config, None, **options).to_dict()
    names = StreamCacheConfig.option_names()
    settings = {key: value for key, value in resolved.items() if key in names}
    if settings["compressor"] == "none":  # an unbounded cache ignores every budget and ranking option
        settings = {"compressor": "none", "camera_cache_mode": settings["camera_cache_mode"]}
    return json.dumps(settings, sort_keys=True, default=str)


def evaluate_sequence(
    model, sequence: LongSequence, variants: Sequence[Variant], config: FidelityConfig
) -> dict[str, Any]:
    """Stream ``sequence`` once per distinct resolved setting of ``variants``; metrics, drift, attention recall.

    Returns a record whose ``runs`` and ``recall`` map every variant's ``run_key`` to its results (variants that
    resolve to the same setting, e.g. ``OVGGT`` and ``evict (ffn)`` on a default config, share one run).
    """
    from ..stream_loop import resolve_cache_config

    patch = model.config.patch_size
    grid = (sequence.images.shape[1] // patch, sequence.images.shape[2] // patch)
    options_by_key: dict[str, dict[str, Any]] = {}
    for variant in variants:
        options_by_key.setdefault(variant.run_key, _resolved_options(model, variant, grid, len(sequence)))
    signature_of = {key: _signature(model, options) for key, options in options_by_key.items()}
    options_by_signature = {signature_of[key]: options for key, options in options_by_key.items()}
    none_signature = next(signature_of[variant.run_key] for variant in variants if not variant.bounded)

    recall = None
    if config.attention_recall:
        # Camera-study rows change nothing in the global caches: replay only the distinct global settings.
        wanted = {signature_of[v.run_key] for v in variants if v.camera_frames is None and v.group in
                  config.recall_groups}
        replay = {
            signature: resolve_cache_config(model.config.cache_config, None, **options)
            for signature, options in options_by_signature.items()
            if signature != none_signature and signature in wanted
        }
        recall = AttentionRecall(model, replay)

    logger.info("%s: none (full cache)%s", sequence.name, " + attention-recall replay" if recall else "")
    runs: dict[str, dict[str, Any]] = {}
    if recall is not None:
        with recall:
            reference = _stream(model, sequence, options_by_signature[none_signature], recall)
    else:
        reference = _stream(model, sequence, options_by_signature[none_signature])
    runs[none_signature] = score_run(reference, sequence, config)
    runs[none_signature]["drift"] = {name: 0.0 for name in _DRIFT_FIELDS}
    for signature, options in options_by_signature.items():
        if signature in runs:
            continue
        logger.info("%s: %s", sequence.name, ", ".join(f"{key}={value}" for key, value in options.items()))
        prediction = _stream(model, sequence, options)
        runs[signature] = score_run(prediction, sequence, config)
        runs[signature]["drift"] = _relative_drift(prediction, reference)
    recalls = recall.results() if recall is not None else {}
    return {
        "sequence": sequence.name,
        "path": sequence.path,
        "seed": sequence.seed,
        "num_frames": len(sequence),
        "revisit_frames": int(sequence.revisit.sum()),
        "revisit": sequence.revisit.tolist(),
        "image_size": [int(sequence.images.shape[2]), int(sequence.images.shape[1])],
        "options": options_by_key,
        "distinct_runs": len(runs),
        "runs": {key: runs[signature] for key, signature in signature_of.items()},
        "recall": {key: recalls[signature] for key, signature in signature_of.items() if signature in recalls},
    }


# -- Aggregation (the tables and plots: fidelity_report) ---------------------------------------------------------------


def _mean(values: Sequence[float | None]) -> float | None:
    finite = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.mean(finite)) if finite else None


def aggregate(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Run key -> metrics averaged over sequences (unweighted; all sequences have the same size)."""
    mean: dict[str, Any] = {}
    keys = list(records[0]["runs"]) if records else []
    for key in keys:
        runs = [record["runs"][key] for record in records]
        entry: dict[str, Any] = {}
        for part in ("overall", "revisit"):
            entry[part] = {metric: _mean([run[part][metric] for run in runs]) for metric in _METRICS}
        entry["drift"] = {name: _mean([run["drift"][name] for run in runs]) for name in _DRIFT_FIELDS}
        for curve in ("abs_rel", "position_error"):
            entry.setdefault("per_frame", {})[curve] = np.mean(
                [run["per_frame"][curve] for run in runs], axis=0
            ).tolist()
        entry["fps"] = _mean([run["fps"] for run in runs])
        entry["peak_cache_bytes"] = max(int(run["peak_cache_bytes"]) for run in runs)
        recalls = [record["recall"][key] for record in records if key in record.get("recall", {})]
        if recalls:
            entry["recall"] = {
                name: _mean([item[name] for item in recalls]) for name in ("recall", "cache_recall", "retained_recall")
            }
            for name in ("per_layer", "per_layer_cache", "per_layer_retained"):
                entry["recall"][name] = np.mean([item[name] for item in recalls], axis=0).tolist()
        mean[key] = entry
    return mean


# -- The benchmark ----------------------------------------------------------------------------------------------------


def _check_settings(model, variants: Sequence[Variant], size: tuple[int, int], num_frames: int) -> None:
    """Raise the cache's configuration errors (budget or camera budget too small) before any frame is streamed."""
    from ..cache_streamvggt import StreamVGGTCache
    from ..stream_loop import resolve_cache_config

    patch = model.config.patch_size
    grid = (size[0] // patch, size[1] // patch)
    pixels = torch.zeros(1, 1, 3, size[0], size[1])
    for variant in variants:
        options = _resolved_options(model, variant, grid, num_frames)
        cache_config = resolve_cache_config(model.config.cache_config, None, **options)
        try:
            StreamVGGTCache(model.config, cache_config).check_step(pixels)
        except ValueError as error:
            raise ValueError(f"row {variant.label!r} ({variant.group}): {error}") from None


def run_fidelity(config: FidelityConfig, model, state=None) -> FidelityResult:
    """Run the benchmark for ``model`` (a `StreamVGGTModel`); sequences sharded over the accelerate processes.

    Every process must call this with the same ``config``; the main process aggregates and writes ``out_dir``.
    """
    state = _process_state(config.device) if state is None else state
    device = torch.device(config.device) if config.device is not None else state.device
    if device.type == "cpu":
        device = torch.device("cpu")  # as the evaluation runner: "cpu:0" and "cpu" must give the same numbers
    model = model.to(device).eval()
    width, height = config.image_size or default_image_size(model.config)
    variants = build_variants(config.budgets, config.sweep_budget, config.sweeps, config.camera_frames, config.methods,
                              config.policies)
    specs = config.sequence_specs()
    out_dir = Path(config.out_dir) if config.out_dir is not None else None
    _check_settings(model, variants, (height, width), config.num_frames)

    records: list[dict[str, Any]] = []
    started = time.perf_counter()
    for round_start in range(0, len(specs), state.num_processes):
        index = round_start + state.process_index
        outcome: dict[str, Any] | None = None
        if index < len(specs):
            path, seed = specs[index]
            sequence = make_long_sequence(path, config.num_frames, height, width, seed=seed,
                                          yaw_rate_deg=config.yaw_rate_deg, min_gap=config.revisit_min_gap)
            logger.info("[process %d] %s (%d/%d)", state.process_index, sequence.name, index + 1, len(specs))
            outcome = evaluate_sequence(model, sequence, variants, config)
            outcome["process_index"] = state.process_index
        for item in _gather(outcome, state):
            if item is None:
                continue
            records.append(item)
            if state.is_main_process and out_dir is not None:
                _write_json(out_dir / "sequences" / f"{item['sequence']}.json", item)
    if not state.is_main_process:
        state.wait_for_everyone()
        return FidelityResult(variants, records, {}, "")

    order = {f"{path}-{seed}": position for position, (path, seed) in enumerate(specs)}
    records.sort(key=lambda record: order[record["sequence"]])
    mean = aggregate(records)
    patch = model.config.patch_size
    grid = (height // patch, width // patch)
    base = Variant(_SWEEP_BASE, "main", config.sweep_budget, tuple(sorted(MAIN_METHODS[_SWEEP_BASE].items())))
    resolved = _resolved_options(model, base, grid, config.num_frames)  # whether or not the main rows ran
    caches, entries = _camera_caches(model.config, model.config.cache_config)
    camera_budget = model.config.cache_config.camera_budget
    policy_tokens = [budget_tokens(model.config.cache_config, model.config.depth, budget, grid,
                                   model.config.patch_start_idx) for budget in config.budgets]
    camera_frames = DEFAULT_CAMERA_FRAMES if camera_budget is None else camera_budget // (caches * entries)
    settings = {
        "model": getattr(model, "name_or_path", "") or type(model).__name__,
        "sequences": ", ".join(record["sequence"] for record in records)
        + f" ({config.num_frames} frames, {width}x{height}, yaw {config.yaw_rate_deg:g}°/frame; revisit frames: "
        + ", ".join(str(record["revisit_frames"]) for record in records) + ")",
        "tokens per frame P": model.config.patch_start_idx + grid[0] * grid[1],
        "global layers L": model.config.depth,
        "budgets (frames per layer)": ", ".join(f"{b:g}" for b in config.budgets),
        "sweep budget (frames per layer)": config.sweep_budget,
        f"budget of {config.sweep_budget:g} frames (tokens)": resolved.get("budget"),
        "policy comparison (tokens, every policy)": ", ".join(
            f"{budget:g} frames: {tokens:,}" for budget, tokens in zip(config.budgets, policy_tokens)
        ) if config.policies else "not run",
        "camera caches": f"{caches} caches x {entries} entries per frame, camera_budget {camera_budget} "
        f"(= {camera_frames} frames each) unless a camera-study row says otherwise",
        "reconstruction": f"every {config.recon_stride}th frame, every {config.pixel_stride}th pixel, Umeyama Sim(3) "
        f"+ ICP 0.1, {config.recon_backend}",
        "device / processes": f"{device} / {state.num_processes}",
        "wall time (s)": round(time.perf_counter() - started, 1),
    }
    tables = format_tables(variants, mean, settings)
    plots: list[str] = []
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "results.md").write_text(tables)
        _write_json(out_dir / "results.json", {
            "config": asdict(config),
            "settings": settings,
            "variants": [asdict(variant) | {"run_key": variant.run_key} for variant in variants],
            "mean": mean,
        })
        if config.plots:
            plots = write_plots(variants, mean, out_dir, records[0]["revisit"] if records else None,
                                config.sweep_budget)
    state.wait_for_everyone()
    return FidelityResult(variants, records, _jsonable(mean), tables, settings, plots)


def load_results(out_dir: str | Path) -> dict[str, Any]:
    """The ``results.json`` of a finished run."""
    return json.loads((Path(out_dir) / "results.json").read_text())
