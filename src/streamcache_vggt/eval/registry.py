"""Name -> dataset loader and name -> metric function look-ups for the evaluation runner.

The runner builds its loader through :data:`DATASETS` and scores every sequence through :data:`METRICS`: the
keys of its metric groups (:data:`METRIC_GROUPS`: ``recon``, ``depth``, ``pose``) name the per-sequence metric
functions here. Unknown names raise ``ValueError`` listing the known ones, so typos in a CLI flag or YAML file fail
loudly.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .datasets import (
    BaseSequenceDataset,
    BonnDataset,
    ETH3DDataset,
    KITTIDepthDataset,
    NRGBDDataset,
    SevenScenesDataset,
    TUMRGBDDataset,
)
from .datasets.synthetic import SyntheticDataset
from .metrics import (
    absolute_trajectory_error,
    evaluate_reconstruction,
    evaluate_trajectory,
    evaluate_video_depth,
    reconstruction_metrics,
    relative_pose_error,
    weighted_average,
)

__all__ = ["DATASETS", "METRICS", "METRIC_GROUPS", "build_dataset", "get_dataset_class", "get_metric"]

#: Dataset name -> loader class.
DATASETS: dict[str, type[BaseSequenceDataset]] = {
    "7scenes": SevenScenesDataset,
    "nrgbd": NRGBDDataset,
    "eth3d": ETH3DDataset,
    "bonn": BonnDataset,
    "kitti": KITTIDepthDataset,
    "tum": TUMRGBDDataset,
    "synthetic": SyntheticDataset,  # generated in memory: runner tests and smoke benchmarks without downloads
}

#: Metric name -> function. The first three are the runner's metric groups, computed once per sequence.
METRICS: dict[str, Callable[..., Any]] = {
    "recon": evaluate_reconstruction,  # 3D reconstruction: alignment, ICP, Acc / Comp / NC
    "depth": evaluate_video_depth,  # video depth: per-video scale, Abs Rel, δ < 1.25, ...
    "pose": evaluate_trajectory,  # camera pose: Sim(3) alignment, ATE, RPE
    "recon_clouds": reconstruction_metrics,
    "depth_average": weighted_average,
    "ate": absolute_trajectory_error,
    "rpe": relative_pose_error,
}

#: Metric groups the runner can compute per sequence (keys of :data:`METRICS`).
METRIC_GROUPS: tuple[str, ...] = ("recon", "depth", "pose")


def _lookup(table: dict[str, Any], kind: str, name: str) -> Any:
    key = name.lower()
    if key not in table:
        raise ValueError(f"Unknown {kind} {name!r}; known: {', '.join(sorted(table))}.")
    return table[key]


def get_dataset_class(name: str) -> type[BaseSequenceDataset]:
    """Loader class registered under ``name`` (case-insensitive)."""
    return _lookup(DATASETS, "dataset", name)


def build_dataset(name: str, root: str, **kwargs: Any) -> BaseSequenceDataset:
    """Instantiate the loader ``name`` on ``root`` with its protocol options ``kwargs``."""
    return get_dataset_class(name)(root, **kwargs)


def get_metric(name: str) -> Callable[..., Any]:
    """Metric function registered under ``name`` (case-insensitive)."""
    return _lookup(METRICS, "metric", name)
