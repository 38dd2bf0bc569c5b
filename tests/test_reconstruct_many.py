"""``reconstruct`` over many videos: input lists, one folder per video, the summary, failures, and 2 CPU processes.

The 2-process run is launched as the evaluation's distributed test launches it (``accelerate launch --multi_gpu
--num_processes 2``: torchrun, a gloo CPU group) and must give every video the outputs it gets alone.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import av
import numpy as np
import pytest
from test_app import free_port

from streamcache_vggt.cli.main import main
from streamcache_vggt.cli.reconstruct_many import expand_inputs, output_names
from streamcache_vggt.eval.scene_renderer import make_sequence

NUM_FRAMES = 4
OPTIONS = ["--compressor", "none", "--no-progress", "--export", "poses"]
VIDEOS = ("room_a.mp4", "room_b.mp4", "room_c.mp4")


def write_video(path, seed: int) -> None:
    images = make_sequence(num_frames=NUM_FRAMES, height=48, width=64, seed=seed).images
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for image in images:
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    """Three rendered videos and one that is not a video at all (``broken.mp4``), in one folder."""
    folder = tmp_path_factory.mktemp("videos")
    for seed, name in enumerate(VIDEOS):
        write_video(folder / name, seed)
    (folder / "broken.mp4").write_bytes(b"not a video")
    return folder


@pytest.fixture(scope="module")
def alone(single_thread, model_dir, videos, tmp_path_factory):
    """Each good video reconstructed on its own: video name -> its poses.json."""
    root = tmp_path_factory.mktemp("alone")
    poses = {}
    for name in VIDEOS:
        out = root / name
        assert main(["reconstruct", str(videos / name), "--model", str(model_dir), "--out", str(out), *OPTIONS]) == 0
        poses[name] = json.loads((out / "poses.json").read_text())
    return poses


def _poses_matrices(poses: dict) -> list:
    return [(frame["name"], frame["camera_to_world"], frame["intrinsics"]) for frame in poses["frames"]]


def test_expand_inputs(videos, tmp_path):
    listed = tmp_path / "list.txt"
    listed.write_text(f"# two videos\n{videos / 'room_b.mp4'}\n\nrelative.mp4\nudp://127.0.0.1:5000\n")
    assert expand_inputs([str(listed)]) == [
        str(videos / "room_b.mp4"),
        str(tmp_path / "relative.mp4"),
        "udp://127.0.0.1:5000",
    ]
    assert expand_inputs([str(videos)]) == [str(videos / name) for name in ("broken.mp4", *VIDEOS)]
    assert expand_inputs([str(videos / "room_a.mp4")]) is None  # one video: an ordinary run
    images = tmp_path / "images"
    images.mkdir()
    (images / "0.png").write_bytes(b"")
    (images / "clip.mp4").write_bytes(b"")
    assert expand_inputs([str(images)]) is None  # a folder with images is one input: its frames
    assert expand_inputs(["a.mp4", "b.mp4"]) == ["a.mp4", "b.mp4"]
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(ValueError, match="names no input"):
        expand_inputs([str(empty)])


def test_output_names_are_unique_folder_names():
    specs = ["x/clip.mp4", "y/clip.mp4", "clip.mkv", "rtsp://cam.local:554/live/1", "-"]
    assert output_names(specs) == ["clip", "clip-2", "clip-3", "cam.local_554_live_1", "stdin"]


def test_many_videos_one_process_summary_and_a_failing_video(single_thread, model_dir, videos, alone, tmp_path, capsys):
    out = tmp_path / "many"
    assert main(["reconstruct", str(videos), "--model", str(model_dir), "--out", str(out), *OPTIONS]) == 2
    summary = json.loads((out / "summary.json").read_text())
    records = {record["input"].rsplit("/", 1)[1]: record for record in summary["videos"]}
    assert summary["processes"] == 1 and len(records) == 4
    assert records["broken.mp4"]["status"].startswith("failed: Cannot open video")  # named, and the others go on
    for name in VIDEOS:
        record = records[name]
        assert (record["status"], record["frames"], record["output"]) == ("ok", NUM_FRAMES, name[:-4])
        assert record["seconds"] > 0 and record["peak_cache_bytes"] > 0
        assert json.loads((out / name[:-4] / "poses.json").read_text()) == alone[name]  # same as alone
    table = (out / "summary.md").read_text()
    assert "| room_a/ |" in table and "failed: Cannot open video" in table
    assert "3 of 4 videos done, 1 not" in capsys.readouterr().out

    # Each video has its own resume state: --resume re-exports the complete ones and retries the failed one.
    assert main(["reconstruct", str(videos), "--model", str(model_dir), "--out", str(out), *OPTIONS, "--resume"]) == 2
    again = json.loads((out / "summary.json").read_text())
    assert [record["frames"] for record in again["videos"]] == [record["frames"] for record in summary["videos"]]


def test_many_inputs_reject_rerun(model_dir, videos, tmp_path, capsys):
    argv = ["reconstruct", str(videos), "--model", str(model_dir), "--out", str(tmp_path / "o"), "--rerun", "x.rrd"]
    assert main(argv) == 2
    assert "--rerun records one input" in capsys.readouterr().err


@pytest.mark.slow
def test_accelerate_two_processes_shard_the_videos(model_dir, videos, alone, tmp_path):
    listed = tmp_path / "videos.txt"
    listed.write_text("".join(f"{videos / name}\n" for name in (*VIDEOS, "broken.mp4")))
    out = tmp_path / "sharded"
    command = [
        sys.executable, "-m", "accelerate.commands.launch",
        "--multi_gpu", "--num_processes", "2", "--num_machines", "1", "--mixed_precision", "no",
        "--dynamo_backend", "no", "--main_process_port", str(free_port()),
        "-m", "streamcache_vggt.cli.main", "reconstruct", str(listed), "--model", str(model_dir), "--out", str(out),
        *OPTIONS,
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", ACCELERATE_USE_CPU="true", CUDA_VISIBLE_DEVICES="")
    completed = subprocess.run(command, capture_output=True, text=True, timeout=400, env=env)
    assert completed.returncode != 0, "the broken video must make the run's status non-zero"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["processes"] == 2, completed.stdout[-3000:] + completed.stderr[-3000:]
    records = summary["videos"]
    assert [record["process"] for record in records] == [0, 1, 0, 1]  # video i on process i % 2
    assert [record["status"] for record in records[:3]] == ["ok"] * 3
    assert records[3]["status"].startswith("failed: Cannot open video")
    for name, record in zip(VIDEOS, records):
        assert record["frames"] == NUM_FRAMES
        sharded = json.loads((out / record["output"] / "poses.json").read_text())
        # Other process settings than pytest's (deterministic algorithms) may move a last float bit.
        assert [entry[0] for entry in _poses_matrices(sharded)] == [entry[0] for entry in _poses_matrices(alone[name])]
        for mine, reference in zip(_poses_matrices(sharded), _poses_matrices(alone[name])):
            np.testing.assert_allclose(mine[1], reference[1], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(mine[2], reference[2], rtol=1e-5, atol=1e-6)


def test_a_video_named_like_the_summary_leaves_the_summary_intact(single_thread, model_dir, videos, alone, tmp_path):
    import shutil

    assert output_names(["a/summary.json.mp4", "b/SUMMARY.md.mkv", "Clip.mp4", "clip.mp4"]) == [
        "summary.json-2",
        "SUMMARY.md-2",
        "Clip",
        "clip-2",  # one folder per input on a case-insensitive file system too
    ]
    named = tmp_path / "in"
    named.mkdir()
    shutil.copy(videos / "room_a.mp4", named / "summary.json.mp4")
    shutil.copy(videos / "room_b.mp4", named / "summary.md.mp4")
    out = tmp_path / "o"
    assert main(["reconstruct", str(named), "--model", str(model_dir), "--out", str(out), *OPTIONS]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [(record["output"], record["status"]) for record in summary["videos"]] == [
        ("summary.json-2", "ok"),
        ("summary.md-2", "ok"),
    ]
    poses = json.loads((out / "summary.json-2" / "poses.json").read_text())
    matrices = [(camera, intrinsics) for _, camera, intrinsics in _poses_matrices(poses)]
    assert matrices == [(camera, intrinsics) for _, camera, intrinsics in _poses_matrices(alone["room_a.mp4"])]
    assert (out / "summary.md").is_file() and not (out / "summary.json.tmp").exists()
