"""Geometry utilities: rotations, pose encodings, unprojection."""

from __future__ import annotations

import math

import torch

from streamcache_vggt.geometry import (
    camera_to_world_points,
    depth_to_camera_points,
    depth_to_world_points,
    extrinsics_intrinsics_to_pose_encoding,
    invert_extrinsics,
    matrix_to_quaternion,
    pose_encoding_to_extrinsics_intrinsics,
    project_points,
    quaternion_to_matrix,
)


def _random_rotations(n: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return quaternion_to_matrix(q)


def test_quaternion_matrix_round_trip():
    rotations = _random_rotations(64)
    assert torch.allclose(
        rotations @ rotations.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(64, 3, 3), atol=1e-12
    )
    assert torch.allclose(torch.linalg.det(rotations), torch.ones(64, dtype=torch.float64), atol=1e-12)
    quaternions = matrix_to_quaternion(rotations)
    assert (quaternions[:, 3] >= 0).all()
    assert torch.allclose(quaternion_to_matrix(quaternions), rotations, atol=1e-12)


def test_unnormalised_quaternion_gives_a_rotation():
    q = torch.tensor([0.0, 0.0, 2.0, 2.0], dtype=torch.float64)  # 90 degrees about z, scaled by 2*sqrt(2)
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert torch.allclose(quaternion_to_matrix(q), expected, atol=1e-12)


def test_hand_made_camera_encoding():
    # 90-degree horizontal FoV on a 100x200 (H x W) image: fx = 100 / tan(45 deg) = 100.
    encoding = torch.tensor([1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 2 * math.atan(0.5), math.pi / 2], dtype=torch.float64)
    extrinsics, intrinsics = pose_encoding_to_extrinsics_intrinsics(encoding, (100, 200))
    assert torch.allclose(
        extrinsics, torch.tensor([[1.0, 0, 0, 1], [0, 1.0, 0, 2], [0, 0, 1.0, 3]], dtype=torch.float64)
    )
    expected_k = torch.tensor([[100.0, 0, 100], [0, 100.0, 50], [0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(intrinsics, expected_k, atol=1e-12)


def test_pose_encoding_round_trip():
    generator = torch.Generator().manual_seed(1)
    encoding = torch.cat(
        [
            torch.randn(2, 5, 3, generator=generator, dtype=torch.float64),
            torch.nn.functional.normalize(torch.randn(2, 5, 4, generator=generator, dtype=torch.float64), dim=-1),
            torch.rand(2, 5, 2, generator=generator, dtype=torch.float64) + 0.5,
        ],
        dim=-1,
    )
    encoding[..., 3:7] = torch.where(encoding[..., 6:7] < 0, -encoding[..., 3:7], encoding[..., 3:7])
    extrinsics, intrinsics = pose_encoding_to_extrinsics_intrinsics(encoding, (42, 56))
    recovered = extrinsics_intrinsics_to_pose_encoding(extrinsics, intrinsics, (42, 56))
    assert torch.allclose(recovered, encoding, atol=1e-10)


def test_unproject_then_project_returns_pixels():
    generator = torch.Generator().manual_seed(2)
    depth = torch.rand(4, 6, generator=generator, dtype=torch.float64) + 1.0
    intrinsics = torch.tensor([[50.0, 0, 3.0], [0, 40.0, 2.0], [0, 0, 1]], dtype=torch.float64)
    rotation = _random_rotations(1, seed=3)[0]
    extrinsics = torch.cat([rotation, torch.tensor([[0.1], [-0.2], [0.3]], dtype=torch.float64)], dim=-1)
    world = depth_to_world_points(depth, intrinsics, extrinsics)
    pixels, z = project_points(world.reshape(-1, 3), extrinsics, intrinsics)
    v, u = torch.meshgrid(torch.arange(4.0, dtype=torch.float64), torch.arange(6.0, dtype=torch.float64), indexing="ij")
    assert torch.allclose(pixels, torch.stack([u, v], -1).reshape(-1, 2), atol=1e-9)
    assert torch.allclose(z, depth.reshape(-1), atol=1e-12)
    camera = depth_to_camera_points(depth, intrinsics)
    assert torch.allclose(camera[..., 2], depth)
    identity = torch.cat([torch.eye(3, dtype=torch.float64), torch.zeros(3, 1, dtype=torch.float64)], -1)
    assert torch.allclose(camera_to_world_points(camera, identity), camera)


def test_invert_extrinsics():
    rotation = _random_rotations(3, seed=4)
    extrinsics = torch.cat([rotation, torch.randn(3, 3, 1, dtype=torch.float64)], dim=-1)
    inverse = invert_extrinsics(extrinsics)
    composed = inverse[..., :3] @ extrinsics[..., :3]
    assert torch.allclose(composed, torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-12)
    assert torch.allclose(invert_extrinsics(inverse), extrinsics, atol=1e-12)
