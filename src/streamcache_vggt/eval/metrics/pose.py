"""Camera-pose metrics: ATE (Sim(3)-aligned RMSE) and RPE (translation, rotation in degrees).

Re-implements what the reference calls through evo (evaluation_protocol.md §4): ``main_ape`` on the translation part
with a Umeyama Sim(3) alignment (``align=True, correct_scale=True``) and ``main_rpe`` with ``delta=1`` frame over
all consecutive pairs on the aligned trajectory. Reported values are RMSEs. Poses are camera-to-world ``[N, 4, 4]``
matrices (OpenCV axes; the metrics do not depend on the camera-axis convention as long as both share one).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "absolute_trajectory_error",
    "align_trajectory",
    "associate_timestamps",
    "error_statistics",
    "evaluate_trajectory",
    "relative_pose_error",
    "umeyama_alignment",
]


def _check_poses(poses: np.ndarray, name: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"`{name}` must have shape [N, 4, 4], got {tuple(poses.shape)}.")
    return poses


def umeyama_alignment(
    source: np.ndarray, target: np.ndarray, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Closed-form least-squares similarity ``target ~= s R source + t`` (Umeyama 1991).

    With means ``mu_s, mu_t``, cross-covariance ``C = mean((t - mu_t)(s - mu_s)^T) = U D V^T`` and
    ``E = diag(1, 1, sign(det U det V))``: ``R = U E V^T``, ``s = trace(D E) / var_s``, ``t = mu_t - s R mu_s``.

    Parameters
    ----------
    source, target : np.ndarray
        ``[N, 3]`` corresponding points (``N >= 3`` not collinear for a unique rotation).
    with_scale : bool
        Estimate the scale (Sim(3)); otherwise ``s = 1`` (SE(3), Kabsch).

    Returns
    -------
    tuple
        ``(scale, rotation [3, 3], translation [3])`` as float64.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(
            f"`source` {tuple(source.shape)} and `target` {tuple(target.shape)} must share a shape [N, 3]."
        )
    if source.shape[0] < 2:
        raise ValueError(f"Umeyama alignment needs at least 2 correspondences, got {source.shape[0]}.")
    mean_source, mean_target = source.mean(axis=0), target.mean(axis=0)
    centered_source, centered_target = source - mean_source, target - mean_target
    variance_source = np.mean(np.sum(centered_source**2, axis=1))
    covariance = centered_target.T @ centered_source / source.shape[0]
    u, d, vt = np.linalg.svd(covariance)
    correction = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        correction[2, 2] = -1.0
    rotation = u @ correction @ vt
    if with_scale:
        if variance_source <= 0:
            raise ValueError("Umeyama alignment with scale needs source points that are not all identical.")
        scale = float(np.trace(np.diag(d) @ correction) / variance_source)
    else:
        scale = 1.0
    translation = mean_target - scale * rotation @ mean_source
    return scale, rotation, translation


def align_trajectory(
    pred_cam2world: np.ndarray, gt_cam2world: np.ndarray, correct_scale: bool = True
) -> tuple[np.ndarray, dict[str, np.ndarray | float]]:
    """Align a predicted trajectory to the GT with a Umeyama fit on the camera positions.

    The similarity ``(s, R_a, t_a)`` maps pose ``i`` to rotation ``R_a R_i`` and position ``s R_a t_i + t_a``.

    Parameters
    ----------
    pred_cam2world, gt_cam2world : np.ndarray
        ``[N, 4, 4]`` camera-to-world poses, paired one-to-one.
    correct_scale : bool
        Fit a Sim(3) (``True``, the protocol) or an SE(3).

    Returns
    -------
    tuple
        ``(aligned [N, 4, 4], {"scale", "R", "t"})``.
    """
    pred = _check_poses(pred_cam2world, "pred_cam2world")
    gt = _check_poses(gt_cam2world, "gt_cam2world")
    if pred.shape != gt.shape:
        raise ValueError(f"Trajectories must have the same length, got {pred.shape[0]} and {gt.shape[0]}.")
    scale, rotation, translation = umeyama_alignment(pred[:, :3, 3], gt[:, :3, 3], with_scale=correct_scale)
    aligned = pred.copy()
    aligned[:, :3, :3] = rotation @ pred[:, :3, :3]
    aligned[:, :3, 3] = scale * pred[:, :3, 3] @ rotation.T + translation
    return aligned, {"scale": scale, "R": rotation, "t": translation}


def error_statistics(errors: np.ndarray) -> dict[str, float]:
    """evo-style statistics of a 1-D error array: ``rmse, mean, median, std, min, max, sse``."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    if errors.size == 0:
        raise ValueError("No errors to summarise.")
    return {
        "rmse": float(np.sqrt(np.mean(errors**2))),
        "mean": float(np.mean(errors)),
        "median": float(np.median(errors)),
        "std": float(np.std(errors)),
        "min": float(np.min(errors)),
        "max": float(np.max(errors)),
        "sse": float(np.sum(errors**2)),
    }


def absolute_trajectory_error(
    pred_cam2world: np.ndarray, gt_cam2world: np.ndarray, align: bool = True, correct_scale: bool = True
) -> float:
    """ATE: RMSE of the camera-position error after Sim(3) alignment (evo ``ape``, translation part).

    Parameters
    ----------
    pred_cam2world, gt_cam2world : np.ndarray
        ``[N, 4, 4]`` camera-to-world poses, paired one-to-one.
    align, correct_scale : bool
        Umeyama alignment before measuring, with scale (protocol: both ``True``).

    Returns
    -------
    float
        RMSE in GT units.
    """
    return evaluate_trajectory(pred_cam2world, gt_cam2world, align=align, correct_scale=correct_scale)["ATE"]


def relative_pose_error(
    pred_cam2world: np.ndarray,
    gt_cam2world: np.ndarray,
    delta: int = 1,
    align: bool = True,
    correct_scale: bool = True,
) -> dict[str, float]:
    """RPE over all pairs ``(i, i + delta)``: ``E_i = (Q_i^-1 Q_{i+d})^-1 (P_i^-1 P_{i+d})``.

    Parameters
    ----------
    pred_cam2world, gt_cam2world : np.ndarray
        ``[N, 4, 4]`` camera-to-world poses (``P`` prediction, ``Q`` GT), paired one-to-one.
    delta : int
        Frame offset of each pair (1 in the protocol).
    align, correct_scale : bool
        Sim(3) alignment of the prediction first (as evo's ``rpe(..., align=True, correct_scale=True)``).

    Returns
    -------
    dict[str, float]
        ``RPE_trans`` (RMSE of ``||translation(E_i)||``) and ``RPE_rot_deg`` (RMSE of the rotation angle of
        ``E_i`` in degrees).
    """
    metrics = evaluate_trajectory(pred_cam2world, gt_cam2world, delta=delta, align=align, correct_scale=correct_scale)
    return {"RPE_trans": metrics["RPE_trans"], "RPE_rot_deg": metrics["RPE_rot_deg"]}


def evaluate_trajectory(
    pred_cam2world: np.ndarray,
    gt_cam2world: np.ndarray,
    delta: int = 1,
    align: bool = True,
    correct_scale: bool = True,
) -> dict:
    """ATE, RPE-trans and RPE-rot of one trajectory pair, plus evo-style statistics.

    Parameters
    ----------
    pred_cam2world, gt_cam2world : np.ndarray
        ``[N, 4, 4]`` camera-to-world poses, paired one-to-one (see :func:`associate_timestamps`).
    delta : int
        RPE frame offset.
    align, correct_scale : bool
        Sim(3) (or SE(3)) Umeyama alignment of the prediction.

    Returns
    -------
    dict
        ``ATE``, ``RPE_trans``, ``RPE_rot_deg`` (floats) and ``debug`` (alignment, statistics, pair count).
    """
    pred = _check_poses(pred_cam2world, "pred_cam2world")
    gt = _check_poses(gt_cam2world, "gt_cam2world")
    if pred.shape != gt.shape:
        raise ValueError(f"Trajectories must have the same length, got {pred.shape[0]} and {gt.shape[0]}.")
    if delta < 1 or delta >= gt.shape[0]:
        raise ValueError(f"`delta` must be in [1, {gt.shape[0] - 1}], got {delta}.")
    if align:
        aligned, similarity = align_trajectory(pred, gt, correct_scale=correct_scale)
    else:
        aligned, similarity = pred, {"scale": 1.0, "R": np.eye(3), "t": np.zeros(3)}

    ate_errors = np.linalg.norm(gt[:, :3, 3] - aligned[:, :3, 3], axis=1)

    gt_relative = np.linalg.inv(gt[:-delta]) @ gt[delta:]
    pred_relative = np.linalg.inv(aligned[:-delta]) @ aligned[delta:]
    error = np.linalg.inv(gt_relative) @ pred_relative
    rpe_trans = np.linalg.norm(error[:, :3, 3], axis=1)
    # The rotation-vector norm is accurate for tiny angles, unlike arccos((trace - 1) / 2).
    rpe_rot = np.degrees(np.linalg.norm(Rotation.from_matrix(error[:, :3, :3]).as_rotvec(), axis=1))

    ate_stats, trans_stats, rot_stats = map(error_statistics, (ate_errors, rpe_trans, rpe_rot))
    return {
        "ATE": ate_stats["rmse"],
        "RPE_trans": trans_stats["rmse"],
        "RPE_rot_deg": rot_stats["rmse"],
        "debug": {
            "sim3_pred_to_gt": {
                "scale": float(similarity["scale"]),
                "R": np.asarray(similarity["R"]).tolist(),
                "t": np.asarray(similarity["t"]).tolist(),
            },
            "ate_stats": ate_stats,
            "rpe_trans_stats": trans_stats,
            "rpe_rot_deg_stats": rot_stats,
            "n_rpe_pairs": int(error.shape[0]),
        },
    }


def associate_timestamps(
    first: np.ndarray, second: np.ndarray, max_difference: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Pair two timestamp lists one-to-one by nearest time, within ``max_difference`` seconds.

    Greedy on increasing time difference (as TUM's ``associate.py`` and evo's ``associate_trajectories``), so
    each timestamp is used at most once. When both lists have the same length the protocol instead copies the
    GT timestamps onto the prediction; do that before calling.

    Parameters
    ----------
    first, second : np.ndarray
        ``[N]`` and ``[M]`` timestamps in seconds.
    max_difference : float
        Largest accepted time difference.

    Returns
    -------
    tuple
        ``(indices_first [K], indices_second [K])`` sorted by ``first`` time.
    """
    first = np.asarray(first, dtype=np.float64).reshape(-1)
    second = np.asarray(second, dtype=np.float64).reshape(-1)
    if first.size == 0 or second.size == 0:
        raise ValueError("Cannot associate an empty timestamp list.")
    # Candidates: the two neighbours of every `first` time in the sorted `second` list (no N x M matrix).
    order_second = np.argsort(second, kind="stable")
    sorted_second = second[order_second]
    position = np.searchsorted(sorted_second, first)
    candidates_first = np.repeat(np.arange(first.size), 2)
    candidates_sorted = np.clip(np.stack([position - 1, position], axis=1).reshape(-1), 0, second.size - 1)
    candidates_second = order_second[candidates_sorted]
    difference = np.abs(first[candidates_first] - second[candidates_second])
    close = difference <= max_difference
    candidates_first, candidates_second = candidates_first[close], candidates_second[close]
    difference = difference[close]
    order = np.argsort(difference, kind="stable")
    used_first = np.zeros(first.size, dtype=bool)
    used_second = np.zeros(second.size, dtype=bool)
    pairs = []
    # Greedy one-to-one matching is sequential by nature; it runs over <= 2N timestamp candidates.
    for index_first, index_second in zip(candidates_first[order], candidates_second[order]):
        if not used_first[index_first] and not used_second[index_second]:
            used_first[index_first] = used_second[index_second] = True
            pairs.append((index_first, index_second))
    if not pairs:
        raise ValueError(f"No timestamps within {max_difference} s of each other.")
    pairs_array = np.array(sorted(pairs), dtype=np.int64)
    return pairs_array[:, 0], pairs_array[:, 1]
