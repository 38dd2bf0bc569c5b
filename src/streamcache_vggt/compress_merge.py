"""Compressor ``"merge"``: every token that leaves the cache is fused into its nearest retained token."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from .compress_base import COMPRESSORS, Compressor

if TYPE_CHECKING:
    from .configuration_streamvggt import StreamCacheConfig


@COMPRESSORS.register("merge")
@dataclass
class MergeCompressor(Compressor):
    """Keep the top ``B_l`` tokens; merge all others (head-averaged key cosine, mass-weighted fusion).

    Parameters
    ----------
    merge_into_protected : bool, default False
        Whether protected tokens (frame 0, anchors) may absorb merged tokens.
    """

    merge_into_protected: bool = False

    @classmethod
    def from_cache_config(cls, cache_config: StreamCacheConfig) -> "MergeCompressor":
        return cls(merge_into_protected=cache_config.merge_into_protected)

    def merge_count(self, num_out: int) -> int:
        return num_out


__all__ = ["MergeCompressor"]
