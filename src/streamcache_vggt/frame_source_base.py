"""What every frame source shares: `Frame`, the `FrameSource` base class with its frame selection, and the limits
on frame size (`DEFAULT_MAX_FRAME_PIXELS`, `check_frame_size`) and the reducer that shrinks frames where they are
decoded (`FrameSource.reduce_frames`). The sources themselves and the factory are in `frame_sources`.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from PIL import Image

#: Frames of more pixels than this are refused before they are decoded: 8K video (DCI 8192 x 4320) is admitted. A
#: decoded frame takes 3 bytes a pixel (106 MB at this size), and a few hundred KB of a video can hold dozens of them.
DEFAULT_MAX_FRAME_PIXELS = 8192 * 4320

#: Shrinks a decoded frame to the size the model will use (`FrameSource.reduce_frames`).
FrameReducer = Callable[[Image.Image], Image.Image]
@dataclass
class Frame:
    """One decoded frame.

    Attributes
    ----------
    image : PIL.Image.Image
        The frame, in its file's PIL mode (videos: RGB).
    index : int
        Index in the source: position in the sorted file list, or the decoded video frame number.
    name : str
        A file name for exports: the image's file name, or ``"<video stem>_<index:06d>"`` for videos.
    timestamp : float or None
        Presentation time in seconds (videos only).
    """

    image: Image.Image
    index: int
    name: str
    timestamp: float | None = None


def natural_sort_key(text: str) -> list[Any]:
    """Key that sorts ``frame2`` before ``frame10`` (digit runs compare as integers, the rest case-insensitively)."""
    # re.split with a capture group alternates text and digit runs, so keys of two names always align by type.
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", text)] + [text]


class FrameTooLarge(ValueError):
    """A frame (or the size a source declares) over ``max_frame_pixels``: an error, never a silent end of stream."""


def check_frame_size(width: int, height: int, max_frame_pixels: int, what: str) -> None:
    """Refuse ``what`` (a source, named for the message) when its frames of ``width`` x ``height`` are too large."""
    if width * height > max_frame_pixels:
        raise FrameTooLarge(
            f"{what} has frames of {width}x{height} = {width * height:,} pixels, over the limit of {max_frame_pixels:,}"
            f" (--max-frame-pixels / max_frame_pixels; the default {DEFAULT_MAX_FRAME_PIXELS:,} admits 8K video): "
            "refused before decoding it"
        )


def _check_selection(stride: int, start: int, max_frames: int | None) -> None:
    if not isinstance(stride, int) or stride < 1:
        raise ValueError(f"`stride` must be an integer >= 1, got {stride!r}.")
    if not isinstance(start, int) or start < 0:
        raise ValueError(f"`start` must be an integer >= 0, got {start!r}.")
    if max_frames is not None and (not isinstance(max_frames, int) or max_frames < 1):
        raise ValueError(f"`max_frames` must be None or an integer >= 1, got {max_frames!r}.")


class FrameSource:
    """Base class: an iterable of PIL images with frame selection (`stride`, `start`, `max_frames`).

    Subclasses implement `iter_frames`, which yields `Frame` objects lazily. Iterating the source itself yields
    the PIL images only. A source can be iterated several times; each pass decodes again.
    """

    def __init__(
        self,
        stride: int = 1,
        start: int = 0,
        max_frames: int | None = None,
        max_frame_pixels: int = DEFAULT_MAX_FRAME_PIXELS,
    ) -> None:
        _check_selection(stride, start, max_frames)
        if isinstance(max_frame_pixels, bool) or not isinstance(max_frame_pixels, int) or max_frame_pixels < 1:
            raise ValueError(f"`max_frame_pixels` must be an integer >= 1, got {max_frame_pixels!r}.")
        self.stride = stride
        self.start = start
        self.max_frames = max_frames
        self.max_frame_pixels = max_frame_pixels
        self.frame_reducer: FrameReducer | None = None

    def reduce_frames(self, reducer: FrameReducer | None) -> None:
        """Shrink every frame with ``reducer`` where it is decoded (a live source: in its decoding thread, before the
        frame is queued), so that memory follows the model's input size, not the source's resolution."""
        self.frame_reducer = reducer

    def _reduced(self, image: Image.Image) -> Image.Image:
        return image if self.frame_reducer is None else self.frame_reducer(image)

    def _carry_limits(self, other: FrameSource) -> FrameSource:
        """``other`` (the rest of this selection, `after`) with this source's frame-size limit and reducer."""
        other.max_frame_pixels = self.max_frame_pixels
        other.reduce_frames(self.frame_reducer)
        return other

    def iter_frames(self) -> Iterator[Frame]:
        raise NotImplementedError

    def __iter__(self) -> Iterator[Image.Image]:
        for frame in self.iter_frames():
            yield frame.image

    @property
    def num_frames(self) -> int | None:
        """Number of frames the selection will yield, or `None` when the source does not know it in advance."""
        return None

    def _selected_count(self, total: int) -> int:
        count = max(0, -(-(total - self.start) // self.stride))  # ceil((total - start) / stride), >= 0
        return count if self.max_frames is None else min(count, self.max_frames)

    def request_stop(self) -> None:
        """End an iteration that may be waiting for its next frame (a live source), from any thread or a signal
        handler. A file source reads its next frame without waiting: the consumer's stop is enough, nothing to do."""

    def after(self, index: int, done: int) -> FrameSource | None:
        """The rest of this selection once ``done`` frames were taken, the last at source index ``index``.

        Used to resume an interrupted run: the result yields the frames this source would have yielded next
        (``None`` when there are none). The base version decodes and drops the frames up to ``index``.
        """
        remaining = None if self.max_frames is None else self.max_frames - done
        if remaining is not None and remaining <= 0:
            return None
        return self._carry_limits(_FramesAfter(self, index, done, remaining))


class _FramesAfter(FrameSource):
    """The frames of ``source`` whose index is above ``index``, at most ``max_frames`` (see `FrameSource.after`)."""

    def __init__(self, source: FrameSource, index: int, done: int, max_frames: int | None) -> None:
        super().__init__(max_frames=max_frames)
        self.source = source
        self.index = index
        self.done = done
        self.on_error = getattr(source, "on_error", "raise")

    def request_stop(self) -> None:
        self.source.request_stop()

    def reduce_frames(self, reducer: FrameReducer | None) -> None:
        super().reduce_frames(reducer)
        self.source.reduce_frames(reducer)  # the frames are decoded by the wrapped source

    @property
    def num_frames(self) -> int | None:
        total = self.source.num_frames
        return None if total is None else max(0, total - self.done)

    def iter_frames(self) -> Iterator[Frame]:
        yielded = 0
        for frame in self.source.iter_frames():
            if frame.index <= self.index:
                continue
            if self.max_frames is not None and yielded >= self.max_frames:
                return
            yielded += 1
            yield frame


__all__ = [
    "DEFAULT_MAX_FRAME_PIXELS",
    "Frame",
    "FrameReducer",
    "FrameSource",
    "FrameTooLarge",
    "check_frame_size",
    "natural_sort_key",
]
