"""Output file names of frames: safe to write, and one per frame.

A frame's exports are named after its input (``img_0.png`` -> ``depth/img_0.npy``, ``colmap/images/img_0.png``).
Input names are not under our control: a file name may hold a newline or a tab (which would split a line of
COLMAP's ``images.txt``), other control characters, spaces, or start with a dot (a hidden file). `safe_file_stem`
replaces each such character by ``_``; distinct inputs can then meet on one name (``a\\nb.png`` and ``a\\tb.png``
both give ``a_b``), and `unique_file_stem` gives the later ones a numbered suffix (``a_b_2``), so no frame's files
overwrite another's. The records (``frames.jsonl``, ``poses.json``) keep each frame's original name.
"""

from __future__ import annotations

import unicodedata
from collections.abc import Iterable

#: Characters never written into a file name, besides control, format and separator characters (Unicode C*, Z*).
_RESERVED = frozenset('/\\<>:"|?*')


def _unsafe(character: str) -> bool:
    return character in _RESERVED or unicodedata.category(character)[0] in ("C", "Z")


def safe_file_stem(stem: str) -> str:
    """``stem`` with every unsafe character (control, whitespace, path separators, ``<>:"|?*``) and a leading dot
    replaced by ``_``; ``"frame"`` for an empty stem."""
    cleaned = "".join("_" if _unsafe(character) else character for character in stem)
    if cleaned.startswith("."):
        cleaned = "_" + cleaned[1:]
    return cleaned or "frame"


def unique_file_stem(stem: str, taken: set[str] | frozenset[str]) -> str:
    """``stem``, or ``stem_2``, ``stem_3``, ... (the first not in ``taken``)."""
    if stem not in taken:
        return stem
    number = 2
    while f"{stem}_{number}" in taken:
        number += 1
    return f"{stem}_{number}"


def unique_file_stems(stems: Iterable[str]) -> list[str]:
    """`safe_file_stem` of each stem, made unique in order with `unique_file_stem`."""
    taken: set[str] = set()
    unique = []
    for stem in stems:
        name = unique_file_stem(safe_file_stem(stem), taken)
        taken.add(name)
        unique.append(name)
    return unique


__all__ = ["safe_file_stem", "unique_file_stem", "unique_file_stems"]
