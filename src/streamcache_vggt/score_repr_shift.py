"""Scorer ``"repr_shift"`` (OVGGT's ``repr_shift_spatial``): new tokens by representation shift, old ones by keys.

Ranks before the new frame attends (``compression_order="before_attention"``), when the layer's own FFN has not run:
the new frame's tokens are scored by the *previous* global layer's representation shift of the same frame (the L2
norm of its FFN residual, patch scores blended with their 3x3 binomial smoothing by ``spatial_alpha``); the old
candidates by their key diversity ``1 - s`` averaged over the heads (``s`` as in `score_key_diversity`). Each set
is min-max normalised with OVGGT's ``(x - min) / (max - min + 1e-8)`` (a uniform set maps to 0), weighted by
``hybrid_beta`` (new) and ``1 - hybrid_beta`` (old), and one selection is shared by the heads. The layer's budget
score is the mean combined score of the candidates.

Where there is no previous layer (global layer 0) or no old candidate, the scorer falls back to the key-diversity
ranking, per head when the storage keeps per-head sets (``head_selection="per_head"``), with the mean similarity
as the budget score — as the upstream code does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from .score_base import SCORERS, KeyRankingScorer
from .score_key_diversity import KeyDiversityScorer, similarity_to_mean_key

if TYPE_CHECKING:
    from .configuration_streamvggt import StreamCacheConfig

#: OVGGT's min-max denominator guard.
MIN_MAX_EPS = 1e-8


def min_max_eps(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``(x - min) / (max - min + 1e-8)`` over ``mask`` per stream, ``values [B, T]`` (a uniform set maps to 0)."""
    big = torch.finfo(values.dtype).max
    low = torch.where(mask, values, big).amin(dim=-1, keepdim=True)
    high = torch.where(mask, values, -big).amax(dim=-1, keepdim=True)
    return (values - low) / (high - low + MIN_MAX_EPS)


@SCORERS.register("repr_shift")
@dataclass
class ReprShiftScorer(KeyRankingScorer):
    """See the module docstring; ``weight`` is the new tokens' weight (``hybrid_beta``, OVGGT's
    ``importance_weight``)."""

    weight: float = 0.5
    #: Ranks from the keys, with the previous layer's FFN scores for the new tokens (`StreamVGGTCache` hands them).
    reads_previous_layer_scores = True

    @classmethod
    def from_cache_config(cls, cache_config: StreamCacheConfig) -> "ReprShiftScorer":
        return cls(weight=cache_config.hybrid_beta)

    def rank_keys(
        self,
        keys: torch.Tensor,
        protected: torch.Tensor,
        per_head: bool,
        new_scores: torch.Tensor | None = None,
        is_new: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(ranking, layer_score)`` of a layer's slots (protected at ``+inf``): the hybrid ranking ``[B, T]`` when
        the previous layer's smoothed scores of the new tokens (``new_scores [B, T]`` at the slots ``is_new``) are
        given and old candidates exist, else the key-diversity fallback."""
        candidates = ~protected
        old = candidates if is_new is None else candidates & ~is_new
        if new_scores is None or is_new is None or not bool(old.any()):
            return KeyDiversityScorer().rank_keys(keys, protected, per_head)
        new = candidates & is_new
        diversity = (1.0 - similarity_to_mean_key(keys, candidates)).mean(dim=1)  # [B, T]
        combined = torch.where(
            is_new,
            self.weight * min_max_eps(new_scores.float(), new),
            (1.0 - self.weight) * min_max_eps(diversity, old),
        )
        weights = candidates.to(combined.dtype)
        layer_score = (combined * weights).sum() / weights.sum().clamp_min(1.0)
        return torch.where(protected, float("inf"), combined), layer_score


__all__ = ["MIN_MAX_EPS", "ReprShiftScorer", "min_max_eps"]
