"""Compressor ``"evict"`` (OVGGT-style): tokens that leave the cache are deleted."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .compress_base import COMPRESSORS, Compressor


@COMPRESSORS.register("evict")
@dataclass
class EvictCompressor(Compressor):
    """Keep the top ``B_l`` tokens by ranking score; evict the rest (per head too: `Compressor.compress_per_head`)."""

    selects_per_head = True

    def merge_count(self, num_out: Any) -> Any:
        return 0


__all__ = ["EvictCompressor"]
