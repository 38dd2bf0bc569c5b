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

from .cache_layer_per_head import PerHeadLayer

if TYPE_CHECKING:
    from .cache_layers import StreamCacheLayer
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


def compress_without_ffn_scores(
    layer: StreamCacheLayer, compressor: Compressor, ranker: TokenRanker, budget: int | torch.Tensor, per_head: bool
) -> tuple[TriageResult | None, torch.Tensor | None]:
    """Bring ``layer`` back to ``budget``, ranked by its keys or by the compressor itself, per head if ``per_head``.

    Returns the triage (`None` when nothing left) and the layer's score for the budget allocation (`None` when the
    layer did not compress or the compressor ranked by itself).
    """
    stored = layer.filled
    if isinstance(stored, int) and isinstance(budget, int) and stored <= budget:
        return None, None
    if compressor.ranks_itself:
        return compressor.compress_unranked(layer, budget), None
    extent = layer.extent
    keys, protected = layer.keys[:, :, :extent], layer.meta.protected[:, :extent]
    ranking, layer_score = ranker.rank_keys(keys, protected, per_head)
    if per_head:
        if not isinstance(layer, PerHeadLayer) or not isinstance(budget, int):
            raise RuntimeError("per-head selection needs eager per-head storage (StreamVGGTCache builds it)")
        return compressor.compress_per_head(layer, ranking, budget), layer_score
    return compressor.compress(layer, ranking, budget), layer_score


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


__all__ = ["check_selection_options", "compress_without_ffn_scores", "token_identities"]
