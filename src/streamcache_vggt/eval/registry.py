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

__all__ = [
    "DATASETS",
    "METRICS",
    "METRIC_GROUPS",
    "build_dataset",
    "dataset_names",
    "get_dataset_class",
    "get_metric",
    "training_datasets",
]

#: Dataset name -> loader class: the one table of datasets. Evaluation (``evaluate --dataset``), training (``train
#: --data NAME:ROOT``, from each class's `training_options`) and the CLI help look datasets up here; each class
#: carries its own name and options, so a new dataset is its loader plus one entry.
DATASETS: dict[str, type[BaseSequenceDataset]] = {
    cls.name: cls
    for cls in (
        SevenScenesDataset,
        NRGBDDataset,
        ETH3DDataset,
        BonnDataset,
        KITTIDepthDataset,
        TUMRGBDDataset,
        SyntheticDataset,  # generated in memory: runner tests and smoke benchmarks without downloads
    )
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


def dataset_names() -> str:
    """``"7scenes, nrgbd, ..."``: the registered dataset names, for help texts."""
    return ", ".join(DATASETS)


def training_datasets() -> dict[str, type[BaseSequenceDataset]]:
    """The datasets that can be trained on (`BaseSequenceDataset.training_options` is set), by name."""
    return {name: cls for name, cls in DATASETS.items() if cls.training_options is not None}


def build_dataset(name: str, root: str, **kwargs: Any) -> BaseSequenceDataset:
    """Instantiate the loader ``name`` on ``root`` with its protocol options ``kwargs``."""
    return get_dataset_class(name)(root, **kwargs)


def get_metric(name: str) -> Callable[..., Any]:
    """Metric function registered under ``name`` (case-insensitive)."""
    return _lookup(METRICS, "metric", name)
