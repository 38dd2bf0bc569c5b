"""How a global layer chooses what it keeps without FFN scores, and what it holds (`token_identities`).

The default compression (`StreamVGGTCache.compress`) ranks a layer's tokens from the block's FFN scores, after the
new frame attended. Two kinds of policy need no FFN score: a scorer that ranks from the stored keys alone
(``key_diversity``) and a compressor that ranks by itself (``window``). They can therefore also run *before* the
new frame attends (``compression_order="before_attention"``, as the OVGGT and InfiniteVGGT codes do), and an
evicting one can keep a different set per head (``head_selection="per_head"``, `cache_layer_per_head`).
`docs/cache.md`, "Published policies", lists which policy uses which option.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from .cache_layer_growing import GrowingLayer
from .cache_layer_per_head import PerHeadLayer

if TYPE_CHECKING:
    from .cache_layers import StreamCacheLayer
    from .cache_prefix_anchors import CoverageAnchors
    from .compress_base import Compressor, TriageResult
    from .configuration_streamvggt import StreamCacheConfig
    from .score_ranking import TokenRanker


def check_selection_options(
    config: StreamCacheConfig, compressor: Compressor, ranker: TokenRanker, static_shapes: bool
) -> None:
    """Refuse combinations of the ordering and head-selection options that cannot run, before anything is built."""
    if config.compression_order == "before_attention" and not (ranker.ranks_by_keys or compressor.ranks_itself):
        raise ValueError(
            'compression_order="before_attention" ranks before the block has computed any FFN score, so it needs '
            f'scorer="key_diversity" or compressor="window"; got scorer={config.scorer!r}, '
            f"compressor={config.compressor!r}"
        )
    if config.head_selection == "per_head":
        if not compressor.selects_per_head:
            raise ValueError(
                'head_selection="per_head" keeps a different set per head, which only evicting compressors can do; '
                f'got compressor={config.compressor!r} (use "evict" or "window")'
            )
        if static_shapes:
            raise ValueError('head_selection="per_head" runs with eager storage only; expected static_shapes=False')
    if config.new_frame_keep_ratio < 1 and (
        config.compression_order != "after_attention" or config.head_selection != "per_head"
    ):
        raise ValueError(
            f"new_frame_keep_ratio={config.new_frame_keep_ratio} prunes a frame after it attended, in per-head "
            f'storage; expected compression_order="after_attention" and head_selection="per_head", got '
            f"{config.compression_order!r} and {config.head_selection!r}"
        )
    if config.camera_budget_allocation == "softmax" and static_shapes:
        raise ValueError(
            'camera_budget_allocation="softmax" runs with eager storage only; expected static_shapes=False'
        )


def own_buffer_layers(
    config: StreamCacheConfig, reservations: list[int], min_budget: int, tokens_per_frame: int
) -> list[StreamCacheLayer] | None:
    """The eager bounded layers of a policy that cannot use the shared pool, `None` for the others.

    Per-head selection needs per-head identities (`PerHeadLayer`; only such a policy pays for them: shared selection
    keeps the pool). Compressing before attention needs the survivors where the block reads them, the filled
    prefix of own buffers (`GrowingLayer` keeps them at the front; a pooled layer keeps them at the end).
    """
    if config.head_selection == "per_head":
        return [PerHeadLayer(capacity, min_budget, tokens_per_frame) for capacity in reservations]
    if config.compression_order == "before_attention":
        return [GrowingLayer(capacity, min_budget) for capacity in reservations]
    return None


def prefix_length(
    config: StreamCacheConfig, frame_index: int, tokens_per_frame: int, anchors: CoverageAnchors | None = None
) -> int | None:
    """With ``protection="prefix"``, the protected prefix for stream frame ``frame_index``: frame 0's ``P`` tokens
    plus ``int(n * P * prefix_anchor_keep_ratio)`` for the ``n`` history anchors registered so far (one every
    ``prefix_anchor_interval`` frames, from that frame on, or the coverage ``anchors``' count; at most
    ``prefix_max_anchors``); `None` otherwise."""
    if config.protection != "prefix":
        return None
    count = history_anchor_count(config, frame_index, anchors)
    return tokens_per_frame + int(count * tokens_per_frame * config.prefix_anchor_keep_ratio)


def history_anchor_count(config: StreamCacheConfig, frame_index: int, anchors: CoverageAnchors | None = None) -> int:
    """The history anchors registered before stream frame ``frame_index`` streams: the coverage ``anchors``' count,
    else the fixed-interval ones (one every ``prefix_anchor_interval`` frames from that frame on, at most
    ``prefix_max_anchors``; 0 without an interval)."""
    if anchors is not None:
        return anchors.registered
    interval = config.prefix_anchor_interval
    return min(frame_index // interval, config.prefix_max_anchors) if interval > 0 else 0


def check_frames_per_step(config: StreamCacheConfig, frames: int) -> None:
    """Compressing before attention streams one frame per call: its compacted cache keeps no frame-causal order
    among a step's frames."""
    if config.compression_order == "before_attention" and frames != 1:
        raise ValueError(
            'compression_order="before_attention" streams one frame per call (its compressed cache has no '
            f"frame-causal order among a step's frames), got {frames}"
        )


def compress_without_ffn_scores(
    layer: StreamCacheLayer,
    compressor: Compressor,
    ranker: TokenRanker,
    budget: int | torch.Tensor,
    prefix: int | None = None,
    new_scores: torch.Tensor | None = None,
) -> tuple[TriageResult | None, torch.Tensor | None]:
    """Bring ``layer`` back to ``budget``, ranked by its keys or by the compressor itself; per head where the layer
    keeps per-head sets (`PerHeadLayer`, built only for ``head_selection="per_head"``).

    ``prefix`` (``protection="prefix"``) protects the first slots in cache order instead of the flagged tokens; a
    budget at or below the protected count keeps the protected tokens only. ``new_scores [B, extent]`` are the
    previous layer's scores of this step's tokens at their slots (``repr_shift``). Returns the triage (`None` when
    nothing left) and the layer's score for the budget allocation (`None` when the layer did not rank).
    """
    stored = layer.filled
    if isinstance(stored, int) and isinstance(budget, int) and stored <= budget:
        return None, None
    if compressor.ranks_itself:
        return compressor.compress_unranked(layer, budget), None
    extent = layer.extent
    keys, protected = layer.keys[:, :, :extent], layer.meta.protected[:, :extent]
    if prefix is not None:
        protected = (torch.arange(extent, device=keys.device) < prefix).unsqueeze(0).expand_as(protected)
    protected_count = int(protected[0].sum())
    if isinstance(budget, int) and budget <= protected_count:  # no room for a candidate: keep what is protected
        only_protected = torch.where(protected, float("inf"), 0.0)
        return compressor.compress(layer, only_protected, protected_count), None
    is_new = layer.new_slots().expand_as(protected) if new_scores is not None else None
    ranking, layer_score = ranker.rank_keys(keys, protected, isinstance(layer, PerHeadLayer), new_scores, is_new)
    if ranking.dim() == 3:
        if not isinstance(layer, PerHeadLayer) or not isinstance(budget, int):
            raise RuntimeError("per-head selection needs eager per-head storage (StreamVGGTCache builds it)")
        return compressor.compress_per_head(layer, ranking, budget), layer_score
    return compressor.compress(layer, ranking, budget), layer_score


def keep_top_new_tokens(layer: StreamCacheLayer, importance: torch.Tensor, keep_ratio: float) -> torch.Tensor:
    """OVGGT's intra-frame pruning (``layers/attention.py: intra_frame_prune``): of the step's ``n`` new tokens keep
    the top ``max(int(n * keep_ratio), 1)`` by ``importance [B, n]``, in frame order (every old token stays);
    returns their importance ``[B, kept]``, the new tokens' scores of the compression that follows."""
    batch, count = importance.shape
    keep = max(int(count * keep_ratio), 1)
    if keep >= count:
        return importance
    kept = importance.argsort(dim=-1, descending=True, stable=True)[:, :keep].sort(dim=-1).values  # [B, keep]
    chosen = torch.zeros_like(importance, dtype=torch.bool).scatter_(1, kept, True)
    slots = ~layer.new_slots().expand(batch, -1) | (layer.place_new(chosen.float()) > 0)
    layer.keep_slots(slots, int(layer.filled) - (count - keep))
    layer.keep_new_tokens(keep)
    return importance.gather(1, kept)


def token_identities(
    layer: StreamCacheLayer, tokens_per_frame: int | None, num_streams: int | None, num_heads: int
) -> torch.Tensor:
    """``[B, heads, N]`` int64 ``frame * tokens_per_frame + token`` of every token ``layer`` stores, in cache order.

    With shared selection every head holds the same tokens (the metadata's, expanded over the heads); a per-head layer
    reports each head's own. A merged token carries its target's identity. Works for every storage strategy (a pooled
    segment is read where it lies, a static window up to its stored count); empty before the first frame.
    """
    if not layer.is_initialized or tokens_per_frame is None:
        return torch.empty(num_streams or 0, num_heads, 0, dtype=torch.long)
    if isinstance(layer, PerHeadLayer):
        return layer.token_identities().clone()
    held = layer.export_tokens()
    if held is None:
        return torch.empty(num_streams or 0, num_heads, 0, dtype=torch.long)
    keys, _, meta = held
    identities = meta.frame.long() * tokens_per_frame + meta.token.long()  # [B, N]
    return identities.unsqueeze(1).expand(-1, keys.shape[1], -1).clone()


__all__ = [
    "check_frames_per_step",
    "keep_top_new_tokens",
    "check_selection_options",
    "compress_without_ffn_scores",
    "history_anchor_count",
    "own_buffer_layers",
    "prefix_length",
    "token_identities",
]
