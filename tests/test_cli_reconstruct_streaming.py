"""``reconstruct`` without losing work: streamed outputs, Ctrl-C / SIGTERM, --resume, output folders, failures.

Every case checks the exit code, the message and that the outputs of the frames done are kept.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from safetensors import safe_open
from test_cli_reconstruct import HEIGHT, WIDTH, with_fixed_field_of_view, write_video

from streamcache_vggt.cli.main import main
from streamcache_vggt.exports import StreamingExport
from streamcache_vggt.hub import loading as model_loading

NUM_FRAMES = 12
# A bounded cache, so that compression and dynamic anchors are part of what a resume must restore.
OPTIONS = ["--compressor", "evict", "--budget", "400", "--no-progress", "--conf-threshold", "40%"]


@pytest.fixture(scope="module")
def model_dir(tiny_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("model")
    with_fixed_field_of_view(tiny_model).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    write_video(path, NUM_FRAMES)
    return path


def reconstruct(video, model_dir, out, *extra) -> list[str]:
    return ["reconstruct", str(video), "--model", str(model_dir), "--out", str(out), *OPTIONS, *extra]


@pytest.fixture(scope="module")
def uninterrupted(model_dir, video, tmp_path_factory):
    """One complete run exporting every format: what interrupted-and-resumed runs must reproduce."""
    out = tmp_path_factory.mktemp("uninterrupted")
    assert main(reconstruct(video, model_dir, out, "--export", "all")) == 0
    return out


def files_of(root: Path) -> dict[str, bytes]:
    return {path.relative_to(root).as_posix(): path.read_bytes() for path in sorted(root.rglob("*")) if path.is_file()}


def assert_same_outputs(first: Path, second: Path) -> None:
    one, two = files_of(first), files_of(second)
    assert sorted(one) == sorted(two)
    different = [name for name in one if one[name] != two[name]]
    assert different == [], different


def pose_frames(out: Path) -> int:
    return len(json.loads((out / "poses.json").read_text())["frames"])


def session_frames(path: Path) -> int:
    with safe_open(str(path), framework="pt") as handle:
        return json.loads(handle.metadata()["streamvggt_session"])["cache"]["frames_seen"]


def stop_after(monkeypatch, frames: int, action) -> None:
    """Run ``action()`` right after the ``frames``-th frame was exported (once)."""
    add_frame = StreamingExport.add_frame

    def add_frame_then_act(self, result):
        add_frame(self, result)
        if self.frames == frames:
            action()

    monkeypatch.setattr(StreamingExport, "add_frame", add_frame_then_act)


# ---------------------------------------------------------------------------------------------- interrupt, resume


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM"])
def test_a_signal_stops_cleanly_and_resume_gives_the_uninterrupted_outputs(
    model_dir, video, uninterrupted, tmp_path, monkeypatch, capsys, signal_name
):
    out = tmp_path / "out"
    stop_after(monkeypatch, 5, lambda: signal.raise_signal(getattr(signal, signal_name)))
    assert main(reconstruct(video, model_dir, out, "--export", "all")) == 130
    captured = capsys.readouterr()
    assert f"interrupted ({signal_name}) after 5 frames" in captured.out and "--resume" in captured.out
    assert f"{signal_name} received: stopping after the current frame" in captured.err
    # Everything streamed so far is there, whole-scene outputs included.
    assert pose_frames(out) == 5 and len(list((out / "depth").glob("*.png"))) == 5
    assert len((out / "trajectory_tum.txt").read_text().splitlines()) == 1 + 5
    assert len(trimesh.load(out / "points.ply").vertices) > 0
    assert len(list((out / "colmap" / "images").glob("*.png"))) == 5
    assert session_frames(out / "frame_store" / "session.safetensors") == 5

    monkeypatch.undo()
    assert main(reconstruct(video, model_dir, out, "--export", "all", "--resume")) == 0
    assert f"reconstructed {NUM_FRAMES - 5} frames (resumed after 5 frames)" in capsys.readouterr().out
    assert_same_outputs(uninterrupted, out)  # byte for byte, chunks and run state included
    assert not (out / "frame_store" / "session.safetensors").exists()  # nothing left to resume


def test_a_crash_resumes_from_the_last_saved_session(model_dir, video, uninterrupted, tmp_path, monkeypatch):
    out = tmp_path / "out"

    def crash():
        raise RuntimeError("simulated crash")

    stop_after(monkeypatch, 7, crash)
    with pytest.raises(RuntimeError, match="simulated crash"):
        main(reconstruct(video, model_dir, out, "--export", "all", "--save-every", "3"))
    # Frames 0..6 were recorded, but the last session was saved after frame 5 (every 3 frames).
    assert len((out / "frame_store" / "frames.jsonl").read_text().splitlines()) == 7
    assert session_frames(out / "frame_store" / "session.safetensors") == 6

    monkeypatch.undo()
    assert main(reconstruct(video, model_dir, out, "--export", "all", "--save-every", "3", "--resume")) == 0
    assert_same_outputs(uninterrupted, out)


def test_resume_refuses_missing_runs_and_other_options(model_dir, video, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    assert main(reconstruct(video, model_dir, out, "--export", "poses", "--resume")) == 2
    assert "holds no run to resume" in capsys.readouterr().err

    stop_after(monkeypatch, 2, lambda: signal.raise_signal(signal.SIGINT))
    assert main(reconstruct(video, model_dir, out, "--export", "poses")) == 130
    monkeypatch.undo()
    before = files_of(out)
    argv = reconstruct(video, model_dir, out, "--export", "poses,ply", "--resume")
    argv[argv.index("400")] = "300"  # another --budget
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert error.count("error:") == 1 and "Traceback" not in error
    assert "budget 400 (run) vs 300 (now)" in error and "export ['poses'] (run) vs ['poses', 'ply'] (now)" in error
    assert files_of(out) == before  # nothing touched


def test_resuming_a_complete_run_rebuilds_its_whole_scene_outputs(model_dir, video, tmp_path, capsys):
    out = tmp_path / "out"
    argv = reconstruct(video, model_dir, out, "--export", "ply,poses", "--max-frames", "3")
    assert main(argv) == 0
    complete = files_of(out)
    (out / "points.ply").unlink()
    (out / "poses.json").write_text("damaged")
    assert main([*argv, "--resume"]) == 0
    assert "reconstructed 0 frames (resumed after 3 frames)" in capsys.readouterr().out
    assert files_of(out) == complete


def test_sigint_to_a_running_process_flushes_every_output(model_dir, tmp_path):
    """A real process, a real Ctrl-C: exit 130, and the outputs hold exactly the frames done."""
    video = tmp_path / "long.mp4"
    write_video(video, 120)
    out = tmp_path / "out"
    argv = reconstruct(video, model_dir, out, "--export", "ply,depth,poses")
    process = subprocess.Popen(
        [sys.executable, "-m", "streamcache_vggt.cli.main", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    records = out / "frame_store" / "frames.jsonl"
    deadline = time.monotonic() + 300
    while not records.is_file() or records.read_text().count("\n") < 3:
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"reconstruct ended or stalled before 3 frames: {process.communicate()}")
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 130, stderr
    done = pose_frames(out)
    assert 3 <= done < 120
    assert f"interrupted (SIGINT) after {done} frames" in stdout and "Traceback" not in stderr
    assert len(records.read_text().splitlines()) == done
    assert len((out / "trajectory_tum.txt").read_text().splitlines()) == 1 + done
    assert len(list((out / "depth").glob("long_*.png"))) == done == len(list((out / "depth").glob("*_conf.npy")))
    assert len(json.loads((out / "depth" / "depth.json").read_text())["frames"]) == done
    assert len(trimesh.load(out / "points.ply").vertices) > 0
    assert session_frames(out / "frame_store" / "session.safetensors") == done


# ---------------------------------------------------------------------------------------------- output folders


def test_bad_output_folders_are_refused_before_the_model_loads(model_dir, video, tmp_path, monkeypatch, capsys):
    def no_loading(*args, **kwargs):
        raise AssertionError("the model must not be loaded for a bad --out")

    monkeypatch.setattr(model_loading, "load_model", no_loading)
    a_file = tmp_path / "notes.txt"
    a_file.write_text("keep me")
    for out, message in [(a_file, "is an existing file"), (a_file / "out", "cannot create output folder")]:
        assert main(reconstruct(video, model_dir, out)) == 2
        error = capsys.readouterr().err
        assert error.count("error:") == 1 and message in error and str(a_file) in error
    assert a_file.read_text() == "keep me"


def test_a_reused_out_is_refused_unless_overwritten(model_dir, video, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(reconstruct(video, model_dir, out, "--export", "glb,poses", "--max-frames", "3")) == 0
    (out / "mine.txt").write_text("not an output")
    before = files_of(out)
    assert main(reconstruct(video, model_dir, out, "--export", "ply")) == 2
    error = capsys.readouterr().err
    listed = "(frame_store, poses.json, scene.glb, trajectory_tum.txt)"
    assert f"already holds the outputs of a previous run {listed}" in error
    assert "--resume" in error and "--overwrite" in error
    assert files_of(out) == before

    assert main(reconstruct(video, model_dir, out, "--export", "ply", "--max-frames", "2", "--overwrite")) == 0
    names = {path.relative_to(out).as_posix() for path in out.rglob("*") if path.is_file()}
    assert {"points.ply", "mine.txt"} <= names
    assert not {"scene.glb", "poses.json", "trajectory_tum.txt"} & names  # the previous run's files are gone
    assert len((out / "frame_store" / "frames.jsonl").read_text().splitlines()) == 2


# ---------------------------------------------------------------------------------------------- failures


def test_a_failing_exporter_does_not_stop_the_others(tiny_model, video, tmp_path, capsys):
    """The fixture model's raw cameras have fields of view above pi: COLMAP refuses them, the rest is written."""
    raw_model = tmp_path / "raw_model"
    tiny_model.save_pretrained(raw_model)
    out = tmp_path / "out"
    assert main(reconstruct(video, raw_model, out, "--export", "all", "--max-frames", "4")) == 2
    captured = capsys.readouterr()
    failures = [line for line in captured.err.splitlines() if "error:" in line]
    assert len(failures) == 1 and "the colmap export failed: frames [" in failures[0]
    assert "degenerate predicted intrinsics" in failures[0]
    for name in ("points.ply", "scene.glb", "poses.json", "trajectory_tum.txt", "depth/depth.json"):
        assert (out / name).is_file(), name
    assert pose_frames(out) == 4 and "reconstructed 4 frames" in captured.out


def _image_folder(path: Path, sizes: list[tuple[int, int]]) -> Path:
    path.mkdir()
    rng = np.random.default_rng(0)
    for index, (width, height) in enumerate(sizes):
        pixels = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(path / f"img_{index:02d}.png")
    return path


def test_an_odd_sized_image_stops_with_its_name_or_is_skipped(model_dir, tmp_path, capsys, caplog):
    folder = _image_folder(tmp_path / "frames", [(WIDTH, HEIGHT), (WIDTH, HEIGHT), (56, 56), (WIDTH, HEIGHT)])
    out = tmp_path / "out"
    assert main(reconstruct(folder, model_dir, out, "--export", "poses,ply")) == 2
    captured = capsys.readouterr()
    assert "stopped by an error after 2 frames" in captured.out
    (line,) = [line for line in captured.err.splitlines() if "error:" in line]
    assert "'img_02.png' (index 2 in the source)" in line and "56x56" in line
    assert pose_frames(out) == 2 and (out / "points.ply").is_file()  # the frames before it are kept

    # The same run, resumed with --on-error skip: the odd image is skipped and the run completes.
    with caplog.at_level("WARNING"):
        assert main(reconstruct(folder, model_dir, out, "--export", "poses,ply", "--resume", "--on-error", "skip")) == 0
    assert "img_02.png" in caplog.text and "skipping it" in caplog.text
    names = [frame["name"] for frame in json.loads((out / "poses.json").read_text())["frames"]]
    assert names == ["img_00.png", "img_01.png", "img_03.png"]


def test_a_truncated_video_warns_and_keeps_the_frames_it_has(model_dir, tmp_path, capsys, caplog):
    from test_frame_sources import _write_noise_video

    path = tmp_path / "cut.avi"
    _write_noise_video(path, 30)
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.4)])
    with caplog.at_level("WARNING"):
        assert main(reconstruct(path, model_dir, tmp_path / "out", "--export", "poses")) == 0
    done = pose_frames(tmp_path / "out")
    assert 0 < done < 30
    assert f"announces 30 frames but only {done} could be decoded" in caplog.text
    assert f"reconstructed {done} frames" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------------- --compile


def camera_poses(out: Path) -> np.ndarray:
    return np.array([frame["camera_to_world"] for frame in json.loads((out / "poses.json").read_text())["frames"]])


@pytest.mark.slow
def test_compile_streams_compiled_steps_and_resumes_compiled(model_dir, video, uninterrupted, tmp_path, monkeypatch):
    """``--compile``: every step after the first is one compiled graph (``fullgraph=True``), in a new run and in a
    resumed one, and the poses match the eager run's (compiled and eager kernels agree to float rounding)."""
    import torch
    from torch._dynamo.testing import CompileCounterWithBackend

    compiled_with: list[dict] = []
    counters: list[CompileCounterWithBackend] = []
    original = torch.compile

    def counting_compile(function, **options):
        compiled_with.append(options)
        # Dynamo's capture only: the inductor backend takes minutes here (tests/test_cache_performance.py has it)
        counters.append(CompileCounterWithBackend("eager"))
        return original(function, **{**options, "backend": counters[-1]})

    monkeypatch.setattr(torch, "compile", counting_compile)
    torch._dynamo.reset()
    out = tmp_path / "out"
    stop_after(monkeypatch, 5, lambda: signal.raise_signal(signal.SIGINT))
    assert main(reconstruct(video, model_dir, out, "--export", "poses", "--compile")) == 130
    monkeypatch.undo()  # the stop after frame 5 (and the patched compile, set again below)
    monkeypatch.setattr(torch, "compile", counting_compile)
    torch._dynamo.reset()
    assert main(reconstruct(video, model_dir, out, "--export", "poses", "--compile", "--resume")) == 0
    assert [options.get("fullgraph") for options in compiled_with] == [True, True]  # one per run (new model)
    assert [counter.frame_count for counter in counters] == [1, 1]  # one graph each, no recompilation
    assert pose_frames(out) == NUM_FRAMES
    np.testing.assert_allclose(camera_poses(out), camera_poses(uninterrupted), rtol=0, atol=1e-5)


def test_compile_with_an_unbounded_cache_is_a_usage_error(model_dir, video, tmp_path, capsys):
    argv = reconstruct(video, model_dir, tmp_path / "out", "--export", "poses", "--compile")
    argv[argv.index("evict")] = "none"
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert error.count("error:") == 1 and "--compile needs a bounded cache" in error and "Traceback" not in error


@pytest.mark.parametrize("preset", ["infinitevggt", "ovggt"])
def test_a_preset_run_resumes_to_its_uninterrupted_outputs(model_dir, video, tmp_path, monkeypatch, capsys, preset):
    """Per-head sessions are saved (session format 3): an upstream preset's run, stopped after 5 frames and resumed,
    writes the uninterrupted run's files byte for byte."""
    options = ["--export", "poses,ply,depth", "--compressor", preset]
    whole = tmp_path / "whole"
    assert main(reconstruct(video, model_dir, whole, *options)) == 0
    assert f"compressor {preset} (evict)" in capsys.readouterr().out
    out = tmp_path / "out"
    stop_after(monkeypatch, 5, lambda: signal.raise_signal(signal.SIGINT))
    assert main(reconstruct(video, model_dir, out, *options)) == 130
    assert session_frames(out / "frame_store" / "session.safetensors") == 5
    monkeypatch.undo()
    assert main(reconstruct(video, model_dir, out, *options, "--resume")) == 0
    assert f"reconstructed {NUM_FRAMES - 5} frames (resumed after 5 frames)" in capsys.readouterr().out
    assert_same_outputs(whole, out)
