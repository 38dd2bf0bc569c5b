"""Coloured point cloud as a binary little-endian PLY (``x y z`` float32, ``red green blue`` uint8 per vertex)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .atomic import atomic_write
from .reconstruction import BaseReconstruction

logger = logging.getLogger(__name__)

PLY_FILENAME = "points.ply"

_VERTEX_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)


def voxel_downsample(points: np.ndarray, colors: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Replace the points of each occupied voxel by their centroid and mean colour.

    Parameters
    ----------
    points : np.ndarray
        ``[N, 3]`` positions.
    colors : np.ndarray
        ``[N, 3]`` ``uint8`` colours.
    voxel_size : float
        Edge of the cubic voxels, in the reconstruction's unit (> 0).

    Returns
    -------
    tuple of np.ndarray
        ``[M, 3]`` ``float32`` centroids and ``[M, 3]`` ``uint8`` colours, ``M <= N``, ordered by voxel index.
    """
    if not voxel_size > 0:
        raise ValueError(f"`voxel_size` must be > 0, got {voxel_size}.")
    if len(points) == 0:
        return points.astype(np.float32).reshape(0, 3), colors.astype(np.uint8).reshape(0, 3)
    voxels = np.floor(points / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(voxels, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((counts.size, 6), dtype=np.float64)
    np.add.at(sums, inverse, np.concatenate([points, colors], axis=1).astype(np.float64))
    means = sums / counts[:, None]
    return means[:, :3].astype(np.float32), np.round(means[:, 3:]).astype(np.uint8)


def write_ply_points(path: str | os.PathLike[str], points: np.ndarray, colors: np.ndarray) -> Path:
    """Write ``[N, 3]`` points with ``[N, 3]`` ``uint8`` colours to a binary little-endian PLY file."""
    points = np.asarray(points)
    colors = np.asarray(colors)
    if points.ndim != 2 or points.shape[1] != 3 or colors.shape != points.shape:
        raise ValueError(f"`points` and `colors` must both be [N, 3], got {points.shape} and {colors.shape}.")
    vertices = np.empty(len(points), dtype=_VERTEX_DTYPE)
    for axis, name in enumerate("xyz"):
        vertices[name] = points[:, axis]
    for channel, name in enumerate(("red", "green", "blue")):
        vertices[name] = colors[:, channel]
    header = "\n".join(
        [
            "ply",
            "format binary_little_endian 1.0",
            "comment streamcache-vggt point cloud (world frame = first camera, OpenCV axes)",
            f"element vertex {len(vertices)}",
            "property float x",
            "property float y",
            "property float z",
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            "end_header",
        ]
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as handle:  # a failed write never leaves a truncated points.ply
        handle.write((header + "\n").encode("ascii"))
        handle.write(vertices.data)  # the array's own buffer: no second copy of every vertex
    return path


def write_ply(
    recon: BaseReconstruction,
    out_dir: str | os.PathLike[str],
    conf_threshold: float | str | None = None,
    source: str = "world_points",
    voxel_size: float | None = None,
    max_points: int | None = None,
    filename: str = PLY_FILENAME,
) -> list[Path]:
    """Export the confident points of a reconstruction as ``out_dir/points.ply``.

    Parameters
    ----------
    recon : BaseReconstruction
        The reconstruction.
    out_dir : str or Path
        Output folder (created).
    conf_threshold : float, str or None
        Absolute value or ``"P%"`` percentile, see `confidence_mask`.
    source : {"world_points", "depth"}
        Point head map or unprojected depth.
    voxel_size : float, optional
        If given, average the points per voxel of this size (in the reconstruction's unit).
    max_points : int, optional
        Random (seeded) subset size taken before the voxel grid.
    filename : str
        Name of the file in `out_dir`.

    Returns
    -------
    list of Path
        The written file.
    """
    selection = recon.confident_points(conf_threshold, source=source, max_points=max_points, with_origin=False)
    points, colors = selection["points"], selection["colors"]
    if voxel_size is not None:
        count = len(points)
        points, colors = voxel_downsample(points, colors, voxel_size)
        logger.info(f"Voxel downsampling ({voxel_size}): {count} -> {len(points)} points.")
    return [write_ply_points(Path(out_dir) / filename, points, colors)]


__all__ = ["PLY_FILENAME", "voxel_downsample", "write_ply", "write_ply_points"]
