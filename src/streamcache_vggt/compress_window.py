"""Compressor ``"window"``: StreamingLLM's attention sink plus a recent window, the baseline every policy must beat.

A layer keeps its protected tokens (frame 0 — the sink — and any anchor tokens) and, in the rest of its budget, the
latest *whole* frames that fit: with ``n_p`` protected tokens and ``P`` tokens per frame, the ``floor((B_l - n_p) /
P)`` most recent frames. Nothing is scored: the ranking handed in is ignored and every token of an older frame is
evicted. The kept set is the same for every head (per-head selection changes nothing here).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from .compress_base import COMPRESSORS, Compressor, TriageResult

if TYPE_CHECKING:
    from .cache_protocols import CompressibleLayer


@COMPRESSORS.register("window")
@dataclass
class WindowCompressor(Compressor):
    """Keep the protected tokens and the latest whole frames that fit the budget; evict the rest."""

    #: The ranking is the frames' recency, not a score (`StreamVGGTCache` computes no ranking for it).
    ranks_itself = True
    selects_per_head = True

    def merge_count(self, num_out: Any) -> Any:
        return 0

    def compress(
        self, layer: CompressibleLayer, ranking: torch.Tensor, budget: int | torch.Tensor
    ) -> TriageResult | None:
        """The ranking handed in is ignored (see `compress_unranked`)."""
        return self.compress_unranked(layer, budget)

    def compress_unranked(self, layer: CompressibleLayer, budget: int | torch.Tensor) -> TriageResult | None:
        stored = layer.filled
        if isinstance(stored, int) and isinstance(budget, int) and stored <= budget:
            return None
        meta = layer.meta
        extent = layer.extent
        frames, tokens = meta.frame[:, :extent], meta.token[:, :extent]
        protected = meta.protected[:, :extent]
        valid = layer.valid_slots()
        filled = protected if valid is None else protected & valid
        protected_count = filled.sum(-1, keepdim=True)  # [B, 1]
        tokens_per_frame = tokens.amax() + 1  # every frame has all P tokens (token indices 0..P-1)
        room = torch.clamp(torch.as_tensor(budget, device=frames.device) - protected_count, min=0)
        kept_frames = room // tokens_per_frame
        # Recency: the newest frame ranks first; protected tokens above everything; unfilled slots below.
        recency = frames.double() * tokens_per_frame.double() + (tokens_per_frame - 1 - tokens).double()
        window_ranking = torch.where(protected, float("inf"), recency)
        if valid is not None:
            window_ranking = torch.where(valid, window_ranking, float("-inf"))
        fitted = protected_count + kept_frames * tokens_per_frame  # [B, 1]: the whole frames that fit
        if isinstance(budget, int) and not isinstance(stored, torch.Tensor):
            # Eager: one Python count for all streams (they hold the same frames and protected counts).
            return super().compress(layer, window_ranking, int(fitted.min()))
        return super().compress(layer, window_ranking, fitted.min().squeeze())


__all__ = ["WindowCompressor"]
