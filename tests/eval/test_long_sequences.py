"""Long leave-and-revisit sequences (`streamcache_vggt.eval.long_sequences`): determinism, GT, revisit flags."""

from __future__ import annotations

import numpy as np
import pytest

from streamcache_vggt.eval.long_sequences import (
    REVISIT_PATHS,
    camera_path,
    make_long_sequence,
    revisit_frames,
    view_coverage,
)
from streamcache_vggt.eval.metrics import backproject_depth
from streamcache_vggt.eval.scene_renderer import _random_scene


@pytest.fixture(scope="module")
def loop():
    # 30 degrees per frame: one lap every 12 frames.
    return make_long_sequence("loop", num_frames=30, height=24, width=32, seed=4, yaw_rate_deg=30.0)


def test_deterministic_by_seed(loop):
    again = make_long_sequence("loop", num_frames=30, height=24, width=32, seed=4, yaw_rate_deg=30.0)
    for name in ("images", "depths", "cam2world", "revisit", "revisit_of"):
        np.testing.assert_array_equal(getattr(again, name), getattr(loop, name))
    other = make_long_sequence("loop", num_frames=30, height=24, width=32, seed=5, yaw_rate_deg=30.0)
    assert not np.array_equal(other.images, loop.images)


def test_ground_truth_is_consistent(loop):
    assert loop.images.shape == (30, 24, 32, 3) and loop.images.dtype == np.uint8
    assert (loop.depths > 0).all() and np.isfinite(loop.depths).all()
    rotations = loop.cam2world[:, :3, :3]
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (30, 3, 3)),
                               atol=1e-12)
    # A lap later the camera is back where it was: same pose up to the pitch wobble, so the depth maps agree closely.
    np.testing.assert_allclose(loop.cam2world[12, :3, 3], loop.cam2world[0, :3, 3], atol=1e-9)
    points_0 = backproject_depth(loop.depths[0], loop.intrinsics[0], loop.cam2world[0])
    points_12 = backproject_depth(loop.depths[12], loop.intrinsics[12], loop.cam2world[12])
    assert np.median(np.linalg.norm(points_0 - points_12, axis=-1)) < 0.5


def test_coverage_sees_itself_and_flags_revisits_after_a_lap(loop):
    coverage = view_coverage(loop.depths, loop.intrinsics, loop.cam2world)
    np.testing.assert_allclose(np.diag(coverage), 1.0)
    assert coverage[6, 0] < 0.2  # half a lap later frame 0 is behind the camera
    assert coverage[12, 0] > 0.8  # one lap later it is seen again
    flagged = np.flatnonzero(loop.revisit)
    assert flagged.size and flagged.min() >= 10 and not loop.revisit[:10].any()
    assert loop.revisit[12] and loop.revisit_of[12] == 0
    assert (loop.revisit_of[loop.revisit] <= flagged - 10).all()
    assert (loop.revisit_of[~loop.revisit] == -1).all()


def test_revisit_needs_the_camera_to_leave():
    # Three frames that always see each other: nothing is a revisit however large the gap.
    coverage = np.ones((30, 30))
    revisit, revisit_of = revisit_frames(coverage, min_gap=5)
    assert not revisit.any() and (revisit_of == -1).all()
    # Frame 0 unseen at frames 1..9, seen again from frame 10 on.
    coverage[1:10, 0] = 0.0
    revisit, revisit_of = revisit_frames(coverage, min_gap=5)
    assert not revisit[:10].any() and revisit[10:].all() and (revisit_of[10:] == 0).all()


@pytest.mark.parametrize("path", REVISIT_PATHS)
def test_every_path_revisits(path):
    sequence = make_long_sequence(path, num_frames=60, height=24, width=32, seed=1, yaw_rate_deg=12.0)
    assert sequence.name == f"{path}-1"
    assert sequence.revisit.sum() >= 5
    data = sequence.to_sequence_data()
    assert len(data) == 60 and data.frame_ids[0] == "frame-000000"


def test_return_path_ends_at_the_start():
    scene = _random_scene(np.random.default_rng(0))
    poses = camera_path("return", 101, scene, yaw_rate_deg=2.0)
    assert np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3]) < 0.1
    heading = poses[:, [0, 2], 2] / np.linalg.norm(poses[:, [0, 2], 2], axis=1, keepdims=True)
    np.testing.assert_allclose(heading[-1], heading[0], atol=1e-9)  # the same yaw; only the pitch wobble differs


def test_bad_arguments_are_rejected():
    scene = _random_scene(np.random.default_rng(0))
    with pytest.raises(ValueError, match="Unknown camera path 'spiral'"):
        camera_path("spiral", 10, scene)
    with pytest.raises(ValueError, match="at least 2 frames"):
        camera_path("loop", 1, scene)
    with pytest.raises(ValueError, match="yaw_rate_deg"):
        camera_path("loop", 10, scene, yaw_rate_deg=0.0)
