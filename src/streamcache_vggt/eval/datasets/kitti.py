"""KITTI depth (validation drives) loader (video depth, evaluation_protocol.md §3.5, §5).

Layout (GT and images gathered per drive, as the reference preparation does)::

    root/depth_selection/val_selection_cropped/groundtruth_depth_gathered/<drive>_02/*.png   uint16, metres * 256
    root/depth_selection/val_selection_cropped/image_gathered/<drive>_02/*.png              RGB, same file names

``root`` may also point directly at ``val_selection_cropped``. GT 0 = invalid; there is **no** 80 m cap
(``max_depth=None``). Each drive contributes its first 110 GT frames (sorted by name).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from .base import BaseSequenceDataset, SequenceData, read_depth_png, read_rgb

__all__ = ["KITTI_VAL_DRIVES", "KITTIDepthDataset"]

logger = logging.getLogger(__name__)

#: The 13 drives of KITTI's depth-completion validation split (the drives the reference downloads).
KITTI_VAL_DRIVES: tuple[str, ...] = (
    "2011_09_26_drive_0002_sync", "2011_09_26_drive_0005_sync", "2011_09_26_drive_0013_sync",
    "2011_09_26_drive_0020_sync", "2011_09_26_drive_0023_sync", "2011_09_26_drive_0036_sync",
    "2011_09_26_drive_0079_sync", "2011_09_26_drive_0095_sync", "2011_09_26_drive_0113_sync",
    "2011_09_28_drive_0037_sync", "2011_09_29_drive_0026_sync", "2011_09_30_drive_0016_sync",
    "2011_10_03_drive_0047_sync",
)  # fmt: skip

_DEPTH_SCALE = 256.0


class KITTIDepthDataset(BaseSequenceDataset):
    """KITTI validation drives for video depth.

    Parameters
    ----------
    root : str or Path
        KITTI root (see module docstring).
    max_frames : int
        First GT frames per drive (protocol: 110; long variants up to 500). There is no stride option.
    drives : tuple[str, ...], optional
        Drive names without the ``_02`` suffix (default: every gathered drive present, sorted).
    resolution : tuple[int, int], optional
        ``(W, H)`` crop-resize target; ``None`` = native (the video-depth protocol evaluates at GT size).
    """

    name = "kitti"
    training_options: ClassVar[dict[str, Any] | None] = {}  # depth only: distillation (no poses)
    task = "video_depth"
    frame_options = ("max_frames",)
    default_metrics = ("depth",)

    def __init__(
        self,
        root: str | Path | None,
        max_frames: int = 110,
        drives: tuple[str, ...] | None = None,
        resolution: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(root, resolution)
        if max_frames < 1:
            raise ValueError(f"`max_frames` must be >= 1, got {max_frames}.")
        self.max_frames, self.drives = max_frames, drives
        nested = self.root / "depth_selection" / "val_selection_cropped"
        self.base = nested if nested.is_dir() else self.root
        if not (self.base / "groundtruth_depth_gathered").is_dir():
            raise ValueError(f"No groundtruth_depth_gathered/ under {str(self.root)!r} (see the KITTI layout).")

    def protocol(self) -> dict[str, Any]:
        return super().protocol() | {"max_frames": self.max_frames, "max_depth": self.max_depth}

    def sequence_names(self) -> list[str]:
        found = sorted(
            path.name[: -len("_02")]
            for path in (self.base / "groundtruth_depth_gathered").iterdir()
            if path.is_dir() and path.name.endswith("_02")
        )
        names = [name for name in found if self.drives is None or name in self.drives]
        if self.drives is None and set(names) != set(KITTI_VAL_DRIVES):
            logger.info("KITTI: %d drives present (the protocol uses the 13 validation drives).", len(names))
        return names

    def _load(self, name: str) -> SequenceData:
        gt_files = sorted((self.base / "groundtruth_depth_gathered" / f"{name}_02").glob("*.png"))[: self.max_frames]
        if len(gt_files) < self.max_frames:
            logger.warning("KITTI %s: only %d of %d GT frames.", name, len(gt_files), self.max_frames)
        if not gt_files:
            raise ValueError(f"KITTI {name}: no GT depth PNG.")
        image_dir = self.base / "image_gathered" / f"{name}_02"
        missing = [path.name for path in gt_files if not (image_dir / path.name).is_file()]
        if missing:
            raise ValueError(f"KITTI {name}: no image for GT frames {missing[:3]} in {str(image_dir)!r}.")
        return SequenceData(
            name=name,
            images=np.stack([read_rgb(image_dir / path.name) for path in gt_files]),
            depths=np.stack([read_depth_png(path, _DEPTH_SCALE) for path in gt_files]),
            frame_ids=[path.stem for path in gt_files],
        )
