"""Benchmark dataset loaders, one file per dataset, behind the :class:`SequenceDataset` protocol."""

from .base import (
    BaseSequenceDataset,
    SequenceData,
    SequenceDataset,
    crop_resize,
    read_depth_png,
    read_rgb,
    sample_indices,
)
from .bonn import BONN_SEQUENCES, BonnDataset
from .eth3d import ETH3D_SCENES, ETH3DDataset
from .kitti import KITTI_VAL_DRIVES, KITTIDepthDataset
from .nrgbd import NRGBD_INTRINSICS, NRGBD_SCENES, NRGBDDataset
from .seven_scenes import SEVEN_SCENES_INTRINSICS, SEVEN_SCENES_TEST_SPLIT, SevenScenesDataset
from .tum import TUM_INTRINSICS, TUMRGBDDataset, read_tum_trajectory

__all__ = [
    "BONN_SEQUENCES",
    "ETH3D_SCENES",
    "KITTI_VAL_DRIVES",
    "NRGBD_INTRINSICS",
    "NRGBD_SCENES",
    "SEVEN_SCENES_INTRINSICS",
    "SEVEN_SCENES_TEST_SPLIT",
    "TUM_INTRINSICS",
    "BaseSequenceDataset",
    "BonnDataset",
    "ETH3DDataset",
    "KITTIDepthDataset",
    "NRGBDDataset",
    "SequenceData",
    "SequenceDataset",
    "SevenScenesDataset",
    "TUMRGBDDataset",
    "crop_resize",
    "read_depth_png",
    "read_rgb",
    "read_tum_trajectory",
    "sample_indices",
]
