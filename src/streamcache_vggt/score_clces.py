"""Scorer ``"clces"``: Cross-Layer Consistency-Enhanced Scoring (StreamCacheVGGT).

A token whose importance rank is stable across consecutive global layers is a reliable keep. For the current frame
and layer ``l``, with the window of the last ``W`` layers up to ``l``:
``Cons_i = max(0, 1 - sigma_i * sqrt(12))`` where ``sigma_i`` is the (unbiased) standard deviation of the token's
normalised rank over the window (``sqrt(12)`` rescales: a uniformly random rank has ``sigma = 1/sqrt(12)``), and
``s_hat_i = s_i * (1 + lambda * Cons_i)``. With fewer than two layers in the window there is no evidence and
``Cons = 0`` (a decision of `docs/cache.md`). ``lambda = 0`` reproduces ``"ffn"`` exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from .score_base import SCORERS, ScoringContext, TokenScorer, normalised_ranks

if TYPE_CHECKING:
    from .configuration_streamvggt import StreamCacheConfig


@SCORERS.register("clces")
@dataclass
class CLCESScorer(TokenScorer):
    """
    Parameters
    ----------
    window : int, default 5
        Number of layers (the current one included) over which rank consistency is measured.
    strength : float, default 0.5
        ``lambda``: how much a fully consistent token is boosted.
    """

    window: int = 5
    strength: float = 0.5

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"CLCES window must be >= 1, got {self.window}")
        if self.strength < 0:
            raise ValueError(f"CLCES strength (lambda) must be >= 0, got {self.strength}")

    @classmethod
    def from_cache_config(cls, cache_config: StreamCacheConfig) -> "CLCESScorer":
        return cls(window=cache_config.clces_window, strength=cache_config.clces_lambda)

    def enhance(self, raw_scores: torch.Tensor, context: ScoringContext) -> torch.Tensor:
        history = context.rank_history
        history.append(normalised_ranks(raw_scores))
        del history[: -self.window]  # keep only the window: memory is O(W * P) per step
        if self.strength == 0 or len(history) < 2:
            return raw_scores
        ranks = torch.stack(history)  # [W', B, S, P]
        sigma = ranks.std(dim=0, unbiased=True)
        consistency = (1.0 - sigma * math.sqrt(12.0)).clamp_min(0.0)
        return raw_scores * (1.0 + self.strength * consistency)


__all__ = ["CLCESScorer"]
