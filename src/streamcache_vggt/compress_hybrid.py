"""Compressor ``"hybrid"``: Hierarchical Cache Compression (HCC) of StreamCacheVGGT — retain / merge / evict.

The top ``B_l`` tokens are retained; of the tokens that must leave, the best ``ceil(r_m * |out|)`` by ranking are
merged into retained tokens and the rest are evicted. ``merge_ratio = 0`` is exactly ``evict`` and
``merge_ratio = 1`` exactly ``merge`` (the same code paths run).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from .compress_base import COMPRESSORS, Compressor
from .compress_evict import EvictCompressor
from .compress_merge import MergeCompressor

if TYPE_CHECKING:
    from .configuration_streamvggt import StreamCacheConfig


@COMPRESSORS.register("hybrid")
@dataclass
class HybridCompressor(Compressor):
    """
    Parameters
    ----------
    merge_ratio : float, default 0.15
        Fraction of the tokens leaving the cache that are merged instead of evicted.
    merge : MergeCompressor
        The merging policy the merged share is routed to.
    evict : EvictCompressor
        The eviction policy the rest is routed to.
    """

    merge_ratio: float = 0.15
    merge: MergeCompressor = field(default_factory=MergeCompressor)
    evict: EvictCompressor = field(default_factory=EvictCompressor)

    def __post_init__(self) -> None:
        if not 0.0 <= self.merge_ratio <= 1.0:
            raise ValueError(f"merge_ratio must be in [0, 1], got {self.merge_ratio}")

    @classmethod
    def from_cache_config(cls, cache_config: StreamCacheConfig) -> "HybridCompressor":
        return cls(
            merge_ratio=cache_config.merge_ratio,
            merge=MergeCompressor.from_cache_config(cache_config),
            evict=EvictCompressor.from_cache_config(cache_config),
        )

    @property
    def merge_into_protected(self) -> bool:  # type: ignore[override]  # the base's class attribute, delegated here
        return self.merge.merge_into_protected

    def merge_count(self, num_out: int) -> int:
        merged = math.ceil(self.merge_ratio * num_out - 1e-9)
        return self.merge.merge_count(merged) + self.evict.merge_count(num_out - merged)


__all__ = ["HybridCompressor"]
