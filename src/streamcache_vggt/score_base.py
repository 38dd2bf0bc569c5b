"""Token scoring for cache compression: the scorer interface and the scoring steps shared by every policy.

Order of operations per global layer and frame (`docs/cache.md`): raw FFN-residual score -> scorer enhancement
(``ffn``: identity, ``clces``: cross-layer rank consistency) -> 3x3 binomial spatial smoothing of patch scores ->
hybrid ranking against the key diversity of stored tokens -> protection (``+inf``) -> triage. `score_ranking`
chains these steps (`TokenRanker`); every function here is pure and vectorised. Shapes: ``B`` streams, ``S`` new
frames, ``P`` tokens per frame, ``T`` stored tokens, ``H`` heads, ``D`` head dim.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, TypeVar

import torch
import torch.nn.functional as F

from .registry import Registry

if TYPE_CHECKING:
    from .configuration_streamvggt import StreamCacheConfig

SCORERS = Registry("scorer")
# Masses are scores; a zero score would make a token weightless in merging.
MIN_MASS = 1e-6


@dataclass
class ScoringContext:
    """What a scorer may look at for the current step of one layer.

    Attributes
    ----------
    layer_idx : int
        The global layer being compressed.
    tokens_per_frame : int
        ``P``.
    rank_history : list of torch.Tensor
        Normalised ranks ``[B, S, P]`` of the raw scores of the layers already processed in this step (reset every
        step: CLCES keeps no memory across frames).
    """

    layer_idx: int
    tokens_per_frame: int
    rank_history: list[torch.Tensor] = field(default_factory=list)


ScorerT = TypeVar("ScorerT", bound="TokenScorer")


class TokenScorer:
    """Interface: ``enhance(raw [B, S, P], context) -> [B, S, P]``, higher = keep.

    A scorer with parameters overrides `from_cache_config` to read them from the `StreamCacheConfig`. A scorer that
    ranks a layer's slots from its stored keys (`key_diversity`, `repr_shift`) sets `ranks_by_keys` and implements
    `rank_keys`; one that also reads the previous layer's FFN scores of the new tokens sets
    `reads_previous_layer_scores`.
    """

    #: Whether the ranking comes from the stored keys (`rank_keys`), not from this layer's FFN scores.
    ranks_by_keys: bool = False
    #: Whether `rank_keys` takes the previous layer's scores of the new tokens (``new_scores``, ``is_new``).
    reads_previous_layer_scores: bool = False

    @classmethod
    def from_cache_config(cls: type[ScorerT], cache_config: StreamCacheConfig) -> ScorerT:
        """The scorer configured by ``cache_config`` (the base class takes no parameters)."""
        return cls()

    def enhance(self, raw_scores: torch.Tensor, context: ScoringContext) -> torch.Tensor:
        raise NotImplementedError

    def rank_keys(
        self,
        keys: torch.Tensor,
        protected: torch.Tensor,
        per_head: bool,
        new_scores: torch.Tensor | None = None,
        is_new: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(ranking, layer_score)`` of a layer's slots from its keys ``[B, H, T, D]`` (scorers that set
        `ranks_by_keys`): the ranking ``[B, H, T]`` per head, else ``[B, T]``, protected slots at ``+inf``."""
        raise RuntimeError(f"scorer {type(self).__name__} does not rank by keys")


class KeyRankingScorer(TokenScorer):
    """A scorer that ranks a layer's slots from its stored keys (`rank_keys`), not from this layer's FFN scores:
    those pass through `enhance` unchanged (they only weigh merges, if a merging compressor is combined with it)."""

    ranks_by_keys = True

    def enhance(self, raw_scores: torch.Tensor, context: ScoringContext) -> torch.Tensor:
        return raw_scores


def normalised_ranks(scores: torch.Tensor) -> torch.Tensor:
    """Rank of every token within its frame (ascending, 0..P-1, by double argsort), divided by ``P - 1``."""
    tokens = scores.shape[-1]
    ranks = scores.argsort(dim=-1, stable=True).argsort(dim=-1, stable=True).to(torch.float32)
    return ranks / max(tokens - 1, 1)


# An explicit device: this module is imported lazily, possibly first while transformers builds a model under a
# `torch.device("meta")` context, which would otherwise make the constant a data-less meta tensor.
BINOMIAL_KERNEL = torch.tensor([[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]], device="cpu") / 16.0


def smooth_patch_scores(
    scores: torch.Tensor, grid_size: tuple[int, int], patch_start_idx: int, alpha: float
) -> torch.Tensor:
    """``alpha * smooth(s) + (1 - alpha) * s`` on the patch grid (3x3 binomial, zero padding), ``[B, S, P]``.

    Camera and register scores are left unchanged.
    """
    if alpha == 0:
        return scores
    batch, frames, tokens = scores.shape
    height, width = grid_size
    patches = scores[..., patch_start_idx:].reshape(batch * frames, 1, height, width)
    kernel = BINOMIAL_KERNEL.to(device=scores.device, dtype=scores.dtype).view(1, 1, 3, 3)
    smoothed = F.conv2d(patches, kernel, padding=1).view(batch, frames, height * width)
    mixed = alpha * smoothed + (1 - alpha) * scores[..., patch_start_idx:]
    return torch.cat([scores[..., :patch_start_idx], mixed], dim=-1)


def key_diversity(keys: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """Diversity ``d_i = mean_h (1 - cos(k_i^h, m_h))`` of stored tokens, ``m_h`` the mean normalised candidate key.

    Parameters
    ----------
    keys : torch.Tensor
        ``[B, H, T, D]`` stored keys.
    candidates : torch.Tensor
        ``[B, T]`` bool, the tokens that define the mean (the unprotected stored ones).

    Returns
    -------
    torch.Tensor
        ``[B, T]`` (meaningful on the candidates). Computed with norms and contractions only, so no normalised copy
        of the cache is materialised.
    """
    # Computed in float64 and rounded to 1e-9, so that mathematically equal diversities (two candidates are always
    # equidistant from their mean) tie exactly and the stable slot order decides, instead of float32 kernel noise
    # that changes with the batch size (streams must not influence each other's triage). MPS has no float64.
    dtype = torch.float32 if keys.device.type == "mps" else torch.float64
    keys_hp = keys.to(dtype)
    norms = torch.linalg.vector_norm(keys_hp, dim=-1).clamp_min(1e-12)  # [B, H, T]
    weights = candidates.to(dtype).unsqueeze(1) / norms  # 1/|k| on candidates, 0 elsewhere
    count = candidates.to(dtype).sum(-1).clamp_min(1.0).view(-1, 1, 1)
    mean_key = torch.einsum("bhtd,bht->bhd", keys_hp, weights) / count  # [B, H, D]
    mean_norm = torch.linalg.vector_norm(mean_key, dim=-1, keepdim=True).clamp_min(1e-12)  # [B, H, 1]
    cosine = torch.einsum("bhtd,bhd->bht", keys_hp, mean_key) / (norms * mean_norm)
    return torch.round((1.0 - cosine).mean(dim=1), decimals=9).float()


def min_max_normalise(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Min-max normalise ``values [B, T]`` over ``mask`` per stream, to [0, 1].

    A set of size 1 or with zero range normalises to 1, not 0 (a decision of `docs/cache.md`: a lone or uniform
    candidate set should not be ranked below everything else).
    """
    big = torch.finfo(values.dtype).max
    low = torch.where(mask, values, big).amin(dim=-1, keepdim=True)
    high = torch.where(mask, values, -big).amax(dim=-1, keepdim=True)
    span = high - low
    normalised = (values - low) / torch.where(span > 0, span, torch.ones_like(span))
    return torch.where(span > 0, normalised, torch.ones_like(values))


def hybrid_ranking(
    new_scores: torch.Tensor,
    diversity: torch.Tensor,
    is_new: torch.Tensor,
    protected: torch.Tensor,
    beta: float,
) -> torch.Tensor:
    """Ranking score ``r [B, T]``: ``beta * norm(s)`` for new tokens, ``(1 - beta) * norm(d)`` for old ones, and
    ``+inf`` for protected tokens (so top-k keeps them with no special case).

    Parameters
    ----------
    new_scores : torch.Tensor
        ``[B, T]`` enhanced, smoothed scores (meaningful where ``is_new``).
    diversity : torch.Tensor
        ``[B, T]`` key diversity (meaningful on old tokens).
    is_new, protected : torch.Tensor
        ``[B, T]`` bool: the tokens of the current step; the protected tokens.
    beta : float
        Weight of the new tokens' scores against the old tokens' diversity.
    """
    new_candidates = is_new & ~protected
    old_candidates = ~is_new & ~protected
    ranking = torch.where(
        is_new,
        beta * min_max_normalise(new_scores, new_candidates),
        (1 - beta) * min_max_normalise(diversity, old_candidates),
    )
    return torch.where(protected, torch.full_like(ranking, float("inf")), ranking)


__all__ = [
    "MIN_MASS",
    "SCORERS",
    "KeyRankingScorer",
    "ScoringContext",
    "TokenScorer",
    "hybrid_ranking",
    "key_diversity",
    "min_max_normalise",
    "normalised_ranks",
    "smooth_patch_scores",
]
