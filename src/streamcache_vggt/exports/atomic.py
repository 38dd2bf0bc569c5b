"""Export files appear whole or not at all: each is written under a temporary name and renamed on success.

A failed write (a full disk, a quota, an interrupted process) must never leave a truncated file under the final name:
a 0-byte ``scene.glb`` or half a ``points.ply`` looks like an output, and a later ``--resume`` or a viewer would take
it for one. Every exporter writes through `atomic_write`: the data goes to ``<name>.tmp`` beside the target (same
folder, so the rename is atomic on POSIX and Windows), which replaces the target once it is closed; on an error the
temporary file is removed and the target is left as it was (absent, or the previous complete file). The ``.tmp``
name is the one `StreamingExport` recognises as an unfinished write of a run.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

TEMPORARY_SUFFIX = ".tmp"


def temporary_path(path: str | os.PathLike[str]) -> Path:
    """The temporary sibling ``<name>.tmp`` that `atomic_write` writes ``path`` through."""
    path = Path(path)
    return path.with_name(path.name + TEMPORARY_SUFFIX)


@contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb", **open_options: Any) -> Iterator[IO[Any]]:
    """Open ``path`` for writing so that it only appears once complete (see the module docstring).

    Parameters
    ----------
    path : str or Path
        The final file; its folder must exist.
    mode : {"wb", "w"}
        Binary or text.
    **open_options
        Passed to `open` (e.g. ``newline=""``).

    Yields
    ------
    file object
        Write to it; the target is replaced when the ``with`` block ends without an error.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"`mode` must be 'wb' or 'w', got {mode!r}.")
    target = Path(path)
    temporary = temporary_path(target)
    try:
        with open(temporary, mode, **open_options) as handle:
            yield handle
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """``Path(path).write_bytes(data)`` through `atomic_write`."""
    with atomic_write(path) as handle:
        handle.write(data)
    return Path(path)


def save_image_atomic(path: str | os.PathLike[str], image: Any, format: str = "PNG") -> Path:
    """Save a PIL image through `atomic_write` (the format is explicit: the temporary name has no image suffix)."""
    with atomic_write(path) as handle:
        image.save(handle, format=format)
    return Path(path)


__all__ = ["TEMPORARY_SUFFIX", "atomic_write", "save_image_atomic", "temporary_path", "write_bytes_atomic"]
