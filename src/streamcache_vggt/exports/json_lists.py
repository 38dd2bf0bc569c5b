"""JSON documents with one entry per frame, written entry by entry (memory does not grow with the frames)."""

from __future__ import annotations

import json
import os
import textwrap
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from .atomic import atomic_write

_PLACEHOLDER = "__streamcache_frames__"


def write_json_with_frames(
    path: str | os.PathLike[str], head: Mapping[str, Any], frames: Iterable[Mapping[str, Any]], key: str = "frames"
) -> Path:
    """Write ``{**head, key: [*frames]}`` as ``json.dumps(..., indent=2)`` would, consuming ``frames`` lazily.

    The output is byte-identical to ``json.dumps(document, indent=2)``; only one frame entry is in memory at a time.
    """
    path = Path(path)
    text = json.dumps({**head, key: _PLACEHOLDER}, indent=2)
    before, after = text.split(json.dumps(_PLACEHOLDER), 1)
    with atomic_write(path, "w") as handle:  # never a half-written document
        handle.write(before)
        empty = True
        for frame in frames:
            handle.write(("[\n" if empty else ",\n") + textwrap.indent(json.dumps(frame, indent=2), "    "))
            empty = False
        handle.write("[]" if empty else "\n  ]")
        handle.write(after)
    return path


__all__ = ["write_json_with_frames"]
