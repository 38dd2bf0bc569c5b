"""What the web demo streams: an uploaded video, a set of uploaded images, or the bundled demo sequence.

Uploads are linked (or copied) into the run's folder under their own names and opened with `open_frame_source`,
exactly as ``streamcache-vggt reconstruct`` opens its input, so a bad upload fails with the CLI's message (the run
folder is stripped from paths, so the message names the file as the user knows it). A file over the upload limit
(`DEFAULT_MAX_UPLOAD_BYTES`, ``--max-upload-size``) is refused.
"""

from __future__ import annotations

import functools
import os
import re
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..frame_sources import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, FrameSource, open_frame_source

DEMO_SEQUENCE_FRAMES = 32
DEMO_SEQUENCE_SEED = 0


class InputError(ValueError):
    """An upload or an option the demo cannot use; the message is shown in the page as it is."""


def _upload_name(path: Path) -> str:
    # Browsers may send names with folders (directory uploads); keep the file name only, never a path.
    name = Path(path).name
    if not name or name in (".", ".."):
        raise InputError(f"Cannot use an upload without a file name ({str(path)!r}).")
    return name


def user_message(error: BaseException, run_dir: str | os.PathLike[str]) -> str:
    """The error's message with the run folder removed from the paths it mentions."""
    text = str(error)
    for prefix in {str(Path(run_dir) / "input") + os.sep, str(Path(run_dir).resolve() / "input") + os.sep}:
        text = text.replace(prefix, "")
    return text


#: The largest upload the page takes (``--max-upload-size``): Gradio refuses a larger file before storing it
#: (``launch(max_file_size=...)``), and `open_uploads` refuses one it is handed (a page mounted elsewhere).
DEFAULT_MAX_UPLOAD_BYTES = 500 * 10**6
_SIZE_UNITS = {"": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "kib": 2**10, "mib": 2**20, "gib": 2**30}


def parse_size(text: str) -> int:
    """``"500MB"``, ``"2GiB"``, ``"1000000"`` -> bytes (decimal kB / MB / GB, binary KiB / MiB / GiB)."""
    match = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]+)?)\s*([A-Za-z]*)\s*", str(text))
    unit = match.group(2).lower() if match else ""
    if match is None or unit not in _SIZE_UNITS:
        raise ValueError(f"expected a size such as 500MB, 2GiB or a number of bytes, got {text!r}")
    size = int(float(match.group(1)) * _SIZE_UNITS[unit])
    if size < 1:
        raise ValueError(f"expected a size of at least 1 byte, got {text!r}")
    return size


def _place(upload: Path, target: Path) -> None:
    # A hard link where the file system allows it: the run reads the upload without storing it a second time.
    try:
        os.link(upload, target)
    except OSError:
        shutil.copyfile(upload, target)


def open_uploads(
    uploads: Sequence[str | os.PathLike[str]] | None,
    run_dir: str | os.PathLike[str],
    stride: int = 1,
    max_frames: int | None = None,
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
) -> tuple[FrameSource, list[str]]:
    """Link (or copy) the uploaded files into ``run_dir/input`` and open them as one frame source.

    One file: opened like the CLI's input (a video by its extension, else an image). Several files: images only,
    streamed in natural order of their names (like an image folder given to the CLI); files without an image
    extension are left out and named in the returned notes.

    Returns
    -------
    (FrameSource, list of str)
        The source and notes for the page (files left out).

    Raises
    ------
    InputError
        Nothing uploaded, a file over ``max_upload_bytes``, several videos, or a video among images.
    ValueError, FileNotFoundError
        From `open_frame_source` (unreadable video, no image, bad stride, ...), as the CLI raises them.
    """
    paths = [Path(upload) for upload in (uploads or [])]
    if not paths:
        raise InputError("Nothing to reconstruct: upload a video or a set of images, or choose the demo sequence.")
    names = [_upload_name(path) for path in paths]
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise InputError(f"Several uploads have the same file name ({', '.join(duplicates)}); rename them.")
    videos = [name for name in names if Path(name).suffix.lower() in VIDEO_EXTENSIONS]
    if len(paths) > 1 and videos:
        raise InputError(
            f"Upload either one video or a set of images, not both or several videos (got {len(paths)} files, "
            f"videos: {', '.join(videos)})."
        )
    sizes = [path.stat().st_size if path.is_file() else 0 for path in paths]
    too_large = [f"{name} ({size:,} bytes)" for name, size in zip(names, sizes) if size > max_upload_bytes]
    if too_large:
        raise InputError(
            f"Uploads are limited to {max_upload_bytes:,} bytes a file (--max-upload-size); too large: "
            f"{', '.join(too_large)}."
        )
    input_dir = Path(run_dir) / "input"
    input_dir.mkdir(parents=True, exist_ok=True)
    for path, name in zip(paths, names):
        _place(path, input_dir / name)
    if len(paths) == 1:
        return open_frame_source(input_dir / names[0], stride=stride, max_frames=max_frames), []
    ignored = sorted(name for name in names if Path(name).suffix.lower() not in IMAGE_EXTENSIONS)
    notes = [f"left out {len(ignored)} file(s) without an image extension: {', '.join(ignored)}"] if ignored else []
    return open_frame_source(input_dir, stride=stride, max_frames=max_frames), notes


@functools.lru_cache(maxsize=2)
def _render_demo_sequence(num_frames: int, height: int, width: int) -> np.ndarray:
    try:
        from ..eval.scene_renderer import make_sequence
    except ImportError as error:  # scipy
        raise ImportError(f"The demo sequence needs the renderer's dependencies ({error}): `pip install scipy`.")
    sequence = make_sequence(num_frames=num_frames, height=height, width=width, seed=DEMO_SEQUENCE_SEED)
    images = sequence.images
    images.setflags(write=False)
    return images


def demo_sequence_size(img_size: int, patch_size: int) -> tuple[int, int]:
    """``(height, width)`` to render the demo sequence at: the model's input width, a 4:3 frame in whole patches."""
    height = max(patch_size, int(round(img_size * 0.75 / patch_size)) * patch_size)
    return height, img_size


def demo_sequence(img_size: int, patch_size: int, num_frames: int = DEMO_SEQUENCE_FRAMES) -> np.ndarray:
    """The bundled demo sequence: ``[N, H, W, 3]`` ``uint8`` frames of a synthetic room, rendered on first use.

    Rendered with `eval.scene_renderer.make_sequence` (deterministic, seed 0) at the model's input size and kept in
    memory for the next runs.
    """
    height, width = demo_sequence_size(img_size, patch_size)
    return _render_demo_sequence(num_frames, height, width)


def open_demo_sequence(
    run_dir: str | os.PathLike[str],
    img_size: int,
    patch_size: int,
    stride: int = 1,
    max_frames: int | None = None,
    num_frames: int = DEMO_SEQUENCE_FRAMES,
) -> FrameSource:
    """The demo sequence as PNG files in ``run_dir/input`` (``demo_000000.png``, ...), opened like an image folder."""
    from PIL import Image

    input_dir = Path(run_dir) / "input"
    input_dir.mkdir(parents=True, exist_ok=True)
    for index, image in enumerate(demo_sequence(img_size, patch_size, num_frames)):
        Image.fromarray(image).save(input_dir / f"demo_{index:06d}.png", compress_level=1)
    return open_frame_source(input_dir, stride=stride, max_frames=max_frames)


__all__ = [
    "DEFAULT_MAX_UPLOAD_BYTES",
    "DEMO_SEQUENCE_FRAMES",
    "InputError",
    "demo_sequence",
    "demo_sequence_size",
    "open_demo_sequence",
    "open_uploads",
    "parse_size",
    "user_message",
]
