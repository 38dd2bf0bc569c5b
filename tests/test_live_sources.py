"""Live sources: a writer process streams MPEG-TS of rendered synthetic frames to 127.0.0.1 (TCP, UDP) or a pipe.

The writer is forked from the test process (it already has the frames and the libraries, so it starts at once) and
runs `synthetic_stream.send_stream`. Assertions are counts and invariants that hold however loaded the machine is:
with a slow consumer in real-time mode, frames are dropped and ``processed + dropped == received``; TCP and pipes
lose nothing, so ``received == sent`` there; the newest frame is always kept, so the last frame sent is processed.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import signal
import socket
import sys
import threading
import time

import pytest
from PIL import Image

from streamcache_vggt import StreamingReconstructionPipeline
from streamcache_vggt.cli.main import main
from streamcache_vggt.eval.scene_renderer import make_sequence
from streamcache_vggt.eval.synthetic_stream import send_stream
from streamcache_vggt.exports import StreamingExport
from streamcache_vggt.exports.run import ReconstructionRun
from streamcache_vggt.frame_sources import open_frame_source
from streamcache_vggt.live import LiveFrameSource, LiveStats, PushedFrameSource, is_live_source, summary_line

NUM_FRAMES = 24
FPS = 30.0
SLOW_STEP_SECONDS = 0.3  # the artificially slow model: ~9 frames of the stream arrive during one step
BASE_OPTIONS = ["--compressor", "none", "--no-progress", "--export", "poses"]
SUMMARY = re.compile(
    r"live source: received (\d+) frames.*, processed (\d+)(?: \([\d.]+ frames/s\))?(?:, dropped (\d+))?.*"
    r"; ended by: (.+)"
)


@pytest.fixture(scope="module")
def frames():
    # 64 x 48: the tiny fixture model (img_size 56) crops it to 56 x 42.
    return make_sequence(num_frames=NUM_FRAMES, height=48, width=64, seed=3).images


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _send_to_fd(fd: int, frames, fps, stall_after, hold) -> None:
    os.dup2(fd, 1)  # the writer's standard output is the pipe
    send_stream("-", frames, fps, stall_after, hold)


class Writer:
    """A forked writer process (ended when the test ends)."""

    def __init__(self, target: str, frames, fps: float = FPS, stall_after: int | None = None, hold: float = 0.0):
        context = multiprocessing.get_context("fork")
        self.read_fd = None
        if target == "-":
            self.read_fd, write_fd = os.pipe()
            self.process = context.Process(target=_send_to_fd, args=(write_fd, frames, fps, stall_after, hold))
            self.process.start()
            os.close(write_fd)
        else:
            self.process = context.Process(target=send_stream, args=(target, frames, fps, stall_after, hold))
            self.process.start()

    def close(self) -> None:
        if self.process.is_alive():
            self.process.terminate()
        self.process.join(timeout=30)
        if self.read_fd is not None:
            os.close(self.read_fd)


@pytest.fixture
def writers():
    started: list[Writer] = []
    yield lambda *args, **kwargs: started.append(Writer(*args, **kwargs)) or started[-1]
    for writer in started:
        writer.close()


def _wait_until_bound(port: int, timeout: float = 60.0) -> None:
    """Wait until the reader holds UDP ``port`` (so that no datagram is sent before anyone listens)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                return
        time.sleep(0.02)
    raise AssertionError(f"nothing bound UDP port {port} within {timeout} s")


def _slow_model(monkeypatch) -> None:
    original = StreamingReconstructionPipeline._forward

    def slow_forward(self, model_inputs, stream):
        time.sleep(SLOW_STEP_SECONDS)
        return original(self, model_inputs, stream)

    monkeypatch.setattr(StreamingReconstructionPipeline, "_forward", slow_forward)


def _summary(printed: str) -> tuple[int, int, int | None, str]:
    match = SUMMARY.search(printed)
    assert match, printed
    received, processed, dropped, ended_by = match.groups()
    return int(received), int(processed), None if dropped is None else int(dropped), ended_by.strip()


def _poses(out) -> list[dict]:
    return json.loads((out / "poses.json").read_text())["frames"]


# ----------------------------------------------------------------------------------------------------------------
# reconstruct on live sources
# ----------------------------------------------------------------------------------------------------------------


def test_reconstruct_from_a_pipe_processes_every_frame_and_ends_at_eof(
    single_thread, model_dir, frames, writers, tmp_path, monkeypatch, capsys
):
    writer = writers("-", frames, fps=1000.0)
    monkeypatch.setattr(sys, "stdin", os.fdopen(os.dup(writer.read_fd), "rb"))
    out = tmp_path / "out"
    assert main(["reconstruct", "-", "--model", str(model_dir), "--out", str(out), *BASE_OPTIONS]) == 0
    received, processed, dropped, ended_by = _summary(capsys.readouterr().out)
    assert (received, processed, dropped, ended_by) == (NUM_FRAMES, NUM_FRAMES, None, "end of stream")
    poses = _poses(out)
    assert [frame["name"] for frame in poses] == [f"stdin_{index:06d}" for index in range(NUM_FRAMES)]


def test_reconstruct_realtime_drops_frames_for_a_slow_model_over_tcp(
    single_thread, model_dir, frames, writers, tmp_path, monkeypatch, capsys
):
    _slow_model(monkeypatch)
    port = _free_port()
    writers(f"tcp://127.0.0.1:{port}", frames)  # connects (retrying) once the reader listens
    out = tmp_path / "out"
    argv = ["reconstruct", f"tcp://127.0.0.1:{port}?listen=1", "--model", str(model_dir), "--out", str(out)]
    assert main([*argv, *BASE_OPTIONS, "--realtime"]) == 0
    printed = capsys.readouterr().out
    received, processed, dropped, ended_by = _summary(printed)
    assert received == NUM_FRAMES  # TCP loses nothing
    assert f"received {NUM_FRAMES} frames (30.0 frames/s)" in printed  # the stream's own rate, however busy we are
    assert dropped is not None and dropped > 0
    assert processed + dropped == received
    assert ended_by == "end of stream"
    names = [frame["name"] for frame in _poses(out)]
    assert len(names) == processed
    indices = [int(name.split("_")[1]) for name in names]
    assert indices == sorted(indices) and indices[-1] == NUM_FRAMES - 1  # in order; the newest frame is kept


def test_reconstruct_without_realtime_processes_every_frame_of_a_slow_model(
    single_thread, model_dir, frames, writers, tmp_path, monkeypatch, capsys
):
    _slow_model(monkeypatch)
    port = _free_port()
    writers(f"tcp://127.0.0.1:{port}", frames[:8])
    out = tmp_path / "out"
    argv = ["reconstruct", f"tcp://127.0.0.1:{port}?listen=1", "--model", str(model_dir), "--out", str(out)]
    assert main([*argv, *BASE_OPTIONS]) == 0
    assert _summary(capsys.readouterr().out) == (8, 8, None, "end of stream")
    assert len(_poses(out)) == 8


def test_reconstruct_ends_cleanly_when_the_stream_stalls(
    single_thread, model_dir, frames, writers, tmp_path, monkeypatch, capsys
):
    port = _free_port()
    writers(f"tcp://127.0.0.1:{port}", frames, stall_after=5, hold=120.0)  # 5 frames, then silence
    out = tmp_path / "out"
    argv = ["reconstruct", f"tcp://127.0.0.1:{port}?listen=1", "--model", str(model_dir), "--out", str(out)]
    started = time.perf_counter()
    assert main([*argv, *BASE_OPTIONS, "--stall-timeout", "1.5"]) == 0
    assert time.perf_counter() - started < 100  # long before the writer's 120 s hold ends
    assert _summary(capsys.readouterr().out) == (5, 5, None, "stalled")
    assert len(_poses(out)) == 5
    state = json.loads((out / "frame_store" / "run.json").read_text())
    assert state["complete"] is True


def test_a_stalled_pipe_ends_the_run_with_every_frame_that_arrived(
    single_thread, model_dir, frames, writers, tmp_path, monkeypatch, capsys
):
    # The pipe reader's own timeout ends the read, so the demuxer hands over the frame its parser still held.
    writer = writers("-", frames, fps=1000.0, stall_after=5, hold=120.0)
    monkeypatch.setattr(sys, "stdin", os.fdopen(os.dup(writer.read_fd), "rb"))
    out = tmp_path / "out"
    started = time.perf_counter()
    # A bounded cache here (the other tests run "none"): 40 tokens per layer hold 2 of the 5 frames of 17 tokens.
    argv = ["reconstruct", "-", "--model", str(model_dir), "--out", str(out), "--compressor", "hybrid", "--budget",
            "160", "--no-progress", "--export", "poses", "--stall-timeout", "1"]
    assert main(argv) == 0
    assert time.perf_counter() - started < 100
    assert _summary(capsys.readouterr().out) == (5, 5, None, "stalled")
    assert [frame["name"] for frame in _poses(out)] == [f"stdin_{index:06d}" for index in range(5)]


def test_ctrl_c_stops_a_live_run_and_keeps_it_resumable(
    single_thread, model_dir, frames, writers, tmp_path, monkeypatch, capsys
):
    original = StreamingReconstructionPipeline._forward
    steps = []

    def forward_then_interrupt(self, model_inputs, stream):
        steps.append(1)
        if len(steps) == 2:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while the second frame is being reconstructed
        return original(self, model_inputs, stream)

    monkeypatch.setattr(StreamingReconstructionPipeline, "_forward", forward_then_interrupt)
    port = _free_port()
    writers(f"tcp://127.0.0.1:{port}", frames, fps=10.0)
    out = tmp_path / "out"
    argv = ["reconstruct", f"tcp://127.0.0.1:{port}?listen=1", "--model", str(model_dir), "--out", str(out)]
    assert main([*argv, *BASE_OPTIONS]) == 130
    printed = capsys.readouterr().out
    assert "interrupted (SIGINT) after 2 frames" in printed
    assert _summary(printed)[1] == 2
    assert len(_poses(out)) == 2
    assert json.loads((out / "frame_store" / "run.json").read_text())["complete"] is False
    assert (out / "frame_store" / "session.safetensors").is_file()  # --resume continues with the live stream


def test_reconstruct_live_option_errors(model_dir, tmp_path, capsys):
    still = tmp_path / "frame.png"
    Image.fromarray(make_sequence(num_frames=1, height=48, width=64).images[0]).save(still)
    for extra, message in (
        ([str(still), "--realtime"], "apply to live sources"),
        (["udp://127.0.0.1:9", "--stall-timeout", "0"], "--stall-timeout must be > 0"),
    ):
        argv = ["reconstruct", *extra, "--model", str(model_dir), "--out", str(tmp_path / "out")]
        assert main(argv) == 2
        error = capsys.readouterr().err.strip().splitlines()
        assert len(error) == 1 and message in error[0], error


# ----------------------------------------------------------------------------------------------------------------
# the source itself
# ----------------------------------------------------------------------------------------------------------------


def test_udp_realtime_source_counts_received_processed_and_dropped(frames, writers):
    port = _free_port(socket.SOCK_DGRAM)
    processed = []
    source = LiveFrameSource(f"udp://127.0.0.1:{port}", realtime=True, stall_timeout=3.0)
    generator = source.iter_frames()
    # The decoder binds the port on the first `next` (in a thread here); the writer starts once it is bound, so no
    # datagram goes out before anyone listens.
    first: list = []
    consumer = threading.Thread(target=lambda: first.append(next(generator)), daemon=True)
    consumer.start()
    _wait_until_bound(port)
    writers(f"udp://127.0.0.1:{port}", frames)
    consumer.join(timeout=60)
    assert first, "no frame arrived over UDP"
    processed.append(first[0].index)
    for frame in generator:
        time.sleep(SLOW_STEP_SECONDS)  # a consumer slower than the 30 fps source
        processed.append(frame.index)
    stats = source.stats
    assert 0 < stats.received <= NUM_FRAMES
    assert stats.delivered == len(processed)
    assert stats.delivered + stats.dropped == stats.received
    assert stats.dropped > 0
    assert processed == sorted(processed)
    assert stats.ended_by == "stalled"  # UDP has no end of stream: the stall timeout ends it


def test_the_source_rate_comes_from_the_stream_timestamps_where_it_has_them():
    stats = LiveStats()
    for index in range(10):
        stats.count_received(100.0 + index / 30, index / 30)
    stats.count_received(100.0 + 9 / 30 + 3.0, 10 / 30)  # the last frame, handed over when the read timed out
    assert stats.received == 11 and stats.source_fps == pytest.approx(30.0)
    untimed = LiveStats()
    for index in range(5):
        untimed.count_received(10.0 + index * 0.1, None)  # no timestamps (e.g. a page's camera): arrival times
    assert untimed.source_fps == pytest.approx(10.0)


def test_a_looped_or_restarted_stream_clock_keeps_the_source_rate_and_the_counts_add_up():
    looped = LiveStats()
    for index in range(100):  # 25 frames/s, its clock back to 0 every 10 frames (a looped file)
        looped.count_received(50.0 + index / 25, (index % 10) / 25)
    assert looped.source_fps == pytest.approx(25.0)  # last - first timestamp gave 9 frames in 0.36 s per lap
    restarted = LiveStats()
    for index in range(50):  # 25 frames/s, the clock restarted at a resolution change after 25 frames
        restarted.count_received(10.0 + index / 25, (index % 25) / 25)
    assert restarted.source_fps == pytest.approx(25.0)  # not 50: the second half covers the same timestamps
    stopped = LiveStats(received=12, delivered=7, dropped=3, ended_by="stopped")
    assert stopped.unprocessed == 2
    source = PushedFrameSource(realtime=True)
    source.stats = stopped
    assert "received 12 frames, processed 7, dropped 3 (--realtime), 2 still queued when it stopped" in summary_line(
        source
    )


def test_request_stop_ends_the_iteration(frames, writers):
    port = _free_port()
    writers(f"tcp://127.0.0.1:{port}", frames, fps=10.0)
    source = LiveFrameSource(f"tcp://127.0.0.1:{port}?listen=1")
    seen = []
    for frame in source.iter_frames():
        seen.append(frame.index)
        if len(seen) == 3:
            source.request_stop()
    assert len(seen) < NUM_FRAMES and source.stats.ended_by == "stopped"
    assert seen[:3] == [0, 1, 2]


def test_run_request_stop_ends_a_source_waiting_for_frames_and_keeps_the_run_resumable(
    single_thread, tiny_model, frames, tmp_path
):
    # Two frames, then the camera sends nothing: the run waits in the source until its stop ends that wait (the
    # stall timeout is only a safety net: it would end the run as "stalled", 20 s later).
    source = PushedFrameSource(name="camera", realtime=False, queue_size=4, stall_timeout=20.0)
    for image in frames[:2]:
        source.push(Image.fromarray(image))
    run = ReconstructionRun(StreamingExport(tmp_path / "out", "poses"))
    run.open()
    run.begin(tiny_model, source, compressor="none")
    streamed = 0
    for _ in run.stream():
        streamed += 1
        if streamed == 2:
            stopped_at = time.perf_counter()
            threading.Timer(0.3, run.request_stop).start()  # e.g. Ctrl-C while the run waits for frame 3
    waited = time.perf_counter() - stopped_at
    outcome = run.finish()
    assert (outcome.frames, outcome.streamed, outcome.complete) == (2, 2, False)
    assert source.stats.ended_by == "stopped" and waited < 10.0
    assert json.loads((tmp_path / "out" / "frame_store" / "run.json").read_text())["complete"] is False


def test_no_first_frame_is_a_clear_error():
    port = _free_port(socket.SOCK_DGRAM)
    source = LiveFrameSource(f"udp://127.0.0.1:{port}", start_timeout=0.5)
    with pytest.raises(ValueError, match="delivered no frame within 0.5 s"):
        list(source.iter_frames())


@pytest.mark.parametrize(
    "spec, live",
    [
        ("-", True),
        ("udp://127.0.0.1:5000", True),
        ("tcp://127.0.0.1:5000?listen=1", True),
        ("rtsp://camera.local/stream", True),
        ("https://example.org/live.m3u8", True),
        ("/dev/video0", True),
        ("avfoundation:0", True),
        ("dshow:video=Integrated Camera", True),
        ("clip.mp4", False),
        ("C:/videos/clip.mp4", False),
        ("udp:", False),
    ],
)
def test_is_live_source(spec, live):
    assert is_live_source(spec) is live


def test_open_frame_source_routes_live_specs_with_their_options(tmp_path):
    assert isinstance(open_frame_source("udp://127.0.0.1:5000"), LiveFrameSource)
    source = open_frame_source("-", stride=2, realtime=True, stall_timeout=2.0)
    assert isinstance(source, LiveFrameSource) and source.realtime and source.queue_size == 1 and source.stride == 2
    with pytest.raises(ValueError, match="is not a live source"):
        LiveFrameSource("clip.mp4")
    with pytest.raises(ValueError, match="`stall_timeout` must be > 0"):
        LiveFrameSource("-", stall_timeout=0)
