"""One sequence: stream its frames through the model, then score the predictions with the protocol's metrics.

Frames are fed one at a time at the model-input size (:func:`model_input_size`); the predictions are copied to the
host per frame. Each metric group of the protocol calls its function from the metric table of
:mod:`streamcache_vggt.eval.registry` (``get_metric(group)``) on inputs prepared here.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from PIL import Image

from .datasets.base import BaseSequenceDataset, SequenceData
from .registry import get_metric

if TYPE_CHECKING:
    from ..modeling_streamvggt import StreamVGGTModel

__all__ = ["evaluate_sequence", "model_input_size", "score_sequence", "stream_sequence"]


def model_input_size(height: int, width: int, img_size: int, patch_size: int) -> tuple[int, int]:
    """``(H, W)`` the frames are fed at: long side = ``img_size``, each side floored to a multiple of the patch.

    The video-depth protocol's "eval" resize (evaluation_protocol.md §3.1: 640x480 -> 518x378 at 518). Frames that
    already have this size (the crop-resized reconstruction datasets, e.g. 518x392) are fed unchanged.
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
        bicubic = torch.nn.functional.interpolate(tensor, size=(height, width), mode="bicubic", align_corners=False)
        return bicubic[:, 0].numpy(), "torch_bicubic"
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


def _host(value: torch.Tensor | None, name: str) -> np.ndarray:
    if value is None:
        raise ValueError(f"The model has no `{name}` output; the evaluation needs its camera, depth and point heads.")
    return value.float().cpu().numpy()


def stream_sequence(
    model: StreamVGGTModel, data: SequenceData, cache_overrides: Mapping[str, Any], device: torch.device
) -> dict[str, Any]:
    """Stream the frames of ``data`` one at a time; predictions on the host plus timing and cache statistics.

    Parameters
    ----------
    model : StreamVGGTModel
        On ``device``, in eval mode.
    data : SequenceData
        The sequence (frames ``[N, H, W, 3]`` uint8), resized here to :func:`model_input_size`.
    cache_overrides : dict
        ``StreamCacheConfig`` fields of this stream.
    device : torch.device
        The model's device (for synchronisation and peak-memory statistics).

    Returns
    -------
    dict
        ``world_points [N, h, w, 3]``, ``depth [N, h, w]``, ``extrinsics [N, 3, 4]`` (float64), ``input_size
        (h, w)``, ``seconds``, ``peak_cache_bytes``, ``peak_stored_tokens``, ``peak_device_memory_bytes``.
    """
    height, width = model_input_size(
        data.images.shape[1], data.images.shape[2], model.config.img_size, model.config.patch_size
    )
    world_points: list[np.ndarray] = []
    depths: list[np.ndarray] = []
    extrinsics: list[np.ndarray] = []
    peak_bytes = peak_tokens = 0
    session = model.new_session(**cache_overrides)
    _reset_peak_memory(device)
    _synchronize(device)
    start = time.perf_counter()
    for output in model.stream(_frames(data.images, height, width), session=session):
        # Copying to the host each frame also synchronises the device, so the timing covers the real work.
        world_points.append(_host(output.world_points, "world_points")[0, 0])
        depths.append(_host(output.depth, "depth")[0, 0, ..., 0])
        extrinsics.append(_host(output.extrinsics, "extrinsics")[0, 0])
        peak_bytes = max(peak_bytes, int(session.cache.memory_bytes()))
        peak_tokens = max(peak_tokens, int(sum(session.cache.stored_tokens())))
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


def cam2world_from_extrinsics(extrinsics: np.ndarray) -> np.ndarray:
    """``[N, 3, 4]`` camera-from-world -> ``[N, 4, 4]`` camera-to-world."""
    matrices = np.tile(np.eye(4), (extrinsics.shape[0], 1, 1))
    matrices[:, :3, :4] = extrinsics
    return np.linalg.inv(matrices)


@dataclass
class MetricInputs:
    """The arguments of one metric-group call, plus facts about how they were prepared (added to its result)."""

    args: tuple[Any, ...]
    kwargs: dict[str, Any] = field(default_factory=dict)
    notes: dict[str, Any] = field(default_factory=dict)


def _recon_inputs(data: SequenceData, prediction: Mapping[str, Any], protocol: Mapping[str, Any]) -> MetricInputs:
    gt_size = data.depths.shape[1:]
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
    return MetricInputs(
        (prediction["world_points"], data.depths, data.intrinsics, data.cam2world),
        {
            "alignment": protocol["recon_alignment"],
            "frame": protocol["recon_frame"],
            "crop_size": crop_size,
            "icp_threshold": protocol["icp_threshold"],
            "backend": protocol["recon_backend"],
        },
    )


def _depth_inputs(data: SequenceData, prediction: Mapping[str, Any], protocol: Mapping[str, Any]) -> MetricInputs:
    pred_depth, resize = _resize_depth(prediction["depth"], *data.depths.shape[1:])
    return MetricInputs(
        (pred_depth, data.depths),
        {
            "mode": protocol["depth_alignment"],
            "max_depth": protocol["max_depth"],
            "post_clip_max": protocol["post_clip_max"],
        },
        {"resize_to_gt": resize},
    )


def _pose_inputs(data: SequenceData, prediction: Mapping[str, Any], protocol: Mapping[str, Any]) -> MetricInputs:
    if data.cam2world is None:
        raise ValueError(f"Sequence {data.name!r} has no GT poses: the pose metrics need them.")
    if len(data) < 3:
        raise ValueError(f"Sequence {data.name!r} has {len(data)} frames; ATE / RPE need at least 3.")
    return MetricInputs((cam2world_from_extrinsics(prediction["extrinsics"]), data.cam2world))


#: Metric group -> how its inputs are prepared from the GT and the predictions (the function: ``get_metric(group)``).
_METRIC_INPUTS: dict[str, Callable[[SequenceData, Mapping[str, Any], Mapping[str, Any]], MetricInputs]] = {
    "recon": _recon_inputs,
    "depth": _depth_inputs,
    "pose": _pose_inputs,
}


def score_sequence(data: SequenceData, prediction: Mapping[str, Any], protocol: Mapping[str, Any]) -> dict[str, Any]:
    """The protocol's metric groups on one sequence: ``group -> result dict`` (functions from the registry)."""
    metrics: dict[str, Any] = {}
    for group in protocol["metrics"]:
        inputs = _METRIC_INPUTS[group](data, prediction, protocol)
        metrics[group] = get_metric(group)(*inputs.args, **inputs.kwargs) | inputs.notes
    return metrics


def evaluate_sequence(
    model: StreamVGGTModel,
    dataset: BaseSequenceDataset,
    name: str,
    protocol: Mapping[str, Any],
    cache_overrides: Mapping[str, Any],
    device: torch.device,
) -> dict[str, Any]:
    """Load, stream and score sequence ``name``: the per-sequence record written to ``sequences/<name>.json``."""
    data = dataset.load_sequence(name)
    prediction = stream_sequence(model, data, cache_overrides, device)
    metrics = score_sequence(data, prediction, protocol)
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
