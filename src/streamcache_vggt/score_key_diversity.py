"""Scorer ``"key_diversity"`` (InfiniteVGGT): rank a layer's tokens by how unlike the mean key they are.

For the unprotected tokens of a layer (the candidates) and each head ``h``: normalise every key, take the mean
``m_h`` of the normalised candidate keys, and score ``s_i^h = k̂_i^h · m_h`` (the cosine to the mean, scaled by
``|m_h|``, which is the same for every token of the head, so the ranking is the cosine's). The tokens *least*
similar to the mean are kept: the ranking is ``-s``, per head with ``head_selection="per_head"``, averaged over the
heads otherwise. The layer's score for the budget allocation is the mean of ``s`` over the candidates, heads and
streams (InfiniteVGGT's ``avg_scores``: `docs/cache.md`, "Published policies").

The scorer reads only the stored keys, never the FFN scores, so it also ranks before the new frame attends
(``compression_order="before_attention"``). Computed in float32 as the upstream code does, so that the set kept at
the boundary is the upstream one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .score_base import SCORERS, KeyRankingScorer


def similarity_to_mean_key(keys: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """``s [B, H, T]``: each normalised key's dot product with its head's mean normalised candidate key.

    Parameters
    ----------
    keys : torch.Tensor
        ``[B, H, T, D]`` the layer's keys.
    candidates : torch.Tensor
        ``[B, T]`` bool, the tokens that define the mean (the unprotected filled slots).
    """
    normalised = F.normalize(keys.float(), p=2, dim=-1)
    weights = candidates.to(normalised.dtype).unsqueeze(1)  # [B, 1, T]
    count = weights.sum(-1, keepdim=True).clamp_min(1.0)  # [B, 1, 1]
    mean_key = torch.einsum("bhtd,bxt->bhd", normalised, weights) / count  # [B, H, D]
    return torch.einsum("bhtd,bhd->bht", normalised, mean_key)


def mean_candidate_similarity(similarity: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """The mean of ``similarity [B, H, T]`` over the candidates ``[B, T]`` of every head and stream (a 0-d tensor)."""
    weights = candidates.to(similarity.dtype).unsqueeze(1).expand_as(similarity)
    return (similarity * weights).sum() / weights.sum().clamp_min(1.0)


@SCORERS.register("key_diversity")
@dataclass
class KeyDiversityScorer(KeyRankingScorer):
    """Ranks stored tokens by the (negated) similarity of their keys to the mean key; see the module docstring."""

    def rank_keys(
        self,
        keys: torch.Tensor,
        protected: torch.Tensor,
        per_head: bool,
        new_scores: torch.Tensor | None = None,
        is_new: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(ranking, layer_score)``: ranking ``[B, H, T]`` (``per_head``) or ``[B, T]``, higher = keep, protected
        tokens at ``+inf``; the layer's mean candidate similarity (a 0-d tensor). The keys alone decide: the new
        tokens' scores are not read."""
        candidates = ~protected
        similarity = similarity_to_mean_key(keys, candidates)
        layer_score = mean_candidate_similarity(similarity, candidates)
        ranking = -similarity if per_head else -similarity.mean(dim=1)
        shield = protected.unsqueeze(1) if per_head else protected
        return torch.where(shield, float("inf"), ranking), layer_score


__all__ = ["KeyDiversityScorer", "mean_candidate_similarity", "similarity_to_mean_key"]
