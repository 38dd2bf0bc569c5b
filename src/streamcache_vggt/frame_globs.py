"""Glob patterns matched by a walk that follows links to folders but never into a loop (`glob_files`), and a list
of paths without the second names of a file (`once_each`). `frame_sources.GlobFrameSource` uses both.
"""

from __future__ import annotations

import fnmatch
import glob as globlib
import os
import re
from collections.abc import Sequence
from pathlib import Path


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


def once_each(paths: Sequence[Path]) -> list[Path]:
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


__all__ = ["glob_files", "once_each"]
