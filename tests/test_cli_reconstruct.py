"""End to end: ``streamcache-vggt reconstruct`` on a tiny converted model and a generated video file."""

from __future__ import annotations

import copy
import io
import json
import sys

import av
import numpy as np
import pycolmap
import pytest
import torch
import trimesh
from safetensors.torch import save_file

from streamcache_vggt import StreamingReconstructionPipeline, StreamVGGTModel
from streamcache_vggt.cli.main import main
from streamcache_vggt.exports import confidence_mask, invert_extrinsics, quaternion_to_rotation_matrix
from streamcache_vggt.hub import loading

NUM_FRAMES, WIDTH, HEIGHT = 6, 56, 42  # the tiny model's img_size is 56: crop mode keeps 56 x 42
# The tiny fixture model's default compressor ("hybrid") may not be built yet; the tests stream unbounded.
BASE_OPTIONS = ["--compressor", "none", "--no-progress"]


def write_video(path, num_frames: int = NUM_FRAMES) -> None:
    """A smooth synthetic clip: a colour gradient drifting to the right."""
    rows, columns = np.mgrid[0:HEIGHT, 0:WIDTH]
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        for index in range(num_frames):
            frame = np.stack(
                [(columns * 4 + index * 6) % 256, rows * 5 % 256, (columns + rows + index * 10) % 256], axis=-1
            ).astype(np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def with_fixed_field_of_view(model: StreamVGGTModel, fov: float = 1.0) -> StreamVGGTModel:
    """A copy whose camera head predicts ``fov`` radians for every frame.

    The random fixture weights predict fields of view above pi (negative or infinite focal lengths), which no
    camera model accepts (pycolmap rejects them). Zeroing the fov rows of the last pose layer and splitting ``fov``
    over the refinement iterations (the head sums one delta per iteration) makes the cameras well posed while the
    rest of the network stays the fixture's.
    """
    model = copy.deepcopy(model)
    last_layer = model.camera_head.pose_branch.fc2
    with torch.no_grad():
        last_layer.weight[7:9] = 0.0
        last_layer.bias[7:9] = fov / model.config.camera_iterations
    return model


@pytest.fixture(scope="module")
def model_dir(tiny_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("model")
    with_fixed_field_of_view(tiny_model).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    write_video(path)
    return path


@pytest.fixture(scope="module")
def full_run(model_dir, video, tmp_path_factory):
    """One run exporting every format (shared by the assertions below)."""
    out = tmp_path_factory.mktemp("out")
    argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(out), *BASE_OPTIONS]
    argv += ["--export", "ply,glb,colmap,depth,poses", "--conf-threshold", "50%"]
    return out, argv


@pytest.fixture(scope="module")
def full_run_output(full_run):
    out, argv = full_run
    capture = pytest.MonkeyPatch()  # module-scoped: capture stdout by hand
    stdout = io.StringIO()
    capture.setattr(sys, "stdout", stdout)
    try:
        code = main(argv)
    finally:
        capture.undo()
    return code, stdout.getvalue(), out


@pytest.fixture(scope="module")
def pipeline_results(model_dir, video):
    """The same stream through the Python pipeline: what the CLI must have exported."""
    model = StreamVGGTModel.from_pretrained(model_dir)
    pipe = StreamingReconstructionPipeline(model=model, device=torch.device("cpu"))
    return list(pipe(str(video), compressor="none"))


def test_every_export_is_written_and_summarised(full_run_output):
    code, stdout, out = full_run_output
    assert code == 0
    expected = ["points.ply", "scene.glb", "poses.json", "trajectory_tum.txt", "depth/depth.json"]
    expected += [f"colmap/sparse/0/{name}.txt" for name in ("cameras", "images", "points3D")]
    for name in expected:
        assert (out / name).is_file(), name
    assert len(list((out / "depth").glob("clip_*.png"))) == NUM_FRAMES
    assert len(list((out / "colmap" / "images").glob("*.png"))) == NUM_FRAMES
    assert f"reconstructed {NUM_FRAMES} frames" in stdout
    assert "frames/s mean" in stdout and "peak cache memory:" in stdout
    assert "points.ply" in stdout and "depth/ (" in stdout


def test_ply_holds_the_confident_pipeline_points(full_run_output, pipeline_results):
    _, _, out = full_run_output
    cloud = trimesh.load(out / "points.ply")
    points = np.stack([r["world_points"] for r in pipeline_results])
    confidence = np.stack([r["world_points_conf"] for r in pipeline_results])
    mask = confidence_mask(confidence, "50%") & np.isfinite(points).all(-1)
    assert 0 < len(cloud.vertices) == mask.sum() < mask.size
    np.testing.assert_allclose(np.asarray(cloud.vertices), points[mask], rtol=0, atol=1e-6)
    colors = np.stack([r["image"] for r in pipeline_results])[mask]
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], colors)


def test_glb_has_points_and_camera_frustums(full_run_output):
    _, _, out = full_run_output
    scene = trimesh.load(out / "scene.glb")
    assert isinstance(scene, trimesh.Scene)
    kinds = {type(geometry).__name__ for geometry in scene.geometry.values()}
    assert "PointCloud" in kinds
    assert len(scene.geometry) >= 2  # the points and the camera frustums


def test_colmap_model_reloads_with_the_predicted_poses(full_run_output, pipeline_results):
    _, _, out = full_run_output
    reconstruction = pycolmap.Reconstruction(str(out / "colmap" / "sparse" / "0"))
    assert reconstruction.num_images() == NUM_FRAMES
    assert reconstruction.num_points3D() > 0
    images = sorted(reconstruction.images.values(), key=lambda image: image.name)
    for image, result in zip(images, pipeline_results):
        cam_from_world = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        np.testing.assert_allclose(cam_from_world.matrix(), result["extrinsics"], atol=1e-5)
        camera = reconstruction.cameras[image.camera_id]
        assert (camera.width, camera.height) == (WIDTH, HEIGHT)
        np.testing.assert_allclose(camera.calibration_matrix(), result["intrinsics"], rtol=1e-5)


def test_tum_trajectory_parses_and_matches_the_poses(full_run_output, pipeline_results):
    _, _, out = full_run_output
    rows = [line.split() for line in (out / "trajectory_tum.txt").read_text().splitlines() if not line.startswith("#")]
    assert len(rows) == NUM_FRAMES and all(len(row) == 8 for row in rows)
    values = np.array(rows, dtype=np.float64)
    assert np.all(np.diff(values[:, 0]) > 0)  # video timestamps, increasing
    np.testing.assert_allclose(values[:, 0], np.arange(NUM_FRAMES) / 10, atol=1e-6)  # 10 fps clip
    camera_to_world = invert_extrinsics(np.stack([r["extrinsics"] for r in pipeline_results]).astype(np.float64))
    np.testing.assert_allclose(values[:, 1:4], camera_to_world[:, :3, 3], atol=1e-5)
    quaternion_wxyz = values[:, [7, 4, 5, 6]]  # TUM stores qx qy qz qw
    np.testing.assert_allclose(quaternion_to_rotation_matrix(quaternion_wxyz), camera_to_world[:, :3, :3], atol=1e-5)
    poses = json.loads((out / "poses.json").read_text())
    assert len(poses["frames"]) == NUM_FRAMES


def test_stride_max_frames_compressor_and_bfloat16(model_dir, video, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(out), *BASE_OPTIONS]
    argv += ["--compressor", "evict", "--budget", "200"]  # the last --compressor wins
    argv += ["--stride", "3", "--start", "1", "--max-frames", "2", "--dtype", "bfloat16", "--export", "poses,depth"]
    assert main(argv) == 0
    names = sorted(path.stem for path in (out / "depth").glob("*.png"))
    assert names == ["clip_000001", "clip_000004"]
    depth = np.load(out / "depth" / "clip_000004.npy")
    assert depth.shape == (HEIGHT, WIDTH) and depth.dtype == np.float32 and np.isfinite(depth).all()
    stdout = capsys.readouterr().out
    assert "reconstructed 2 frames" in stdout and "bfloat16" in stdout and "compressor evict" in stdout


BOUNDED_OPTIONS = ["--compressor", "evict", "--budget", "200", "--no-progress", "--export", "poses"]


def peak_cache_bytes(stdout: str) -> int:
    line = next(line for line in stdout.splitlines() if line.startswith("peak cache memory:"))
    return int(line.rsplit("(", 1)[1].split()[0].replace(",", ""))


def peak_bytes_by_value(model_dir, video, tmp_path, capsys, flag: str, values: tuple[str, ...]) -> dict[str, int]:
    """The exact peak cache bytes ``reconstruct`` reports for each value of ``flag`` (bounded evict stream)."""
    peaks = {}
    for value in values:
        argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(tmp_path / value), *BOUNDED_OPTIONS]
        assert main([*argv, flag, value]) == 0
        peaks[value] = peak_cache_bytes(capsys.readouterr().out)
    return peaks


def bounded_pipeline_cache(model_dir, video, **options):
    """The cache after the same bounded stream through the Python pipeline (float32)."""
    pipe = StreamingReconstructionPipeline(model=StreamVGGTModel.from_pretrained(model_dir), device=torch.device("cpu"))
    for _ in pipe(str(video), compressor="evict", budget=200, **options):
        pass
    return pipe.session.cache


def test_bfloat16_stores_the_global_keys_and_values_in_half_the_bytes(model_dir, video, tmp_path, capsys):
    """``--dtype bfloat16`` (the weights cast once, the camera head float32) halves the global layers' K/V bytes;
    camera caches and token metadata keep their float32 / integer sizes, so the whole cache shrinks by exactly half
    the global K/V."""
    peaks = peak_bytes_by_value(model_dir, video, tmp_path, capsys, "--dtype", ("float32", "bfloat16"))
    cache = bounded_pipeline_cache(model_dir, video)
    pool = cache.pool  # eager bounded: the global layers' keys and values live in one shared pool
    global_kv = pool.keys.numel() * pool.keys.element_size() * 2
    assert pool.dtype == torch.float32 and all(layer.keys.dtype == torch.float32 for layer in cache.layers)
    assert peaks["float32"] == cache.memory_bytes()
    assert peaks["float32"] - peaks["bfloat16"] == global_kv // 2


def test_uniform_budget_allocation_sizes_the_cache_tighter_than_dynamic(model_dir, video, tmp_path, capsys):
    """``--budget-allocation`` reaches the cache: under uniform budgets the layers' pool holds budget + one frame,
    under dynamic ones a little slack more for the budgets that move, so the same budget takes fewer bytes under
    uniform."""
    peaks = peak_bytes_by_value(model_dir, video, tmp_path, capsys, "--budget-allocation", ("dynamic", "uniform"))
    cache = bounded_pipeline_cache(model_dir, video, budget_allocation="uniform")
    assert peaks["uniform"] == cache.memory_bytes() < peaks["dynamic"]
    layers = cache.layers
    assert sum(layer.capacity for layer in layers) == cache.pool.capacity == 200 + cache.tokens_per_frame


def test_official_checkpoint_is_converted_once_and_cached(fixture_weights, tiny_config, video, tmp_path, monkeypatch):
    monkeypatch.setenv(loading.CACHE_ENV_VAR, str(tmp_path / "cache"))
    checkpoint = tmp_path / "official.safetensors"
    save_file({k: v.contiguous() for k, v in fixture_weights.items()}, checkpoint)
    config = tmp_path / "config.json"
    config.write_text(json.dumps(tiny_config.to_dict()))
    argv = ["reconstruct", str(video), "--model", str(checkpoint), "--config", str(config), *BASE_OPTIONS]
    argv += ["--max-frames", "2", "--export", "poses"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    converted = list((tmp_path / "cache" / "converted").iterdir())
    assert len(converted) == 1 and (converted[0] / "config.json").is_file()

    import streamcache_vggt.hub.conversion

    def no_conversion(*args, **kwargs):
        raise AssertionError("the cached conversion should have been reused")

    monkeypatch.setattr(streamcache_vggt.hub.conversion, "convert_official_checkpoint", no_conversion)
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    first = json.loads((tmp_path / "a" / "poses.json").read_text())
    second = json.loads((tmp_path / "b" / "poses.json").read_text())
    assert first == second


@pytest.mark.parametrize("model", ["someone/not-a-model", "./no/such/folder", "missing.pth"])
def test_missing_model_offline_is_a_clear_error(model, video, tmp_path, monkeypatch, capsys):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf" / "hub"))
    code = main(["reconstruct", str(video), "--model", model, "--out", str(tmp_path / "out"), *BASE_OPTIONS])
    assert code == 2
    error = capsys.readouterr().err
    assert "error:" in error and model in error and "Traceback" not in error


def test_bad_options_are_rejected_before_loading(model_dir, video, tmp_path, capsys):
    base = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(tmp_path), *BASE_OPTIONS]
    assert main([*base, "--export", "ply,obj"]) == 2
    assert "obj" in capsys.readouterr().err
    assert main([*base, "--conf-threshold", "high"]) == 2
    assert "--conf-threshold" in capsys.readouterr().err
    assert main([*base, "--compressor", "zip"]) == 2
    assert "compressor" in capsys.readouterr().err


def test_rerun_recording_is_written(model_dir, video, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk is an optional dependency")
    recording = tmp_path / "live.rrd"
    argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(tmp_path / "out"), *BASE_OPTIONS]
    assert main([*argv, "--max-frames", "3", "--export", "poses", "--rerun", str(recording)]) == 0
    data = recording.read_bytes()
    assert data[:4] == b"RRF2" and len(data) > 10_000


def test_rerun_missing_gives_an_install_hint(model_dir, video, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # makes `import rerun` raise ImportError
    argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(tmp_path / "out"), *BASE_OPTIONS]
    assert main([*argv, "--rerun", str(tmp_path / "live.rrd")]) == 2
    assert "pip install rerun-sdk" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_device_resolution_never_hard_codes_cuda(monkeypatch):
    monkeypatch.setattr(torch.accelerator, "is_available", lambda: False)
    assert loading.resolve_device("auto") == torch.device("cpu")
    monkeypatch.setattr(torch.accelerator, "is_available", lambda: True)
    # Any non-CUDA accelerator: the default must come from torch.accelerator, not from a hard-coded "cuda".
    monkeypatch.setattr(torch.accelerator, "current_accelerator", lambda: torch.device("xpu", 0))
    assert loading.resolve_device(None) == torch.device("xpu")
    assert loading.resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="Invalid device"):
        loading.resolve_device("gpu-please")
    assert loading.parse_dtype("bf16") is torch.bfloat16
    with pytest.raises(ValueError, match="float32"):
        loading.parse_dtype("int8")
