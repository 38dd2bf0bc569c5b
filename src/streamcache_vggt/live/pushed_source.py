"""`PushedFrameSource`: frames pushed by the caller (a browser's camera, a robot's image callback), read by one
consumer through the bounded `FrameQueue` that the decoded live sources use too."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

from PIL import Image

from ..frame_sources import Frame, FrameSource
from .frame_queue import DEFAULT_REALTIME_QUEUE_SIZE, POLL_SECONDS, FrameQueue, LiveStats


class PushedFrameSource(FrameSource):
    """Frames pushed by the caller (a browser's camera, a robot's image callback), read by one consumer.

    `push` never waits in real-time mode (default): when the consumer is still busy, the oldest waiting frame is
    dropped and counted, so the consumer always gets the newest one. `close` ends the stream after the frames already
    queued; so does ``max_frames`` delivered frames, or ``stall_timeout`` seconds without a push.

    Parameters
    ----------
    name : str
        Prefix of the frame names (``"<name>_<index:06d>"``).
    realtime : bool, default True
        Drop the oldest waiting frame when the queue is full; otherwise `push` waits for room.
    queue_size : int, default 1
        Frames waiting for the consumer.
    max_frames : int, optional
        End the stream after this many delivered frames.
    stall_timeout : float, optional
        End the stream when nothing was pushed for this many seconds (after the first push).
    """

    def __init__(
        self,
        name: str = "frame",
        realtime: bool = True,
        queue_size: int = DEFAULT_REALTIME_QUEUE_SIZE,
        max_frames: int | None = None,
        stall_timeout: float | None = None,
    ) -> None:
        super().__init__(max_frames=max_frames)
        if not isinstance(queue_size, int) or queue_size < 1:
            raise ValueError(f"`queue_size` must be an integer >= 1, got {queue_size!r}.")
        self.name = name
        self.realtime = realtime
        self.stall_timeout = stall_timeout
        self.stats = LiveStats()
        self._queue = FrameQueue(queue_size)
        self._stop = threading.Event()

    @property
    def closed(self) -> bool:
        return self._queue.closed

    def push(self, image: Any, timestamp: float | None = None) -> None:
        """Queue one frame (a PIL image, or anything the pipeline takes); ignored once the stream is closed."""
        if self._queue.closed:
            return
        index = self.stats.received
        self.stats.count_received(time.perf_counter(), timestamp)
        if isinstance(image, Image.Image):  # queued at the model's size (`reduce_frames`), not the camera's
            image = self._reduced(image)
        frame = Frame(image=image, index=index, name=f"{self.name}_{index:06d}", timestamp=timestamp)
        self.stats.dropped += self._queue.put(frame, drop_oldest=self.realtime, stop=self._stop)

    def close(self, reason: str = "closed") -> None:
        """End the stream once the queued frames are consumed."""
        if not self._queue.closed:
            self.stats.ended_by = self.stats.ended_by or reason
            self._queue.close()
            self._stop.set()

    def request_stop(self) -> None:
        """End the stream from any thread (the consumer stops): as `close`, ended by ``"stopped"``."""
        self.close("stopped")

    def after(self, index: int, done: int) -> FrameSource | None:
        raise ValueError("a pushed frame source cannot be resumed")

    def iter_frames(self) -> Iterator[Frame]:
        try:
            while True:
                if self.max_frames is not None and self.stats.delivered >= self.max_frames:
                    self.close("max frames")
                    return
                frame = self._queue.get(POLL_SECONDS)
                if frame is not None:
                    self.stats.delivered += 1
                    yield frame
                    self.stats.finished_at = time.perf_counter()
                    continue
                if self._queue.closed and not len(self._queue):
                    return
                last = self.stats.last_frame_at
                if self.stall_timeout is not None and last is not None:
                    if time.perf_counter() - last > self.stall_timeout:
                        self.close("stalled")
        finally:
            self.close("stopped")


__all__ = ["PushedFrameSource"]
