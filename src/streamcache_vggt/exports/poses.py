"""Camera poses: a JSON file (camera-to-world 4x4 and intrinsics per frame) and a TUM trajectory.

- ``poses.json``: per frame ``name``, ``index``, ``timestamp``, ``camera_to_world`` (4x4, OpenCV camera axes),
  ``world_to_camera`` (4x4, the model's extrinsics), ``intrinsics`` (3x3 pixels), plus ``width`` / ``height``.
- ``trajectory_tum.txt``: one line ``timestamp tx ty tz qx qy qz qw`` per frame, the camera-to-world pose with
  the quaternion scalar last (TUM RGB-D format, read by ``evo``). Timestamps are the frames' times in seconds
  when known (video), else the frame indices.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from .reconstruction import Reconstruction, rotation_matrix_to_quaternion

logger = logging.getLogger(__name__)

POSES_FILENAME = "poses.json"
TUM_FILENAME = "trajectory_tum.txt"


def write_tum_trajectory(path: str | os.PathLike[str], timestamps: np.ndarray, camera_to_world: np.ndarray) -> Path:
    """Write ``[S]`` timestamps and ``[S, 4, 4]`` camera-to-world poses as a TUM trajectory file."""
    quaternions = rotation_matrix_to_quaternion(camera_to_world[:, :3, :3])  # (w, x, y, z)
    rows = np.column_stack([timestamps, camera_to_world[:, :3, 3], quaternions[:, 1:], quaternions[:, :1]])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, fmt="%.6f " + " ".join(["%.9f"] * 7), header="timestamp tx ty tz qx qy qz qw")
    return path


def write_poses(recon: Reconstruction, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Export ``out_dir/poses.json`` and ``out_dir/trajectory_tum.txt`` (see the module docstring).

    Parameters
    ----------
    recon : Reconstruction
        The reconstruction.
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
    timestamps = recon.timestamps if recon.timestamps is not None else np.arange(recon.num_frames, dtype=np.float64)

    document = {
        "convention": "OpenCV camera axes (x right, y down, z forward); world = first camera; "
        "camera_to_world maps camera to world coordinates; intrinsics in pixels of width x height",
        "width": recon.width,
        "height": recon.height,
        "frames": [
            {
                "name": recon.names[index],
                "index": index,
                "timestamp": float(timestamps[index]),
                "camera_to_world": camera_to_world[index].tolist(),
                "world_to_camera": world_to_camera[index].tolist(),
                "intrinsics": recon.intrinsics[index].tolist(),
            }
            for index in range(recon.num_frames)
        ],
    }
    poses_path = out_dir / POSES_FILENAME
    poses_path.write_text(json.dumps(document, indent=2))
    return [poses_path, write_tum_trajectory(out_dir / TUM_FILENAME, timestamps, camera_to_world)]


__all__ = ["POSES_FILENAME", "TUM_FILENAME", "write_poses", "write_tum_trajectory"]
