"""`VideoFrameSource`: the frames of a video file, decoded lazily with PyAV, checked against the frame-size limit
before the first is decoded and shrunk as they are decoded (`FrameSource.reduce_frames`)."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .frame_source_base import DEFAULT_MAX_FRAME_PIXELS, Frame, FrameSource, check_frame_size

logger = logging.getLogger(__name__)


#: Decoded frames a frame-threaded decoder may hold at once, in bytes: it holds one frame per thread, so a video of
#: huge frames decodes with fewer threads (16 threads of 8K frames held 850 MB).
DECODER_FRAME_BYTES = 256 * 2**20


def decoder_threads(width: int, height: int) -> int:
    """Decoder threads for frames of ``width`` x ``height`` (0: FFmpeg's choice, one a core, for ordinary sizes)."""
    frame_bytes = max(1, width * height * 3 // 2)  # a YUV 4:2:0 frame
    threads = DECODER_FRAME_BYTES // frame_bytes
    return 0 if threads >= (os.cpu_count() or 1) else max(1, threads)


def import_av() -> Any:
    try:
        import av
    except ImportError as error:
        raise ImportError(
            "Reading video files needs PyAV, which is not installed. Install it with `pip install av`, or extract "
            "the frames to an image folder and pass the folder instead."
        ) from error
    return av


class VideoFrameSource(FrameSource):
    """Frames of a video file, decoded lazily with PyAV (one decoded frame in memory at a time).

    Parameters
    ----------
    path : str or Path
        The video file (any container/codec FFmpeg reads); its first video stream is used.
    stride, start, max_frames : int
        Frame selection over decoded frame numbers (see the module docstring).

    Notes
    -----
    Frames before `start` are decoded and dropped rather than reached by seeking: container seeks land on key
    frames, so decoding from the beginning is the only frame-exact way. When fewer frames decode than the container
    announces (a truncated file), a warning gives both numbers.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        stride: int = 1,
        start: int = 0,
        max_frames: int | None = None,
        max_frame_pixels: int = DEFAULT_MAX_FRAME_PIXELS,
    ) -> None:
        super().__init__(stride=stride, start=start, max_frames=max_frames, max_frame_pixels=max_frame_pixels)
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"Video file {str(self.path)!r} does not exist.")
        av = import_av()
        # Open once now so that an unreadable file fails at construction, not in the middle of a pipeline.
        try:
            with av.open(str(self.path)) as container:
                if not container.streams.video:
                    raise ValueError(f"File {str(self.path)!r} has no video stream.")
                stream = container.streams.video[0]
                self._stream_frames = int(stream.frames or 0)  # 0 when the container does not say
                self.frame_size = (stream.codec_context.width, stream.codec_context.height)
        except av.error.FFmpegError as error:
            raise ValueError(f"Cannot open video {str(self.path)!r}: {error}") from error
        check_frame_size(self.frame_size[0], self.frame_size[1], max_frame_pixels, f"video {str(self.path)!r}")

    @property
    def num_frames(self) -> int | None:
        """Selected frame count from the container's frame count, or `None` if the container does not store it."""
        return self._selected_count(self._stream_frames) if self._stream_frames > 0 else None

    def iter_frames(self) -> Iterator[Frame]:
        av = import_av()
        yielded = 0
        decoded = 0
        name = str(self.path)
        try:
            with av.open(str(self.path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                stream.codec_context.thread_count = decoder_threads(*self.frame_size)
                for index, video_frame in enumerate(container.decode(stream)):
                    decoded = index + 1
                    # A stream may change its resolution: every frame is checked before it is converted.
                    check_frame_size(video_frame.width, video_frame.height, self.max_frame_pixels, f"video {name!r}")
                    if index < self.start or (index - self.start) % self.stride:
                        continue
                    yield Frame(
                        image=self._reduced(video_frame.to_image()),
                        index=index,
                        name=f"{self.path.stem}_{index:06d}",
                        timestamp=None if video_frame.time is None else float(video_frame.time),
                    )
                    yielded += 1
                    if self.max_frames is not None and yielded >= self.max_frames:
                        return
        except av.error.FFmpegError as error:
            message = f"Error while decoding video {str(self.path)!r} after {decoded} frames: {error}"
            raise ValueError(message) from error
        if 0 < decoded < self._stream_frames:
            # A truncated or damaged file: the decoder stops early without an error, so say it.
            logger.warning(
                f"Video {str(self.path)!r}: its container announces {self._stream_frames} frames but only {decoded} "
                f"could be decoded (the file may be truncated or damaged); the stream ends after frame {decoded - 1}."
            )
        if yielded == 0:
            raise ValueError(
                f"No frame selected from video {str(self.path)!r}: decoded {decoded} frames, start={self.start}, "
                f"stride={self.stride}."
            )


__all__ = ["DECODER_FRAME_BYTES", "VideoFrameSource", "decoder_threads", "import_av"]
