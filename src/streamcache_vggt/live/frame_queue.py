"""What every live source shares: the bounded queue between the thread that produces frames and the consumer, and
the counters of a live iteration (`LiveStats`: received, delivered, dropped, why it ended).

`stream_source.LiveFrameSource` (a decoding thread) and `pushed_source.PushedFrameSource` (frames pushed by a caller,
e.g. the web page's camera) fill a `FrameQueue`; the pipeline or `reconstruct` takes frames from it.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

from ..frame_sources import Frame

#: How often a waiting thread (producer, decoder or consumer) looks at the stop flag and the stall clock (seconds).
POLL_SECONDS = 0.05
#: Frames waiting for the consumer in real-time mode: the newest only, so that it never works on stale frames.
DEFAULT_REALTIME_QUEUE_SIZE = 1


@dataclass
class LiveStats:
    """What a live source did so far (updated while it runs).

    Attributes
    ----------
    received : int
        Frames decoded and selected (``stride`` / ``start`` / ``max_frames``).
    delivered : int
        Frames handed to the consumer.
    dropped : int
        Frames discarded in real-time mode because the consumer was busy (``received - delivered`` at the end of a
        stream that was read to its end).
    ended_by : str or None
        Why the stream ended: ``"end of stream"``, ``"stalled"``, ``"stopped"``, ``"max frames"`` or
        ``"error: ..."`` (``None`` while running).
    first_frame_at, last_frame_at : float or None
        `time.perf_counter` times of the first and the last received frame.
    first_stream_time, last_stream_time : float or None
        The stream's own timestamps (seconds) of those frames, where it has them.
    stream_span : float
        Seconds of stream time the received frames cover: the sum of the steps between consecutive timestamps that
        advance (a stream that loops or restarts its clock, e.g. at a resolution change, steps back: not counted).
    stream_steps : int
        The number of those steps.
    finished_at : float or None
        When the consumer came back for a frame after the last one it processed (the end of its work).
    """

    received: int = 0
    delivered: int = 0
    dropped: int = 0
    ended_by: str | None = None
    first_frame_at: float | None = None
    last_frame_at: float | None = None
    first_stream_time: float | None = None
    last_stream_time: float | None = None
    stream_span: float = 0.0
    stream_steps: int = 0
    finished_at: float | None = None

    def count_received(self, now: float, stream_time: float | None) -> None:
        """One more frame received at `time.perf_counter` ``now`` (``stream_time``: its timestamp, if any)."""
        self.received += 1
        self.first_frame_at = self.first_frame_at or now
        self.last_frame_at = now
        if stream_time is not None:
            if self.last_stream_time is not None and stream_time > self.last_stream_time:
                self.stream_span += stream_time - self.last_stream_time
                self.stream_steps += 1
            self.first_stream_time = stream_time if self.first_stream_time is None else self.first_stream_time
            self.last_stream_time = stream_time

    @property
    def source_fps(self) -> float | None:
        """Frames per second of the source (``None`` before the second frame).

        From the steps of the stream's own timestamps where they advance, else from the arrival times. Arrival
        times understate the rate of a stream that stalls or ends: the demuxer hands over its last frame only when
        the read that waits for more times out (a 300-frame UDP stream at 30 fps read "23 frames/s" with a 3 s stall
        timeout). Last minus first timestamp would not do either: a looped stream's clock comes back to its start
        (it read "303025.0 frames/s"), one restarted at a resolution change covers half the time (twice the rate).
        """
        if self.first_frame_at is None or self.last_frame_at is None or self.received < 2:
            return None
        if self.stream_steps and self.stream_span > 0:
            return self.stream_steps / self.stream_span
        return (self.received - 1) / max(self.last_frame_at - self.first_frame_at, 1e-9)

    @property
    def unprocessed(self) -> int:
        """Frames received but neither processed nor dropped: those still queued when the consumer stopped."""
        return max(0, self.received - self.delivered - self.dropped)

    @property
    def processed_fps(self) -> float | None:
        """Frames per second the consumer processed, from the first frame's arrival to its last frame's end."""
        if self.first_frame_at is None or self.finished_at is None or self.delivered < 1:
            return None
        return self.delivered / max(self.finished_at - self.first_frame_at, 1e-9)


class FrameQueue:
    """A bounded queue between the decoding thread and the consumer, which can drop its oldest frame.

    Closing is a flag, not an item, so the consumer still gets every frame queued before the end.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._frames: deque[Frame] = deque()
        self._condition = threading.Condition()
        self.closed = False
        self.error: BaseException | None = None

    def put(self, frame: Frame, drop_oldest: bool, stop: threading.Event) -> int:
        """Queue ``frame``; returns the number of frames dropped for it (``drop_oldest``) or waits for room."""
        with self._condition:
            dropped = 0
            while len(self._frames) >= self.capacity:
                if drop_oldest:
                    self._frames.popleft()
                    dropped += 1
                elif stop.is_set():
                    return 0
                else:
                    self._condition.wait(POLL_SECONDS)
            self._frames.append(frame)
            self._condition.notify_all()
            return dropped

    def get(self, timeout: float) -> Frame | None:
        """The oldest queued frame; ``None`` after ``timeout`` seconds without one, or when closed and empty."""
        with self._condition:
            if not self._frames and not self.closed:
                self._condition.wait(timeout)
            if not self._frames:
                return None
            frame = self._frames.popleft()
            self._condition.notify_all()
            return frame

    def close(self, error: BaseException | None = None) -> None:
        with self._condition:
            self.closed = True
            self.error = error
            self._condition.notify_all()

    def __len__(self) -> int:
        with self._condition:
            return len(self._frames)


__all__ = ["DEFAULT_REALTIME_QUEUE_SIZE", "POLL_SECONDS", "FrameQueue", "LiveStats"]
