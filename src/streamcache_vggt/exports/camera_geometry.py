"""Camera geometry shared by the exporters: rotation <-> quaternion, camera-to-world poses, depth unprojection.

Conventions (those of VGGT, as `reconstruction`): ``extrinsics`` are camera-from-world ``[R | t]`` with OpenCV camera
axes (x right, y down, z forward); quaternions are scalar first ``(w, x, y, z)`` with ``w >= 0``; the ray of pixel
``(u, v)`` (column, row) is ``K^-1 [u, v, 1]`` (as VGGT's ``unproject_depth_map_to_point_map``). Everything is
NumPy, computed in float64 (the unprojected points are returned as float32).
"""

from __future__ import annotations

import numpy as np

__all__ = ["invert_extrinsics", "quaternion_to_rotation_matrix", "rotation_matrix_to_quaternion", "unproject_depth"]


def rotation_matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Convert rotation matrices to unit quaternions, scalar first, with ``w >= 0``.

    Parameters
    ----------
    rotation : np.ndarray
        ``[..., 3, 3]`` rotation matrices.

    Returns
    -------
    np.ndarray
        ``[..., 4]`` quaternions ``(w, x, y, z)``.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    m00, m01, m02 = rotation[..., 0, 0], rotation[..., 0, 1], rotation[..., 0, 2]
    m10, m11, m12 = rotation[..., 1, 0], rotation[..., 1, 1], rotation[..., 1, 2]
    m20, m21, m22 = rotation[..., 2, 0], rotation[..., 2, 1], rotation[..., 2, 2]
    # Four candidate solutions (Shepperd); each is computed from the largest of 4w^2, 4x^2, 4y^2, 4z^2, which keeps
    # the division well conditioned for every rotation (also near 180 degrees).
    squares = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1
    )
    candidates = np.stack(
        [
            np.stack([squares[..., 0], m21 - m12, m02 - m20, m10 - m01], axis=-1),
            np.stack([m21 - m12, squares[..., 1], m10 + m01, m02 + m20], axis=-1),
            np.stack([m02 - m20, m10 + m01, squares[..., 2], m21 + m12], axis=-1),
            np.stack([m10 - m01, m02 + m20, m21 + m12, squares[..., 3]], axis=-1),
        ],
        axis=-2,
    )
    best = np.argmax(squares, axis=-1)[..., None, None]
    quaternion = np.take_along_axis(candidates, np.broadcast_to(best, (*best.shape[:-2], 1, 4)), axis=-2)[..., 0, :]
    quaternion = quaternion / np.linalg.norm(quaternion, axis=-1, keepdims=True)
    return np.where(quaternion[..., :1] < 0, -quaternion, quaternion)


def quaternion_to_rotation_matrix(quaternion: np.ndarray) -> np.ndarray:
    """Inverse of `rotation_matrix_to_quaternion`: ``[..., 4]`` ``(w, x, y, z)`` -> ``[..., 3, 3]``."""
    quaternion = np.asarray(quaternion, dtype=np.float64)
    w, x, y, z = np.moveaxis(quaternion / np.linalg.norm(quaternion, axis=-1, keepdims=True), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def invert_extrinsics(extrinsics: np.ndarray) -> np.ndarray:
    """``[..., 3, 4]`` camera-from-world ``[R | t]`` -> ``[..., 4, 4]`` world-from-camera (camera-to-world)."""
    rotation, translation = extrinsics[..., :3, :3], extrinsics[..., :3, 3:]
    rotation_t = np.swapaxes(rotation, -1, -2)
    camera_to_world = np.zeros((*extrinsics.shape[:-2], 4, 4), dtype=np.float64)
    camera_to_world[..., :3, :3] = rotation_t
    camera_to_world[..., :3, 3:] = -rotation_t @ translation
    camera_to_world[..., 3, 3] = 1.0
    return camera_to_world


def unproject_depth(depth: np.ndarray, intrinsics: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
    """World points ``[H, W, 3]`` (float32) of one ``[H, W]`` depth map, ``[3, 3]`` intrinsics, ``[4, 4]`` pose."""
    height, width = depth.shape
    rows, columns = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    pixels = np.stack([columns, rows, np.ones_like(rows)], axis=-1).astype(np.float64)  # [H, W, 3]
    rays = np.einsum("ij,hwj->hwi", np.linalg.inv(intrinsics), pixels)  # z = 1
    camera_points = rays * depth[..., None].astype(np.float64)
    world = np.einsum("ij,hwj->hwi", camera_to_world[:3, :3], camera_points) + camera_to_world[:3, 3]
    return world.astype(np.float32)
