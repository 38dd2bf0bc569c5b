"""Camera poses: a JSON file (camera-to-world 4x4 and intrinsics per frame) and a TUM trajectory.

- ``poses.json``: per frame ``name``, ``index``, ``timestamp``, ``camera_to_world`` (4x4, OpenCV camera axes),
  ``world_to_camera`` (4x4, the model's extrinsics), ``intrinsics`` (3x3 pixels), plus ``width`` / ``height``.
- ``trajectory_tum.txt``: one line ``timestamp tx ty tz qx qy qz qw`` per frame, the camera-to-world pose with
  the quaternion scalar last (TUM RGB-D format, read by ``evo``). Timestamps are the frames' times in seconds
  when known (video), else the frame indices. A streamed run appends each frame's line as it arrives
  (`TumTrajectoryWriter`) and rewrites both files from its frame records at the end.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .atomic import atomic_write
from .json_lists import write_json_with_frames
from .reconstruction import BaseReconstruction, invert_extrinsics, rotation_matrix_to_quaternion

logger = logging.getLogger(__name__)

POSES_FILENAME = "poses.json"
TUM_FILENAME = "trajectory_tum.txt"
TUM_HEADER = "# timestamp tx ty tz qx qy qz qw\n"
_TUM_FORMAT = "%.6f " + " ".join(["%.9f"] * 7)


def tum_lines(timestamps: np.ndarray, camera_to_world: np.ndarray) -> list[str]:
    """One TUM line (``timestamp tx ty tz qx qy qz qw``, newline included) per ``[S]`` time and ``[S, 4, 4]`` pose."""
    quaternions = rotation_matrix_to_quaternion(camera_to_world[:, :3, :3])  # (w, x, y, z)
    rows = np.column_stack([timestamps, camera_to_world[:, :3, 3], quaternions[:, 1:], quaternions[:, :1]])
    return [_TUM_FORMAT % tuple(row) + "\n" for row in rows]


def write_tum_trajectory(path: str | os.PathLike[str], timestamps: np.ndarray, camera_to_world: np.ndarray) -> Path:
    """Write ``[S]`` timestamps and ``[S, 4, 4]`` camera-to-world poses as a TUM trajectory file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "w") as handle:
        handle.write(TUM_HEADER)
        handle.writelines(tum_lines(np.asarray(timestamps, dtype=np.float64), camera_to_world))
    return path


class TumTrajectoryWriter:
    """Appends one TUM line per streamed frame to ``path`` (header first), flushed after every frame.

    Parameters
    ----------
    path : str or Path
        The trajectory file; a new file is started (an existing one is replaced).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._handle = open(self.path, "w")
        self._handle.write(TUM_HEADER)
        self._handle.flush()

    def append(self, timestamp: float, extrinsics: np.ndarray) -> None:
        """Add the pose of a frame with camera-from-world ``[3, 4]`` ``extrinsics`` at ``timestamp`` seconds."""
        camera_to_world = invert_extrinsics(np.asarray(extrinsics, dtype=np.float64)[None])
        self._handle.writelines(tum_lines(np.array([timestamp], dtype=np.float64), camera_to_world))
        self._handle.flush()

    def close(self) -> None:
        self._handle.close()


def pose_timestamps(recon: BaseReconstruction) -> np.ndarray:
    """The frames' times in seconds when known, else their indices (what the TUM file and poses.json hold)."""
    if recon.timestamps is not None:
        return np.asarray(recon.timestamps, dtype=np.float64)
    return np.arange(recon.num_frames, dtype=np.float64)


def write_poses(recon: BaseReconstruction, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Export ``out_dir/poses.json`` and ``out_dir/trajectory_tum.txt`` (see the module docstring).

    Parameters
    ----------
    recon : BaseReconstruction
        The reconstruction (in memory, or the frames of a streamed run on disk).
    out_dir : str or Path
        Output folder (created).

    Returns
    -------
    list of Path
        The two written files.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    camera_to_world = recon.camera_to_world
    world_to_camera = np.concatenate(
        [recon.extrinsics, np.broadcast_to([[[0.0, 0.0, 0.0, 1.0]]], (recon.num_frames, 1, 4))], axis=1
    )
    timestamps = pose_timestamps(recon)

    head = {
        "convention": "OpenCV camera axes (x right, y down, z forward); world = first camera; "
        "camera_to_world maps camera to world coordinates; intrinsics in pixels of width x height",
        "width": recon.width,
        "height": recon.height,
    }
    frames = (
        {
            "name": recon.frame_names[index],
            "index": index,
            "timestamp": float(timestamps[index]),
            "camera_to_world": camera_to_world[index].tolist(),
            "world_to_camera": world_to_camera[index].tolist(),
            "intrinsics": recon.intrinsics[index].tolist(),
        }
        for index in range(recon.num_frames)
    )
    poses_path = write_json_with_frames(out_dir / POSES_FILENAME, head, frames)
    return [poses_path, write_tum_trajectory(out_dir / TUM_FILENAME, timestamps, camera_to_world)]


__all__ = [
    "POSES_FILENAME",
    "TUM_FILENAME",
    "TumTrajectoryWriter",
    "pose_timestamps",
    "tum_lines",
    "write_poses",
    "write_tum_trajectory",
]
