"""Microsoft 7-Scenes loader (multi-view reconstruction, evaluation_protocol.md §1-§2, §5).

Layout (the official per-sequence zips extracted in place)::

    root/<scene>/seq-XX/frame-000000.color.png        640x480 RGB
    root/<scene>/seq-XX/frame-000000.depth.png        uint16 mm, raw Kinect (65535 = invalid)
    root/<scene>/seq-XX/frame-000000.depth.proj.png   uint16 mm, pseudo-GT in the RGB camera (SimpleRecon)
    root/<scene>/seq-XX/frame-000000.pose.txt         4x4 camera-to-world

Intrinsics are fixed: ``fx = fy = 525, cx = 320, cy = 240`` at 640x480. Depths > 10 m or < 1e-3 m become
invalid. The default depth file is ``depth.proj.png`` (Spann3R / CUT3R / StreamVGGT / TTT3R / Pi3); OVGGT reads
the raw ``depth.png`` -- pass ``depth_file="raw"``; results on the two are not comparable (evaluation_protocol.md §2.4).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from .base import BaseSequenceDataset, SequenceData, read_depth_png, read_rgb, sample_indices

__all__ = ["SEVEN_SCENES_INTRINSICS", "SEVEN_SCENES_TEST_SPLIT", "SevenScenesDataset"]

logger = logging.getLogger(__name__)

#: Pinhole intrinsics of every 7-Scenes colour frame at 640x480.
SEVEN_SCENES_INTRINSICS = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])

#: The 18 test sequences (``TestSplit.txt`` of each scene).
SEVEN_SCENES_TEST_SPLIT: tuple[str, ...] = (
    "chess/seq-03", "chess/seq-05", "fire/seq-03", "fire/seq-04", "heads/seq-01",
    "office/seq-02", "office/seq-06", "office/seq-07", "office/seq-09", "pumpkin/seq-01", "pumpkin/seq-07",
    "redkitchen/seq-03", "redkitchen/seq-04", "redkitchen/seq-06", "redkitchen/seq-12", "redkitchen/seq-14",
    "stairs/seq-01", "stairs/seq-04",
)  # fmt: skip

_MIN_DEPTH, _MAX_DEPTH = 1e-3, 10.0


class SevenScenesDataset(BaseSequenceDataset):
    """7-Scenes test sequences with the protocol's key-frame sampling.

    Parameters
    ----------
    root : str or Path
        Folder holding ``<scene>/seq-XX/`` (see module docstring).
    stride : int
        Take every ``stride``-th frame from frame 0 (the protocols' ``kf_every``): 200 (CUT3R / StreamVGGT: 5
        frames, 3 for stairs), 20 (Spann3R), 2 (TTT3R, OVGGT), 40 (Pi3 dense).
    max_frames : int, optional
        Cap on sampled frames (TTT3R: 200; OVGGT's is commented out upstream: ``None``).
    depth_file : {"proj", "raw"}
        ``depth.proj.png`` (default, majority protocol) or the raw ``depth.png`` (OVGGT).
    split : {"test", "all"}
        The 18 test sequences (those present under ``root``), or every ``<scene>/seq-XX`` found.
    resolution : tuple[int, int], optional
        ``(W, H)`` crop-resize target, e.g. ``(518, 392)`` for StreamVGGT / OVGGT; ``None`` = 640x480.
    """

    name = "7scenes"
    training_options: ClassVar[dict[str, Any] | None] = {"stride": 1, "split": "all"}
    task = "mv_recon"
    default_metrics = ("recon",)
    default_aspect = 3 / 4  # 518x392, the StreamVGGT / OVGGT setting

    def __init__(
        self,
        root: str | Path | None,
        stride: int = 200,
        max_frames: int | None = None,
        depth_file: Literal["proj", "raw"] = "proj",
        split: Literal["test", "all"] = "test",
        resolution: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(root, resolution)
        if depth_file not in ("proj", "raw"):
            raise ValueError(f"`depth_file` must be 'proj' or 'raw', got {depth_file!r}.")
        if split not in ("test", "all"):
            raise ValueError(f"`split` must be 'test' or 'all', got {split!r}.")
        sample_indices(1, stride, max_frames)  # validates the sampling arguments
        self.stride, self.max_frames, self.depth_file, self.split = stride, max_frames, depth_file, split

    def protocol(self) -> dict[str, Any]:
        return super().protocol() | {
            "stride": self.stride,
            "max_frames": self.max_frames,
            "depth_file": "depth.proj.png" if self.depth_file == "proj" else "depth.png",
            "split": self.split,
        }

    def sequence_names(self) -> list[str]:
        if self.split == "all":
            return sorted(f"{path.parent.name}/{path.name}" for path in self.root.glob("*/seq-*") if path.is_dir())
        present = [name for name in SEVEN_SCENES_TEST_SPLIT if (self.root / name).is_dir()]
        if len(present) < len(SEVEN_SCENES_TEST_SPLIT):
            logger.info("7-Scenes: %d of %d test sequences present.", len(present), len(SEVEN_SCENES_TEST_SPLIT))
        return present

    def _load(self, name: str) -> SequenceData:
        folder = self.root / name
        colour_files = sorted(folder.glob("frame-*.color.png"))
        if not colour_files:
            raise ValueError(f"No frame-*.color.png in {str(folder)!r}.")
        stems = [path.name[: -len(".color.png")] for path in colour_files]
        indices = sample_indices(len(stems), self.stride, self.max_frames)
        suffix, invalid = (".depth.proj.png", (0,)) if self.depth_file == "proj" else (".depth.png", (0, 65535))
        images, depths, poses = [], [], []
        for index in indices:
            stem = folder / stems[index]
            images.append(read_rgb(f"{stem}.color.png"))
            depths.append(read_depth_png(f"{stem}{suffix}", 1000.0, invalid, _MIN_DEPTH, _MAX_DEPTH))
            poses.append(np.loadtxt(f"{stem}.pose.txt", dtype=np.float64).reshape(4, 4))
        images_array = np.stack(images)
        scale = images_array.shape[2] / 640.0  # keeps the fixed intrinsics right for resized copies of the data
        intrinsics = SEVEN_SCENES_INTRINSICS.copy()
        intrinsics[:2] *= scale
        return SequenceData(
            name=name,
            images=images_array,
            depths=np.stack(depths),
            intrinsics=np.tile(intrinsics, (len(indices), 1, 1)),
            cam2world=np.stack(poses),
            timestamps=indices.astype(np.float64),
            frame_ids=[stems[index] for index in indices],
        )
