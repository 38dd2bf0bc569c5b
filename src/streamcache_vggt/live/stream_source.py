"""Live frame sources: capture devices, network streams and standard input, decoded in a thread of their own.

A live source never ends on its own schedule and cannot be rewound, so it is read differently from a file: a
decoding thread reads the stream as it arrives and hands frames to the consumer (the pipeline, `reconstruct`)
through a small bounded queue. Two ways to read it:

- **every frame** (default): when the queue is full the decoder waits, so every frame of the stream is processed.
  The source is slowed down to the model's pace where it can be (pipes, TCP); a UDP sender cannot be slowed, and
  datagrams the socket cannot hold are lost before they are decoded.
- **real time** (``realtime=True``): the decoder never waits; when the model is slower than the source, the
  oldest waiting frame is dropped so that the model always gets the newest one. Dropped frames are counted
  (`LiveStats.dropped`), live and at the end.

A source that stalls (no data for ``stall_timeout`` seconds; ``start_timeout`` before the first) or ends (end of
stream, closed pipe) ends the iteration cleanly: the consumer finishes and writes its outputs. The stall is seen by
the decoding thread itself where it can be (FFmpeg's read timeout on network streams, the pipe reader's own on
standard input): the read that times out is an end of stream for the demuxer, which then hands over the frames it
still held (an MPEG-TS demuxer holds the last frame until the next one starts, when the sender omits video PES
lengths, as FFmpeg does by default), so every frame that arrived before the stall is processed. The consumer's own
clock is the safety net, later by a grace period, for reads nothing interrupts (capture devices). `request_stop` ends it
from another thread (Ctrl-C in `reconstruct`).

Accepted specs (`is_live_source`):

- ``"-"``: standard input, e.g. ``ffmpeg -i camera.mp4 -f mpegts - | streamcache-vggt reconstruct - ...``;
- a network URL: ``rtsp://``, ``rtsps://``, ``rtmp://``, ``srt://``, ``udp://``, ``rtp://``, ``tcp://`` and
  ``http(s)://`` (MJPEG over HTTP, HLS playlists, ...); whatever FFmpeg reads from that protocol;
- a capture device: ``/dev/videoN`` (Linux, Video4Linux2), or ``FORMAT:DEVICE`` with an FFmpeg input device
  format, e.g. ``avfoundation:0`` (macOS), ``dshow:video=Integrated Camera`` (Windows), ``v4l2:/dev/video2``.

Example
-------
>>> source = LiveFrameSource("udp://127.0.0.1:5000", realtime=True)
>>> for frame in source.iter_frames():
...     frame.index, source.stats.dropped
"""

from __future__ import annotations

import logging
import os
import select
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

from ..frame_source_base import DEFAULT_MAX_FRAME_PIXELS, Frame, FrameSource, FrameTooLarge, check_frame_size
from ..frame_video import import_av
from .frame_queue import DEFAULT_REALTIME_QUEUE_SIZE, POLL_SECONDS, FrameQueue, LiveStats

logger = logging.getLogger(__name__)

STDIN_SPEC = "-"
NETWORK_SCHEMES = ("rtsp", "rtsps", "rtmp", "rtmps", "srt", "udp", "rtp", "tcp", "http", "https")
#: FFmpeg input devices accepted as ``FORMAT:DEVICE``.
CAPTURE_FORMATS = ("v4l2", "video4linux2", "avfoundation", "dshow", "x11grab", "gdigrab", "kmsgrab")
DEFAULT_STALL_TIMEOUT = 10.0
#: The wait for the first frame: long enough to start the sender after the reader (which listens first).
DEFAULT_START_TIMEOUT = 60.0
DEFAULT_QUEUE_SIZE = 8
# Demuxer options that make FFmpeg start on the first frames instead of analysing seconds of a live stream
# (not `fflags=nobuffer`: it discards the frames read while probing).
_LOW_LATENCY_OPTIONS = {"probesize": "32768", "analyzeduration": "1"}
# How much later than the decoder's own timeout the consumer's clock ends a stream whose reads time out by
# themselves (network, standard input): the decoder's timeout flushes the demuxer's last frames, the consumer's would
# race it and lose them. At least this many seconds, at most one more timeout.
_CONSUMER_GRACE_SECONDS = 2.0


def is_live_source(spec: Any) -> bool:
    """Whether ``spec`` names a live source (standard input, a network URL or a capture device)."""
    if not isinstance(spec, str):
        return False
    if spec == STDIN_SPEC or spec.startswith("/dev/video"):
        return True
    scheme, separator, rest = spec.partition(":")
    if not separator or not rest:
        return False
    scheme = scheme.lower()
    return (scheme in NETWORK_SCHEMES and rest.startswith("//")) or scheme in CAPTURE_FORMATS


class _PipeReader:
    """Standard input as a file object for PyAV that gives up when asked to stop or when the pipe stalls.

    A bare ``read`` would block for ever. Here no data for ``start_timeout`` seconds (before the first byte) or
    ``stall_timeout`` (after it) is an end of stream for the demuxer (``timed_out`` says which it was), so that it
    hands over the frames it still holds, as FFmpeg's own read timeout does for network streams.
    """

    def __init__(self, fd: int, stop: threading.Event, start_timeout: float, stall_timeout: float) -> None:
        self.fd = fd
        self.stop = stop
        self.start_timeout = start_timeout
        self.stall_timeout = stall_timeout
        self.timed_out = False
        self._got_data = False

    def read(self, size: int) -> bytes:
        if os.name == "nt":  # no select() on Windows pipes: a blocking read (stops once the writer closes)
            return b"" if self.stop.is_set() else os.read(self.fd, size)
        deadline = time.perf_counter() + (self.stall_timeout if self._got_data else self.start_timeout)
        while not self.stop.is_set():
            ready, _, _ = select.select([self.fd], [], [], POLL_SECONDS)
            if ready:
                data = os.read(self.fd, size)
                self._got_data = self._got_data or bool(data)
                return data
            if time.perf_counter() > deadline:
                self.timed_out = True
                break
        return b""  # end of stream for the demuxer


def _stdin_fd() -> int:
    stream = getattr(sys.stdin, "buffer", sys.stdin)
    try:
        return stream.fileno()
    except (AttributeError, OSError, ValueError) as error:  # pytest capture, a closed stdin
        raise ValueError(f"standard input ('-') cannot be read as a stream here: {error}") from None


class LiveFrameSource(FrameSource):
    """Frames of a live stream, decoded with PyAV in a background thread (see the module docstring).

    Parameters
    ----------
    spec : str
        ``"-"`` (standard input), a network URL or a capture device (see `is_live_source`).
    stride, start, max_frames : int
        Frame selection over the decoded frame numbers, applied before real-time dropping.
    realtime : bool, default False
        Drop the oldest waiting frame when the consumer is slower than the source (the newest is kept); otherwise
        every frame is processed.
    stall_timeout : float, default 10
        End the stream when no frame arrives for this many seconds after the first one.
    start_timeout : float, default 60
        Give up (a `ValueError`) when the first frame has not arrived after this many seconds.
    queue_size : int, optional
        Frames decoded ahead of the consumer (default 8; 1 in real-time mode).
    format : str, optional
        FFmpeg input format, when it cannot be told from the spec (e.g. ``"mpegts"`` for a raw pipe).
    options : dict, optional
        FFmpeg demuxer / protocol / device options (e.g. ``{"framerate": "30", "video_size": "640x480"}`` for a
        camera), added to low-latency defaults.

    Attributes
    ----------
    stats : LiveStats
        Counters of the current (or last) iteration.
    """

    def __init__(
        self,
        spec: str,
        stride: int = 1,
        start: int = 0,
        max_frames: int | None = None,
        realtime: bool = False,
        stall_timeout: float = DEFAULT_STALL_TIMEOUT,
        start_timeout: float = DEFAULT_START_TIMEOUT,
        queue_size: int | None = None,
        format: str | None = None,
        options: dict[str, str] | None = None,
        max_frame_pixels: int = DEFAULT_MAX_FRAME_PIXELS,
    ) -> None:
        super().__init__(stride=stride, start=start, max_frames=max_frames, max_frame_pixels=max_frame_pixels)
        if not is_live_source(spec):
            raise ValueError(
                f"{spec!r} is not a live source; expected '-' (standard input), a network URL "
                f"({', '.join(s + '://' for s in NETWORK_SCHEMES)}) or a capture device (/dev/videoN, FORMAT:DEVICE "
                f"with FORMAT among {', '.join(CAPTURE_FORMATS)})."
            )
        for name, value in (("stall_timeout", stall_timeout), ("start_timeout", start_timeout)):
            if not value > 0:
                raise ValueError(f"`{name}` must be > 0 seconds, got {value!r}.")
        if queue_size is None:
            queue_size = DEFAULT_REALTIME_QUEUE_SIZE if realtime else DEFAULT_QUEUE_SIZE
        if not isinstance(queue_size, int) or queue_size < 1:
            raise ValueError(f"`queue_size` must be an integer >= 1, got {queue_size!r}.")
        import_av()  # fail now, not in the decoding thread, when PyAV is missing
        self.spec = spec
        self.realtime = realtime
        self.stall_timeout = float(stall_timeout)
        self.start_timeout = float(start_timeout)
        self.queue_size = queue_size
        self.format = format
        self.options = dict(options or {})
        self.stats = LiveStats()
        self._stop = threading.Event()
        self._pipe: _PipeReader | None = None
        self.on_error = "raise"

    @property
    def label(self) -> str:
        """A short name for frame names and messages: ``stdin``, ``stream`` or ``camera``."""
        if self.spec == STDIN_SPEC:
            return "stdin"
        return "stream" if self._is_network else "camera"

    @property
    def _is_network(self) -> bool:
        return self.spec.partition(":")[0].lower() in NETWORK_SCHEMES

    def after(self, index: int, done: int) -> FrameSource | None:
        """A live source cannot be rewound: resuming continues with the frames arriving from now on."""
        remaining = None if self.max_frames is None else self.max_frames - done
        if remaining is not None and remaining <= 0:
            return None
        rest = LiveFrameSource(
            self.spec, self.stride, 0, remaining, self.realtime, self.stall_timeout, self.start_timeout,
            self.queue_size, self.format, self.options,
        )  # fmt: skip
        return self._carry_limits(rest)

    def request_stop(self) -> None:
        """End the current iteration soon (from any thread): the consumer gets the frames already queued."""
        self._stop.set()

    # -- opening and decoding (the decoding thread) -------------------------------------------------------------------

    def _open(self, av: Any) -> Any:
        options = {**_LOW_LATENCY_OPTIONS, **self.options}
        if self.spec == STDIN_SPEC:
            self._pipe = _PipeReader(_stdin_fd(), self._stop, self.start_timeout, self.stall_timeout)
            return av.open(self._pipe, format=self.format, container_options=options)
        scheme, _, rest = self.spec.partition(":")
        scheme = scheme.lower()
        if self.spec.startswith("/dev/video"):
            return av.open(self.spec, format=self.format or "v4l2", container_options=self.options)
        if scheme in CAPTURE_FORMATS:
            return av.open(rest, format=self.format or scheme, container_options=self.options)
        if scheme == "udp":
            # A slow consumer must not kill the stream: FFmpeg's UDP ring buffer then drops datagrams instead.
            options.setdefault("overrun_nonfatal", "1")
        # The read timeout aborts a blocked network read, so that a stalled stream ends the decoding thread too.
        return av.open(
            self.spec, format=self.format, container_options=options, timeout=(self.start_timeout, self.stall_timeout)
        )

    def _decode(self, queue: FrameQueue) -> None:
        """The decoding thread: whatever happens in it ends the consumer's iteration with that error, never a stall."""
        try:
            self._decode_into(queue)
        except Exception as error:  # MemoryError included: a dead thread would otherwise read as a stalled stream
            reason = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__
            queue.close(ValueError(f"the decoding thread of live source {self.spec!r} failed: {reason}"))

    def _decode_into(self, queue: FrameQueue) -> None:
        av = import_av()
        selected = 0
        error: BaseException | None = None
        try:
            container = self._open(av)
        except (av.error.FFmpegError, OSError, ValueError) as open_error:
            if self._stop.is_set():
                queue.close()
            elif isinstance(open_error, av.error.ExitError):  # PyAV's open timeout interrupted FFmpeg
                queue.close(ValueError(self._no_frame_message()))
            else:
                queue.close(ValueError(f"Cannot open live source {self.spec!r}: {open_error}"))
            return
        what = f"live source {self.spec!r}"
        try:
            with container:
                if not container.streams.video:
                    raise ValueError(f"live source {self.spec!r} has no video stream")
                stream = container.streams.video[0]
                # The size the stream declares (0 where the probe did not find it): refused before the first decode.
                check_frame_size(stream.codec_context.width, stream.codec_context.height, self.max_frame_pixels, what)
                # Slice threads, not frame threads: a frame-threaded decoder holds back one frame per thread (15
                # frames of latency on 16 cores, and the frames before a stall until the stream ends).
                stream.thread_type = "SLICE"
                for index, video_frame in enumerate(container.decode(stream)):
                    if self._stop.is_set():
                        self.stats.ended_by = self.stats.ended_by or "stopped"
                        break
                    # Every frame too (a stream may change its resolution), before it is converted to RGB.
                    check_frame_size(video_frame.width, video_frame.height, self.max_frame_pixels, what)
                    if index < self.start or (index - self.start) % self.stride:
                        continue
                    frame = Frame(
                        image=self._reduced(video_frame.to_image()),  # queued at the model's size, not the source's
                        index=index,
                        name=f"{self.label}_{index:06d}",
                        timestamp=None if video_frame.time is None else float(video_frame.time),
                    )
                    self.stats.count_received(time.perf_counter(), frame.timestamp)
                    self.stats.dropped += queue.put(frame, drop_oldest=self.realtime, stop=self._stop)
                    selected += 1
                    if self.max_frames is not None and selected >= self.max_frames:
                        self.stats.ended_by = "max frames"
                        break
                else:
                    if self._pipe is not None and self._pipe.timed_out and not self._stop.is_set():
                        error = self._read_timed_out(selected)
                    self.stats.ended_by = self.stats.ended_by or ("stopped" if self._stop.is_set() else "end of stream")
        except FrameTooLarge as too_large:
            self.stats.ended_by = "a frame over max_frame_pixels"
            error = too_large  # never a silent end of stream: the run ends with it
        except (av.error.FFmpegError, OSError, ValueError) as decode_error:
            if self._stop.is_set():
                self.stats.ended_by = self.stats.ended_by or "stopped"
            elif isinstance(decode_error, av.error.ExitError):  # PyAV's read timeout: no data for stall_timeout
                error = self._read_timed_out(selected)
            elif selected == 0:
                error = ValueError(f"Cannot read live source {self.spec!r}: {decode_error}")
            else:
                # A broken or timed-out connection mid-stream ends it like an end of stream: keep what arrived.
                self.stats.ended_by = f"error: {decode_error}"
                logger.warning(f"live source {self.spec!r}: {decode_error}; ending the stream after {selected} frames")
        queue.close(error)

    def _read_timed_out(self, selected: int) -> BaseException | None:
        """A read that timed out (FFmpeg's, or the pipe reader's): no first frame is an error, later ones a stall."""
        if selected == 0:
            return ValueError(self._no_frame_message())
        self._log_stall()
        return None

    def _log_stall(self) -> None:
        if self.stats.ended_by == "stalled":  # the decoder's read timeout and the consumer's clock both see it
            return
        self.stats.ended_by = "stalled"
        logger.warning(
            f"live source {self.spec!r}: no frame for {self.stall_timeout:g} s; ending the stream after "
            f"{self.stats.received} frames"
        )

    def _no_frame_message(self) -> str:
        return (
            f"live source {self.spec!r} delivered no frame within {self.start_timeout:g} s (is the stream running? "
            "raise the start timeout if it starts later)"
        )

    # -- the consumer side ----------------------------------------------------------------------------------------

    @property
    def _decoder_times_out(self) -> bool:
        """Whether the decoding thread's reads end by themselves after the timeouts (network, standard input)."""
        return self.spec == STDIN_SPEC or self._is_network

    def _consumer_timeout(self, timeout: float) -> float:
        """When the consumer's clock gives up: at ``timeout`` where only it can, later where the decoder's does."""
        if not self._decoder_times_out:
            return timeout
        return timeout + max(_CONSUMER_GRACE_SECONDS, min(timeout, 4 * _CONSUMER_GRACE_SECONDS))

    def iter_frames(self) -> Iterator[Frame]:
        self._stop.clear()
        self.stats = LiveStats()
        self._pipe = None
        start_timeout = self._consumer_timeout(self.start_timeout)
        stall_timeout = self._consumer_timeout(self.stall_timeout)
        queue = FrameQueue(self.queue_size)
        decoder = threading.Thread(target=self._decode, args=(queue,), name="live-source-decoder", daemon=True)
        waiting_since = time.perf_counter()
        decoder.start()
        try:
            while True:
                frame = queue.get(POLL_SECONDS)
                if frame is not None:
                    self.stats.delivered += 1
                    yield frame
                    self.stats.finished_at = time.perf_counter()
                    continue
                if queue.closed and not len(queue):
                    if queue.error is not None:
                        raise queue.error
                    return
                if self._stop.is_set():
                    self.stats.ended_by = self.stats.ended_by or "stopped"
                    return
                if not decoder.is_alive() and not queue.closed:  # cannot happen (`_decode` closes it): never a stall
                    raise ValueError(f"the decoding thread of live source {self.spec!r} ended without a word")
                last = self.stats.last_frame_at
                if last is None and time.perf_counter() - waiting_since > start_timeout:
                    self.stats.ended_by = "no frame"
                    raise ValueError(self._no_frame_message())
                if last is not None and time.perf_counter() - last > stall_timeout:
                    self._log_stall()
                    return
        finally:
            self._stop.set()
            # The decoder notices the stop flag within a poll; a read blocked in FFmpeg ends at its own timeout.
            decoder.join(timeout=1.0)
            if self.stats.ended_by is None:
                self.stats.ended_by = "stopped"


#: `LiveFrameSource` options that `open_frame_source` passes on for a live spec (and refuses for a file).
LIVE_OPTIONS = ("realtime", "stall_timeout", "start_timeout", "queue_size", "format", "options")


def open_live_source(
    spec: str,
    stride: int = 1,
    start: int = 0,
    max_frames: int | None = None,
    max_frame_pixels: int = DEFAULT_MAX_FRAME_PIXELS,
    **options: Any,
) -> LiveFrameSource:
    """How `open_frame_source` opens the specs `is_live_source` claims (registered by ``import streamcache_vggt``)."""
    unknown = sorted(set(options) - set(LIVE_OPTIONS))
    if unknown:
        raise ValueError(
            f"unknown live source option(s) {', '.join(unknown)}; expected some of {', '.join(LIVE_OPTIONS)}"
        )
    return LiveFrameSource(spec, stride, start, max_frames, max_frame_pixels=max_frame_pixels, **options)


__all__ = [
    "CAPTURE_FORMATS",
    "DEFAULT_START_TIMEOUT",
    "DEFAULT_STALL_TIMEOUT",
    "LIVE_OPTIONS",
    "NETWORK_SCHEMES",
    "LiveFrameSource",
    "is_live_source",
    "open_live_source",
]
