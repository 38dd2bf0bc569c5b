"""Metric tests: hand-checkable cases and the upstream reference fixtures (tests/fixtures/metrics)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from streamcache_vggt.eval.metrics import (
    DEPTH_METRIC_KEYS,
    RECON_METRIC_KEYS,
    align_depth,
    associate_timestamps,
    backproject_depth,
    evaluate_reconstruction,
    evaluate_trajectory,
    evaluate_video_depth,
    icp_point_to_point,
    lower_median,
    reconstruction_metrics,
    umeyama_alignment,
    weighted_average,
)
from streamcache_vggt.eval.scene_renderer import make_sequence

REPO_ROOT = Path(__file__).resolve().parents[2]
FIXTURES = REPO_ROOT / "tests" / "fixtures" / "metrics"


@pytest.fixture(scope="module")
def expected() -> dict:
    path = FIXTURES / "expected.json"
    if not path.is_file():
        pytest.fail(f"Metric fixtures missing: {path} (expected in the repository under tests/fixtures/metrics).")
    return json.loads(path.read_text(encoding="utf-8"))


def _load(name: str) -> dict[str, np.ndarray]:
    path = FIXTURES / f"{name}.npz"
    if not path.is_file():
        pytest.fail(f"Metric fixture missing: {path}.")
    with np.load(path) as data:
        return dict(data)


def _assert_close(actual: float, reference: float, rel: float, abs_: float = 0.0, what: str = "") -> None:
    assert actual == pytest.approx(reference, rel=rel, abs=abs_), f"{what}: {actual!r} vs {reference!r}"


def _random_rotation(seed: int) -> np.ndarray:
    return Rotation.random(random_state=seed).as_matrix()


# ---------------------------------------------------------------------------------------------- hand-checkable


def test_lower_median_takes_lower_middle() -> None:
    assert lower_median(np.array([4.0, 1.0, 3.0, 2.0])) == 2.0
    assert lower_median(np.array([5.0, 1.0, 3.0])) == 3.0


def test_identical_clouds_give_zero_distance_and_unit_nc() -> None:
    points = np.random.default_rng(0).uniform(-1, 1, size=(2000, 3)) * [1.0, 1.0, 0.01]
    metrics = reconstruction_metrics(points, points)
    for key in ("acc", "acc_med", "comp", "comp_med"):
        assert metrics[key] == 0.0
    for key in ("nc1", "nc1_med", "nc2", "nc2_med", "nc", "nc_med"):
        assert metrics[key] == pytest.approx(1.0, abs=1e-12)


def test_known_offset_gives_offset_distance() -> None:
    # Two parallel planes 5 cm apart on a 1 cm grid: every nearest neighbour is straight across.
    u, v = np.meshgrid(np.arange(50) * 0.01, np.arange(40) * 0.01)
    plane = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1)
    metrics = reconstruction_metrics(plane + [0.0, 0.0, 0.05], plane)
    for key in ("acc", "acc_med", "comp", "comp_med"):
        assert metrics[key] == pytest.approx(0.05, abs=1e-12)
    assert metrics["nc"] == pytest.approx(1.0, abs=1e-9)


def test_icp_undoes_small_rigid_motion() -> None:
    sequence = make_sequence(num_frames=2, height=48, width=64, seed=1)
    cloud = backproject_depth(sequence.depths, sequence.intrinsics, sequence.cam2world).reshape(-1, 3)
    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_euler("xyz", [0.01, -0.015, 0.02]).as_matrix()
    motion[:3, 3] = [0.02, -0.01, 0.015]
    moved = cloud @ motion[:3, :3].T + motion[:3, 3]
    for backend in ("open3d", "numpy"):
        result = icp_point_to_point(moved, cloud, 0.1, backend=backend)
        np.testing.assert_allclose(result["transformation"] @ motion, np.eye(4), atol=1e-6)


def test_umeyama_recovers_known_similarity() -> None:
    source = np.random.default_rng(2).normal(size=(100, 3))
    rotation, scale, translation = _random_rotation(3), 2.5, np.array([1.0, -2.0, 0.5])
    target = scale * source @ rotation.T + translation
    fitted_scale, fitted_rotation, fitted_translation = umeyama_alignment(source, target)
    assert fitted_scale == pytest.approx(scale, rel=1e-12)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(fitted_translation, translation, atol=1e-12)


def test_pose_metrics_known_scale_and_offset() -> None:
    gt = make_sequence(num_frames=12, seed=4).cam2world
    similarity = np.eye(4)
    similarity[:3, :3] = _random_rotation(5)
    pred = similarity @ gt
    pred[:, :3, 3] *= 0.3  # pure Sim(3) of the GT trajectory: every metric is 0
    metrics = evaluate_trajectory(pred, gt)
    assert metrics["ATE"] < 1e-12 and metrics["RPE_trans"] < 1e-12 and metrics["RPE_rot_deg"] < 1e-9
    assert metrics["debug"]["sim3_pred_to_gt"]["scale"] == pytest.approx(1 / 0.3, rel=1e-10)
    # A 1 cm offset of one of 12 frames without alignment: ATE = 0.01 / sqrt(12).
    shifted = gt.copy()
    shifted[3, 0, 3] += 0.01
    assert 0 < evaluate_trajectory(shifted, gt, align=False)["ATE"] == pytest.approx(0.01 / np.sqrt(12))


def test_depth_scale_alignment_undoes_known_scale() -> None:
    gt = np.random.default_rng(6).uniform(0.5, 8.0, size=(3, 10, 12))
    for mode in ("scale", "scale&shift"):
        result = evaluate_video_depth(gt / 2.0, gt, mode=mode)
        assert result["Abs Rel"] < (1e-6 if mode == "scale" else 2e-3)
        assert result["δ < 1.25"] == 1.0
    metric = evaluate_video_depth(gt * 1.1, gt, mode="metric")
    assert metric["Abs Rel"] == pytest.approx(0.1, rel=1e-6)
    assert metric["δ < 1.25"] == 1.0 and metric["δ < 1."] == 0.0


def test_depth_caps_and_weighting() -> None:
    gt = np.array([[[1.0, 2.0, 80.0, 0.0, -1.0]]])
    pred = np.array([[[1.0, 4.0, 80.0, 5.0, 5.0]]], dtype=np.float32)
    capped = evaluate_video_depth(pred, gt, mode="metric", max_depth=70.0)
    uncapped = evaluate_video_depth(pred, gt, mode="metric", max_depth=None)
    assert capped["valid_pixels"] == 2 and uncapped["valid_pixels"] == 3
    assert capped["Abs Rel"] == pytest.approx(0.5)
    averaged = weighted_average([capped, uncapped])
    assert averaged["Abs Rel"] == pytest.approx((2 * 0.5 + 3 * (1 / 3)) / 5)


def test_invalid_arguments_raise_value_error() -> None:
    with pytest.raises(ValueError, match="known"):
        align_depth(np.ones(3), np.ones(3), mode="median")
    with pytest.raises(ValueError, match="shape"):
        reconstruction_metrics(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="backend"):
        icp_point_to_point(np.zeros((3, 3)), np.zeros((3, 3)), backend="pcl")


def test_associate_timestamps_one_to_one() -> None:
    first, second = associate_timestamps(np.array([0.0, 1.0, 2.0]), np.array([2.004, 0.003, 5.0, 1.009]), 0.01)
    assert first.tolist() == [0, 1, 2] and second.tolist() == [1, 3, 0]


def test_synthetic_reconstruction_of_gt_is_perfect() -> None:
    # Predicting the GT itself (in camera-1 coordinates, arbitrary scale) must score 0 / 1 after alignment.
    sequence = make_sequence(num_frames=3, height=240, width=240, seed=7)
    world = backproject_depth(sequence.depths, sequence.intrinsics, sequence.cam2world)
    first = np.linalg.inv(sequence.cam2world[0])
    pred = 0.4 * (world @ first[:3, :3].T + first[:3, 3])
    metrics = evaluate_reconstruction(pred, sequence.depths, sequence.intrinsics, sequence.cam2world)
    assert metrics["acc"] < 1e-5 and metrics["comp"] < 1e-5 and metrics["nc"] > 0.999999


# ---------------------------------------------------------------------------------------------- fixtures


@pytest.mark.parametrize("backend", ["open3d", "numpy"])
def test_fixture_recon_a(expected: dict, backend: str) -> None:
    data = _load("recon_a")
    pred, gt = data["pred_points"].astype(np.float64), data["gt_points"].astype(np.float64)
    reference = expected["recon_a"]
    metrics = reconstruction_metrics(pred, gt, backend=backend)
    for key in RECON_METRIC_KEYS:
        _assert_close(metrics[key], reference["no_alignment"][key], 1e-9, what=f"no_alignment {key}")
    icp = icp_point_to_point(pred, gt, 0.1, backend=backend)
    np.testing.assert_allclose(icp["transformation"], reference["icp_only"]["icp_transformation"], rtol=0, atol=1e-9)
    assert icp["correspondence_count"] == reference["icp_only"]["icp_correspondence_count"]
    _assert_close(icp["fitness"], reference["icp_only"]["icp_fitness"], 1e-9, what="fitness")
    _assert_close(icp["inlier_rmse"], reference["icp_only"]["icp_inlier_rmse"], 1e-9, what="inlier_rmse")
    moved = pred @ icp["transformation"][:3, :3].T + icp["transformation"][:3, 3]
    metrics = reconstruction_metrics(moved, gt, backend=backend)
    for key in RECON_METRIC_KEYS:
        _assert_close(metrics[key], reference["icp_only"][key], 1e-9, what=f"icp_only {key}")


def test_fixture_recon_a_normals(expected: dict) -> None:
    data, debug = _load("recon_a"), _load("recon_a_debug")
    # Supplying the reference normals isolates the nearest-neighbour part of the metric.
    metrics = reconstruction_metrics(
        data["pred_points"], data["gt_points"], debug["pred_normals"], debug["gt_normals"]
    )
    for key in RECON_METRIC_KEYS:
        _assert_close(metrics[key], expected["recon_a"]["no_alignment"][key], 1e-6, what=key)


@pytest.mark.parametrize("frame", ["first_camera", "world"])
def test_fixture_recon_b(expected: dict, frame: str) -> None:
    data = _load("recon_b")
    reference = expected["recon_b"]
    result = evaluate_reconstruction(
        data["pred_pts3d"], data["gt_depth"], data["intrinsics"], data["cam2world"], data["valid_mask"], frame=frame
    )
    references = reference["metrics"] if frame == "first_camera" else reference["metrics_cut3r_frame_variant"]
    for key in RECON_METRIC_KEYS:
        _assert_close(result[key], references[key], 2e-4, what=key)
    assert result["n_gt"] == result["n_pred"] == references["n_gt"]
    steps, intermediates = reference["intermediates"], result["intermediates"]
    for key in ("gt_shift_z", "pred_shift_z", "gt_scale", "pred_scale"):
        _assert_close(intermediates[key], steps[key], 1e-6, what=key)
    assert intermediates["n_valid_pixels_full_images"] == steps["n_valid_pixels_full_images"]
    assert intermediates["n_valid_pixels_per_view_full"] == steps["n_valid_pixels_per_view_full"]
    assert intermediates["n_points_after_crop_and_mask"] == steps["n_points_after_crop_and_mask"]
    if frame == "first_camera":
        np.testing.assert_allclose(intermediates["icp_transformation"], steps["icp_transformation"], atol=1e-5)


@pytest.mark.parametrize("case", ["depth_indoor", "depth_outdoor"])
@pytest.mark.parametrize("config", ["max_depth_70", "max_depth_None", "max_depth_70_post_clip_70"])
@pytest.mark.parametrize("mode", ["scale", "scale&shift", "metric"])
def test_fixture_video_depth(expected: dict, case: str, config: str, mode: str, single_thread) -> None:
    data = _load(case)
    settings = expected[case]["configs"][config]
    reference = settings["modes"][mode]
    rel, delta_abs = {"metric": (1e-6, 1e-6), "scale&shift": (1e-3, 1e-4), "scale": (1e-2, 2e-3)}[mode]
    results = {}
    for name, values in reference["per_sequence"].items():
        result = evaluate_video_depth(
            data[f"{name}_pred_depth_resized"], data[f"{name}_gt_depth"], mode, settings["max_depth"],
            settings["post_clip_max"],
        )
        assert result["valid_pixels"] == values["valid_pixels"]
        for key in DEPTH_METRIC_KEYS:
            if key.startswith("δ"):
                _assert_close(result[key], values[key], 0.0, delta_abs, what=f"{name} {key}")
            else:
                _assert_close(result[key], values[key], rel, what=f"{name} {key}")
        results[name] = result
    averaged = weighted_average(results)
    for key in DEPTH_METRIC_KEYS:
        if key.startswith("δ"):
            _assert_close(averaged[key], reference["weighted_average"][key], 0.0, delta_abs, what=key)
        else:
            _assert_close(averaged[key], reference["weighted_average"][key], rel, what=key)


@pytest.mark.parametrize("case", ["pose_a", "pose_b", "pose_c"])
def test_fixture_pose(expected: dict, case: str) -> None:
    data = _load(case)
    reference = expected[case]
    result = evaluate_trajectory(data["pred_cam2world"], data["gt_cam2world"])
    for key in ("ATE", "RPE_trans", "RPE_rot_deg"):
        if case == "pose_c":
            assert abs(result[key] - reference[key]) <= 1e-12, key
        else:
            _assert_close(result[key], reference[key], 1e-9, what=key)
    assert result["debug"]["n_rpe_pairs"] == reference["debug"]["n_rpe_pairs"]
    similarity = reference["debug"]["sim3_pred_to_gt"]
    _assert_close(result["debug"]["sim3_pred_to_gt"]["scale"], similarity["scale"], 1e-9, what="scale")
    np.testing.assert_allclose(result["debug"]["sim3_pred_to_gt"]["R"], similarity["R"], atol=1e-9)
