"""Neural RGB-D (NRGBD) synthetic scenes loader (multi-view reconstruction, evaluation_protocol.md §2, §5).

Layout (``neural_rgbd_data.zip`` extracted)::

    root/<scene>/images/img{i}.png      RGB
    root/<scene>/depth/depth{i}.png     uint16 mm (0 = invalid)
    root/<scene>/poses.txt              4 lines per frame: 4x4 camera-to-world, OpenGL axes

Poses are converted to OpenCV axes by negating columns 1 and 2 (camera y and z). A pose containing ``nan`` is
invalid; such frames are dropped after sampling (with a warning). Intrinsics: ``fx = fy = 554.2562584220408,
cx = 320, cy = 240``. Depths > 10 m or < 1e-3 m become invalid. Sampling: every ``min(stride, N // 2)``-th frame
from frame 0 (CUT3R / StreamVGGT: ``kf_every = 500``, 1-4 frames).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from .base import BaseSequenceDataset, SequenceData, read_depth_png, read_rgb, sample_indices

__all__ = ["NRGBD_INTRINSICS", "NRGBD_SCENES", "NRGBDDataset", "read_nrgbd_poses"]

logger = logging.getLogger(__name__)

#: Pinhole intrinsics of every NRGBD frame (640x480).
NRGBD_INTRINSICS = np.array([[554.2562584220408, 0.0, 320.0], [0.0, 554.2562584220408, 240.0], [0.0, 0.0, 1.0]])

#: The nine evaluation scenes.
NRGBD_SCENES: tuple[str, ...] = (
    "breakfast_room", "complete_kitchen", "green_room", "grey_white_room", "kitchen",
    "morning_apartment", "staircase", "thin_geometry", "whiteroom",
)  # fmt: skip

_MIN_DEPTH, _MAX_DEPTH = 1e-3, 10.0
_OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def read_nrgbd_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``poses.txt``: ``([N, 4, 4]`` OpenCV camera-to-world, ``[N]`` bool validity)``."""
    values = np.array(Path(path).read_text().split(), dtype=np.float64)  # "nan" parses to NaN
    if values.size % 16:
        raise ValueError(f"{str(path)!r} does not hold whole 4x4 matrices ({values.size} numbers).")
    poses = values.reshape(-1, 4, 4)
    valid = np.asarray(np.isfinite(poses).all(axis=(1, 2)))
    return poses @ _OPENGL_TO_OPENCV, valid


def _frame_number(path: Path) -> int:
    match = re.search(r"(\d+)", path.stem)
    if match is None:
        raise ValueError(f"No frame number in {path.name!r}.")
    return int(match.group(1))


class NRGBDDataset(BaseSequenceDataset):
    """NRGBD scenes with the protocol's sparse sampling.

    Parameters
    ----------
    root : str or Path
        Folder holding ``<scene>/`` (see module docstring).
    stride : int
        Stride upper bound (the protocols' ``kf_every``): the stride used is ``min(stride, N // 2)`` (500 in CUT3R /
        StreamVGGT; Spann3R 40; Pi3 dense 100).
    max_frames : int, optional
        Cap on sampled frames.
    scenes : tuple[str, ...], optional
        Scenes to evaluate (default: the nine of :data:`NRGBD_SCENES` present under ``root``).
    resolution : tuple[int, int], optional
        ``(W, H)`` crop-resize target; ``None`` = native.
    """

    name = "nrgbd"
    training_options: ClassVar[dict[str, Any] | None] = {"stride": 1}
    task = "mv_recon"
    default_metrics = ("recon",)
    default_aspect = 3 / 4

    def __init__(
        self,
        root: str | Path | None,
        stride: int = 500,
        max_frames: int | None = None,
        scenes: tuple[str, ...] | None = None,
        resolution: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(root, resolution)
        sample_indices(1, stride, max_frames)
        self.stride, self.max_frames = stride, max_frames
        self.scenes = tuple(scenes) if scenes is not None else NRGBD_SCENES

    def protocol(self) -> dict[str, Any]:
        return super().protocol() | {
            "stride": self.stride,
            "max_frames": self.max_frames,
            "effective_stride": "min(stride, N // 2)",
        }

    def sequence_names(self) -> list[str]:
        return [scene for scene in self.scenes if (self.root / scene / "poses.txt").is_file()]

    def _load(self, name: str) -> SequenceData:
        folder = self.root / name
        image_files = sorted((folder / "images").glob("img*.png"), key=_frame_number)
        if not image_files:
            raise ValueError(f"No images/img*.png in {str(folder)!r}.")
        poses, valid = read_nrgbd_poses(folder / "poses.txt")
        if poses.shape[0] < len(image_files):
            raise ValueError(f"{name}: {poses.shape[0]} poses for {len(image_files)} images.")
        stride = max(1, min(self.stride, len(image_files) // 2))
        indices = sample_indices(len(image_files), stride, self.max_frames)
        numbers = np.array([_frame_number(image_files[index]) for index in indices])
        keep = valid[numbers]
        if not keep.all():
            logger.warning("NRGBD %s: dropping %d sampled frames with NaN poses.", name, int((~keep).sum()))
        indices, numbers = indices[keep], numbers[keep]
        if indices.size == 0:
            raise ValueError(f"NRGBD {name}: no sampled frame has a valid pose.")
        images = np.stack([read_rgb(image_files[index]) for index in indices])
        depths = np.stack(
            [
                read_depth_png(folder / "depth" / f"depth{number}.png", 1000.0, (0,), _MIN_DEPTH, _MAX_DEPTH)
                for number in numbers
            ]
        )
        return SequenceData(
            name=name,
            images=images,
            depths=depths,
            intrinsics=np.tile(NRGBD_INTRINSICS, (indices.size, 1, 1)),
            cam2world=poses[numbers],
            timestamps=numbers.astype(np.float64),
            frame_ids=[image_files[index].stem for index in indices],
        )
