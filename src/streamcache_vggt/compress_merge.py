"""Compressor ``"merge"``: every token that leaves the cache is fused into its nearest retained token."""

from __future__ import annotations

from dataclasses import dataclass

from .compress_base import COMPRESSORS, Compressor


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

    def merge_count(self, num_out: int) -> int:
        return num_out


__all__ = ["MergeCompressor"]
