"""Camera geometry in pure torch: pose encodings, rotations, unprojection.

Conventions (as VGGT): extrinsics are **camera-from-world** ``[R | t]`` (``x_cam = R x_world + t``) with OpenCV axes
(x right, y down, z forward); the world frame is the camera frame of a stream's first frame. The 9-channel pose
encoding ``absT_quaR_FoV`` is ``[t_x, t_y, t_z, q_x, q_y, q_z, q_w, fov_h, fov_w]`` (quaternion scalar-last).
Intrinsics put the principal point at the image centre: ``f_y = (H/2) / tan(fov_h/2)``, ``f_x = (W/2) / tan(fov_w/2)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def quaternion_to_matrix(quaternions: torch.Tensor) -> torch.Tensor:
    """XYZW quaternions ``[..., 4]`` -> rotation matrices ``[..., 3, 3]``.

    The quaternion need not be unit: the conversion divides by ``|q|^2`` (the model's raw output is not normalised).
    """
    x, y, z, w = torch.unbind(quaternions, -1)
    two_s = 2.0 / (quaternions * quaternions).sum(-1)
    matrix = torch.stack(
        (
            1 - two_s * (y * y + z * z),
            two_s * (x * y - z * w),
            two_s * (x * z + y * w),
            two_s * (x * y + z * w),
            1 - two_s * (x * x + z * z),
            two_s * (y * z - x * w),
            two_s * (x * z - y * w),
            two_s * (y * z + x * w),
            1 - two_s * (x * x + y * y),
        ),
        -1,
    )
    return matrix.reshape(quaternions.shape[:-1] + (3, 3))


def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` -> unit XYZW quaternions ``[..., 4]`` with ``w >= 0``.

    Numerically robust: the quaternion is computed from the best-conditioned of four candidate formulas.
    """
    if matrix.shape[-2:] != (3, 3):
        raise ValueError(f"Expected rotation matrices of shape [..., 3, 3], got {tuple(matrix.shape)}")
    batch_shape = matrix.shape[:-2]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = torch.unbind(matrix.reshape(batch_shape + (9,)), -1)
    q_abs = torch.sqrt(
        F.relu(
            torch.stack(
                [
                    1.0 + m00 + m11 + m22,
                    1.0 + m00 - m11 - m22,
                    1.0 - m00 + m11 - m22,
                    1.0 - m00 - m11 + m22,
                ],
                dim=-1,
            )
        )
    )
    # Rows: candidate quaternions (w, x, y, z) each scaled by 2 * q_abs of its pivot component.
    candidates = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    )
    floor = torch.tensor(0.1, dtype=q_abs.dtype, device=q_abs.device)
    candidates = candidates / (2.0 * torch.maximum(q_abs[..., None], floor))
    best = q_abs.argmax(dim=-1)
    wxyz = torch.gather(candidates, -2, best[..., None, None].expand(batch_shape + (1, 4))).squeeze(-2)
    xyzw = wxyz[..., [1, 2, 3, 0]]
    return torch.where(xyzw[..., 3:4] < 0, -xyzw, xyzw)


def pose_encoding_to_extrinsics_intrinsics(
    pose_encoding: torch.Tensor, image_size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """``[..., 9]`` encodings -> extrinsics ``[..., 3, 4]`` (camera-from-world) and intrinsics ``[..., 3, 3]``.

    ``image_size`` is ``(H, W)`` in pixels.
    """
    if pose_encoding.shape[-1] != 9:
        raise ValueError(f"Expected absT_quaR_FoV encodings with 9 channels, got shape {tuple(pose_encoding.shape)}")
    height, width = image_size
    translation = pose_encoding[..., :3]
    rotation = quaternion_to_matrix(pose_encoding[..., 3:7])
    extrinsics = torch.cat([rotation, translation[..., None]], dim=-1)
    fy = (height / 2.0) / torch.tan(pose_encoding[..., 7] / 2.0)
    fx = (width / 2.0) / torch.tan(pose_encoding[..., 8] / 2.0)
    intrinsics = torch.zeros(pose_encoding.shape[:-1] + (3, 3), dtype=pose_encoding.dtype, device=pose_encoding.device)
    intrinsics[..., 0, 0] = fx
    intrinsics[..., 1, 1] = fy
    intrinsics[..., 0, 2] = width / 2.0
    intrinsics[..., 1, 2] = height / 2.0
    intrinsics[..., 2, 2] = 1.0
    return extrinsics, intrinsics


def extrinsics_intrinsics_to_pose_encoding(
    extrinsics: torch.Tensor, intrinsics: torch.Tensor, image_size: tuple[int, int]
) -> torch.Tensor:
    """Inverse of `pose_encoding_to_extrinsics_intrinsics` (the principal point is assumed centred)."""
    height, width = image_size
    quaternion = matrix_to_quaternion(extrinsics[..., :3, :3])
    fov_h = 2 * torch.atan((height / 2.0) / intrinsics[..., 1, 1])
    fov_w = 2 * torch.atan((width / 2.0) / intrinsics[..., 0, 0])
    return torch.cat([extrinsics[..., :3, 3], quaternion, fov_h[..., None], fov_w[..., None]], dim=-1)


def invert_extrinsics(extrinsics: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of rigid ``[..., 3, 4]`` (or ``[..., 4, 4]``) transforms, returned as ``[..., 3, 4]``."""
    rotation = extrinsics[..., :3, :3]
    translation = extrinsics[..., :3, 3:]
    rotation_t = rotation.transpose(-1, -2)
    return torch.cat([rotation_t, -rotation_t @ translation], dim=-1)


def depth_to_camera_points(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Unproject z-depth ``[..., H, W]`` with intrinsics ``[..., 3, 3]`` -> camera-frame points ``[..., H, W, 3]``.

    Pixel ``(u, v)`` is the column/row index (pixel centres at integer coordinates, as VGGT).
    """
    height, width = depth.shape[-2:]
    v, u = torch.meshgrid(
        torch.arange(height, dtype=depth.dtype, device=depth.device),
        torch.arange(width, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    fx = intrinsics[..., 0, 0, None, None]
    fy = intrinsics[..., 1, 1, None, None]
    cx = intrinsics[..., 0, 2, None, None]
    cy = intrinsics[..., 1, 2, None, None]
    x = (u - cx) * depth / fx
    y = (v - cy) * depth / fy
    return torch.stack([x, y, depth], dim=-1)


def camera_to_world_points(points: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """Camera-frame points ``[..., H, W, 3]`` -> world frame, given camera-from-world ``[..., 3, 4]``."""
    cam_to_world = invert_extrinsics(extrinsics)
    rotation = cam_to_world[..., None, None, :3, :3]
    translation = cam_to_world[..., None, None, :3, 3]
    return (rotation @ points.unsqueeze(-1)).squeeze(-1) + translation


def depth_to_world_points(depth: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """Z-depth ``[..., H, W]`` -> world points ``[..., H, W, 3]`` (the depth head + camera head point map)."""
    return camera_to_world_points(depth_to_camera_points(depth, intrinsics), extrinsics)


def project_points(points_world: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor):
    """Project world points ``[..., M, 3]`` into a camera: pixel ``(u, v)`` ``[..., M, 2]`` and depth ``[..., M]``."""
    camera = (extrinsics[..., None, :3, :3] @ points_world.unsqueeze(-1)).squeeze(-1) + extrinsics[..., None, :3, 3]
    z = camera[..., 2]
    pixels = (intrinsics[..., None, :2, :2] @ (camera[..., :2] / z.unsqueeze(-1)).unsqueeze(-1)).squeeze(-1)
    return pixels + intrinsics[..., None, :2, 2], z


__all__ = [
    "camera_to_world_points",
    "depth_to_camera_points",
    "depth_to_world_points",
    "extrinsics_intrinsics_to_pose_encoding",
    "invert_extrinsics",
    "matrix_to_quaternion",
    "pose_encoding_to_extrinsics_intrinsics",
    "project_points",
    "quaternion_to_matrix",
]
