"""Synthetic posed RGB-D generator: determinism, speed, geometric consistency, disk layouts."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from streamcache_vggt.eval.metrics import backproject_depth
from streamcache_vggt.eval.scene_renderer import make_sequence, write_7scenes_layout, write_tum_layout


def test_shapes_dtypes_and_speed() -> None:
    start = time.perf_counter()
    sequence = make_sequence(num_frames=20, height=48, width=64, seed=0)
    elapsed = time.perf_counter() - start
    assert elapsed < 2.0, f"20 frames at 64x48 took {elapsed:.2f} s"
    assert sequence.images.shape == (20, 48, 64, 3) and sequence.images.dtype == np.uint8
    assert sequence.depths.shape == (20, 48, 64) and sequence.depths.dtype == np.float32
    assert sequence.intrinsics.shape == (20, 3, 3) and sequence.cam2world.shape == (20, 4, 4)
    assert sequence.images_float.max() <= 1.0
    assert (sequence.depths > 0).all() and np.isfinite(sequence.depths).all()
    rotations = sequence.cam2world[:, :3, :3]
    identity = np.broadcast_to(np.eye(3), (20, 3, 3))
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), identity, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)


def test_deterministic_from_seed() -> None:
    first, second = make_sequence(seed=3), make_sequence(seed=3)
    np.testing.assert_array_equal(first.images, second.images)
    np.testing.assert_array_equal(first.depths, second.depths)
    np.testing.assert_array_equal(first.cam2world, second.cam2world)
    assert not np.array_equal(first.images, make_sequence(seed=4).images)


def test_motion_is_smooth_and_textures_vary() -> None:
    sequence = make_sequence(num_frames=20, seed=1)
    steps = np.linalg.norm(np.diff(sequence.cam2world[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.2 and steps.min() > 0  # moving, without jumps
    assert (np.abs(np.diff(steps)) < 0.05).all()
    # Textured and low-texture regions: some 4x4 patches are nearly flat, others strongly varying.
    patches = sequence.images.astype(np.float64).reshape(20, 12, 4, 16, 4, 3).std(axis=(2, 4)).mean(axis=-1)
    assert patches.min() < 2.0 and patches.max() > 10.0


def test_depth_is_multi_view_consistent() -> None:
    # A point seen in frame 0 projects into frame 1 at a pixel whose depth matches (exact analytic depth).
    sequence = make_sequence(num_frames=2, height=48, width=64, seed=2, motion_scale=0.3)
    world = backproject_depth(sequence.depths[:1], sequence.intrinsics[:1], sequence.cam2world[:1]).reshape(-1, 3)
    world_to_1 = np.linalg.inv(sequence.cam2world[1])
    camera = world @ world_to_1[:3, :3].T + world_to_1[:3, 3]
    pixels = camera @ sequence.intrinsics[1].T
    u, v = pixels[:, 0] / pixels[:, 2], pixels[:, 1] / pixels[:, 2]
    inside = (u >= 0) & (u <= 63) & (v >= 0) & (v <= 47) & (camera[:, 2] > 0)
    sampled = sequence.depths[1][np.rint(v[inside]).astype(int), np.rint(u[inside]).astype(int)]
    relative = np.abs(sampled - camera[inside, 2]) / camera[inside, 2]
    assert inside.mean() > 0.5 and np.median(relative) < 0.02


def test_invalid_arguments() -> None:
    with pytest.raises(ValueError, match="num_frames"):
        make_sequence(num_frames=0)
    with pytest.raises(ValueError, match="hole_fraction"):
        make_sequence(hole_fraction=1.5)
    holes = make_sequence(num_frames=2, seed=0, hole_fraction=0.2)
    assert 0.1 < (holes.depths == 0).mean() < 0.3


def test_write_layouts(tmp_path: Path) -> None:
    sequence = make_sequence(num_frames=3, seed=5)
    folder = write_7scenes_layout(sequence, tmp_path / "7s", scene="chess", sequence_name="seq-03")
    assert (folder / "frame-000002.color.png").is_file() and (folder.parent / "TestSplit.txt").is_file()
    depth_mm = np.asarray(Image.open(folder / "frame-000001.depth.proj.png"))
    np.testing.assert_allclose(depth_mm / 1000.0, sequence.depths[1], atol=6e-4)
    np.testing.assert_allclose(np.loadtxt(folder / "frame-000001.pose.txt"), sequence.cam2world[1], atol=1e-9)
    tum = write_tum_layout(sequence, tmp_path / "tum")
    assert len((tum / "rgb.txt").read_text().splitlines()) == 3 + 3
    depth_tum = np.asarray(Image.open(next(iter(sorted((tum / "depth").glob("*.png"))))))
    np.testing.assert_allclose(depth_tum / 5000.0, sequence.depths[0], atol=1.1e-4)
