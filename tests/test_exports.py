"""Tests of the exports on a hand-built reconstruction: three known cameras looking at the plane z = 5."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

from streamcache_vggt.exports import (
    EXPORTERS,
    Reconstruction,
    confidence_mask,
    export_reconstruction,
    parse_formats,
    quaternion_to_rotation_matrix,
    rotation_matrix_to_quaternion,
    voxel_downsample,
)
from streamcache_vggt.exports.glb import OPENCV_TO_GLTF

S, H, W = 3, 28, 42
PLANE_Z = 5.0


def _rotation(axis: str, degrees: float) -> np.ndarray:
    angle = np.deg2rad(degrees)
    c, s = np.cos(angle), np.sin(angle)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _synthetic_reconstruction() -> Reconstruction:
    """Cameras (camera-from-world) looking at the plane z = PLANE_Z; points and depth by exact ray casting."""
    intrinsics = np.array([[40.0, 0, W / 2], [0, 44.0, H / 2], [0, 0, 1]])
    rotations = [np.eye(3), _rotation("y", 10), _rotation("x", -8) @ _rotation("z", 5)]
    centres = [np.zeros(3), np.array([0.5, 0.0, 0.2]), np.array([-0.3, 0.4, 0.5])]
    extrinsics = np.stack([np.hstack([R, (-R @ c)[:, None]]) for R, c in zip(rotations, centres)])

    rows, columns = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    pixels = np.stack([columns, rows, np.ones_like(rows)], -1).astype(np.float64)
    rays_camera = pixels @ np.linalg.inv(intrinsics).T  # [H, W, 3], z = 1
    world_points, depth = [], []
    for R, c in zip(rotations, centres):
        rays_world = rays_camera @ R  # R^T ray, row-wise
        scale = (PLANE_Z - c[2]) / rays_world[..., 2]  # camera z-depth equals this scale since ray z = 1
        world_points.append(c + scale[..., None] * rays_world)
        depth.append(scale)
    rng = np.random.default_rng(0)
    confidence = 1.0 + np.arange(S * H * W, dtype=np.float32).reshape(S, H, W) / 100.0
    return Reconstruction(
        images=rng.integers(0, 256, (S, H, W, 3), dtype=np.uint8),
        depth=np.stack(depth),
        depth_conf=confidence,
        world_points=np.stack(world_points),
        world_points_conf=confidence,
        extrinsics=extrinsics,
        intrinsics=np.repeat(intrinsics[None], S, axis=0),
        frame_names=[f"img_{index}.jpg" for index in range(S)],
        timestamps=np.array([0.0, 0.5, 1.0]),
    )


@pytest.fixture(scope="module")
def recon() -> Reconstruction:
    return _synthetic_reconstruction()


def test_synthetic_scene_is_consistent(recon: Reconstruction) -> None:
    np.testing.assert_allclose(recon.world_points[..., 2], PLANE_Z, atol=1e-5)
    # Unprojecting depth with the cameras recovers the point maps.
    np.testing.assert_allclose(recon.points_from_depth(), recon.world_points, atol=1e-4)
    np.testing.assert_allclose(recon.camera_to_world[1, :3, 3], [0.5, 0.0, 0.2], atol=1e-12)


def test_from_outputs_stacks_streamed_frames(recon: Reconstruction) -> None:
    def tensor(array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(array)).float()[None, None]  # [B=1, S=1, ...]

    outputs = [
        SimpleNamespace(
            depth=tensor(recon.depth[index, ..., None]),
            depth_conf=tensor(recon.depth_conf[index]),
            world_points=tensor(recon.world_points[index]),
            world_points_conf=tensor(recon.world_points_conf[index]),
            extrinsics=tensor(recon.extrinsics[index]),
            intrinsics=tensor(recon.intrinsics[index]),
        )
        for index in range(S)
    ]
    pixel_values = [torch.from_numpy(recon.images[index]).permute(2, 0, 1)[None].float() / 255 for index in range(S)]
    rebuilt = Reconstruction.from_outputs(outputs, pixel_values, frame_names=recon.frame_names)
    np.testing.assert_array_equal(rebuilt.images, recon.images)
    assert rebuilt.depth.shape == (S, H, W) and rebuilt.depth.dtype == np.float32
    np.testing.assert_allclose(rebuilt.world_points, recon.world_points, atol=1e-6)
    np.testing.assert_allclose(rebuilt.extrinsics, recon.extrinsics, atol=1e-6)
    assert rebuilt.frame_names == recon.frame_names

    outputs[1].depth = None
    with pytest.raises(ValueError, match="Output 1 has no `depth`"):
        Reconstruction.from_outputs(outputs, pixel_values)


def test_reconstruction_validates_shapes(recon: Reconstruction) -> None:
    with pytest.raises(ValueError, match=r"`depth` must have shape \[3, 28, 42\]"):
        Reconstruction(**{**recon.__dict__, "depth": recon.depth[:2]})
    with pytest.raises(ValueError, match="uint8"):
        Reconstruction(**{**recon.__dict__, "images": recon.images.astype(np.float32)})


def test_confidence_mask_absolute_and_percentile() -> None:
    confidence = np.arange(1, 101, dtype=np.float32)  # 1 .. 100
    confidence[0] = np.nan
    assert confidence_mask(confidence).sum() == 99
    assert confidence_mask(confidence, 51).sum() == 50  # absolute: 51 .. 100
    assert confidence_mask(confidence, "50%").sum() == 50  # median of 2..100 is 51
    assert confidence_mask(confidence, "0%").sum() == 99
    with pytest.raises(ValueError, match="percentile"):
        confidence_mask(confidence, "50")
    with pytest.raises(ValueError, match=r"\[0, 100\]"):
        confidence_mask(confidence, "150%")


def test_quaternion_round_trip() -> None:
    rng = np.random.default_rng(1)
    quaternions = rng.normal(size=(64, 4))
    quaternions /= np.linalg.norm(quaternions, axis=1, keepdims=True)
    quaternions[quaternions[:, 0] < 0] *= -1
    rotations = quaternion_to_rotation_matrix(quaternions)
    np.testing.assert_allclose(rotation_matrix_to_quaternion(rotations), quaternions, atol=1e-12)
    # 180 degrees about x: w = 0, a case where the naive trace formula breaks down.
    np.testing.assert_allclose(rotation_matrix_to_quaternion(np.diag([1.0, -1.0, -1.0])), [0, 1, 0, 0], atol=1e-12)


def test_ply_round_trip_with_trimesh(recon: Reconstruction, tmp_path: Path) -> None:
    trimesh = pytest.importorskip("trimesh")
    (path,) = EXPORTERS["ply"].write(recon, tmp_path, conf_threshold="50%")
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    expected = recon.confident_points("50%")
    assert len(expected["points"]) == S * H * W // 2
    cloud = trimesh.load(path)
    np.testing.assert_allclose(np.asarray(cloud.vertices), expected["points"], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], expected["colors"])


def test_voxel_downsampling(recon: Reconstruction, tmp_path: Path) -> None:
    points = np.array([[0.1, 0.1, 0.1], [0.2, 0.3, 0.4], [1.5, 0.1, 0.1]])
    colors = np.array([[0, 0, 0], [100, 200, 50], [10, 10, 10]], dtype=np.uint8)
    merged, merged_colors = voxel_downsample(points, colors, voxel_size=1.0)
    np.testing.assert_allclose(merged, [[0.15, 0.2, 0.25], [1.5, 0.1, 0.1]], atol=1e-6)
    np.testing.assert_array_equal(merged_colors, [[50, 100, 25], [10, 10, 10]])

    trimesh = pytest.importorskip("trimesh")
    (path,) = EXPORTERS["ply"].write(recon, tmp_path, voxel_size=0.5)
    cloud = trimesh.load(path)
    assert 0 < len(cloud.vertices) < S * H * W
    np.testing.assert_allclose(np.asarray(cloud.vertices)[:, 2], PLANE_Z, atol=1e-5)  # still on the plane


def test_glb_round_trip_with_trimesh(recon: Reconstruction, tmp_path: Path) -> None:
    trimesh = pytest.importorskip("trimesh")
    (path,) = EXPORTERS["glb"].write(recon, tmp_path, conf_threshold=10.0)
    scene = trimesh.load(path)
    assert isinstance(scene, trimesh.Scene)
    expected = recon.confident_points(10.0)
    cloud = next(g for g in scene.geometry.values() if isinstance(g, trimesh.PointCloud))
    np.testing.assert_allclose(np.asarray(cloud.vertices), expected["points"] @ OPENCV_TO_GLTF.T, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], expected["colors"])
    cameras = next(g for g in scene.geometry.values() if isinstance(g, trimesh.Trimesh))
    apexes = np.asarray(cameras.vertices).reshape(S, 5, 3)[:, 0]
    np.testing.assert_allclose(apexes, recon.camera_to_world[:, :3, 3] @ OPENCV_TO_GLTF.T, atol=1e-5)


def _check_colmap_text(sparse: Path, recon: Reconstruction, max_points: int) -> None:
    """Parse the text model by hand (format check independent of pycolmap)."""
    camera_lines = [line.split() for line in (sparse / "cameras.txt").read_text().splitlines() if line[:1] != "#"]
    assert len(camera_lines) == S and camera_lines[0][1:4] == ["PINHOLE", str(W), str(H)]
    np.testing.assert_allclose([float(v) for v in camera_lines[0][4:]], [40.0, 44.0, W / 2, H / 2])
    image_lines = [line for line in (sparse / "images.txt").read_text().splitlines() if line[:1] != "#"]
    assert len(image_lines) == 2 * S
    for index in range(S):
        fields = image_lines[2 * index].split()
        rotation = quaternion_to_rotation_matrix(np.array(fields[1:5], float))
        np.testing.assert_allclose(rotation, recon.extrinsics[index, :, :3], atol=1e-9)
        np.testing.assert_allclose(np.array(fields[5:8], float), recon.extrinsics[index, :, 3], atol=1e-9)
        assert fields[9] == f"img_{index}.png"
    point_lines = [line for line in (sparse / "points3D.txt").read_text().splitlines() if line[:1] != "#"]
    assert len(point_lines) == max_points


def test_colmap_model_reads_back_with_same_poses(recon: Reconstruction, tmp_path: Path) -> None:
    written = EXPORTERS["colmap"].write(recon, tmp_path, max_points=500)
    sparse = tmp_path / "colmap" / "sparse" / "0"
    assert {path.name for path in written} >= {"cameras.txt", "images.txt", "points3D.txt", "img_0.png"}
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "colmap" / "images" / "img_2.png")), recon.images[2])
    _check_colmap_text(sparse, recon, max_points=500)

    pycolmap = pytest.importorskip("pycolmap")
    model = pycolmap.Reconstruction(str(sparse))
    assert (len(model.cameras), len(model.images), len(model.points3D)) == (S, S, 500)
    for image in model.images.values():
        index = int(image.name.removeprefix("img_").removesuffix(".png"))
        np.testing.assert_allclose(image.cam_from_world().matrix(), recon.extrinsics[index], atol=1e-9)
        camera = model.cameras[image.camera_id]
        assert camera.model.name == "PINHOLE" and (camera.width, camera.height) == (W, H)
        np.testing.assert_allclose(camera.params, [40.0, 44.0, W / 2, H / 2])
    # One-view tracks: every point is seen once, where it was predicted, with a ~zero reprojection error.
    for point in list(model.points3D.values())[:50]:
        assert point.track.length() == 1
        assert point.error < 1e-3
        np.testing.assert_allclose(point.xyz[2], PLANE_Z, atol=1e-5)


def test_colmap_without_tracks(recon: Reconstruction, tmp_path: Path) -> None:
    EXPORTERS["colmap"].write(recon, tmp_path, max_points=100, tracks=False, shared_camera=True, write_images=False)
    sparse = tmp_path / "colmap" / "sparse" / "0"
    assert not (tmp_path / "colmap" / "images").exists()
    pycolmap = pytest.importorskip("pycolmap")
    model = pycolmap.Reconstruction(str(sparse))
    assert len(model.cameras) == 1 and len(model.points3D) == 100
    assert all(point.track.length() == 0 for point in model.points3D.values())


def test_depth_float_and_png_with_scale(recon: Reconstruction, tmp_path: Path) -> None:
    EXPORTERS["depth"].write(recon, tmp_path)
    depth_dir = tmp_path / "depth"
    metadata = json.loads((depth_dir / "depth.json").read_text())
    assert metadata["scale"] == 10000.0  # max depth ~5.5 -> 65535 / 5.5 ~ 11900 -> 10^4
    assert metadata["frames"][1]["png"] == "img_1.png"
    np.testing.assert_array_equal(np.load(depth_dir / "img_1.npy"), recon.depth[1])
    np.testing.assert_array_equal(np.load(depth_dir / "img_1_conf.npy"), recon.depth_conf[1])
    png = np.asarray(Image.open(depth_dir / "img_1.png"))
    assert png.dtype == np.uint16 and png.shape == (H, W)
    np.testing.assert_allclose(png / metadata["scale"], recon.depth[1], atol=0.5 / metadata["scale"] + 1e-7)

    EXPORTERS["depth"].write(recon, tmp_path / "npz", float_format="npz", png_scale=1000, conf_threshold="50%")
    with np.load(tmp_path / "npz" / "depth" / "img_0.npz") as archive:
        np.testing.assert_array_equal(archive["depth"], recon.depth[0])
    masked = np.asarray(Image.open(tmp_path / "npz" / "depth" / "img_0.png"))
    assert (masked == 0).all()  # frame 0 holds the least confident third of the pixels


def test_poses_json_and_tum(recon: Reconstruction, tmp_path: Path) -> None:
    EXPORTERS["poses"].write(recon, tmp_path)
    document = json.loads((tmp_path / "poses.json").read_text())
    assert len(document["frames"]) == S
    for index, frame in enumerate(document["frames"]):
        camera_to_world = np.array(frame["camera_to_world"])
        np.testing.assert_allclose(camera_to_world[:3, :3], recon.extrinsics[index, :, :3].T, atol=1e-12)
        np.testing.assert_allclose(np.linalg.inv(camera_to_world)[:3], recon.extrinsics[index], atol=1e-12)
        np.testing.assert_allclose(frame["intrinsics"], recon.intrinsics[index])

    lines = (tmp_path / "trajectory_tum.txt").read_text().splitlines()
    assert lines[0].startswith("#")
    rows = np.array([line.split() for line in lines[1:]], dtype=np.float64)
    assert rows.shape == (S, 8)
    np.testing.assert_allclose(rows[:, 0], [0.0, 0.5, 1.0])
    centres = -np.einsum("sji,sj->si", recon.extrinsics[:, :, :3], recon.extrinsics[:, :, 3])  # -R^T t
    np.testing.assert_allclose(rows[:, 1:4], centres, atol=1e-8)
    quaternion_wxyz = np.concatenate([rows[:, 7:8], rows[:, 4:7]], axis=1)  # TUM stores qx qy qz qw
    np.testing.assert_allclose(
        quaternion_to_rotation_matrix(quaternion_wxyz), np.swapaxes(recon.extrinsics[:, :, :3], 1, 2), atol=1e-8
    )


def test_export_reconstruction_writes_every_format(recon: Reconstruction, tmp_path: Path) -> None:
    written = export_reconstruction(
        recon,
        tmp_path,
        formats="ply,glb,colmap,depth,poses",
        conf_threshold="20%",
        options={"ply": {"voxel_size": 0.2}},
    )
    assert all(path.is_file() for path in written)
    names = {path.relative_to(tmp_path).as_posix() for path in written}
    assert {"points.ply", "scene.glb", "colmap/sparse/0/images.txt", "depth/depth.json", "trajectory_tum.txt"} <= names
    assert parse_formats("all") == ["ply", "glb", "colmap", "depth", "poses"]
    with pytest.raises(ValueError, match="Unknown export format.*known formats: ply, glb"):
        export_reconstruction(recon, tmp_path, formats="ply,obj")
    with pytest.raises(ValueError, match="not exported"):
        export_reconstruction(recon, tmp_path, formats="ply", options={"glb": {}})


def test_colmap_rejects_degenerate_cameras(recon: Reconstruction, tmp_path: Path) -> None:
    import dataclasses

    intrinsics = recon.intrinsics.copy()
    intrinsics[1, 0, 0] = np.inf  # a predicted horizontal field of view of 0
    broken = dataclasses.replace(recon, intrinsics=intrinsics)
    with pytest.raises(ValueError, match=r"frames \[1\] have degenerate predicted intrinsics"):
        EXPORTERS["colmap"].write(broken, tmp_path, max_points=10, write_images=False)
    assert not (tmp_path / "colmap" / "sparse" / "0" / "cameras.txt").exists()


def test_a_failed_write_leaves_no_truncated_file_under_the_final_name(tmp_path):
    """A full disk, for real: files may not grow past 10 kB while the whole-scene exports are built (RLIMIT_FSIZE;
    Python ignores SIGXFSZ, so a write past the limit fails with EFBIG as a write to a full disk fails)."""
    import resource

    from test_exports_streaming import ALL_FORMATS, float32_cameras, pipeline_results

    from streamcache_vggt.exports import StreamingExport

    recon = float32_cameras(_synthetic_reconstruction())
    out = tmp_path / "out"
    export = StreamingExport(out, ALL_FORMATS, conf_threshold="35%")
    export.start()
    for result in pipeline_results(recon):
        export.add_frame(result)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (10_000, hard))
    try:
        outcome = export.finish()
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    # points.ply (34 kB), scene.glb (39 kB) and COLMAP's images.txt / points3D.txt do not fit; the rest does.
    assert set(outcome.failures) == {"ply", "glb", "colmap"}
    assert all("File too large" in message for message in outcome.failures.values()), outcome.failures
    for name in ("points.ply", "scene.glb", "colmap/sparse/0/images.txt", "colmap/sparse/0/points3D.txt"):
        assert not (out / name).exists(), name  # absent, never a truncated file under the final name
    assert not list(out.rglob("*.tmp"))
    assert {"points.ply", "scene.glb"}.isdisjoint(path.name for path in outcome.files)
    assert json.loads((out / "poses.json").read_text())["frames"][2]["name"] == recon.frame_names[2]
