"""Loader tests: each dataset read back from a tiny folder written in its layout (synthetic content)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from streamcache_vggt.cli.main import build_parser
from streamcache_vggt.cli.train import rgbd_source
from streamcache_vggt.eval.datasets import (
    BonnDataset,
    ETH3DDataset,
    KITTIDepthDataset,
    NRGBDDataset,
    SequenceDataset,
    SevenScenesDataset,
    TUMRGBDDataset,
    crop_resize,
    sample_indices,
)
from streamcache_vggt.eval.registry import (
    DATASETS,
    build_dataset,
    dataset_names,
    get_dataset_class,
    get_metric,
    training_datasets,
)
from streamcache_vggt.eval.scene_renderer import make_sequence, write_7scenes_layout, write_tum_layout


def _save_uint16(path: Path, depth: np.ndarray, scale: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.round(depth * scale).astype(np.uint16)).save(path)


def _save_rgb(path: Path, image: np.ndarray, format: str | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path, format=format)


def test_sample_indices() -> None:
    assert sample_indices(1000, 200).tolist() == [0, 200, 400, 600, 800]
    assert sample_indices(500, 200).tolist() == [0, 200, 400]  # stairs: 3 frames
    assert sample_indices(10, 2, max_frames=3).tolist() == [0, 2, 4]
    with pytest.raises(ValueError, match="stride"):
        sample_indices(10, 0)


def test_seven_scenes(tmp_path: Path) -> None:
    # 64x48 is 640x480 / 10, so the loader's fixed intrinsics scale to f = 52.5, c = (32, 24).
    sequence = make_sequence(num_frames=7, height=48, width=64, seed=0, fov_deg=np.degrees(2 * np.arctan(32 / 52.5)))
    sequence.depths[0, 0, 0] = 0.0  # a hole: 65535 in depth.png, 0 in depth.proj.png
    sequence.depths[0, 0, 1] = 12.0  # beyond the 10 m cap
    write_7scenes_layout(sequence, tmp_path, scene="chess", sequence_name="seq-03")
    write_7scenes_layout(sequence, tmp_path, scene="chess", sequence_name="seq-01")  # a training sequence

    dataset = SevenScenesDataset(tmp_path, stride=3)
    assert isinstance(dataset, SequenceDataset)
    assert dataset.sequence_names() == ["chess/seq-03"]
    assert SevenScenesDataset(tmp_path, split="all").sequence_names() == ["chess/seq-01", "chess/seq-03"]
    data = dataset.load_sequence("chess/seq-03")
    assert data.frame_ids == ["frame-000000", "frame-000003", "frame-000006"]
    np.testing.assert_array_equal(data.images, sequence.images[[0, 3, 6]])
    np.testing.assert_allclose(data.depths[1:], sequence.depths[[3, 6]], atol=6e-4)
    assert data.depths[0, 0, 0] == 0.0 and data.depths[0, 0, 1] == 0.0
    np.testing.assert_allclose(data.intrinsics, sequence.intrinsics[[0, 3, 6]], atol=1e-9)
    np.testing.assert_allclose(data.cam2world, sequence.cam2world[[0, 3, 6]], atol=1e-9)
    raw = SevenScenesDataset(tmp_path, stride=3, depth_file="raw").load_sequence("chess/seq-03")
    assert raw.depths[0, 0, 0] == 0.0
    np.testing.assert_array_equal(raw.depths, data.depths)
    assert dataset.protocol()["depth_file"] == "depth.proj.png"
    with pytest.raises(ValueError, match="available"):
        dataset.load_sequence("fire/seq-03")
    with pytest.raises(ValueError, match="depth_file"):
        SevenScenesDataset(tmp_path, depth_file="kinect")


def test_crop_resize_keeps_geometry() -> None:
    # 640x480 -> 518x392 (StreamVGGT): rescale to 522x392, crop 2 columns on each side.
    image = np.zeros((480, 640, 3), dtype=np.uint8)
    depth = np.arange(480 * 640, dtype=np.float32).reshape(480, 640)
    intrinsics = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])
    out_image, out_depth, out_k = crop_resize(image, depth, intrinsics, (518, 392))
    assert out_image.shape == (392, 518, 3) and out_depth.shape == (392, 518)
    scale = 392 / 480 + 1e-8
    assert out_k[0, 0] == pytest.approx(525 * scale)
    assert out_k[0, 2] == pytest.approx((320 + 0.5) * scale - 0.5 - 2)
    assert out_k[1, 2] == pytest.approx((240 + 0.5) * scale - 0.5)
    # Nearest-neighbour depth (OpenCV INTER_NEAREST): output (0, 2) reads source column floor(4 * 640 / 522).
    assert out_depth[0, 0] == depth[0, int(2 * 640 / 522)]


def test_nrgbd(tmp_path: Path) -> None:
    sequence = make_sequence(num_frames=6, height=48, width=64, seed=1)
    scene = tmp_path / "kitchen"
    opengl = sequence.cam2world @ np.diag([1.0, -1.0, -1.0, 1.0])
    lines = []
    for index in range(6):
        _save_rgb(scene / "images" / f"img{index}.png", sequence.images[index])
        _save_uint16(scene / "depth" / f"depth{index}.png", sequence.depths[index], 1000.0)
        matrix = np.full((4, 4), np.nan) if index == 4 else opengl[index]
        lines += [" ".join(f"{value:.10f}" for value in row) for row in matrix]
    (scene / "poses.txt").write_text("\n".join(lines) + "\n")

    dataset = NRGBDDataset(tmp_path)
    assert dataset.sequence_names() == ["kitchen"]
    data = dataset.load_sequence("kitchen")  # stride min(500, 6 // 2) = 3: frames 0, 3
    assert data.frame_ids == ["img0", "img3"]
    np.testing.assert_allclose(data.cam2world, sequence.cam2world[[0, 3]], atol=1e-9)
    np.testing.assert_allclose(data.depths, sequence.depths[[0, 3]], atol=6e-4)
    assert data.intrinsics[0, 0, 0] == pytest.approx(554.2562584220408)
    dense = NRGBDDataset(tmp_path, stride=2).load_sequence("kitchen")  # frames 0, 2, 4 -> 4 has a NaN pose
    assert dense.frame_ids == ["img0", "img2"]


def _write_eth3d(root: Path, sequence) -> None:
    scene = root / "office"
    height, width = sequence.depths.shape[1:]
    fx, fy, cx, cy = sequence.intrinsics[0][[0, 1, 0], [0, 1, 2]].tolist() + [sequence.intrinsics[0, 1, 2]]
    calibration = scene / "dslr_calibration_jpg"
    calibration.mkdir(parents=True)
    params = [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    (calibration / "cameras.txt").write_text(
        "# Camera list\n0 THIN_PRISM_FISHEYE %d %d %s\n" % (width, height, " ".join(map(str, params)))
    )
    lines = ["# Image list", "# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"]
    for index in range(len(sequence)):
        world2cam = np.linalg.inv(sequence.cam2world[index])
        qx, qy, qz, qw = Rotation.from_matrix(world2cam[:3, :3]).as_quat()
        tx, ty, tz = world2cam[:3, 3]
        name = f"dslr_images/DSC_{index:04d}.JPG"
        lines += [f"{index} {qw} {qx} {qy} {qz} {tx} {ty} {tz} 0 {name}", ""]  # empty POINTS2D line
        _save_rgb(scene / "images" / name, sequence.images[index], format="JPEG")
        depth = sequence.depths[index].copy()
        depth[0, 0] = np.inf
        path = scene / "ground_truth_depth" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        depth.astype("<f4").tofile(path)
    (calibration / "images.txt").write_text("\n".join(lines) + "\n")


def test_eth3d(tmp_path: Path) -> None:
    sequence = make_sequence(num_frames=6, height=48, width=64, seed=2)
    _write_eth3d(tmp_path, sequence)
    dataset = ETH3DDataset(tmp_path, distortion="ignore")
    assert dataset.sequence_names() == ["office"]
    data = dataset.load_sequence("office")  # stride 5: frames 0, 5
    assert data.frame_ids == ["DSC_0000", "DSC_0005"]
    np.testing.assert_allclose(data.cam2world, sequence.cam2world[[0, 5]], atol=1e-9)
    np.testing.assert_allclose(data.intrinsics, sequence.intrinsics[[0, 5]], atol=1e-9)
    assert data.depths[0, 0, 0] == 0.0
    np.testing.assert_array_equal(data.depths[:, 1:, 1:], sequence.depths[[0, 5], 1:, 1:])
    assert np.abs(data.images.astype(int) - sequence.images[[0, 5]]).mean() < 10  # JPEG round trip
    undistorted = ETH3DDataset(tmp_path).load_sequence("office")
    # Fisheye with k = 0 is the equidistant model: the principal point is fixed, the border moves.
    assert undistorted.depths[0, 24, 32] == sequence.depths[0, 24, 32]
    assert undistorted.depths.shape == data.depths.shape


def test_bonn(tmp_path: Path) -> None:
    sequence = make_sequence(num_frames=8, height=12, width=16, seed=3)
    folder = tmp_path / "rgbd_bonn_crowd2"
    for index in range(8):
        _save_rgb(folder / "rgb" / f"{1000 + index:.6f}.png", sequence.images[index])
        _save_uint16(folder / "depth" / f"{1000 + index:.6f}.png", sequence.depths[index], 5000.0)
    write_tum_layout(sequence, tmp_path / "scratch")
    (folder / "groundtruth.txt").write_text((tmp_path / "scratch/rgbd_dataset_synthetic/groundtruth.txt").read_text())
    dataset = BonnDataset(tmp_path, start=2, max_frames=4, with_poses=True)
    assert dataset.sequence_names() == ["crowd2"]
    data = dataset.load_sequence("crowd2")
    np.testing.assert_array_equal(data.images, sequence.images[2:6])
    np.testing.assert_allclose(data.depths, sequence.depths[2:6], atol=1.1e-4)
    np.testing.assert_allclose(data.cam2world, sequence.cam2world[2:6], atol=1e-8)
    assert dataset.protocol()["max_depth"] == 70.0
    with pytest.raises(ValueError, match="expected 110 frames"):
        BonnDataset(tmp_path).load_sequence("crowd2")  # default [30:140] needs 140 frames


def test_bonn_prepared_layout(tmp_path: Path) -> None:
    sequence = make_sequence(num_frames=3, height=12, width=16, seed=4)
    folder = tmp_path / "rgbd_bonn_balloon2"
    for index in range(3):
        _save_rgb(folder / "rgb_3" / f"{index:04d}.png", sequence.images[index])
        _save_uint16(folder / "depth_3" / f"{index:04d}.png", sequence.depths[index], 5000.0)
    data = BonnDataset(tmp_path, max_frames=3).load_sequence("balloon2")  # start 30 + prepared folder: as is
    np.testing.assert_array_equal(data.images, sequence.images)


def test_kitti(tmp_path: Path) -> None:
    base = tmp_path / "depth_selection" / "val_selection_cropped"
    sequences = {}
    for seed, drive in enumerate(["2011_09_26_drive_0002_sync", "2011_09_26_drive_0005_sync"]):
        sequence = make_sequence(num_frames=5, height=12, width=40, seed=seed)
        sequence.depths[:, ::2] = 0.0  # sparse LiDAR GT
        sequences[drive] = sequence
        for index in range(5):
            name = f"{drive}_image_{index:010d}_image_02.png"
            _save_uint16(base / "groundtruth_depth_gathered" / f"{drive}_02" / name, sequence.depths[index], 256.0)
            _save_rgb(base / "image_gathered" / f"{drive}_02" / name, sequence.images[index])
    dataset = KITTIDepthDataset(tmp_path, max_frames=3)
    assert dataset.sequence_names() == sorted(sequences)
    assert dataset.protocol()["max_depth"] is None
    data = dataset.load_sequence("2011_09_26_drive_0005_sync")
    expected = sequences["2011_09_26_drive_0005_sync"]
    assert len(data) == 3
    np.testing.assert_allclose(data.depths, expected.depths[:3], atol=2e-3)
    assert (data.depths[:, ::2] == 0).all()
    np.testing.assert_array_equal(data.images, expected.images[:3])


def test_tum(tmp_path: Path) -> None:
    sequence = make_sequence(num_frames=10, height=48, width=64, seed=5)
    write_tum_layout(sequence, tmp_path, name="rgbd_dataset_freiburg3_walking_xyz")
    dataset = TUMRGBDDataset(tmp_path, stride=3, max_frames=3)
    assert dataset.sequence_names() == ["rgbd_dataset_freiburg3_walking_xyz"]
    data = dataset.load_sequence("rgbd_dataset_freiburg3_walking_xyz")
    np.testing.assert_array_equal(data.images, sequence.images[[0, 3, 6]])
    np.testing.assert_allclose(data.depths, sequence.depths[[0, 3, 6]], atol=1.1e-4)
    np.testing.assert_allclose(data.cam2world, sequence.cam2world[[0, 3, 6]], atol=1e-8)
    np.testing.assert_allclose(data.intrinsics[0], [[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])
    default = TUMRGBDDataset(tmp_path)  # CUT3R: [::3][:90]
    assert len(default.load_sequence("rgbd_dataset_freiburg3_walking_xyz")) == 4


def test_resolution_option_crop_resizes(tmp_path: Path) -> None:
    sequence = make_sequence(num_frames=2, height=48, width=64, seed=6, fov_deg=np.degrees(2 * np.arctan(32 / 52.5)))
    write_7scenes_layout(sequence, tmp_path, scene="heads", sequence_name="seq-01")
    data = SevenScenesDataset(tmp_path, stride=1, resolution=(28, 28)).load_sequence("heads/seq-01")
    assert data.images.shape == (2, 28, 28, 3) and data.depths.shape == (2, 28, 28)
    assert data.intrinsics[0, 0, 0] == pytest.approx(52.5 * (28 / 48 + 1e-8))


def test_registry(tmp_path: Path) -> None:
    assert set(DATASETS) == {"7scenes", "nrgbd", "eth3d", "bonn", "kitti", "tum", "synthetic"}
    assert get_dataset_class("7Scenes") is SevenScenesDataset
    with pytest.raises(ValueError, match="known: 7scenes, bonn"):
        get_dataset_class("scannet")
    with pytest.raises(ValueError, match="known:"):
        get_metric("chamfer")
    assert callable(get_metric("ate"))
    with pytest.raises(ValueError, match="not a folder"):
        build_dataset("tum", str(tmp_path / "missing"))


def test_datasets_are_declared_once(tmp_path: Path, monkeypatch, capsys) -> None:
    # One table, keyed by each class's own name; training reads each class's own options from it.
    assert all(name == cls.name for name, cls in DATASETS.items())
    assert set(training_datasets()) == {"7scenes", "nrgbd", "eth3d", "bonn", "kitti", "tum"}  # synthetic: eval only
    sequence = make_sequence(num_frames=4, height=48, width=64, seed=0)
    write_7scenes_layout(sequence, tmp_path, scene="chess", sequence_name="seq-01")  # a training sequence
    source = rgbd_source(f"7scenes:{tmp_path}")
    assert isinstance(source, SevenScenesDataset) and source.sequence_names() == ["chess/seq-01"]  # split="all"
    assert len(source.load_sequence("chess/seq-01").frame_ids) == 4  # stride 1: every frame

    # A new dataset is its class plus one table entry: evaluation, training and the CLI help all see it.
    class EveryOtherFrame(SevenScenesDataset):
        name = "my7scenes"
        training_options = {"stride": 2, "split": "all"}

    monkeypatch.setitem(DATASETS, EveryOtherFrame.name, EveryOtherFrame)
    assert get_dataset_class("my7scenes") is EveryOtherFrame
    trained = rgbd_source(f"my7scenes:{tmp_path}")
    assert type(trained) is EveryOtherFrame and len(trained.load_sequence("chess/seq-01").frame_ids) == 2
    assert "my7scenes" in dataset_names()
    for command, listed in (("train", "LAYOUT in 7scenes"), ("eval", "registry name: 7scenes")):
        with pytest.raises(SystemExit):
            build_parser().parse_args([command, "--help"])
        help_text = " ".join(capsys.readouterr().out.split())
        assert listed in help_text and "my7scenes" in help_text, command
    with pytest.raises(ValueError, match=r"LAYOUT in \['7scenes', .*'my7scenes'"):
        rgbd_source("scannet:/data")
