"""Scorer ``"ffn"``: the raw FFN-residual magnitude of each new token (OVGGT), unchanged."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .score_base import SCORERS, ScoringContext, TokenScorer


@SCORERS.register("ffn")
@dataclass
class FFNNormScorer(TokenScorer):
    """``s_i = ||ls2(MLP(norm2(h_i)))||_2`` as computed by the global block's own forward (no extra pass)."""

    def enhance(self, raw_scores: torch.Tensor, context: ScoringContext) -> torch.Tensor:
        return raw_scores


__all__ = ["FFNNormScorer"]
