"""Lazy frame sources: video files, image folders, glob patterns and lists of image paths.

Every source yields PIL images one at a time, so a long video never sits in memory. Images keep their PIL mode
(RGBA, L, P, and ``I;16`` for 16-bit files, ...): the image processor converts them the way the official VGGT
preprocessing does, and reads 16-bit images at their real depth (scaled by 65535, not clipped at 255).

Frame selection is the same everywhere: the frames with source index ``start, start + stride, start + 2 * stride,
...``, at most ``max_frames`` of them. For image lists the index is the position in the (naturally sorted) file list;
for videos it is the decoded frame number.

Example
-------
>>> source = open_frame_source("scene.mp4", stride=2, max_frames=100)
>>> for frame in source.iter_frames():
...     frame.index, frame.name, frame.timestamp, frame.image.size
"""

from __future__ import annotations

import fnmatch
import glob as globlib
import logging
import os
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from PIL import Image, UnidentifiedImageError

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".ts", ".gif")
ON_ERROR_CHOICES = ("raise", "skip")

# What PIL raises for unreadable, truncated or non-image files.
_IMAGE_ERRORS = (OSError, UnidentifiedImageError, SyntaxError, ValueError, Image.DecompressionBombError)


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

    def __init__(self, stride: int = 1, start: int = 0, max_frames: int | None = None) -> None:
        _check_selection(stride, start, max_frames)
        self.stride = stride
        self.start = start
        self.max_frames = max_frames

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
        return _FramesAfter(self, index, done, remaining)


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


class ImageFilesFrameSource(FrameSource):
    """Frames from an explicit, ordered list of image files (decoded one by one, when iterated).

    Parameters
    ----------
    paths : sequence of str or Path
        Image files, in frame order (used as given; no sorting or extension filter).
    stride, start, max_frames : int
        Frame selection over the list positions (see the module docstring).
    on_error : {"raise", "skip"}, default "raise"
        What to do with a missing, unreadable or corrupt file: raise a `ValueError` naming it, or log a warning
        naming it and continue. Skipped files still count as positions for the selection.
    description : str, optional
        How the list was obtained (for error messages).
    """

    def __init__(
        self,
        paths: Sequence[str | os.PathLike[str]],
        stride: int = 1,
        start: int = 0,
        max_frames: int | None = None,
        on_error: str = "raise",
        description: str | None = None,
    ) -> None:
        super().__init__(stride=stride, start=start, max_frames=max_frames)
        if on_error not in ON_ERROR_CHOICES:
            raise ValueError(f"`on_error` must be one of {ON_ERROR_CHOICES}, got {on_error!r}.")
        self.paths = [Path(path) for path in paths]
        self.on_error = on_error
        self.description = description or f"a list of {len(self.paths)} image paths"
        if not self.paths:
            raise ValueError(f"No image files in {self.description}.")
        if self.num_frames == 0:
            raise ValueError(
                f"No frame selected from {self.description}: {len(self.paths)} files, start={start}, stride={stride}."
            )

    @property
    def num_frames(self) -> int:
        """Number of selected files (skipped corrupt files included)."""
        return self._selected_count(len(self.paths))

    def after(self, index: int, done: int) -> FrameSource | None:
        """The rest of the selection after position ``index`` (no image before it is decoded again)."""
        remaining = None if self.max_frames is None else self.max_frames - done
        start = index + self.stride
        if (remaining is not None and remaining <= 0) or start >= len(self.paths):
            return None
        return ImageFilesFrameSource(self.paths, self.stride, start, remaining, self.on_error, self.description)

    def iter_frames(self) -> Iterator[Frame]:
        selected = range(self.start, len(self.paths), self.stride)
        if self.max_frames is not None:
            selected = selected[: self.max_frames]
        yielded = 0
        for index in selected:
            path = self.paths[index]
            try:
                with Image.open(path) as image:
                    # Force the full decode here, so that truncated files fail now and under their name.
                    image.load()
            except (FileNotFoundError, *_IMAGE_ERRORS) as error:
                message = f"Cannot read image {str(path)!r} (frame {index} of {self.description}): {error}"
                if self.on_error == "raise":
                    raise ValueError(message + " (pass on_error='skip' to skip unreadable images).") from error
                logger.warning(message + "; skipping it.")
                continue
            yielded += 1
            yield Frame(image=image, index=index, name=path.name)
        if yielded == 0:
            raise ValueError(f"None of the {len(selected)} selected images of {self.description} could be read.")


def _image_files_in(folder: Path) -> list[Path]:
    images = [path for path in folder.iterdir() if path.is_file() and path.suffix.lower() in IMAGE_EXTENSIONS]
    hidden = sorted(path.name for path in images if path.name.startswith("."))
    if hidden:  # hidden files are usually junk (macOS '._x.png' forks), but never skipped without a word
        shown = ", ".join(repr(name) for name in hidden[:10]) + (", ..." if len(hidden) > 10 else "")
        logger.warning(
            f"Skipping {len(hidden)} hidden image file(s) in folder {str(folder)!r} (names starting with '.'): "
            f"{shown}; rename them to use them."
        )
    files = [path for path in images if not path.name.startswith(".")]
    return sorted(files, key=lambda path: natural_sort_key(path.name))


class ImageFolderFrameSource(ImageFilesFrameSource):
    """Frames from the image files of one folder (not recursive; hidden files ignored), in natural order.

    Parameters
    ----------
    folder : str or Path
        Directory holding the frames; files with an extension in `IMAGE_EXTENSIONS` (any case) are used.
    stride, start, max_frames, on_error
        As for `ImageFilesFrameSource`.
    """

    def __init__(
        self,
        folder: str | os.PathLike[str],
        stride: int = 1,
        start: int = 0,
        max_frames: int | None = None,
        on_error: str = "raise",
    ) -> None:
        folder = Path(folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"Image folder {str(folder)!r} does not exist or is not a directory.")
        paths = _image_files_in(folder)
        if not paths:
            raise ValueError(
                f"No image files in folder {str(folder)!r} (looked for extensions {', '.join(IMAGE_EXTENSIONS)})."
            )
        super().__init__(paths, stride, start, max_frames, on_error, description=f"folder {str(folder)!r}")
        self.folder = folder


def _name_matches(pattern: str, name: str) -> bool:
    # As glob: a wildcard never matches a leading dot unless the pattern starts with one.
    if name.startswith(".") and not pattern.startswith("."):
        return False
    return fnmatch.fnmatchcase(name, pattern) if os.name != "nt" else fnmatch.fnmatch(name, pattern)


def _parts_match(patterns: Sequence[str], parts: Sequence[str]) -> bool:
    """Whether the path ``parts`` match the pattern segments (``**``: zero or more folders, not hidden ones)."""
    if not patterns:
        return not parts
    if patterns[0] == "**":
        if _parts_match(patterns[1:], parts):
            return True
        return bool(parts) and not parts[0].startswith(".") and _parts_match(patterns, parts[1:])
    return bool(parts) and _name_matches(patterns[0], parts[0]) and _parts_match(patterns[1:], parts[1:])


def glob_files(pattern: str) -> list[Path]:
    """The files matching ``pattern`` (``**`` recurses), following symbolic links to folders but never into a loop.

    `glob.glob` follows every link: a link ``loop -> ..`` lists a tree again at every depth, two self-links make
    the walk exponential. Here a folder is walked once (by its real path), and a link back to the folder holding it
    or to one of its parents is not followed.
    """
    segments = [segment for segment in re.split(r"[/\\]" if os.name == "nt" else "/", pattern) if segment]
    fixed = next((position for position, segment in enumerate(segments) if globlib.has_magic(segment)), len(segments))
    root = os.path.join(os.sep if os.path.isabs(pattern) else "", *segments[:fixed]) or os.curdir
    if fixed == len(segments):
        return [Path(root)] if os.path.isfile(root) else []
    patterns = segments[fixed:]
    if "**" not in patterns:  # no recursion: globbing cannot loop
        return [Path(match) for match in globlib.glob(pattern) if os.path.isfile(match)]
    found: list[Path] = []
    walked: set[str] = set()
    for folder, subfolders, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        walked.add(real)
        keep = []
        for name in subfolders:
            target = os.path.realpath(os.path.join(folder, name))
            looping = target == real or real.startswith(target.rstrip(os.sep) + os.sep)
            if not looping and target not in walked:
                walked.add(target)
                keep.append(name)
        subfolders[:] = keep
        relative = Path(os.path.relpath(folder, root)).parts if folder != root else ()
        found.extend(Path(folder, name) for name in files if _parts_match(patterns, (*relative, name)))
    return found


def _once_each(paths: Sequence[Path]) -> list[Path]:
    """``paths`` without the later names of a file already listed (a link to it, or the same file reached twice)."""
    seen: set[tuple[int, int]] = set()
    unique = []
    for path in paths:
        try:
            status = path.stat()
        except OSError:  # a dangling link: kept, so that reading it fails under its name
            unique.append(path)
            continue
        if (status.st_dev, status.st_ino) not in seen:
            seen.add((status.st_dev, status.st_ino))
            unique.append(path)
    return unique


class GlobFrameSource(ImageFilesFrameSource):
    """Frames from the image files matching a glob pattern (``**`` recurses), in natural order of their paths.

    Symbolic links to folders are followed but never into a loop, and a file reached twice (through a link) is
    read once (`glob_files`).

    Parameters
    ----------
    pattern : str
        A glob pattern such as ``"frames/*.jpg"``; matches without an image extension are ignored.
    stride, start, max_frames, on_error
        As for `ImageFilesFrameSource`.
    """

    def __init__(
        self,
        pattern: str,
        stride: int = 1,
        start: int = 0,
        max_frames: int | None = None,
        on_error: str = "raise",
    ) -> None:
        candidates = sorted(glob_files(os.path.expanduser(pattern)), key=lambda path: natural_sort_key(str(path)))
        matches = _once_each([path for path in candidates if path.suffix.lower() in IMAGE_EXTENSIONS])
        if not matches:
            raise ValueError(
                f"The glob pattern {pattern!r} matches no image file (extensions {', '.join(IMAGE_EXTENSIONS)})."
            )
        super().__init__(matches, stride, start, max_frames, on_error, description=f"glob {pattern!r}")
        self.pattern = pattern


def _import_av() -> Any:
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
    ) -> None:
        super().__init__(stride=stride, start=start, max_frames=max_frames)
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"Video file {str(self.path)!r} does not exist.")
        av = _import_av()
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

    @property
    def num_frames(self) -> int | None:
        """Selected frame count from the container's frame count, or `None` if the container does not store it."""
        return self._selected_count(self._stream_frames) if self._stream_frames > 0 else None

    def iter_frames(self) -> Iterator[Frame]:
        av = _import_av()
        yielded = 0
        decoded = 0
        try:
            with av.open(str(self.path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                for index, video_frame in enumerate(container.decode(stream)):
                    decoded = index + 1
                    if index < self.start or (index - self.start) % self.stride:
                        continue
                    yield Frame(
                        image=video_frame.to_image(),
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


#: Openers of other kinds of sources (the installed package's live sources): ``(claims, opener)`` pairs.
_SOURCE_OPENERS: list[tuple[Callable[[Any], bool], Callable[..., FrameSource]]] = []


def register_source_opener(claims: Callable[[Any], bool], opener: Callable[..., FrameSource]) -> None:
    """Let `open_frame_source` open the specs ``claims(spec)`` accepts with ``opener(spec, stride, start, max_frames,
    **options)`` (``options``: the keyword arguments `open_frame_source` does not know). Registering again replaces."""
    _SOURCE_OPENERS[:] = [(known, other) for known, other in _SOURCE_OPENERS if other is not opener]
    _SOURCE_OPENERS.append((claims, opener))


def open_frame_source(
    source: str | os.PathLike[str] | Sequence[str | os.PathLike[str]] | FrameSource,
    stride: int = 1,
    start: int = 0,
    max_frames: int | None = None,
    on_error: str = "raise",
    **options: Any,
) -> FrameSource:
    """Open any supported frame source: the one factory for files, folders, globs and live sources.

    Parameters
    ----------
    source : str, Path, sequence of paths, or FrameSource
        - a directory: its image files in natural order (`ImageFolderFrameSource`);
        - a string with glob characters (``*?[``) that is not an existing path: `GlobFrameSource`;
        - a file with a video extension (`VIDEO_EXTENSIONS`): `VideoFrameSource`;
        - another file: a single image;
        - a list/tuple of paths: `ImageFilesFrameSource`, in the given order;
        - a spec a registered opener claims (`register_source_opener`): with the installed package, ``"-"``, a stream
          URL or a capture device open as a `streamcache_vggt.live.LiveFrameSource`;
        - a `FrameSource`: returned as is (the selection arguments must then be left at their defaults).
    stride, start, max_frames : int
        Frame selection (see the module docstring).
    on_error : {"raise", "skip"}
        Handling of unreadable images in image lists (not used for videos, where a decode error always raises).
    **options
        Options of the registered opener (live sources: ``realtime``, ``stall_timeout``, ``start_timeout``, ...);
        an error for any other source.

    Returns
    -------
    FrameSource

    Raises
    ------
    FileNotFoundError
        If the path does not exist.
    ValueError
        If the source holds no (selected) frame, or is not readable.
    """
    for claims, opener in _SOURCE_OPENERS:
        if claims(source):
            return opener(source, stride, start, max_frames, **options)
    if options:
        raise ValueError(
            f"{', '.join(sorted(options))} apply to live sources ('-', a stream URL or a camera), not to {source!r}"
        )
    if isinstance(source, FrameSource):
        if (stride, start, max_frames) != (1, 0, None):
            raise ValueError("Pass stride/start/max_frames when building the FrameSource, not to open_frame_source.")
        return source
    if isinstance(source, (list, tuple)):
        return ImageFilesFrameSource(source, stride, start, max_frames, on_error)
    if not isinstance(source, (str, os.PathLike)):
        raise ValueError(
            f"Unsupported frame source of type {type(source).__name__}; expected a path, a glob pattern, a list "
            "of paths or a FrameSource."
        )
    path = Path(source)
    if path.is_dir():
        return ImageFolderFrameSource(path, stride, start, max_frames, on_error)
    if path.is_file():
        if path.suffix.lower() in VIDEO_EXTENSIONS:
            return VideoFrameSource(path, stride, start, max_frames)
        return ImageFilesFrameSource([path], stride, start, max_frames, on_error, description=f"file {str(path)!r}")
    if isinstance(source, str) and globlib.has_magic(source):
        return GlobFrameSource(source, stride, start, max_frames, on_error)
    hint = "" if _SOURCE_OPENERS else " (live sources, such as '-' or a stream URL, need the streamcache_vggt package)"
    raise FileNotFoundError(
        f"Frame source {str(source)!r} is neither an existing file or folder nor a glob pattern{hint}."
    )


__all__ = [
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
    "Frame",
    "FrameSource",
    "GlobFrameSource",
    "ImageFilesFrameSource",
    "ImageFolderFrameSource",
    "VideoFrameSource",
    "glob_files",
    "natural_sort_key",
    "open_frame_source",
    "register_source_opener",
]
