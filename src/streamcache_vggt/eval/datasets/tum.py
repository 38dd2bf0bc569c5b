"""TUM RGB-D loader (camera pose: TUM-dynamics, evaluation_protocol.md §4) and TUM-format trajectory helpers.

Layout (an extracted ``rgbd_dataset_freiburgX_*`` archive)::

    root/rgbd_dataset_<name>/rgb/<timestamp>.png      RGB
    root/rgbd_dataset_<name>/depth/<timestamp>.png    uint16, metres * 5000 (0 = invalid)
    root/rgbd_dataset_<name>/{rgb,depth}.txt          "timestamp filename" per line, '#' comments
    root/rgbd_dataset_<name>/groundtruth.txt          "timestamp tx ty tz qx qy qz qw" (camera-to-world)

Colour frames are associated with depth and ground truth by nearest timestamp (<= 0.02 s, as TUM's
``associate.py``). Sampling follows CUT3R: every 3rd associated frame, the first 90 (``stride=3, max_frames=90``);
OVGGT's ``tum_100`` / TTT3R's ``tum_s1_1000`` are ``stride=1`` with ``max_frames`` 100 / 1000. Intrinsics are the
published per-camera values of freiburg 1 / 2 / 3 (chosen from the folder name), or ``intrinsics=...``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from scipy.spatial.transform import Rotation

from ..metrics.pose import associate_timestamps
from .base import BaseSequenceDataset, SequenceData, read_depth_png, read_rgb, sample_indices

__all__ = ["TUM_INTRINSICS", "TUMRGBDDataset", "read_tum_file_list", "read_tum_trajectory", "tum_to_cam2world"]

logger = logging.getLogger(__name__)

#: Published pinhole intrinsics (fx, fy, cx, cy) of the TUM RGB-D colour cameras at 640x480.
TUM_INTRINSICS: dict[str, tuple[float, float, float, float]] = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}

_DEPTH_SCALE = 5000.0
_MAX_TIME_DIFFERENCE = 0.02


def _data_lines(path: Path) -> list[list[str]]:
    lines = [line.split() for line in Path(path).read_text().splitlines()]
    return [line for line in lines if line and not line[0].startswith("#")]


def read_tum_file_list(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """Read ``rgb.txt`` / ``depth.txt``: ``([N]`` timestamps, ``N`` relative file names)``."""
    lines = _data_lines(Path(path))
    if not lines:
        raise ValueError(f"{str(path)!r} lists no file.")
    return np.array([float(line[0]) for line in lines]), [line[1] for line in lines]


def tum_to_cam2world(values: np.ndarray) -> np.ndarray:
    """``[N, 7]`` ``tx ty tz qx qy qz qw`` rows to ``[N, 4, 4]`` camera-to-world matrices."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] != 7:
        raise ValueError(f"TUM poses must have shape [N, 7], got {tuple(values.shape)}.")
    poses = np.tile(np.eye(4), (values.shape[0], 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(values[:, 3:]).as_matrix()  # scipy order x, y, z, w = TUM order
    poses[:, :3, 3] = values[:, :3]
    return poses


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file: ``([N]`` timestamps, ``[N, 4, 4]`` camera-to-world poses)``."""
    lines = _data_lines(Path(path))
    if not lines or any(len(line) < 8 for line in lines):
        raise ValueError(f"{str(path)!r} is not a TUM trajectory ('timestamp tx ty tz qx qy qz qw' per line).")
    values = np.array([line[:8] for line in lines], dtype=np.float64)
    return values[:, 0], tum_to_cam2world(values[:, 1:])


class TUMRGBDDataset(BaseSequenceDataset):
    """TUM RGB-D sequences for pose evaluation.

    Parameters
    ----------
    root : str or Path
        Folder holding ``rgbd_dataset_*`` sequence folders (or one sequence folder itself).
    stride : int
        Every ``stride``-th associated frame (CUT3R: 3).
    max_frames : int, optional
        Cap after striding (CUT3R: 90).
    sequences : tuple[str, ...], optional
        Folder names to use (default: every ``rgbd_dataset_*`` under ``root``, sorted).
    intrinsics : tuple[float, float, float, float], optional
        ``(fx, fy, cx, cy)`` override; default from the freiburg camera in the folder name.
    resolution : tuple[int, int], optional
        ``(W, H)`` crop-resize target; ``None`` = native.
    """

    name = "tum"
    training_options: ClassVar[dict[str, Any] | None] = {"stride": 1, "max_frames": None}
    task = "pose"
    default_metrics = ("pose",)

    def __init__(
        self,
        root: str | Path | None,
        stride: int = 3,
        max_frames: int | None = 90,
        sequences: tuple[str, ...] | None = None,
        intrinsics: tuple[float, float, float, float] | None = None,
        resolution: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(root, resolution)
        sample_indices(1, stride, max_frames)
        self.stride, self.max_frames, self.sequences, self.intrinsics = stride, max_frames, sequences, intrinsics

    def protocol(self) -> dict[str, Any]:
        return super().protocol() | {"stride": self.stride, "max_frames": self.max_frames}

    def _folder(self, name: str) -> Path:
        return self.root if name == self.root.name and (self.root / "rgb.txt").is_file() else self.root / name

    def sequence_names(self) -> list[str]:
        if (self.root / "rgb.txt").is_file():
            return [self.root.name]
        found = sorted(path.name for path in self.root.iterdir() if (path / "rgb.txt").is_file())
        return [name for name in found if self.sequences is None or name in self.sequences]

    def _camera_matrix(self, name: str) -> np.ndarray | None:
        values = self.intrinsics
        if values is None:
            camera = next((key for key in TUM_INTRINSICS if key in name), None)
            if camera is None:
                logger.warning("TUM %s: no freiburg camera in the name; intrinsics unknown.", name)
                return None
            values = TUM_INTRINSICS[camera]
        fx, fy, cx, cy = values
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def _load(self, name: str) -> SequenceData:
        folder = self._folder(name)
        rgb_times, rgb_files = read_tum_file_list(folder / "rgb.txt")
        depth_times, depth_files = read_tum_file_list(folder / "depth.txt")
        gt_times, gt_poses = read_tum_trajectory(folder / "groundtruth.txt")
        rgb_for_depth, depth_index = associate_timestamps(rgb_times, depth_times, _MAX_TIME_DIFFERENCE)
        depth_of_rgb = np.full(rgb_times.size, -1)
        depth_of_rgb[rgb_for_depth] = depth_index
        rgb_for_gt, gt_index = associate_timestamps(rgb_times, gt_times, _MAX_TIME_DIFFERENCE)
        gt_of_rgb = np.full(rgb_times.size, -1)
        gt_of_rgb[rgb_for_gt] = gt_index
        associated = np.nonzero((depth_of_rgb >= 0) & (gt_of_rgb >= 0))[0]
        if associated.size == 0:
            raise ValueError(f"TUM {name}: no colour frame has both a depth map and a pose within 0.02 s.")
        chosen = associated[sample_indices(associated.size, self.stride, self.max_frames)]
        images = np.stack([read_rgb(folder / rgb_files[index]) for index in chosen])
        depths = np.stack(
            [read_depth_png(folder / depth_files[depth_of_rgb[index]], _DEPTH_SCALE) for index in chosen]
        )
        matrix = self._camera_matrix(name)
        return SequenceData(
            name=name,
            images=images,
            depths=depths,
            intrinsics=None if matrix is None else np.tile(matrix, (chosen.size, 1, 1)),
            cam2world=gt_poses[gt_of_rgb[chosen]],
            timestamps=rgb_times[chosen],
            frame_ids=[Path(rgb_files[index]).stem for index in chosen],
        )
