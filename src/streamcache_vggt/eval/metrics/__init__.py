"""Benchmark metrics: 3D reconstruction (Acc / Comp / NC), video depth (Abs Rel, δ) and camera pose (ATE / RPE).

Pure functions on numpy arrays (or torch tensors for depth); see ``docs/design/evaluation_protocol.md`` for the
protocol each one reproduces.
"""

from .depth import (
    DEPTH_ALIGNMENT_MODES,
    DEPTH_METRIC_KEYS,
    align_depth,
    depth_metrics,
    evaluate_video_depth,
    weighted_average,
)
from .pose import (
    absolute_trajectory_error,
    align_trajectory,
    associate_timestamps,
    error_statistics,
    evaluate_trajectory,
    relative_pose_error,
    umeyama_alignment,
)
from .recon import (
    RECON_METRIC_KEYS,
    backproject_depth,
    central_crop_mask,
    estimate_normals,
    evaluate_reconstruction,
    icp_point_to_point,
    lower_median,
    median_scale_shift_alignment,
    reconstruction_metrics,
)

__all__ = [
    "DEPTH_ALIGNMENT_MODES",
    "DEPTH_METRIC_KEYS",
    "RECON_METRIC_KEYS",
    "absolute_trajectory_error",
    "align_depth",
    "align_trajectory",
    "associate_timestamps",
    "backproject_depth",
    "central_crop_mask",
    "depth_metrics",
    "error_statistics",
    "estimate_normals",
    "evaluate_reconstruction",
    "evaluate_trajectory",
    "evaluate_video_depth",
    "icp_point_to_point",
    "lower_median",
    "median_scale_shift_alignment",
    "reconstruction_metrics",
    "relative_pose_error",
    "umeyama_alignment",
    "weighted_average",
]
