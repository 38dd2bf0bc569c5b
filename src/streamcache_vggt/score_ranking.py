"""`TokenRanker`: the ranking pipeline of cache compression, from raw FFN scores to one ranking per layer.

Per global layer and step (`docs/cache.md`, "Scores"): the scorer enhances the new tokens' raw FFN-residual scores
(``ffn``: unchanged, ``clces``: cross-layer rank consistency), patch scores are smoothed on the patch grid, the old
tokens are scored by key diversity, and the two sets are min-max normalised and weighted by ``beta`` into one hybrid
ranking with protected tokens at ``+inf``. The camera caches rank by key diversity alone.

Shape symbols: ``B`` streams, ``H`` heads, ``T`` stored tokens of a layer, ``D`` head dim, ``N`` new tokens of the
step (``S`` frames of ``P`` tokens).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch

from .score_base import SCORERS, ScoringContext, TokenScorer, hybrid_ranking, key_diversity, smooth_patch_scores

if TYPE_CHECKING:
    from .configuration_streamvggt import StreamCacheConfig


@dataclass
class TokenRanker:
    """Ranks the stored and new tokens of a cache layer for the compressors (higher = keep).

    Parameters
    ----------
    scorer : TokenScorer
        Enhances the new tokens' raw scores (``SCORERS`` by name in the cache config).
    spatial_alpha : float, default 0.5
        Weight of the 3x3 binomial smoothing of patch scores.
    hybrid_beta : float, default 0.5
        Weight of the new tokens' scores against the old tokens' key diversity.
    """

    scorer: TokenScorer
    spatial_alpha: float = 0.5
    hybrid_beta: float = 0.5
    _context: ScoringContext | None = field(default=None, init=False, repr=False, compare=False)
    _grid: tuple[int, int] = field(default=(0, 0), init=False, repr=False, compare=False)
    _patch_start_idx: int = field(default=0, init=False, repr=False, compare=False)

    @classmethod
    def from_cache_config(cls, cache_config: StreamCacheConfig) -> "TokenRanker":
        return cls(
            scorer=SCORERS.from_cache_config(cache_config.scorer, cache_config),
            spatial_alpha=cache_config.spatial_alpha,
            hybrid_beta=cache_config.hybrid_beta,
        )

    def begin_step(self, tokens_per_frame: int, grid_size: tuple[int, int], patch_start_idx: int) -> None:
        """Start a step: the scorer's cross-layer context is reset (nothing is remembered across frames)."""
        self._context = ScoringContext(layer_idx=0, tokens_per_frame=tokens_per_frame)
        self._grid, self._patch_start_idx = grid_size, patch_start_idx

    def end_step(self) -> None:
        self._context = None

    def new_token_scores(self, layer_idx: int, raw_scores: torch.Tensor) -> torch.Tensor:
        """Enhanced, smoothed scores ``[B, N]`` of this step's tokens from their raw FFN scores ``[B, N]``.

        Called once per global layer in layer order (the scorer's context accumulates over the layers of a step).
        """
        context = self._context
        if context is None:
            raise RuntimeError("TokenRanker.new_token_scores called outside a step (call begin_step first)")
        context.layer_idx = layer_idx
        batch, num_new = raw_scores.shape
        raw = raw_scores.float().view(batch, num_new // context.tokens_per_frame, context.tokens_per_frame)
        enhanced = self.scorer.enhance(raw, context)
        smoothed = smooth_patch_scores(enhanced, self._grid, self._patch_start_idx, self.spatial_alpha)
        return smoothed.reshape(batch, num_new)

    def rank(
        self,
        keys: torch.Tensor,
        protected: torch.Tensor,
        new_scores: torch.Tensor,
        is_new: torch.Tensor,
        valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Hybrid ranking ``[B, T]`` of a layer's slots; protected tokens at ``+inf``, unfilled slots at ``-inf``.

        Parameters
        ----------
        keys : torch.Tensor
            ``[B, H, T, D]`` the slots (stored tokens and this step's new ones).
        protected : torch.Tensor
            ``[B, T]`` bool.
        new_scores : torch.Tensor
            ``[B, T]`` the new tokens' scores from `new_token_scores` at their slots (anything elsewhere).
        is_new : torch.Tensor
            ``[1 or B, T]`` bool: the slots of this step's tokens.
        valid : torch.Tensor, optional
            ``[1 or B, T]`` bool: the filled slots (static shapes); `None` when all ``T`` slots are filled.
        """
        is_new = is_new.expand_as(protected)
        excluded = protected if valid is None else protected | ~valid
        diversity = key_diversity(keys, ~is_new & ~excluded)
        ranking = hybrid_ranking(new_scores, diversity, is_new, excluded, self.hybrid_beta)
        return ranking if valid is None else torch.where(valid, ranking, float("-inf"))

    @property
    def ranks_by_keys(self) -> bool:
        """Whether the scorer ranks from the stored keys alone (`key_diversity`), reading no FFN score."""
        return self.scorer.ranks_by_keys

    @property
    def reads_previous_layer_scores(self) -> bool:
        """Whether the scorer ranks a layer's new tokens by the previous layer's FFN scores (`repr_shift`)."""
        return self.scorer.reads_previous_layer_scores

    def rank_keys(
        self,
        keys: torch.Tensor,
        protected: torch.Tensor,
        per_head: bool,
        new_scores: torch.Tensor | None = None,
        is_new: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The key-based scorer's ranking (``[B, H, T]`` per head, else ``[B, T]``) and the layer's score;
        ``new_scores [B, T]`` at the slots ``is_new`` are the previous layer's scores of the new tokens, for a scorer
        that reads them."""
        return self.scorer.rank_keys(keys, protected, per_head, new_scores, is_new)

    @staticmethod
    def rank_by_diversity(
        keys: torch.Tensor, protected: torch.Tensor, valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Key-diversity ranking ``[B, T]`` of stored tokens (camera caches); protected tokens at ``+inf``, unfilled
        slots at ``-inf``."""
        excluded = protected if valid is None else protected | ~valid
        diversity = key_diversity(keys, ~excluded)
        ranking = torch.where(protected, torch.full_like(diversity, float("inf")), diversity)
        return ranking if valid is None else torch.where(valid, ranking, float("-inf"))


__all__ = ["TokenRanker"]
