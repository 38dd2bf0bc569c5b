"""Huge frames in tiny files (issue 30, item 1): memory follows the model's input size, not the source's resolution.

A few hundred KB of H.264 at crf 51 hold dozens of 8K frames. Such a video (a file, or piped to standard input) is
reconstructed with every frame and a peak RSS under 1.5 GB, in a subprocess under a capped address space, so that a
regression fails here instead of taking the machine down; frames over ``--max-frame-pixels`` are refused before
one is decoded; an exception in a live source's decoding thread ends the run with that error, never a "stall".
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from PIL import Image

from streamcache_vggt import StreamVGGTImageProcessor
from streamcache_vggt.cli.main import main
from streamcache_vggt.exports.run import model_input_reducer
from streamcache_vggt.live import LiveFrameSource

OPTIONS = ["--compressor", "none", "--no-progress", "--export", "poses"]
HUGE = (7680, 4320)  # 8K UHD: admitted by the default --max-frame-pixels
HUGE_FRAMES = 12  # more than the live queue holds (8): before frames were bounded, a pipe of them peaked at 2.3 GB
#: The address space of the capped runs (torch alone maps about 1 GB of it) and the bound on their peak RSS.
ADDRESS_SPACE_BYTES = 5 * 2**30
PEAK_RSS_BYTES = 1.5 * 2**30


def write_black_video(path: Path, size: tuple[int, int], frames: int, container: str | None = None) -> None:
    """``frames`` black frames of ``size`` in H.264 at crf 51: a few KB each, whatever the resolution."""
    with av.open(str(path), mode="w", format=container) as output:
        stream = output.add_stream("libx264", rate=25)
        stream.width, stream.height, stream.pix_fmt = size[0], size[1], "yuv420p"
        stream.options = {"crf": "51", "preset": "ultrafast"}
        frame = av.VideoFrame(size[0], size[1], "yuv420p")
        for plane, level in zip(frame.planes, (16, 128, 128)):
            plane.update(bytes([level]) * plane.buffer_size)
        for index in range(frames):
            frame.pts = index
            for packet in stream.encode(frame):
                output.mux(packet)
        for packet in stream.encode():
            output.mux(packet)


@pytest.fixture(scope="module")
def huge_stream(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("huge") / "bomb.ts"
    write_black_video(path, HUGE, HUGE_FRAMES, container="mpegts")
    assert path.stat().st_size < 200_000  # the point of the case: a tiny file
    return path


@pytest.fixture(scope="module")
def oversized_stream(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("oversized") / "bomb.ts"
    write_black_video(path, (8192, 8192), 2, container="mpegts")  # 67 MP a frame: over the default limit
    return path


CAPPED_RUN = textwrap.dedent(
    """
    import json, resource, sys
    resource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit}))
    from streamcache_vggt.cli.main import main

    def peak_rss():
        # VmHWM, this process's own high-water mark: getrusage's ru_maxrss survives execve on Linux, so it also
        # reports the peak of the process that started this one (a pytest worker of 1.6 GB read as 1.65 GiB here).
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) * 1024 for line in status if line.startswith("VmHWM:"))

    imported = peak_rss()
    code = main(json.loads(sys.argv[1]))
    print(json.dumps({{"code": code, "peak": peak_rss(), "imported": imported}}))
    """
)


def capped_reconstruct(argv: list[str], stdin_path: Path | None, cwd: Path) -> dict:
    script = CAPPED_RUN.format(limit=ADDRESS_SPACE_BYTES)
    with open(stdin_path or "/dev/null", "rb") as stdin:
        completed = subprocess.run(
            [sys.executable, "-c", script, json.dumps(argv)],
            stdin=stdin,
            capture_output=True,
            text=True,
            cwd=cwd,
            timeout=600,
            env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin", "HF_HUB_OFFLINE": "1"},
        )
    assert completed.returncode == 0, completed.stderr[-3000:]
    result = json.loads(completed.stdout.strip().splitlines()[-1])
    result["stderr"] = completed.stderr
    return result


def test_the_reducer_gives_the_processor_output_bit_for_bit(tiny_model):
    pixels = np.random.default_rng(0).integers(0, 256, (333, 517, 3), dtype=np.uint8)
    image = Image.fromarray(pixels)
    for mode in ("crop", "pad"):
        processor = StreamVGGTImageProcessor.from_model_config(tiny_model.config, mode=mode)
        reduced = model_input_reducer(processor)(image)
        assert reduced.size == processor.get_resized_size(333, 517)[::-1]
        whole = processor(images=[image], return_tensors="pt")["pixel_values"]
        assert torch.equal(processor(images=[reduced], return_tensors="pt")["pixel_values"], whole)
    small = Image.fromarray(pixels[:20, :30])
    assert model_input_reducer(processor)(small) is small  # never enlarged
    grey = image.convert("L")
    assert model_input_reducer(processor)(grey) is grey  # converted by the processor before it resizes: left alone


@pytest.mark.parametrize("through", ["file", "stdin"])
def test_a_tiny_file_of_huge_frames_keeps_every_frame_in_bounded_memory(through, model_dir, huge_stream, tmp_path):
    spec = str(huge_stream) if through == "file" else "-"
    argv = ["reconstruct", spec, "--model", str(model_dir), "--out", str(tmp_path / "o"), "--threads", "1", *OPTIONS]
    if through == "stdin":
        argv += ["--stall-timeout", "5"]
    result = capped_reconstruct(argv, huge_stream if through == "stdin" else None, tmp_path)
    assert result["code"] == 0, result["stderr"][-2000:]
    frames = json.loads((tmp_path / "o" / "poses.json").read_text())["frames"]
    assert len(frames) == HUGE_FRAMES  # nothing silently lost
    assert result["peak"] < PEAK_RSS_BYTES, (
        f"peak RSS {result['peak'] / 2**30:.2f} GiB ({result['imported'] / 2**30:.2f} GiB after the imports); "
        f"the model's config: {(model_dir / 'config.json').read_text()[:3000]}"
    )


def _stdin_of(monkeypatch, path: Path) -> None:
    handle = open(path, "rb")  # noqa: SIM115  # the test process's stdin for the run; closed with the process
    monkeypatch.setattr(sys, "stdin", handle)


def _one_error(capsys) -> str:
    captured = capsys.readouterr()
    errors = [line for line in captured.err.splitlines() if "error" in line.lower() or "Traceback" in line]
    assert len(errors) == 1 and errors[0].startswith("streamcache-vggt reconstruct: error: "), captured.err
    return errors[0]


def test_frames_over_the_limit_are_refused_before_decoding(model_dir, oversized_stream, monkeypatch, tmp_path, capsys):
    out = tmp_path / "o"
    base = ["--model", str(model_dir), "--out", str(out), *OPTIONS]
    assert main(["reconstruct", str(oversized_stream), *base]) == 2  # a file: by the size its stream declares
    assert "8192x8192 = 67,108,864 pixels, over the limit of 35,389,440" in _one_error(capsys)
    _stdin_of(monkeypatch, oversized_stream)
    assert main(["reconstruct", "-", *base, "--stall-timeout", "5"]) == 2  # a pipe: before its first frame
    assert "over the limit" in _one_error(capsys)
    small = tmp_path / "small.png"
    Image.new("RGB", (400, 300)).save(small)
    assert main(["reconstruct", str(small), *base, "--max-frame-pixels", "100000"]) == 2
    assert "400x300 = 120,000 pixels, over the limit of 100,000" in _one_error(capsys)
    assert not out.exists()


def test_an_exception_in_the_decoding_thread_ends_the_run_with_it(model_dir, monkeypatch, tmp_path, capsys):
    video = tmp_path / "clip.ts"
    write_black_video(video, (64, 48), 8, container="mpegts")
    original = LiveFrameSource._reduced
    calls = []

    def failing(self, image):
        calls.append(1)
        if len(calls) == 3:
            raise MemoryError  # what an 8K frame did to the decoding thread before frames were bounded
        return original(self, image)

    monkeypatch.setattr(LiveFrameSource, "_reduced", failing)
    _stdin_of(monkeypatch, video)
    out = tmp_path / "o"
    argv = ["reconstruct", "-", "--model", str(model_dir), "--out", str(out), "--stall-timeout", "5", *OPTIONS]
    assert main(argv) == 2
    error = _one_error(capsys)
    assert "decoding thread of live source '-' failed: MemoryError" in error
    assert "ended by: stalled" not in capsys.readouterr().out
    assert len(json.loads((out / "poses.json").read_text())["frames"]) == 2  # the frames before it are kept
