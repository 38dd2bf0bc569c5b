"""Benchmark runner: stream every sequence of a dataset through the model, score it, write JSON and a Markdown table.

:func:`run_evaluation` is the whole ``streamcache-vggt eval`` command as a function:

1. build the dataset loader (protocol options from :class:`EvaluationConfig`; per-dataset defaults in
   :data:`DATASET_DEFAULTS`);
2. find the sequences whose results are already in ``out_dir`` (resumable: they are skipped, after checking that
   they were produced with the same protocol, model and cache settings);
3. shard the remaining sequences across the processes of the ``accelerate`` state by index
   (``pending[rank::world_size]``, deterministic);
4. per sequence: stream the frames one at a time through ``model.stream`` (peak cache memory, FPS), then compute
   the metric groups of the protocol -- 3D reconstruction (``recon``: coarse alignment, ICP, Acc / Comp / NC),
   video depth (``depth``: one scale per video, Abs Rel, δ < 1.25) and camera pose (``pose``: ATE / RPE);
5. gather the records on the main process after every round (so an interrupted run keeps what it finished), which
   writes ``sequences/<name>.json``, ``results.json`` (per-sequence metrics, the dataset mean, every protocol
   option) and ``results.md`` (per-sequence rows, a mean row, peak cache memory and FPS columns).

The runner is device-agnostic: the model runs on the ``accelerate`` state's device (or ``EvaluationConfig.device``).
The protocol it follows is ``shared/spec/evaluation.md``; see ``docs/evaluation.md`` ("Running the benchmarks").
"""

from __future__ import annotations

import copy
import inspect
import json
import logging
import math
import os
import re
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from PIL import Image

from ..loading import load_model, parse_dtype, resolve_device
from .datasets.base import BaseSequenceDataset, SequenceData
from .metrics import (
    RECON_METRIC_KEYS,
    evaluate_reconstruction,
    evaluate_trajectory,
    evaluate_video_depth,
    weighted_average,
)
from .registry import get_dataset_class


if TYPE_CHECKING:
    from accelerate import PartialState

    from ..modeling_streamvggt import StreamVGGTModel


__all__ = [
    "DATASET_DEFAULTS",
    "METRIC_GROUPS",
    "RESULT_FORMAT_VERSION",
    "TABLE_COLUMNS",
    "EvaluationConfig",
    "EvaluationResult",
    "format_markdown_table",
    "model_input_size",
    "run_evaluation",
    "sequence_file_name",
    "summarize",
]

logger = logging.getLogger(__name__)

#: Bumped when the layout of the result files changes (stored in every file).
RESULT_FORMAT_VERSION = 1

#: Metric groups the runner can compute.
METRIC_GROUPS: tuple[str, ...] = ("recon", "depth", "pose")

_TASK_METRICS: dict[str, tuple[str, ...]] = {"mv_recon": ("recon",), "video_depth": ("depth",), "pose": ("pose",)}

#: Per-dataset protocol defaults (spec §1-§4), used where :class:`EvaluationConfig` leaves an option at ``None``.
#: ``aspect`` is ``H / W`` of the default crop-resize resolution for reconstruction datasets: width = the model's
#: ``img_size``, height rounded to the patch size as VGGT's preprocessing does (518 -> 518x392, the StreamVGGT /
#: OVGGT 7-Scenes and NRGBD setting; 518x350 for ETH3D, whose 3:2 frames Pi3 resizes to width 518 -- likely).
#: ``None`` keeps the native size and lets the model-input resize of the video-depth protocol (§3.1) handle it.
DATASET_DEFAULTS: dict[str, dict[str, Any]] = {
    "7scenes": {"metrics": ("recon",), "crop_size": 224, "recon_alignment": "median", "aspect": 3 / 4},
    "nrgbd": {"metrics": ("recon",), "crop_size": 224, "recon_alignment": "median", "aspect": 3 / 4},
    "eth3d": {"metrics": ("recon",), "crop_size": None, "recon_alignment": "umeyama", "aspect": 2 / 3},
    "bonn": {"metrics": ("depth",), "aspect": None},
    "kitti": {"metrics": ("depth",), "aspect": None},
    "tum": {"metrics": ("pose",), "aspect": None},
    # Tiny generated frames: the 224 crop would not fit, and every metric applies (exact depth and poses).
    "synthetic": {"metrics": METRIC_GROUPS, "crop_size": None, "recon_alignment": "median", "aspect": 3 / 4},
}

#: Markdown table columns per metric group: (result key, header). Arrows say which direction is better.
TABLE_COLUMNS: dict[str, tuple[tuple[str, str], ...]] = {
    "recon": (
        ("acc", "Acc ↓"),
        ("acc_med", "Acc med ↓"),
        ("comp", "Comp ↓"),
        ("comp_med", "Comp med ↓"),
        ("nc", "NC ↑"),
        ("nc_med", "NC med ↑"),
    ),
    "depth": (("Abs Rel", "Abs Rel ↓"), ("δ < 1.25", "δ < 1.25 ↑")),
    "pose": (("ATE", "ATE ↓"), ("RPE_trans", "RPE trans ↓"), ("RPE_rot_deg", "RPE rot (°) ↓")),
}

_POSE_KEYS: tuple[str, ...] = ("ATE", "RPE_trans", "RPE_rot_deg")
_STRIDE_PARAMETERS: tuple[str, ...] = ("kf_every", "stride")
_FRAMES_PARAMETERS: tuple[str, ...] = ("max_frames", "num_frames")
_SEQUENCES_DIR = "sequences"
_SUMMARY_FILE = "results.json"
_TABLE_FILE = "results.md"


@dataclass
class EvaluationConfig:
    """Everything that defines one benchmark run (the CLI flags of ``streamcache-vggt eval``).

    Options left at ``None`` take the dataset's protocol default (:data:`DATASET_DEFAULTS`, loader defaults);
    the resolved values are written into every result file.

    Attributes
    ----------
    dataset : str
        Registry name (``7scenes``, ``nrgbd``, ``eth3d``, ``bonn``, ``kitti``, ``tum``, ``synthetic``).
    root : str, optional
        Dataset root folder (not needed for ``synthetic``).
    model : str, optional
        ``save_pretrained`` folder, Hub repo id or official checkpoint (``.pt`` / ``.pth`` / ``.safetensors``);
        may be omitted when a model object is passed to :func:`run_evaluation`.
    out_dir : str
        Output folder (``sequences/*.json``, ``results.json``, ``results.md``).
    compressor, budget : optional
        Cache compressor and token budget (``StreamCacheConfig`` fields); ``None`` keeps the model's setting.
    cache_options : dict
        Further ``StreamCacheConfig`` fields (``camera_cache_mode``, ``scorer``, ...).
    frames : int, optional
        Frame cap per sequence, mapped onto the loader's ``max_frames`` / ``num_frames``.
    stride : int, optional
        Frame stride, mapped onto the loader's ``kf_every`` / ``stride``.
    dataset_options : dict
        Further loader arguments (``depth_file="raw"``, ``split="all"``, ``start=30``, ...).
    metrics : tuple[str, ...], optional
        Metric groups among :data:`METRIC_GROUPS`; default: the dataset's task.
    resolution : tuple[int, int], optional
        ``(W, H)`` crop-resize of the loader. Reconstruction needs a model-sized resolution (the predicted points
        must be pixel-aligned with the GT); the default is derived from the model's ``img_size``.
    crop_size : int or "full", optional
        Central crop entering ICP and the reconstruction metrics (224 in the CUT3R family); ``"full"`` = all
        pixels.
    recon_alignment : {"median", "umeyama"}, optional
        Coarse reconstruction alignment (CUT3R family / Pi3).
    recon_frame : {"first_camera", "world"}
        Frame of the median alignment (StreamVGGT / OVGGT keep the first camera).
    recon_backend : {"open3d", "numpy"}
        ICP and normals implementation (Open3D is the reference protocol).
    icp_threshold : float
        ICP max correspondence distance in metres.
    depth_alignment : {"scale", "scale&shift", "metric"}
        Video-depth alignment (every published run uses ``"scale"``).
    dtype : str
        Model weights dtype (``float32``, ``bfloat16``, ``float16``).
    device : str, optional
        Overrides the ``accelerate`` state's device (single-process runs).
    overwrite : bool
        Re-evaluate sequences whose results exist instead of skipping them.
    """

    dataset: str
    root: str | None = None
    model: str | None = None
    out_dir: str = "eval-results"
    compressor: str | None = None
    budget: int | None = None
    cache_options: dict[str, Any] = field(default_factory=dict)
    frames: int | None = None
    stride: int | None = None
    dataset_options: dict[str, Any] = field(default_factory=dict)
    metrics: tuple[str, ...] | None = None
    resolution: tuple[int, int] | None = None
    crop_size: int | Literal["full"] | None = None
    recon_alignment: Literal["median", "umeyama"] | None = None
    recon_frame: Literal["first_camera", "world"] = "first_camera"
    recon_backend: Literal["open3d", "numpy"] = "open3d"
    icp_threshold: float = 0.1
    depth_alignment: Literal["scale", "scale&shift", "metric"] = "scale"
    dtype: str = "float32"
    device: str | None = None
    overwrite: bool = False

    def __post_init__(self) -> None:
        self.dataset = self.dataset.lower()
        get_dataset_class(self.dataset)  # unknown names fail here, listing the known ones
        if self.metrics is not None:
            self.metrics = tuple(self.metrics)
            unknown = sorted(set(self.metrics) - set(METRIC_GROUPS))
            if unknown or not self.metrics:
                given = unknown or "(none given)"
                raise ValueError(f"Unknown metric groups {given}; known: {', '.join(METRIC_GROUPS)}.")
        for name in ("frames", "stride", "budget"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"`{name}` must be a positive integer or None, got {value!r}.")
        if self.resolution is not None:
            if len(self.resolution) != 2 or min(self.resolution) < 1:
                raise ValueError(f"`resolution` must be (W, H) with positive sides, got {self.resolution!r}.")
            self.resolution = (int(self.resolution[0]), int(self.resolution[1]))
        if self.crop_size is not None and self.crop_size != "full":
            if not isinstance(self.crop_size, int) or self.crop_size < 1:
                raise ValueError(f"`crop_size` must be a positive integer, 'full' or None, got {self.crop_size!r}.")
        if self.recon_alignment not in (None, "median", "umeyama"):
            raise ValueError(f"`recon_alignment` must be 'median' or 'umeyama', got {self.recon_alignment!r}.")
        if self.recon_frame not in ("first_camera", "world"):
            raise ValueError(f"`recon_frame` must be 'first_camera' or 'world', got {self.recon_frame!r}.")
        if self.recon_backend not in ("open3d", "numpy"):
            raise ValueError(f"`recon_backend` must be 'open3d' or 'numpy', got {self.recon_backend!r}.")
        if self.depth_alignment not in ("scale", "scale&shift", "metric"):
            raise ValueError(
                f"`depth_alignment` must be 'scale', 'scale&shift' or 'metric', got {self.depth_alignment!r}."
            )
        if not self.icp_threshold > 0:
            raise ValueError(f"`icp_threshold` must be > 0, got {self.icp_threshold}.")
        parse_dtype(self.dtype)  # unknown names raise ValueError listing the known ones
        if self.dataset != "synthetic" and self.root is None:
            raise ValueError(f"Dataset {self.dataset!r} needs `root` (the folder holding its files).")
        for key in ("compressor", "budget"):
            if key in self.cache_options:
                raise ValueError(f"Pass `{key}` as its own option, not inside `cache_options`.")

    @property
    def torch_dtype(self) -> torch.dtype:
        """The ``torch.dtype`` of :attr:`dtype`."""
        return parse_dtype(self.dtype)

    def cache_overrides(self) -> dict[str, Any]:
        """``StreamCacheConfig`` fields set by this run (``None`` values keep the model's setting)."""
        overrides = dict(self.cache_options)
        if self.compressor is not None:
            overrides["compressor"] = self.compressor
        if self.budget is not None:
            overrides["budget"] = self.budget
        return overrides


@dataclass
class EvaluationResult:
    """What :func:`run_evaluation` returns (complete on the main process; other ranks get their own share only).

    Attributes
    ----------
    records : list[dict]
        Per-sequence records in protocol order (main process: all finished sequences, including resumed ones).
    mean : dict
        Dataset scores per metric group (protocol aggregation).
    evaluated, skipped : list[str]
        Sequences evaluated in this run / taken from ``out_dir``.
    failed : dict[str, str]
        Sequence -> error message for sequences that raised (not written; a rerun retries them).
    table : str
        The Markdown table (main process).
    out_dir : Path
        Output folder.
    """

    records: list[dict[str, Any]]
    mean: dict[str, dict[str, float]]
    evaluated: list[str]
    skipped: list[str]
    failed: dict[str, str]
    table: str
    out_dir: Path


# ----------------------------------------------------------------------------------------------------------------
# Model loading and inputs
# ----------------------------------------------------------------------------------------------------------------


def model_input_size(height: int, width: int, img_size: int, patch_size: int) -> tuple[int, int]:
    """``(H, W)`` the frames are fed at: long side = ``img_size``, each side floored to a multiple of the patch.

    The video-depth protocol's "eval" resize (spec §3.1: 640x480 -> 518x378 at 518). Frames that already have
    this size (the crop-resized reconstruction datasets, e.g. 518x392) are fed unchanged.
    """
    scale = img_size / max(height, width)
    new_height = max(patch_size, int(round(height * scale)) // patch_size * patch_size)
    new_width = max(patch_size, int(round(width * scale)) // patch_size * patch_size)
    return new_height, new_width


def _resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    if image.shape[:2] == (height, width):
        return image
    # Lanczos when shrinking, bicubic when growing: the DUSt3R-family loaders' choice.
    shrinking = height * width < image.shape[0] * image.shape[1]
    resample = Image.Resampling.LANCZOS if shrinking else Image.Resampling.BICUBIC
    return np.asarray(Image.fromarray(image).resize((width, height), resample=resample))


def _frames(images: np.ndarray, height: int, width: int) -> Iterator[torch.Tensor]:
    # Lazily, one frame at a time: the stream never holds more than one input frame on the device.
    for image in images:
        resized = _resize_image(image, height, width)
        yield torch.from_numpy(np.ascontiguousarray(resized)).permute(2, 0, 1).float().div_(255.0)


def _resize_depth(depth: np.ndarray, height: int, width: int) -> tuple[np.ndarray, str]:
    """``[T, h, w]`` -> ``[T, H, W]`` bicubic (the protocol's OpenCV ``INTER_CUBIC``; torch's bicubic otherwise)."""
    if depth.shape[1:] == (height, width):
        return depth, "none"
    try:
        import cv2
    except ImportError:
        # Same kernel (a = -0.75, half-pixel centres, replicated borders) as INTER_CUBIC.
        tensor = torch.from_numpy(depth.astype(np.float32))[:, None]
        resized = torch.nn.functional.interpolate(tensor, size=(height, width), mode="bicubic", align_corners=False)
        return resized[:, 0].numpy(), "torch_bicubic"
    resized = [cv2.resize(frame.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC) for frame in depth]
    return np.stack(resized), "opencv_inter_cubic"


def _synchronize(device: torch.device) -> None:
    if device.type != "cpu" and torch.accelerator.is_available():
        torch.accelerator.synchronize(device)


def _reset_peak_memory(device: torch.device) -> None:
    if device.type != "cpu" and torch.accelerator.is_available():
        torch.accelerator.reset_peak_memory_stats(device)


def _peak_device_memory(device: torch.device) -> int | None:
    if device.type != "cpu" and torch.accelerator.is_available():
        return int(torch.accelerator.max_memory_allocated(device))
    return None


# ----------------------------------------------------------------------------------------------------------------
# Protocol resolution
# ----------------------------------------------------------------------------------------------------------------


def _dataset_kwargs(config: EvaluationConfig, model_config: Any) -> dict[str, Any]:
    """Loader arguments: ``dataset_options`` + ``--frames`` / ``--stride`` mapped onto the loader's names."""
    cls = get_dataset_class(config.dataset)
    parameters = inspect.signature(cls.__init__).parameters
    kwargs = dict(config.dataset_options)
    for value, candidates, flag in (
        (config.stride, _STRIDE_PARAMETERS, "stride"),
        (config.frames, _FRAMES_PARAMETERS, "frames"),
    ):
        if value is None:
            continue
        name = next((candidate for candidate in candidates if candidate in parameters), None)
        if name is None:
            raise ValueError(
                f"Dataset {config.dataset!r} has no frame {flag} option (its loader takes none of {candidates})."
            )
        if name in kwargs:
            raise ValueError(f"`{flag}` and dataset option {name!r} set the same thing; pass only one.")
        kwargs[name] = value
    unknown = sorted(set(kwargs) - set(parameters) - {"self"})
    if unknown:
        known = sorted(set(parameters) - {"self", "root"})
        raise ValueError(f"Unknown options {unknown} for dataset {config.dataset!r}; known: {', '.join(known)}.")
    if "resolution" in kwargs and config.resolution is not None:
        raise ValueError("`resolution` was given both as a runner option and as a dataset option; pass only one.")
    resolution = config.resolution or kwargs.pop("resolution", None)
    aspect = DATASET_DEFAULTS.get(config.dataset, {}).get("aspect")
    if resolution is None and aspect is not None:
        # Reconstruction needs pixel-aligned predictions: frames are crop-resized to a size the model takes as is.
        patch = model_config.patch_size
        resolution = (model_config.img_size, max(patch, int(round(model_config.img_size * aspect / patch)) * patch))
    kwargs["resolution"] = None if resolution is None else tuple(int(side) for side in resolution)
    return kwargs


def _evaluation_protocol(config: EvaluationConfig, dataset: BaseSequenceDataset) -> dict[str, Any]:
    """Every runner-side option that affects the numbers, resolved against the dataset defaults."""
    defaults = DATASET_DEFAULTS.get(config.dataset, {})
    metrics = config.metrics or defaults.get("metrics") or _TASK_METRICS.get(dataset.task, ())
    if not metrics:
        raise ValueError(f"Dataset {config.dataset!r} (task {dataset.task!r}) has no default metrics; pass `metrics`.")
    if config.crop_size is None:
        crop_size = defaults.get("crop_size", 224)
    else:
        crop_size = None if config.crop_size == "full" else config.crop_size
    protocol: dict[str, Any] = {"metrics": list(metrics), "input_resize": "long side = img_size, floor to patch"}
    if "recon" in metrics:
        protocol.update(
            {
                "recon_alignment": config.recon_alignment or defaults.get("recon_alignment", "median"),
                "recon_frame": config.recon_frame,
                "crop_size": crop_size,
                "icp_threshold": config.icp_threshold,
                "recon_backend": config.recon_backend,
                "confidence_filter": None,  # no standard protocol filters by confidence (spec §8.4)
            }
        )
    if "depth" in metrics:
        protocol.update(
            {
                "depth_alignment": config.depth_alignment,
                "max_depth": getattr(dataset, "max_depth", None),
                "post_clip_max": getattr(dataset, "post_clip_max", None),
                "depth_head": "depth",
            }
        )
    if "pose" in metrics:
        protocol.update({"pose_alignment": "sim3", "rpe_delta": 1})
    return protocol


def _cache_settings(model: StreamVGGTModel, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The full resolved cache config of the stream (unknown fields raise ``ValueError``)."""
    from ..configuration_streamvggt import StreamCacheConfig
    from ..stream_loop import resolve_cache_config

    try:
        resolved = resolve_cache_config(model.config.cache_config, None, **overrides)
    except TypeError as error:  # unknown field names: a user error, reported as such
        raise ValueError(str(error)) from None
    names = StreamCacheConfig.option_names()
    return {key: value for key, value in resolved.to_dict().items() if key in names}


def _jsonable(value: Any) -> Any:
    """Nested numpy / torch / tuple values -> plain JSON types (non-finite floats become ``None``)."""
    if isinstance(value, Mapping):
        return {str(key): _jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(item) for item in value]
    if isinstance(value, (np.ndarray, torch.Tensor)):
        return _jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def sequence_file_name(name: str) -> str:
    """File name of a sequence's JSON: path separators and unusual characters become ``_`` (``/`` -> ``__``)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", name.replace("/", "__")) + ".json"


def _write_json(path: Path, payload: Any) -> None:
    # Write-then-rename: an interrupted run never leaves a truncated file that a resume would trust.
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps(_jsonable(payload), indent=2, ensure_ascii=False) + "\n")
    os.replace(temporary, path)


# ----------------------------------------------------------------------------------------------------------------
# One sequence
# ----------------------------------------------------------------------------------------------------------------


def _stream_sequence(
    model: StreamVGGTModel, data: SequenceData, cache_overrides: Mapping[str, Any], device: torch.device
) -> dict[str, Any]:
    """Stream the frames one at a time; predictions on the host plus timing and cache statistics."""
    height, width = model_input_size(
        data.images.shape[1], data.images.shape[2], model.config.img_size, model.config.patch_size
    )
    world_points, depths, extrinsics = [], [], []
    peak_bytes = peak_tokens = 0
    _reset_peak_memory(device)
    _synchronize(device)
    start = time.perf_counter()
    for output in model.stream(_frames(data.images, height, width), **cache_overrides):
        # Copying to the host each frame also synchronises the device, so the timing covers the real work.
        world_points.append(output.world_points[0, 0].float().cpu().numpy())
        depths.append(output.depth[0, 0, ..., 0].float().cpu().numpy())
        extrinsics.append(output.extrinsics[0, 0].float().cpu().numpy())
        peak_bytes = max(peak_bytes, int(output.cache.memory_bytes()))
        peak_tokens = max(peak_tokens, int(sum(output.cache.stored_tokens())))
    _synchronize(device)
    seconds = time.perf_counter() - start
    return {
        "world_points": np.stack(world_points),
        "depth": np.stack(depths),
        "extrinsics": np.stack(extrinsics).astype(np.float64),
        "input_size": (height, width),
        "seconds": seconds,
        "peak_cache_bytes": peak_bytes,
        "peak_stored_tokens": peak_tokens,
        "peak_device_memory_bytes": _peak_device_memory(device),
    }


def _cam2world_from_extrinsics(extrinsics: np.ndarray) -> np.ndarray:
    """``[N, 3, 4]`` camera-from-world -> ``[N, 4, 4]`` camera-to-world."""
    matrices = np.tile(np.eye(4), (extrinsics.shape[0], 1, 1))
    matrices[:, :3, :4] = extrinsics
    return np.linalg.inv(matrices)


def _score_sequence(data: SequenceData, prediction: Mapping[str, Any], protocol: Mapping[str, Any]) -> dict[str, Any]:
    metrics: dict[str, Any] = {}
    groups = protocol["metrics"]
    gt_size = data.depths.shape[1:]
    if "recon" in groups:
        if data.intrinsics is None or data.cam2world is None:
            raise ValueError(f"Sequence {data.name!r} has no GT intrinsics / poses: 3D reconstruction needs both.")
        if tuple(prediction["input_size"]) != tuple(gt_size):
            fed_height, fed_width = prediction["input_size"]
            raise ValueError(
                "3D reconstruction needs predictions pixel-aligned with the GT, but frames of "
                f"{gt_size[1]}x{gt_size[0]} are fed at {fed_width}x{fed_height}; crop-resize the dataset to a model "
                "size with `resolution` (W = img_size, H a multiple of the patch size)."
            )
        crop_size = protocol["crop_size"]
        if crop_size is not None and crop_size > min(gt_size):
            raise ValueError(
                f"The {crop_size}x{crop_size} central crop does not fit {gt_size[1]}x{gt_size[0]} frames; pass "
                "`crop_size='full'` (CLI: --crop-size full) or a smaller crop."
            )
        metrics["recon"] = evaluate_reconstruction(
            prediction["world_points"],
            data.depths,
            data.intrinsics,
            data.cam2world,
            alignment=protocol["recon_alignment"],
            frame=protocol["recon_frame"],
            crop_size=crop_size,
            icp_threshold=protocol["icp_threshold"],
            backend=protocol["recon_backend"],
        )
    if "depth" in groups:
        pred_depth, resize = _resize_depth(prediction["depth"], *gt_size)
        result = evaluate_video_depth(
            pred_depth,
            data.depths,
            mode=protocol["depth_alignment"],
            max_depth=protocol["max_depth"],
            post_clip_max=protocol["post_clip_max"],
        )
        result["resize_to_gt"] = resize
        metrics["depth"] = result
    if "pose" in groups:
        if data.cam2world is None:
            raise ValueError(f"Sequence {data.name!r} has no GT poses: the pose metrics need them.")
        if len(data) < 3:
            raise ValueError(f"Sequence {data.name!r} has {len(data)} frames; ATE / RPE need at least 3.")
        metrics["pose"] = evaluate_trajectory(_cam2world_from_extrinsics(prediction["extrinsics"]), data.cam2world)
    return metrics


def _evaluate_sequence(
    model: StreamVGGTModel,
    dataset: BaseSequenceDataset,
    name: str,
    protocol: Mapping[str, Any],
    cache_overrides: Mapping[str, Any],
    device: torch.device,
) -> dict[str, Any]:
    data = dataset.load_sequence(name)
    prediction = _stream_sequence(model, data, cache_overrides, device)
    metrics = _score_sequence(data, prediction, protocol)
    frames = len(data)
    return {
        "sequence": name,
        "num_frames": frames,
        "frame_ids": list(data.frame_ids),
        "gt_size": list(data.depths.shape[1:]),
        "input_size": list(prediction["input_size"]),
        "metrics": metrics,
        "seconds": prediction["seconds"],
        "fps": frames / prediction["seconds"] if prediction["seconds"] > 0 else None,
        "peak_cache_bytes": prediction["peak_cache_bytes"],
        "peak_stored_tokens": prediction["peak_stored_tokens"],
        "peak_device_memory_bytes": prediction["peak_device_memory_bytes"],
        "device": str(device),
    }


# ----------------------------------------------------------------------------------------------------------------
# Aggregation and the table
# ----------------------------------------------------------------------------------------------------------------


def summarize(records: Sequence[Mapping[str, Any]], groups: Sequence[str]) -> dict[str, dict[str, float]]:
    """Dataset scores: reconstruction and pose as unweighted means over sequences, video depth weighted by each
    sequence's valid-pixel count (spec §1.8, §3.4, §8.3).

    Parameters
    ----------
    records : sequence of dict
        Per-sequence records (``record["metrics"][group]``).
    groups : sequence of str
        Metric groups to aggregate.

    Returns
    -------
    dict
        ``group -> {metric: value}`` plus ``"run"`` with total frames, total seconds, overall FPS and the peak
        cache memory over sequences.
    """
    if not records:
        return {}
    mean: dict[str, dict[str, float]] = {}
    if "recon" in groups:
        recon = [record["metrics"]["recon"] for record in records]
        mean["recon"] = {key: float(np.mean([item[key] for item in recon])) for key in RECON_METRIC_KEYS}
    if "depth" in groups:
        mean["depth"] = weighted_average([record["metrics"]["depth"] for record in records])
    if "pose" in groups:
        pose = [record["metrics"]["pose"] for record in records]
        mean["pose"] = {key: float(np.mean([item[key] for item in pose])) for key in _POSE_KEYS}
    frames = sum(int(record["num_frames"]) for record in records)
    seconds = sum(float(record["seconds"]) for record in records)
    mean["run"] = {
        "num_frames": frames,
        "seconds": seconds,
        "fps": frames / seconds if seconds > 0 else float("nan"),
        "peak_cache_bytes": max(int(record["peak_cache_bytes"]) for record in records),
        "peak_stored_tokens": max(int(record["peak_stored_tokens"]) for record in records),
    }
    return mean


def _cell(value: Any, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}f}"


def format_markdown_table(
    records: Sequence[Mapping[str, Any]],
    groups: Sequence[str],
    mean: Mapping[str, Mapping[str, float]],
    title: str | None = None,
    notes: Sequence[str] = (),
) -> str:
    """Markdown table in the papers' shape: one row per sequence, a mean row, peak cache memory and FPS columns.

    Parameters
    ----------
    records : sequence of dict
        Per-sequence records in table order.
    groups : sequence of str
        Metric groups (columns from :data:`TABLE_COLUMNS`).
    mean : dict
        Output of :func:`summarize`.
    title : str, optional
        Heading line.
    notes : sequence of str
        Bullet lines written between the title and the table (settings).

    Returns
    -------
    str
        The Markdown text.
    """
    columns = [(group, key, header) for group in groups for key, header in TABLE_COLUMNS[group]]
    headers = ["Sequence", "Frames"] + [header for _, _, header in columns] + ["Peak cache (MiB)", "FPS"]
    align = [":--", "--:"] + ["--:"] * (len(headers) - 2)
    lines = [f"# {title}", ""] if title else []
    lines += [f"- {note}" for note in notes]
    if notes:
        lines.append("")
    lines += ["| " + " | ".join(headers) + " |", "|" + "|".join(align) + "|"]
    for record in records:
        cells = [str(record["sequence"]), str(record["num_frames"])]
        cells += [_cell(record["metrics"][group][key]) for group, key, _ in columns]
        cells += [_cell(record["peak_cache_bytes"] / 2**20, 2), _cell(record["fps"], 2)]
        lines.append("| " + " | ".join(cells) + " |")
    if records:
        run = mean["run"]
        cells = ["**Mean**", str(run["num_frames"])]
        cells += [_cell(mean[group][key]) for group, key, _ in columns]
        cells += [_cell(run["peak_cache_bytes"] / 2**20, 2), _cell(run["fps"], 2)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Mean row: reconstruction and pose metrics are unweighted means over sequences; video-depth metrics are "
        "weighted by valid-pixel count. Peak cache = largest KV-cache size over the sequences; FPS = frames / "
        "streaming seconds (model forward and host copies, metrics excluded).",
    ]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------------------
# The runner
# ----------------------------------------------------------------------------------------------------------------


def _load_existing(
    out_dir: Path, names: Sequence[str], signature: Mapping[str, Any], overwrite: bool
) -> tuple[dict[str, dict[str, Any]], str | None]:
    """Finished records whose signature matches; an error message when a result of another setting is in the way."""
    done: dict[str, dict[str, Any]] = {}
    if overwrite:
        return done, None
    mismatched = []
    for name in names:
        path = out_dir / _SEQUENCES_DIR / sequence_file_name(name)
        if not path.is_file():
            continue
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            logger.warning("Ignoring unreadable result %s (%s); the sequence is evaluated again.", path, error)
            continue
        if record.get("signature") != signature or record.get("sequence") != name:
            mismatched.append(name)
            continue
        done[name] = record
    if mismatched:
        return done, (
            f"{out_dir} already holds results for {', '.join(mismatched)} computed with other settings (protocol, "
            "model or cache); use another output folder or `overwrite` (CLI: --overwrite)."
        )
    return done, None


def _broadcast(value: Any, state: PartialState) -> Any:
    if state.num_processes == 1:
        return value
    from accelerate.utils import broadcast_object_list

    return broadcast_object_list([value])[0]


def _gather(value: Any, state: PartialState) -> list[Any]:
    if state.num_processes == 1:
        return [value]
    from accelerate.utils import gather_object

    return gather_object([value])


def _process_state(config: EvaluationConfig) -> PartialState:
    """The accelerate process state; CPU processes form a gloo group when no accelerator is there to use."""
    from accelerate import PartialState
    from accelerate.utils import parse_flag_from_env

    # `PartialState()` only builds a multi-CPU group when told to use the CPU; without it, CPU-only torchrun /
    # `accelerate launch --multi_gpu` workers would each believe they are the only process.
    use_cpu = (
        config.device == "cpu" or parse_flag_from_env("ACCELERATE_USE_CPU") or not torch.accelerator.is_available()
    )
    state = PartialState(cpu=use_cpu)
    if state.num_processes == 1 and os.environ.get("MASTER_ADDR") and "WORLD_SIZE" not in os.environ:
        # What `accelerate launch --cpu --num_processes N` does without an MPI launcher: it starts one process.
        logger.warning(
            "Running as a single process although a multi-process launch was requested. `accelerate launch --cpu` "
            "starts several processes only through mpirun; on a CPU-only machine use `accelerate launch "
            "--multi_gpu --num_processes N` (torchrun, gloo) instead."
        )
    return state


def run_evaluation(
    config: EvaluationConfig,
    model: StreamVGGTModel | None = None,
    state: PartialState | None = None,
) -> EvaluationResult:
    """Run a benchmark: evaluate the pending sequences of ``config.dataset`` and write the result files.

    Under ``accelerate launch`` every process must call this with the same ``config``; sequences are sharded by
    index and the main process writes all outputs.

    Parameters
    ----------
    config : EvaluationConfig
        The run (dataset, protocol options, model, cache settings, output folder).
    model : StreamVGGTModel, optional
        An already loaded model (moved to the run's device); default: `streamcache_vggt.loading.load_model` on
        ``config.model``.
    state : accelerate.PartialState, optional
        The process state (default: ``PartialState()``, which also initialises the process group under
        ``accelerate launch``).

    Returns
    -------
    EvaluationResult
        On the main process: every finished record, the dataset mean and the table. On the other processes:
        only the records they evaluated.

    Raises
    ------
    ValueError
        For an invalid configuration, an empty dataset, or results of other settings in ``out_dir``.
    """
    state = _process_state(config) if state is None else state
    device = resolve_device(config.device) if config.device is not None else state.device
    if device.type == "cpu":
        # accelerate names the CPU "cpu:0" in multi-process runs; the model's streaming camera path is not bitwise
        # identical for "cpu" and "cpu:0", and single- and multi-process runs must give the same numbers.
        device = torch.device("cpu")
    if config.device is not None and state.num_processes > 1 and device.type != "cpu":
        logger.warning("`device=%s` overrides the accelerate device in a %d-process run.", device, state.num_processes)
    if model is None:
        if config.model is None:
            raise ValueError("Pass a model object or `model` (a folder, Hub repo id or checkpoint) in the config.")
        model = load_model(config.model, device, config.torch_dtype)
    elif model.device != device or model.dtype != config.torch_dtype:
        model = model.to(device=device, dtype=config.torch_dtype)
    model.eval()  # no-op for loaded models; dropout-free inference for a model passed in training mode
    model_id = config.model or getattr(model, "name_or_path", "") or type(model).__name__

    dataset = get_dataset_class(config.dataset)(config.root, **_dataset_kwargs(config, model.config))
    names = dataset.sequence_names()
    if not names:
        raise ValueError(
            f"No {config.dataset} sequence found under {config.root!r} (see docs/evaluation.md for the layouts)."
        )
    protocol = _evaluation_protocol(config, dataset)
    crop_size = protocol.get("crop_size")
    if crop_size is not None and dataset.resolution is not None and crop_size > min(dataset.resolution):
        # Caught here rather than per sequence, before any model time is spent.
        raise ValueError(
            f"The {crop_size}x{crop_size} central crop does not fit {dataset.resolution[0]}x{dataset.resolution[1]} "
            "frames; pass `crop_size='full'` (CLI: --crop-size full) or a smaller crop."
        )
    cache_overrides = config.cache_overrides()
    signature = _jsonable(
        {
            "format_version": RESULT_FORMAT_VERSION,
            "dataset": dataset.protocol(),
            "evaluation": protocol,
            "model": model_id,
            "dtype": str(config.torch_dtype).removeprefix("torch."),
            "cache": _cache_settings(model, cache_overrides),
        }
    )
    out_dir = Path(config.out_dir)

    # The main process decides what is pending and tells the others, so every rank runs the same rounds even
    # when the output folder is only visible to the main process.
    plan: tuple[list[str], list[str], str | None] = ([], [], None)
    if state.is_main_process:
        done, error = _load_existing(out_dir, names, signature, config.overwrite)
        plan = ([name for name in names if name not in done], list(done), error)
    pending, skipped, error = _broadcast(plan, state)
    if error is not None:
        raise ValueError(error)
    if skipped:
        logger.info("Skipping %d sequence(s) already in %s.", len(skipped), out_dir)

    evaluated: list[str] = []
    failed: dict[str, str] = {}
    own_records: list[dict[str, Any]] = []
    for round_start in range(0, len(pending), state.num_processes):
        index = round_start + state.process_index
        outcome: dict[str, Any] | None = None
        if index < len(pending):
            name = pending[index]
            logger.info("[process %d] %s (%d/%d)", state.process_index, name, index + 1, len(pending))
            try:
                outcome = _evaluate_sequence(model, dataset, name, protocol, cache_overrides, device)
                outcome.update({"signature": signature, "process_index": state.process_index})
                own_records.append(outcome)
            except Exception as exception:  # noqa: BLE001
                # One failing sequence must not leave the other ranks waiting in gather_object: report it instead.
                # The traceback is for debugging (-v); the message goes into the table notes and the exit status.
                logger.error(
                    "[process %d] %s failed: %s",
                    state.process_index,
                    name,
                    exception,
                    exc_info=logger.isEnabledFor(logging.INFO),
                )
                outcome = {"sequence": name, "error": f"{type(exception).__name__}: {exception}"}
        for item in _gather(outcome, state):
            if item is None:
                continue
            if "error" in item:
                failed[item["sequence"]] = item["error"]
                if state.is_main_process and config.overwrite:
                    # A result of the previous settings must not stand in for the failed re-evaluation.
                    (out_dir / _SEQUENCES_DIR / sequence_file_name(item["sequence"])).unlink(missing_ok=True)
                continue
            evaluated.append(item["sequence"])
            if state.is_main_process:
                _write_json(out_dir / _SEQUENCES_DIR / sequence_file_name(item["sequence"]), item)

    groups = protocol["metrics"]
    if not state.is_main_process:
        state.wait_for_everyone()
        return EvaluationResult(own_records, {}, evaluated, skipped, failed, "", out_dir)

    records = []
    for name in names:
        path = out_dir / _SEQUENCES_DIR / sequence_file_name(name)
        if path.is_file() and name not in failed:
            records.append(json.loads(path.read_text()))
    mean = summarize(records, groups)
    cache = signature["cache"]
    notes = [
        f"model: `{model_id}` ({signature['dtype']}), device: {device}, processes: {state.num_processes}",
        f"cache: compressor={cache.get('compressor')}, budget={cache.get('budget')}",
        "dataset protocol: " + ", ".join(f"{key}={value}" for key, value in dataset.protocol().items()),
        "evaluation: " + ", ".join(f"{key}={value}" for key, value in protocol.items()),
    ]
    if failed:
        failures = "; ".join(f"{name}: {message}" for name, message in failed.items())
        notes.append(f"failed (not in the table): {failures}")
    table = format_markdown_table(records, groups, mean, title=f"{config.dataset} evaluation", notes=notes)
    summary = {
        "format_version": RESULT_FORMAT_VERSION,
        "config": asdict(config),
        "signature": signature,
        "sequences": {record["sequence"]: copy.deepcopy(record["metrics"]) for record in records},
        "per_sequence_run": {
            record["sequence"]: {
                key: record[key] for key in ("num_frames", "seconds", "fps", "peak_cache_bytes", "peak_stored_tokens")
            }
            for record in records
        },
        "mean": mean,
        "failed": failed,
        "missing": [name for name in names if name not in {record["sequence"] for record in records}],
    }
    # Drop the bulky ICP / alignment details from the summary; they stay in the per-sequence files.
    for metrics in summary["sequences"].values():
        for group in metrics.values():
            for key in ("intermediates", "debug", "alignment"):
                group.pop(key, None)
    _write_json(out_dir / _SUMMARY_FILE, summary)
    (out_dir / _TABLE_FILE).write_text(table)
    logger.info(
        "Wrote %s and %s (%d sequences, %d failed).",
        out_dir / _TABLE_FILE,
        out_dir / _SUMMARY_FILE,
        len(records),
        len(failed),
    )
    state.wait_for_everyone()
    return EvaluationResult(records, mean, evaluated, skipped, failed, table, out_dir)
