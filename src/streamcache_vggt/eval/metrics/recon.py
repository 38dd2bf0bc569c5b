"""Multi-view 3D reconstruction metrics: Accuracy, Completeness and Normal Consistency.

Implements the reconstruction protocol of evaluation_protocol.md §1 (CUT3R family: StreamVGGT, OVGGT, CUT3R,
TTT3R; and the Pi3 variant; how to run it: ``docs/evaluation.md``):

1. back-project the GT depth into a pixel-aligned GT point cloud (:func:`backproject_depth`);
2. coarse alignment -- median z-shift plus median scale, no rotation (:func:`median_scale_shift_alignment`),
   or a closed-form Umeyama Sim(3) for the Pi3 variant;
3. keep the central 224x224 crop of every view, GT-valid pixels only (:func:`central_crop_mask`);
4. rigid point-to-point ICP, prediction -> GT, 0.1 m (:func:`icp_point_to_point`);
5. unoriented normals with Open3D's defaults (:func:`estimate_normals`);
6. nearest-neighbour Acc / Comp / NC with scipy's ``cKDTree`` (:func:`reconstruction_metrics`).

ICP and normals (steps 4 and 5, in :mod:`.registration`, re-exported here) use Open3D by default, exactly as the
reference; ``backend="numpy"`` is a scipy/numpy re-implementation for machines without Open3D. Its numbers are
close but not identical (different neighbour tie-breaking and eigen-solver), so it is a *different protocol* and is
recorded as such by the runner.

Shape symbols: ``S`` views, ``H, W`` image size, ``N`` / ``M`` points.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np
from scipy.spatial import cKDTree

from .pose import umeyama_alignment
from .registration import Backend, check_points, estimate_normals, icp_point_to_point, transform_points

__all__ = [
    "RECON_METRIC_KEYS",
    "backproject_depth",
    "central_crop_mask",
    "estimate_normals",
    "evaluate_reconstruction",
    "icp_point_to_point",
    "lower_median",
    "median_scale_shift_alignment",
    "reconstruction_metrics",
]

logger = logging.getLogger(__name__)

#: Keys returned by :func:`reconstruction_metrics`, in table order.
RECON_METRIC_KEYS: tuple[str, ...] = (
    "acc",
    "acc_med",
    "comp",
    "comp_med",
    "nc1",
    "nc1_med",
    "nc2",
    "nc2_med",
    "nc",
    "nc_med",
)


def lower_median(values: np.ndarray, axis: int | None = None) -> np.ndarray:
    """Median that takes the lower middle element for even counts (PyTorch ``median`` semantics).

    The CUT3R-family coarse alignment runs ``torch.nanmedian``; using the ordinary median instead moves the
    recon metrics by up to ~5e-5 relative, so the reference semantics are reproduced here.

    Parameters
    ----------
    values : np.ndarray
        Input array; NaNs must already be removed.
    axis : int, optional
        Axis to reduce; ``None`` flattens.

    Returns
    -------
    np.ndarray
        The lower median, same dtype as ``values``.
    """
    values = np.asarray(values)
    if axis is None:
        values = values.reshape(-1)
        axis = 0
    count = values.shape[axis]
    if count == 0:
        raise ValueError("lower_median of an empty array.")
    kth = (count - 1) // 2
    return np.take(np.partition(values, kth, axis=axis), kth, axis=axis)


def backproject_depth(
    depth: np.ndarray, intrinsics: np.ndarray, cam2world: np.ndarray | None = None
) -> np.ndarray:
    """Back-project z-depth maps into point maps (OpenCV camera, integer pixel centres).

    ``X_cam = ((u - cx) z / fx, (v - cy) z / fy, z)`` with ``u`` the column and ``v`` the row index, then
    ``X_world = R X_cam + t`` when a camera-to-world pose is given. Computation stays in the input dtype
    (float32 inputs give float32 points, as the reference).

    Parameters
    ----------
    depth : np.ndarray
        ``[S, H, W]`` (or ``[H, W]``) z-depth in metres; invalid pixels may hold any value.
    intrinsics : np.ndarray
        ``[S, 3, 3]`` or ``[3, 3]`` pinhole matrices (zero skew).
    cam2world : np.ndarray, optional
        ``[S, 4, 4]`` or ``[4, 4]`` camera-to-world poses. ``None`` returns camera-frame points.

    Returns
    -------
    np.ndarray
        ``[S, H, W, 3]`` (or ``[H, W, 3]``) points.
    """
    depth = np.asarray(depth)
    single = depth.ndim == 2
    if single:
        depth = depth[None]
    if depth.ndim != 3:
        raise ValueError(f"`depth` must have shape [S, H, W] or [H, W], got {tuple(depth.shape)}.")
    num_views, height, width = depth.shape
    dtype = depth.dtype if np.issubdtype(depth.dtype, np.floating) else np.float64
    depth = depth.astype(dtype, copy=False)
    intrinsics = np.broadcast_to(np.asarray(intrinsics, dtype=dtype), (num_views, 3, 3))
    fx, fy = intrinsics[:, 0, 0, None, None], intrinsics[:, 1, 1, None, None]
    cx, cy = intrinsics[:, 0, 2, None, None], intrinsics[:, 1, 2, None, None]
    u = np.arange(width, dtype=dtype)[None, None, :]
    v = np.arange(height, dtype=dtype)[None, :, None]
    points = np.stack(
        np.broadcast_arrays((u - cx) * depth / fx, (v - cy) * depth / fy, depth), axis=-1
    ).astype(dtype, copy=False)
    if cam2world is not None:
        cam2world = np.broadcast_to(np.asarray(cam2world, dtype=dtype), (num_views, 4, 4))
        rotation, translation = cam2world[:, :3, :3], cam2world[:, :3, 3]
        points = np.einsum("sij,shwj->shwi", rotation, points) + translation[:, None, None, :]
    return points[0] if single else points


def central_crop_mask(height: int, width: int, crop_size: int | None = 224) -> np.ndarray:
    """Boolean ``[H, W]`` mask of the central ``crop_size`` square used by the CUT3R-family metrics.

    Rows ``[H//2 - c//2, H//2 + c//2)`` and columns ``[W//2 - c//2, W//2 + c//2)``; ``None`` keeps all pixels
    (Spann3R at 224 px, Pi3). The crop must fit inside the image.
    """
    mask = np.zeros((height, width), dtype=bool)
    if crop_size is None:
        mask[:] = True
        return mask
    if crop_size > height or crop_size > width:
        raise ValueError(f"crop_size={crop_size} does not fit an image of {height}x{width}.")
    top, left = height // 2 - crop_size // 2, width // 2 - crop_size // 2
    mask[top : top + crop_size, left : left + crop_size] = True
    return mask


def median_scale_shift_alignment(
    pred_points: np.ndarray, gt_points: np.ndarray, valid_mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Coarse CUT3R-family alignment: median z-shift and median scale, no rotation (evaluation_protocol.md §1.4).

    Both clouds must already be in the same camera-1 frame (GT moved by ``inv(cam2world[0])``). Statistics are
    lower medians over the GT-valid pixels of all views. Each cloud's z is shifted by its own median z; the
    prediction is multiplied by ``gt_scale / pred_scale`` where ``scale = median(||p - median(p)||)``. The
    centre is not subtracted. Runs in the input dtype (float32 in the reference).

    Parameters
    ----------
    pred_points, gt_points : np.ndarray
        ``[..., 3]`` point maps of identical shape.
    valid_mask : np.ndarray
        Boolean ``[...]`` GT validity.

    Returns
    -------
    tuple
        ``(pred_aligned, gt_shifted, info)`` with ``info`` holding ``gt_shift_z``, ``pred_shift_z``,
        ``gt_scale``, ``pred_scale`` (after clipping to [1e-3, 1e3]) and ``pred_multiplier``.
    """
    pred_points, gt_points = np.asarray(pred_points), np.asarray(gt_points)
    valid_mask = np.asarray(valid_mask, dtype=bool)
    if pred_points.shape != gt_points.shape or pred_points.shape[-1] != 3:
        raise ValueError(
            f"`pred_points` {tuple(pred_points.shape)} and `gt_points` {tuple(gt_points.shape)} must share a "
            "shape [..., 3]."
        )
    if valid_mask.shape != gt_points.shape[:-1]:
        raise ValueError(f"`valid_mask` {tuple(valid_mask.shape)} must have shape {tuple(gt_points.shape[:-1])}.")
    if not valid_mask.any():
        raise ValueError("`valid_mask` selects no pixel.")

    def shift_z(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shift = lower_median(points[valid_mask][:, 2])
        shifted = points.copy()
        shifted[..., 2] -= shift
        return shifted, shift

    def median_scale(points: np.ndarray) -> np.ndarray:
        selected = points[valid_mask]
        center = lower_median(selected, axis=0)
        return lower_median(np.linalg.norm(selected - center, axis=-1))

    gt_shifted, gt_shift = shift_z(gt_points)
    pred_shifted, pred_shift = shift_z(pred_points)
    gt_scale = median_scale(gt_shifted)
    pred_scale = np.clip(median_scale(pred_shifted), 1e-3, 1e3)
    multiplier = gt_scale / pred_scale
    pred_aligned = pred_shifted * multiplier
    info = {
        "gt_shift_z": float(gt_shift),
        "pred_shift_z": float(pred_shift),
        "gt_scale": float(gt_scale),
        "pred_scale": float(pred_scale),
        "pred_multiplier": float(multiplier),
    }
    return pred_aligned, gt_shifted, info


def reconstruction_metrics(
    pred_points: np.ndarray,
    gt_points: np.ndarray,
    pred_normals: np.ndarray | None = None,
    gt_normals: np.ndarray | None = None,
    backend: Backend = "open3d",
) -> dict[str, float]:
    """Accuracy, Completeness and unoriented Normal Consistency of two aligned clouds (evaluation_protocol.md §1.8).

    * ``acc`` / ``acc_med``: mean / median distance from each predicted point to its nearest GT point;
      ``nc1`` / ``nc1_med``: mean / median of ``|n_gt[nn(p)] . n_pred[p]|`` over the same pairs.
    * ``comp`` / ``comp_med``: mean / median distance from each GT point to its nearest predicted point;
      ``nc2`` / ``nc2_med``: mean / median of ``|n_gt[g] . n_pred[nn(g)]|``.
    * ``nc = (nc1 + nc2) / 2``, ``nc_med = (nc1_med + nc2_med) / 2``; plus ``n_pred``, ``n_gt``.

    Parameters
    ----------
    pred_points : np.ndarray
        ``[N, 3]`` predicted cloud (already aligned).
    gt_points : np.ndarray
        ``[M, 3]`` GT cloud.
    pred_normals, gt_normals : np.ndarray, optional
        ``[N, 3]`` / ``[M, 3]`` normals; estimated with :func:`estimate_normals` when omitted.
    backend : {"open3d", "numpy"}
        Normal estimator used for missing normals.

    Returns
    -------
    dict[str, float]
        The ten metrics of :data:`RECON_METRIC_KEYS` plus ``n_pred`` and ``n_gt``.
    """
    pred_points = check_points(pred_points, "pred_points").astype(np.float64)
    gt_points = check_points(gt_points, "gt_points").astype(np.float64)
    pred_normals = estimate_normals(pred_points, backend) if pred_normals is None else np.asarray(pred_normals)
    gt_normals = estimate_normals(gt_points, backend) if gt_normals is None else np.asarray(gt_normals)
    if pred_normals.shape != pred_points.shape or gt_normals.shape != gt_points.shape:
        raise ValueError("Normals must have the same shape as their points.")
    pred_normals, gt_normals = pred_normals.astype(np.float64), gt_normals.astype(np.float64)

    acc_dist, acc_index = cKDTree(gt_points).query(pred_points, workers=-1)
    nc1 = np.abs(np.sum(gt_normals[acc_index] * pred_normals, axis=-1))
    comp_dist, comp_index = cKDTree(pred_points).query(gt_points, workers=-1)
    nc2 = np.abs(np.sum(gt_normals * pred_normals[comp_index], axis=-1))

    metrics = {
        "acc": float(np.mean(acc_dist)),
        "acc_med": float(np.median(acc_dist)),
        "comp": float(np.mean(comp_dist)),
        "comp_med": float(np.median(comp_dist)),
        "nc1": float(np.mean(nc1)),
        "nc1_med": float(np.median(nc1)),
        "nc2": float(np.mean(nc2)),
        "nc2_med": float(np.median(nc2)),
    }
    metrics["nc"] = (metrics["nc1"] + metrics["nc2"]) / 2
    metrics["nc_med"] = (metrics["nc1_med"] + metrics["nc2_med"]) / 2
    metrics["n_pred"] = int(pred_points.shape[0])
    metrics["n_gt"] = int(gt_points.shape[0])
    return metrics


def evaluate_reconstruction(
    pred_points: np.ndarray,
    gt_depth: np.ndarray,
    intrinsics: np.ndarray,
    cam2world: np.ndarray,
    valid_mask: np.ndarray | None = None,
    alignment: Literal["median", "umeyama"] = "median",
    frame: Literal["first_camera", "world"] = "first_camera",
    crop_size: int | None = 224,
    icp_threshold: float = 0.1,
    backend: Backend = "open3d",
) -> dict[str, Any]:
    """Full multi-view reconstruction evaluation of one sequence (evaluation_protocol.md §1.2-§1.10).

    Parameters
    ----------
    pred_points : np.ndarray
        ``[S, H, W, 3]`` predicted point maps. For ``alignment="median"`` they are in the predicted first
        camera's frame (StreamVGGT's world-point head); for ``"umeyama"`` any frame.
    gt_depth : np.ndarray
        ``[S, H, W]`` GT z-depth in metres (0 = invalid).
    intrinsics : np.ndarray
        ``[S, 3, 3]`` or ``[3, 3]`` GT intrinsics at this resolution.
    cam2world : np.ndarray
        ``[S, 4, 4]`` GT camera-to-world poses (OpenCV axes).
    valid_mask : np.ndarray, optional
        ``[S, H, W]`` GT validity; default ``depth > 0`` and finite back-projection.
    alignment : {"median", "umeyama"}
        ``"median"``: CUT3R-family z-shift + median scale in the camera-1 frame; ``"umeyama"``: Pi3's
        closed-form Sim(3) on valid pixel correspondences, in the GT world frame.
    frame : {"first_camera", "world"}
        Median alignment only: ``"first_camera"`` keeps the shifted camera-1 frame (StreamVGGT / OVGGT);
        ``"world"`` adds the GT z-shift back and maps both clouds by ``cam2world[0]`` (CUT3R / Spann3R /
        TTT3R). Equal up to float rounding.
    crop_size : int, optional
        Central crop entering ICP and the metrics (224 in the CUT3R family; ``None`` = full image).
    icp_threshold : float
        ICP max correspondence distance in metres.
    backend : {"open3d", "numpy"}
        ICP / normal implementation (see module docstring).

    Returns
    -------
    dict
        The metrics of :func:`reconstruction_metrics` plus ``"intermediates"`` (alignment statistics,
        pixel counts, ICP result).
    """
    if alignment not in ("median", "umeyama"):
        raise ValueError(f"Unknown alignment {alignment!r}; known: 'median', 'umeyama'.")
    if frame not in ("first_camera", "world"):
        raise ValueError(f"Unknown frame {frame!r}; known: 'first_camera', 'world'.")
    pred_points = np.asarray(pred_points)
    gt_depth = np.asarray(gt_depth)
    if gt_depth.ndim != 3:
        raise ValueError(f"`gt_depth` must have shape [S, H, W], got {tuple(gt_depth.shape)}.")
    if pred_points.shape != gt_depth.shape + (3,):
        raise ValueError(f"`pred_points` must have shape {gt_depth.shape + (3,)}, got {tuple(pred_points.shape)}.")
    cam2world = np.asarray(cam2world)
    if cam2world.shape != (gt_depth.shape[0], 4, 4):
        raise ValueError(f"`cam2world` must have shape [{gt_depth.shape[0]}, 4, 4], got {tuple(cam2world.shape)}.")
    num_views, height, width = gt_depth.shape

    # Steps 1-4 stay in float32 like the reference (PyTorch); ICP and metrics run in float64.
    work_dtype = np.float32
    gt_world = backproject_depth(gt_depth.astype(work_dtype), intrinsics, cam2world.astype(work_dtype))
    if valid_mask is None:
        valid_mask = (gt_depth > 0) & np.isfinite(gt_world).all(axis=-1)
    valid_mask = np.asarray(valid_mask, dtype=bool)
    if valid_mask.shape != gt_depth.shape:
        raise ValueError(f"`valid_mask` must have shape {gt_depth.shape}, got {tuple(valid_mask.shape)}.")
    pred = pred_points.astype(work_dtype)
    intermediates: dict[str, Any] = {
        "n_valid_pixels_full_images": int(valid_mask.sum()),
        "n_valid_pixels_per_view_full": valid_mask.reshape(num_views, -1).sum(axis=1).tolist(),
    }

    if alignment == "median":
        first_inverse = np.linalg.inv(cam2world[0].astype(work_dtype))
        gt_cam1 = transform_points(gt_world, first_inverse).astype(work_dtype)
        pred_aligned, gt_aligned, info = median_scale_shift_alignment(pred, gt_cam1, valid_mask)
        intermediates.update(info)
        if frame == "world":
            back = np.array([0.0, 0.0, info["gt_shift_z"]], dtype=work_dtype)
            first = cam2world[0].astype(work_dtype)
            gt_aligned = transform_points(gt_aligned + back, first).astype(work_dtype)
            pred_aligned = transform_points(pred_aligned + back, first).astype(work_dtype)
    else:
        scale, rotation, translation = umeyama_alignment(
            pred[valid_mask].astype(np.float64), gt_world[valid_mask].astype(np.float64), with_scale=True
        )
        pred_aligned = scale * pred.astype(np.float64) @ rotation.T + translation
        gt_aligned = gt_world
        intermediates.update({"sim3_scale": float(scale), "sim3_rotation": rotation.tolist()})
        intermediates["sim3_translation"] = translation.tolist()

    keep = valid_mask & central_crop_mask(height, width, crop_size)[None]
    # StreamVGGT additionally drops non-finite predictions; GT and prediction stay pixel-aligned.
    keep &= np.isfinite(pred_aligned).all(axis=-1)
    gt_cloud = gt_aligned[keep].astype(np.float64)
    pred_cloud = pred_aligned[keep].astype(np.float64)
    intermediates["n_points_after_crop_and_mask"] = int(keep.sum())

    icp = icp_point_to_point(pred_cloud, gt_cloud, icp_threshold, backend=backend)
    pred_cloud = transform_points(pred_cloud, icp["transformation"])
    intermediates.update({f"icp_{key}": value for key, value in icp.items()})
    intermediates["icp_transformation"] = icp["transformation"].tolist()

    metrics: dict[str, Any] = reconstruction_metrics(pred_cloud, gt_cloud, backend=backend)
    metrics["intermediates"] = intermediates
    return metrics
