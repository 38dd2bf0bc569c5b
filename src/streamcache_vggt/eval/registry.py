"""Name -> dataset loader and name -> metric function look-ups for the evaluation runner.

Unknown names raise ``ValueError`` listing the known ones, so typos in a CLI flag or YAML file fail loudly.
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


__all__ = ["DATASETS", "METRICS", "build_dataset", "get_dataset_class", "get_metric"]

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

#: Metric name -> function.
METRICS: dict[str, Callable[..., Any]] = {
    "recon": evaluate_reconstruction,
    "recon_clouds": reconstruction_metrics,
    "video_depth": evaluate_video_depth,
    "video_depth_average": weighted_average,
    "pose": evaluate_trajectory,
    "ate": absolute_trajectory_error,
    "rpe": relative_pose_error,
}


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
