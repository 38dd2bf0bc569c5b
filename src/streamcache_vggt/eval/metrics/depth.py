"""Video-depth metrics with one alignment per sequence (Sintel / Bonn / KITTI protocol, evaluation_protocol.md §3).

All frames of a sequence are flattened together and **one** alignment is fitted over its valid pixels:

* ``"scale"`` (every published run): L1-optimal scale in depth space by 10 IRLS iterations,
* ``"scale&shift"``: L1 scale and shift by Adam (lr 1e-4, <= 1000 steps),
* ``"metric"``: none.

The arithmetic runs in PyTorch with the reference dtypes (prediction float32, GT float64; a 0-d scale times the
float32 prediction stays float32, residuals and sums are float64), because the IRLS weights ``1 / |r|`` amplify
last-bit differences. Dataset scores are averages over sequences weighted by valid-pixel counts.

Shape symbols: ``T`` frames, ``H, W`` GT resolution.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np
import torch

__all__ = [
    "DEPTH_ALIGNMENT_MODES",
    "DEPTH_METRIC_KEYS",
    "align_depth",
    "depth_metrics",
    "evaluate_video_depth",
    "weighted_average",
]

AlignmentMode = Literal["scale", "scale&shift", "metric"]

#: Alignment modes of :func:`align_depth`.
DEPTH_ALIGNMENT_MODES: tuple[str, ...] = ("scale", "scale&shift", "metric")

#: Metric names, spelled as in the reference result files and the papers' tables.
DEPTH_METRIC_KEYS: tuple[str, ...] = (
    "Abs Rel",
    "Sq Rel",
    "RMSE",
    "Log RMSE",
    "δ < 1.",
    "δ < 1.25",
    "δ < 1.25^2",
    "δ < 1.25^3",
)

_DELTA_THRESHOLDS: tuple[tuple[str, float], ...] = (
    ("δ < 1.", 1.0),
    ("δ < 1.25", 1.25),
    ("δ < 1.25^2", 1.25**2),
    ("δ < 1.25^3", 1.25**3),
)
_IRLS_ITERATIONS = 10
_IRLS_EPS = 1e-8
_MIN_SCALE = 1e-3
_ADAM_LR = 1e-4
_ADAM_MAX_ITERATIONS = 1000
_ADAM_TOLERANCE = 1e-6
_LOG_CLAMP = 1e-5


def _lower_median(values: torch.Tensor) -> torch.Tensor:
    # torch.median returns the lower middle element for even counts, as the reference.
    return values.median()


def align_depth(
    pred: torch.Tensor | np.ndarray, gt: torch.Tensor | np.ndarray, mode: AlignmentMode = "scale"
) -> tuple[torch.Tensor, dict[str, float]]:
    """Fit and apply the per-sequence alignment of ``pred`` to ``gt`` (both already masked).

    Parameters
    ----------
    pred : torch.Tensor or np.ndarray
        ``[P]`` predicted depths of the valid pixels (cast to float32).
    gt : torch.Tensor or np.ndarray
        ``[P]`` GT depths of the same pixels (cast to float64).
    mode : {"scale", "scale&shift", "metric"}
        ``scale``: ``s0 = mean(g) / mean(p)``, 10 iterations of ``w = 1 / (|s p - g| + 1e-8)``,
        ``s = sum(w p g) / sum(w p^2)``, then ``s = max(s, 1e-3)``. ``scale&shift``: Adam on ``(s, t)`` from
        ``(median(g) / median(p), 0)`` minimising ``sum |s p + t - g|``. ``metric``: identity.

    Returns
    -------
    tuple
        ``(aligned [P] float32, info)`` with ``info`` holding ``s`` (and ``s_init``, ``t``,
        ``adam_iterations_run`` where they apply).
    """
    if mode not in DEPTH_ALIGNMENT_MODES:
        raise ValueError(f"Unknown depth alignment mode {mode!r}; known: {', '.join(DEPTH_ALIGNMENT_MODES)}.")
    pred = torch.as_tensor(pred).to(torch.float32).reshape(-1)
    gt = torch.as_tensor(gt).to(torch.float64).reshape(-1)
    if pred.shape != gt.shape:
        raise ValueError(f"`pred` and `gt` must have the same number of pixels, got {pred.numel()} and {gt.numel()}.")
    if pred.numel() == 0:
        raise ValueError("No valid pixels to align.")

    if mode == "metric":
        return pred, {"s": 1.0}

    if mode == "scale":
        scale = gt.mean() / pred.mean()
        scale_init = float(scale)
        for _ in range(_IRLS_ITERATIONS):
            weights = 1.0 / ((scale * pred - gt).abs() + _IRLS_EPS)
            scale = (weights * pred * gt).sum() / (weights * pred**2).sum()
        scale = scale.clamp(min=_MIN_SCALE)
        return scale * pred, {"s_init": scale_init, "s": float(scale)}

    median_ratio = _lower_median(gt) / _lower_median(pred)
    scale = torch.tensor(float(median_ratio), dtype=torch.float32, requires_grad=True)
    shift = torch.tensor(0.0, dtype=torch.float32, requires_grad=True)
    optimizer = torch.optim.Adam([scale, shift], lr=_ADAM_LR, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0)
    previous_loss: float | None = None
    iterations = 0
    with torch.enable_grad():
        for iterations in range(1, _ADAM_MAX_ITERATIONS + 1):
            optimizer.zero_grad()
            loss = (scale * pred + shift - gt).abs().sum()
            loss.backward()
            optimizer.step()
            current = float(loss.detach())
            if previous_loss is not None and abs(current - previous_loss) < _ADAM_TOLERANCE:
                break
            previous_loss = current
    scale, shift = scale.detach(), shift.detach()
    info = {"s_init": float(median_ratio), "s": float(scale), "t": float(shift), "adam_iterations_run": iterations}
    return scale * pred + shift, info


def depth_metrics(pred: torch.Tensor | np.ndarray, gt: torch.Tensor | np.ndarray) -> dict[str, float]:
    """Abs Rel, Sq Rel, RMSE, Log RMSE and the four δ shares of aligned, masked depths.

    Parameters
    ----------
    pred : torch.Tensor or np.ndarray
        ``[P]`` aligned predicted depths (float32).
    gt : torch.Tensor or np.ndarray
        ``[P]`` GT depths (> 0).

    Returns
    -------
    dict[str, float]
        The keys of :data:`DEPTH_METRIC_KEYS`. ``δ < x`` is the share of pixels with
        ``max(d / d*, d* / d) < x`` (prediction clamped to >= 1e-5 for δ and Log RMSE).
    """
    pred = torch.as_tensor(pred).to(torch.float32).reshape(-1)
    gt = torch.as_tensor(gt).to(torch.float64).reshape(-1)
    if pred.shape != gt.shape or pred.numel() == 0:
        raise ValueError("`pred` and `gt` must be non-empty and of the same size.")
    if not bool((gt > 0).all()):
        raise ValueError("`gt` must be strictly positive on the evaluated pixels.")
    difference = pred - gt
    metrics = {
        "Abs Rel": float((difference.abs() / gt).mean()),
        "Sq Rel": float((difference**2 / gt).mean()),
        "RMSE": float((difference**2).mean().sqrt()),
    }
    clamped = pred.clamp(min=_LOG_CLAMP)
    metrics["Log RMSE"] = float(((clamped.log() - gt.log()) ** 2).mean().sqrt())
    ratio = torch.maximum(clamped / gt, gt / clamped)
    for key, threshold in _DELTA_THRESHOLDS:
        # Averaged in float32 like the reference (the shares carry ~1e-7 float32 rounding).
        metrics[key] = float((ratio < threshold).to(torch.float32).mean())
    return {key: metrics[key] for key in DEPTH_METRIC_KEYS}


def evaluate_video_depth(
    pred_depth: torch.Tensor | np.ndarray,
    gt_depth: torch.Tensor | np.ndarray,
    mode: AlignmentMode = "scale",
    max_depth: float | None = 70.0,
    post_clip_max: float | None = None,
) -> dict:
    """Evaluate one video: mask, one alignment for all frames, optional clip, metrics.

    Parameters
    ----------
    pred_depth : torch.Tensor or np.ndarray
        ``[T, H, W]`` predicted depth already resized to the GT resolution (the protocol uses OpenCV
        ``INTER_CUBIC``).
    gt_depth : torch.Tensor or np.ndarray
        ``[T, H, W]`` GT depth in metres; values <= 0 (0 or the readers' -1) are invalid.
    mode : {"scale", "scale&shift", "metric"}
        Alignment (see :func:`align_depth`).
    max_depth : float, optional
        Valid GT is ``0 < gt < max_depth`` (70 for Sintel and Bonn); ``None`` = ``gt > 0`` only (KITTI).
    post_clip_max : float, optional
        Clip aligned predictions to at most this value (Sintel: 70).

    Returns
    -------
    dict
        The metrics of :func:`depth_metrics`, ``valid_pixels`` (int) and ``alignment`` (fit details).
    """
    pred_depth = torch.as_tensor(pred_depth).to(torch.float32)
    gt_depth = torch.as_tensor(gt_depth).to(torch.float64)
    if pred_depth.shape != gt_depth.shape:
        raise ValueError(
            f"`pred_depth` {tuple(pred_depth.shape)} must be resized to the GT shape {tuple(gt_depth.shape)} first."
        )
    if max_depth is not None and max_depth <= 0:
        raise ValueError(f"`max_depth` must be positive or None, got {max_depth}.")
    mask = gt_depth > 0
    if max_depth is not None:
        mask &= gt_depth < max_depth
    valid_pixels = int(mask.sum())
    if valid_pixels == 0:
        raise ValueError("The sequence has no valid GT pixel.")
    aligned, info = align_depth(pred_depth[mask], gt_depth[mask], mode)
    if post_clip_max is not None:
        aligned = aligned.clamp(max=post_clip_max)
    result: dict = depth_metrics(aligned, gt_depth[mask])
    result["valid_pixels"] = valid_pixels
    result["alignment"] = info
    return result


def weighted_average(per_sequence: Sequence[Mapping[str, float]] | Mapping[str, Mapping[str, float]]) -> dict:
    """Dataset score: each metric averaged over sequences, weighted by ``valid_pixels``.

    Parameters
    ----------
    per_sequence : sequence or mapping of dict
        Results of :func:`evaluate_video_depth` (a list, or a mapping ``name -> result``).

    Returns
    -------
    dict[str, float]
        One weighted mean per key of :data:`DEPTH_METRIC_KEYS` present in the results.
    """
    results = list(per_sequence.values()) if isinstance(per_sequence, Mapping) else list(per_sequence)
    if not results:
        raise ValueError("No sequence results to average.")
    weights = np.array([result["valid_pixels"] for result in results], dtype=np.float64)
    if (weights <= 0).any():
        raise ValueError("Every sequence needs a positive `valid_pixels` count.")
    keys = [key for key in DEPTH_METRIC_KEYS if all(key in result for result in results)]
    values = np.array([[result[key] for key in keys] for result in results], dtype=np.float64)
    averages = (weights[:, None] * values).sum(axis=0) / weights.sum()
    return {key: float(value) for key, value in zip(keys, averages)}
