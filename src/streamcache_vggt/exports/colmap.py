"""COLMAP text model: ``cameras.txt`` (PINHOLE), ``images.txt`` and ``points3D.txt``, plus the frames themselves.

Layout (COLMAP's usual one): ``out_dir/colmap/images/<frame>.png`` and ``out_dir/colmap/sparse/0/*.txt``.
Cameras describe the model's input frames (``W x H`` after preprocessing), which is why the frames are written too.

- ``images.txt`` stores each camera's world-to-camera rotation as a quaternion ``QW QX QY QZ`` and translation
  ``TX TY TZ``: exactly the reconstruction's camera-from-world ``extrinsics`` (COLMAP and VGGT share OpenCV axes).
- Intrinsics are written as predicted (``fx fy cx cy``); the 2-D observations are pixel indices ``(u, v)`` in the
  same convention, so reprojection errors are consistent with the cameras (VGGT puts the principal point at
  ``(W / 2, H / 2)``; COLMAP's pixel centres sit at ``+0.5``, a half-pixel difference that is not corrected).
- ``points3D.txt`` holds a seeded random subset of the confident points. With ``tracks=True`` each point has a
  one-view track: the frame and pixel it was predicted at, with the matching ``POINTS2D`` entry in
  ``images.txt``; its ``ERROR`` is the reprojection error in pixels. With ``tracks=False`` tracks are empty.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import IO

import numpy as np
from PIL import Image

from .atomic import atomic_write, save_image_atomic
from .reconstruction import BaseReconstruction, rotation_matrix_to_quaternion

logger = logging.getLogger(__name__)

COLMAP_DIRNAME = "colmap"
COLMAP_IMAGES_DIRNAME = "images"
COLMAP_SPARSE_DIR = Path("sparse") / "0"
COLMAP_MODEL_FILES = ("cameras.txt", "images.txt", "points3D.txt")


def write_colmap_image(out_dir: str | os.PathLike[str], stem: str, image: np.ndarray) -> Path:
    """Save one frame (``[H, W, 3]`` uint8) as ``out_dir/colmap/images/<stem>.png`` (a streamed run, per frame)."""
    path = Path(out_dir) / COLMAP_DIRNAME / COLMAP_IMAGES_DIRNAME / f"{stem}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    save_image_atomic(path, Image.fromarray(np.asarray(image, dtype=np.uint8)))
    return path


def _savetxt(handle: IO[str], rows: np.ndarray, fmt: str, newline: str = "\n") -> None:
    if len(rows):
        np.savetxt(handle, rows, fmt=fmt, newline=newline)


def write_colmap(
    recon: BaseReconstruction,
    out_dir: str | os.PathLike[str],
    conf_threshold: float | str | None = None,
    source: str = "world_points",
    max_points: int | None = 100_000,
    tracks: bool = True,
    shared_camera: bool = False,
    write_images: bool = True,
) -> list[Path]:
    """Export a COLMAP text model under ``out_dir/colmap``.

    Parameters
    ----------
    recon : BaseReconstruction
        The reconstruction (in memory, or the frames of a streamed run on disk).
    out_dir : str or Path
        Output folder (``colmap/`` is created inside).
    conf_threshold : float, str or None
        Absolute value or ``"P%"`` percentile for the 3-D points, see `confidence_mask`.
    source : {"world_points", "depth"}
        Point head map or unprojected depth.
    max_points : int, optional
        Size of the random (seeded) subset of confident points, default 100 000; ``None`` keeps all.
    tracks : bool, default True
        One-view tracks (see the module docstring) or empty tracks.
    shared_camera : bool, default False
        Write a single camera (the mean intrinsics) when all frames' intrinsics agree within 1e-6 relative;
        otherwise, and by default, one PINHOLE camera per frame (VGGT predicts intrinsics per frame).
    write_images : bool, default True
        Also save the frames as PNG under ``colmap/images``.

    Returns
    -------
    list of Path
        The written files.
    """
    root = Path(out_dir) / COLMAP_DIRNAME
    sparse = root / COLMAP_SPARSE_DIR
    sparse.mkdir(parents=True, exist_ok=True)
    stems = recon.file_stems()
    names = [f"{stem}.png" for stem in stems]
    num_frames = recon.num_frames
    written: list[Path] = []

    # cameras.txt
    intrinsics = recon.intrinsics
    focal = np.stack([intrinsics[:, 0, 0], intrinsics[:, 1, 1]], axis=-1)
    degenerate = ~(np.isfinite(focal) & (focal > 0)).all(axis=-1)
    if degenerate.any():
        # COLMAP readers refuse cameras with non-positive or infinite focal lengths (a predicted field of view
        # <= 0 or >= pi): say which frames instead of writing a model that cannot be read back.
        raise ValueError(
            f"frames {np.flatnonzero(degenerate).tolist()} have degenerate predicted intrinsics (focal lengths "
            f"{focal[degenerate].tolist()}); expected finite positive focal lengths for a COLMAP export"
        )
    share = shared_camera and np.allclose(intrinsics, intrinsics[:1], rtol=1e-6, atol=0.0)
    if shared_camera and not share:
        logger.warning("Frames have different intrinsics; writing one COLMAP camera per frame.")
    camera_intrinsics = intrinsics.mean(axis=0, keepdims=True) if share else intrinsics
    camera_ids = np.ones(num_frames, np.int64) if share else np.arange(1, num_frames + 1)
    camera_rows = np.column_stack(
        [
            np.arange(1, len(camera_intrinsics) + 1),
            camera_intrinsics[:, 0, 0],
            camera_intrinsics[:, 1, 1],
            camera_intrinsics[:, 0, 2],
            camera_intrinsics[:, 1, 2],
        ]
    )
    path = sparse / "cameras.txt"
    with atomic_write(path, "w") as handle:
        handle.write("# Camera list with one line of data per camera:\n")
        handle.write("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        handle.write(f"# Number of cameras: {len(camera_rows)}\n")
        _savetxt(handle, camera_rows, fmt=f"%d PINHOLE {recon.width} {recon.height} %.9g %.9g %.9g %.9g")
    written.append(path)

    # The 3-D points, their observation and reprojection error.
    selection = recon.confident_points(conf_threshold, source=source, max_points=max_points)
    points, frame, pixel = selection["points"].astype(np.float64), selection["frame"], selection["pixel"]
    point_ids = np.arange(1, len(points) + 1)
    rotation, translation = recon.extrinsics[frame, :, :3], recon.extrinsics[frame, :, 3]
    camera_points = np.einsum("nij,nj->ni", rotation, points) + translation
    projected = np.einsum("nij,nj->ni", intrinsics[frame], camera_points)
    with np.errstate(divide="ignore", invalid="ignore"):
        reprojection = np.linalg.norm(projected[:, :2] / projected[:, 2:] - pixel, axis=-1)
    errors = np.where(np.isfinite(reprojection), reprojection, 0.0)
    # Rank of each point among the points of its frame = its POINT2D_IDX (points are sorted by frame).
    point2d_index = np.arange(len(points)) - np.searchsorted(frame, frame, side="left")

    # images.txt
    quaternions = rotation_matrix_to_quaternion(recon.extrinsics[:, :, :3])  # world-to-camera, (w, x, y, z)
    path = sparse / "images.txt"
    frame_starts = np.searchsorted(frame, np.arange(num_frames + 1), side="left")
    with atomic_write(path, "w") as handle:
        handle.write("# Image list with two lines of data per image:\n")
        handle.write("#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n")
        handle.write("#   POINTS2D[] as (X, Y, POINT3D_ID)\n")
        handle.write(f"# Number of images: {num_frames}, mean observations per image: {len(points) / num_frames:g}\n")
        for index in range(num_frames):  # one loop step per frame; the per-point work stays vectorised
            pose = " ".join(f"{value:.12g}" for value in (*quaternions[index], *recon.extrinsics[index, :, 3]))
            handle.write(f"{index + 1} {pose} {camera_ids[index]} {names[index]}\n")
            if tracks:
                begin, end = frame_starts[index], frame_starts[index + 1]
                observations = np.column_stack([pixel[begin:end], point_ids[begin:end]])
                _savetxt(handle, observations, fmt="%d %d %d", newline=" ")
            handle.write("\n")
    written.append(path)

    # points3D.txt
    path = sparse / "points3D.txt"
    columns = [point_ids, points, selection["colors"], errors]
    fmt = "%d %.9g %.9g %.9g %d %d %d %.6g"
    if tracks:
        columns += [frame + 1, point2d_index]
        fmt += " %d %d"
    with atomic_write(path, "w") as handle:
        handle.write("# 3D point list with one line of data per point:\n")
        handle.write("#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        mean_track_length = 1.0 if tracks and len(points) else 0.0
        handle.write(f"# Number of points: {len(points)}, mean track length: {mean_track_length}\n")
        _savetxt(handle, np.column_stack(columns).astype(np.float64) if len(points) else points, fmt=fmt)
    written.append(path)

    if write_images:
        for stem, maps in zip(stems, recon.iter_frames(("images",))):
            written.append(write_colmap_image(out_dir, stem, maps["images"]))
    return written


__all__ = ["COLMAP_DIRNAME", "COLMAP_MODEL_FILES", "write_colmap", "write_colmap_image"]
