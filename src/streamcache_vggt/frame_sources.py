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

Frames larger than ``max_frame_pixels`` are refused before they are decoded, and a source's frames can be shrunk to the
model's input size where they are decoded (`FrameSource.reduce_frames`). The base class is in `frame_source_base`,
the video source in `frame_video`, the glob walk in `frame_globs`.
"""

from __future__ import annotations

import glob as globlib
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from PIL import Image, UnidentifiedImageError

from .frame_globs import glob_files, once_each
from .frame_source_base import (
    DEFAULT_MAX_FRAME_PIXELS,
    Frame,
    FrameReducer,
    FrameSource,
    check_frame_size,
    natural_sort_key,
)
from .frame_video import VideoFrameSource, import_av

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".ts", ".gif")
ON_ERROR_CHOICES = ("raise", "skip")

# What PIL raises for unreadable, truncated or non-image files.
_IMAGE_ERRORS = (OSError, UnidentifiedImageError, SyntaxError, ValueError, Image.DecompressionBombError)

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
        max_frame_pixels: int = DEFAULT_MAX_FRAME_PIXELS,
    ) -> None:
        super().__init__(stride=stride, start=start, max_frames=max_frames, max_frame_pixels=max_frame_pixels)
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
        rest = ImageFilesFrameSource(self.paths, self.stride, start, remaining, self.on_error, self.description)
        return self._carry_limits(rest)

    def iter_frames(self) -> Iterator[Frame]:
        selected = range(self.start, len(self.paths), self.stride)
        if self.max_frames is not None:
            selected = selected[: self.max_frames]
        yielded = 0
        for index in selected:
            path = self.paths[index]
            try:
                with Image.open(path) as image:
                    # The header gives the size: a huge image is refused before its pixels are decoded.
                    check_frame_size(image.width, image.height, self.max_frame_pixels, f"image {str(path)!r}")
                    # Force the full decode here, so that truncated files fail now and under their name.
                    image.load()
                    image = self._reduced(image)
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
        max_frame_pixels: int = DEFAULT_MAX_FRAME_PIXELS,
    ) -> None:
        folder = Path(folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"Image folder {str(folder)!r} does not exist or is not a directory.")
        paths = _image_files_in(folder)
        if not paths:
            raise ValueError(
                f"No image files in folder {str(folder)!r} (looked for extensions {', '.join(IMAGE_EXTENSIONS)})."
            )
        super().__init__(
            paths, stride, start, max_frames, on_error, f"folder {str(folder)!r}", max_frame_pixels=max_frame_pixels
        )
        self.folder = folder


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
        max_frame_pixels: int = DEFAULT_MAX_FRAME_PIXELS,
    ) -> None:
        candidates = sorted(glob_files(os.path.expanduser(pattern)), key=lambda path: natural_sort_key(str(path)))
        matches = once_each([path for path in candidates if path.suffix.lower() in IMAGE_EXTENSIONS])
        if not matches:
            raise ValueError(
                f"The glob pattern {pattern!r} matches no image file (extensions {', '.join(IMAGE_EXTENSIONS)})."
            )
        super().__init__(
            matches, stride, start, max_frames, on_error, f"glob {pattern!r}", max_frame_pixels=max_frame_pixels
        )
        self.pattern = pattern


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
    max_frame_pixels: int = DEFAULT_MAX_FRAME_PIXELS,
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
    max_frame_pixels : int
        Frames of more pixels are refused before they are decoded (`DEFAULT_MAX_FRAME_PIXELS` admits 8K video): a
        video or a stream by the size it declares, an image by its header.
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
            return opener(source, stride, start, max_frames, max_frame_pixels=max_frame_pixels, **options)
    if options:
        raise ValueError(
            f"{', '.join(sorted(options))} apply to live sources ('-', a stream URL or a camera), not to {source!r}"
        )
    limit = max_frame_pixels
    if isinstance(source, FrameSource):
        if (stride, start, max_frames) != (1, 0, None):
            raise ValueError("Pass stride/start/max_frames when building the FrameSource, not to open_frame_source.")
        return source
    if isinstance(source, (list, tuple)):
        return ImageFilesFrameSource(source, stride, start, max_frames, on_error, max_frame_pixels=limit)
    if not isinstance(source, (str, os.PathLike)):
        raise ValueError(
            f"Unsupported frame source of type {type(source).__name__}; expected a path, a glob pattern, a list "
            "of paths or a FrameSource."
        )
    path = Path(source)
    if path.is_dir():
        return ImageFolderFrameSource(path, stride, start, max_frames, on_error, max_frame_pixels=limit)
    if path.is_file():
        if path.suffix.lower() in VIDEO_EXTENSIONS:
            return VideoFrameSource(path, stride, start, max_frames, max_frame_pixels=limit)
        description = f"file {str(path)!r}"
        return ImageFilesFrameSource([path], stride, start, max_frames, on_error, description, max_frame_pixels=limit)
    if isinstance(source, str) and globlib.has_magic(source):
        return GlobFrameSource(source, stride, start, max_frames, on_error, max_frame_pixels=limit)
    hint = "" if _SOURCE_OPENERS else " (live sources, such as '-' or a stream URL, need the streamcache_vggt package)"
    raise FileNotFoundError(
        f"Frame source {str(source)!r} is neither an existing file or folder nor a glob pattern{hint}."
    )


__all__ = [
    "DEFAULT_MAX_FRAME_PIXELS",
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
    "Frame",
    "FrameReducer",
    "FrameSource",
    "GlobFrameSource",
    "ImageFilesFrameSource",
    "ImageFolderFrameSource",
    "VideoFrameSource",
    "check_frame_size",
    "glob_files",
    "import_av",
    "natural_sort_key",
    "open_frame_source",
    "register_source_opener",
]
