"""Attention recall: how much of the full-cache attention a compressor's cache would still hold.

A model-intrinsic fidelity measure, independent of the heads. The stream runs with the full (uncompressed) cache;
beside it, each compressor to study runs as a *shadow* cache that is fed exactly what the full-cache stream
produces (the same new keys / values and FFN scores, layer by layer, and the same head outputs for the anchor
decisions) and makes its own triage decisions on them — its decisions replayed on the full cache. At frame ``t`` and
global layer ``l`` the frame's queries attend over the full cache; with ``a[h, q, k]`` those attention weights
(softmax over every stored token plus the frame's own),

* ``recall = 1 - mean_{h,q} sum_{k dropped} a[h, q, k]`` — the share of the frame's attention mass on tokens the
  compressor kept (the frame's own tokens are always kept: attend, then compress);
* ``cache recall = mean_{h,q} (sum_{k kept, past} a) / (sum_{k past} a)`` — the same share of the mass that falls
  on the cache (earlier frames) only;
* ``retained recall``: as ``cache recall`` but counting merged tokens as dropped (only tokens still stored as
  themselves count) — what merging adds is the difference to ``cache recall``.

A token the compressor **merged** counts as kept as long as the token it was merged into is kept (its information
lives on in the target); an evicted token, or one merged into a token later evicted, is dropped. The merge target
is the retained token with the highest head-averaged key cosine (`docs/cache.md`, "Merging"), recomputed here from
the shadow layer's keys before the triage (the compressors do not report it). Both numbers are 1 when nothing is
dropped.

A policy that selects **per head**, compresses **before attention** (the ``infinitevggt`` / ``ovggt`` presets,
`docs/cache.md` "Published policies") or picks its tokens itself (``window``) only evicts, so its shadow needs no
ownership: what it keeps is what it stores,
read per head from its token identities (``cache.token_identities``). Its recall is measured where the policy's own
frame attends: for an after-attention policy on what the shadow holds before the step (as above), for a
before-attention one after the shadow's update, which compresses first — the set the frame would attend to.

Only the public streaming protocol of `StreamVGGTCache` (``check_step`` / ``begin_step`` / ``update`` /
``compress`` / ``end_step``), its ``compressor`` strategy object and forward hooks on the global blocks are used.

Shape symbols: ``B`` streams (1 here), ``H`` heads, ``P`` tokens per frame, ``T`` stored tokens, ``D`` head dim.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, cast

import torch

from ..cache_anchors import AnchorPolicy, AnchorState
from ..cache_streamvggt import StreamVGGTCache
from ..compress_base import MERGED, PROTECTED, RETAINED, Compressor
from ..configuration_streamvggt import StreamCacheConfig
from ..model_rope import RotaryPositionEmbedding2D

__all__ = ["AttentionRecall", "ShadowCache", "attention_weights"]

_DROPPED = -1


def attention_weights(query: torch.Tensor, rope, keys: torch.Tensor) -> torch.Tensor:
    """Softmax attention weights ``[B, H, N, T]`` of a global block from its normalised (pre-RoPE) queries
    ``[B, H, N, D]``, its ``(cos, sin)`` RoPE tables and every key it attends to ``[B, H, T, D]`` (SDPA's scale)."""
    if rope is not None:
        query = RotaryPositionEmbedding2D.rotate(query, *rope)
    logits = query.float() @ keys.float().transpose(-1, -2) / math.sqrt(query.shape[-1])
    return torch.softmax(logits, dim=-1)


class _RecordingCompressor:
    """Wraps a shadow cache's compressor: runs it unchanged and updates the shadow's token ownership."""

    def __init__(self, inner, shadow: "ShadowCache"):
        self.inner = inner
        self.shadow = shadow

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def compress(self, layer, ranking: torch.Tensor, budget: int):
        stored = layer.length
        ids = self.shadow.token_ids(layer.meta.frame[:, :stored], layer.meta.token[:, :stored])
        keys = layer.keys[:, :, :stored].float().clone()
        result = self.inner.compress(layer, ranking, budget)
        if result is not None:
            self.shadow.apply_triage(self.shadow.current_layer, ids, keys, result.labels)
        return result


@dataclass
class ShadowCache:
    """A compressor replayed on the full-cache stream: a real `StreamVGGTCache` plus token ownership.

    ``owner[l][id]`` is the id of the stored token that represents original token ``id`` of layer ``l`` (itself
    while it is stored, its merge target after a merge, ``-1`` once dropped); ids are ``frame * P + token``.
    """

    name: str
    cache: StreamVGGTCache
    cache_config: StreamCacheConfig
    policy: AnchorPolicy
    anchor_state: AnchorState | None = None
    owner: list[torch.Tensor] = field(default_factory=list)
    current_layer: int = 0
    tokens_per_frame: int = 0
    # Sums over frames of the per-layer recall / cache recall, and the number of frames measured.
    recall_sum: list[float] = field(default_factory=list)
    cache_recall_sum: list[float] = field(default_factory=list)
    retained_recall_sum: list[float] = field(default_factory=list)
    frames_measured: list[int] = field(default_factory=list)
    #: Kept tokens read from the shadow's token identities, per head (no ownership: the policy only evicts).
    by_identity: bool = False
    before_attention: bool = False

    def add_recall(self, layer: int, recall: float, cache_recall: float, retained_recall: float) -> None:
        self.recall_sum[layer] += recall
        self.cache_recall_sum[layer] += cache_recall
        self.retained_recall_sum[layer] += retained_recall
        self.frames_measured[layer] += 1

    def stored_mask(self, layer: int, ids: torch.Tensor) -> torch.Tensor:
        """``[H, T]`` whether each head of the shadow's layer stores original token ``ids [T]``."""
        identities = self.cache.token_identities(layer)[0]  # [H, N]
        size = int(max(int(ids.max()), int(identities.max()) if identities.numel() else 0)) + 1
        table = torch.zeros(identities.shape[0], size, dtype=torch.bool, device=identities.device)
        table.scatter_(1, identities, True)
        return table[:, ids.to(identities.device)]

    def token_ids(self, frames: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        return frames.long() * self.tokens_per_frame + tokens.long()

    def ensure_owner(self, layer: int, size: int, device: torch.device) -> torch.Tensor:
        owner = self.owner[layer]
        if owner.numel() < size:
            grown = torch.full((max(size, 2 * owner.numel()),), _DROPPED, dtype=torch.long, device=device)
            grown[: owner.numel()] = owner.to(device)
            self.owner[layer] = owner = grown
        return owner

    def add_tokens(self, layer: int, ids: torch.Tensor) -> None:
        owner = self.ensure_owner(layer, int(ids.max()) + 1, ids.device)
        owner[ids] = ids

    def apply_triage(self, layer: int, ids: torch.Tensor, keys: torch.Tensor, labels: torch.Tensor) -> None:
        """Update ownership after one triage: ``ids [1, T]`` and ``keys [1, H, T, D]`` as before it, ``labels``."""
        ids, labels = ids[0], labels[0]
        owner = self.owner[layer]
        remap = torch.arange(owner.numel(), device=owner.device)
        out = (labels != RETAINED) & (labels != PROTECTED)
        remap[ids[out]] = _DROPPED
        merged = labels == MERGED
        if bool(merged.any()):
            targets = labels == RETAINED
            if self.cache_config.merge_into_protected:
                targets |= labels == PROTECTED
            if bool(targets.any()):
                # Head-averaged key cosine (the sum over heads has the same argmax), as the merge step computes it.
                normalised = torch.nn.functional.normalize(keys[0].transpose(0, 1), dim=-1).flatten(1)  # [T, H*D]
                similarity = normalised[merged] @ normalised.T
                similarity[:, ~targets] = float("-inf")
                remap[ids[merged]] = ids[similarity.argmax(dim=1)]
        valid = owner >= 0
        owner[valid] = remap[owner[valid]]

    def kept_mask(self, layer: int, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(kept, retained)`` bool masks of original tokens ``ids``: represented at all / stored as themselves."""
        owner = self.ensure_owner(layer, int(ids.max()) + 1, ids.device)[ids]
        return owner >= 0, owner == ids


def _add_identity_recall(shadow: ShadowCache, layer: int, past_weights: torch.Tensor, ids: torch.Tensor) -> None:
    """Recall of an evict-only shadow from the tokens each of its heads stores: ``past_weights [1, H, N, T]`` over
    the past tokens ``ids [T]`` (nothing is merged, so retained recall is cache recall)."""
    kept = shadow.stored_mask(layer, ids).to(past_weights.dtype)  # [H, T]
    kept_mass = torch.einsum("hnt,ht->hn", past_weights[0], kept)
    dropped_mass = torch.einsum("hnt,ht->hn", past_weights[0], 1.0 - kept)
    cache_recall = float((kept_mass / (kept_mass + dropped_mass).clamp_min(1e-30)).mean())
    shadow.add_recall(layer, 1.0 - float(dropped_mass.mean()), cache_recall, cache_recall)


class AttentionRecall:
    """Attach to a model streaming with the full cache; replays ``configs`` and accumulates attention recall.

    Usage::

        recall = AttentionRecall(model, {"evict": StreamCacheConfig(compressor="evict", budget=...)})
        with recall:
            for output in model.stream(frames, compressor="none"):
                recall.after_frame(output)
        recall.results()   # {"evict": {"recall": ..., "cache_recall": ..., "per_layer": [...], ...}}

    The full-cache stream must be a single stream (batch size 1) with compressor ``"none"``.
    """

    def __init__(self, model, configs: Mapping[str, StreamCacheConfig]):
        self.model = model
        self.configs = dict(configs)
        self.shadows: list[ShadowCache] = []
        self._handles: list[Any] = []
        self._queries: dict[int, torch.Tensor] = {}
        self._full_cache: StreamVGGTCache | None = None
        # Per layer, this step's past attention weights [1, H, N, T] and their token ids, for the shadows that
        # compress before attention (measured once their update has compressed).
        self._pending: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    # -- hooks ------------------------------------------------------------------------------------------------------

    def __enter__(self) -> "AttentionRecall":
        aggregator = self.model.aggregator
        self._handles.append(aggregator.register_forward_pre_hook(self._before_aggregator, with_kwargs=True))
        for index, block in enumerate(aggregator.global_blocks):
            self._handles.append(block.attn.q_norm.register_forward_hook(self._capture_query(index)))
            self._handles.append(block.attn.register_forward_hook(self._after_attention(index)))
            self._handles.append(block.register_forward_hook(self._after_block(index)))
        return self

    def __exit__(self, *exc) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles.clear()

    def _new_shadows(self, full_cache: StreamVGGTCache) -> None:
        depth = self.model.config.depth
        self.shadows = []
        for name, cache_config in self.configs.items():
            cache = StreamVGGTCache(self.model.config, cache_config)
            shadow = ShadowCache(
                name=name,
                cache=cache,
                cache_config=cache_config,
                policy=AnchorPolicy.from_cache_config(cache_config),
                owner=[torch.empty(0, dtype=torch.long) for _ in range(depth)],
                recall_sum=[0.0] * depth,
                cache_recall_sum=[0.0] * depth,
                retained_recall_sum=[0.0] * depth,
                frames_measured=[0] * depth,
                by_identity=cache_config.head_selection == "per_head" or cache.compresses_before_attention
                or cache.compressor.ranks_itself,
                before_attention=cache.compresses_before_attention,
            )
            if not shadow.by_identity:  # ownership through the triage labels (merges included)
                cache.compressor = cast(Compressor, _RecordingCompressor(cache.compressor, shadow))
            self.shadows.append(shadow)
        self._full_cache = full_cache

    def _before_aggregator(self, module, args, kwargs):
        pixel_values = args[0] if args else kwargs["pixel_values"]
        cache = kwargs.get("cache")
        if cache is None:
            raise ValueError("AttentionRecall measures a streaming forward: the model must be called with a cache")
        if cache.cache_config.compressor != "none":
            raise ValueError(
                f"AttentionRecall replays compressors on the full cache; stream with compressor='none', "
                f"got {cache.cache_config.compressor!r}"
            )
        batch, frames, _, height, width = pixel_values.shape
        if batch != 1:
            raise ValueError(f"AttentionRecall measures one stream at a time, got batch size {batch}")
        if cache.frames_seen == 0:
            self._new_shadows(cache)
        patch = self.model.config.patch_size
        grid = (height // patch, width // patch)
        for shadow in self.shadows:
            shadow.cache.check_step(pixel_values)
            shadow.cache.begin_step(frames, grid[0], grid[1], module.patch_start_idx, pixel_values.device)
            shadow.tokens_per_frame = module.patch_start_idx + grid[0] * grid[1]
        # A "none" cache computes no FFN scores; the shadows rank with them, so ask the global blocks for them.
        return args, {**kwargs, "return_ffn_scores": True}

    def _capture_query(self, index: int):
        def hook(module, args, output):
            self._queries[index] = output

        return hook

    def _after_attention(self, index: int):
        def hook(module, args, output):
            rope = args[1] if len(args) > 1 else None
            query = self._queries.pop(index)
            layer = self._full_cache.layers[index]
            keys = layer.stored_keys()  # [1, H, T, D]: every earlier frame plus this one
            past = keys.shape[2] - query.shape[2]
            if past <= 0:
                return
            weights = attention_weights(query, rope, keys)  # [1, H, N, T]
            past_weights = weights[..., :past]
            meta = layer.meta
            ids = self.shadows[0].token_ids(meta.frame[0, :past], meta.token[0, :past]) if self.shadows else None
            if ids is None:
                return
            owned = [shadow for shadow in self.shadows if not shadow.by_identity]
            for shadow in self.shadows:
                if shadow.by_identity and not shadow.before_attention:
                    _add_identity_recall(shadow, index, past_weights, ids)
            if any(shadow.before_attention for shadow in self.shadows):
                self._pending[index] = (past_weights, ids)
            # One matmul for every owning shadow, columns (kept, retained, dropped) per shadow. The past mass is
            # kept + dropped (not a separate sum), so nothing dropped gives exactly 1 whatever the float rounding.
            columns = []
            for shadow in owned:
                kept, retained = shadow.kept_mask(index, ids)
                columns += [kept, retained, ~kept]
            if not columns:
                return
            mass = past_weights @ torch.stack(columns, dim=1).to(past_weights.dtype)  # [1, H, N, 3 * shadows]
            kept_mass, retained_mass, dropped_mass = mass[..., 0::3], mass[..., 1::3], mass[..., 2::3]
            past_mass = (kept_mass + dropped_mass).clamp_min(1e-30)
            recall = 1.0 - dropped_mass.mean(dim=(0, 1, 2))
            cache_recall = (kept_mass / past_mass).mean(dim=(0, 1, 2))
            retained_recall = (retained_mass / past_mass).mean(dim=(0, 1, 2))
            for position, shadow in enumerate(owned):
                shadow.add_recall(index, float(recall[position]), float(cache_recall[position]),
                                  float(retained_recall[position]))

        return hook

    def _after_block(self, index: int):
        def hook(module, args, output):
            _, raw_scores = output
            layer = self._full_cache.layers[index]
            new_tokens = raw_scores.shape[1]
            end = layer.length
            keys = layer.keys[:, :, end - new_tokens : end]
            values = layer.values[:, :, end - new_tokens : end]
            frames = layer.meta.frame[:, end - new_tokens : end]
            tokens = layer.meta.token[:, end - new_tokens : end]
            pending = self._pending.pop(index, None)
            for shadow in self.shadows:
                shadow.add_tokens(index, shadow.token_ids(frames[0], tokens[0]))
                shadow.cache.update(keys, values, index)
                shadow.current_layer = index
                if shadow.before_attention and pending is not None:  # its update compressed: what the frame sees
                    _add_identity_recall(shadow, index, *pending)
                shadow.cache.compress(index, raw_scores)

        return hook

    # -- per frame ----------------------------------------------------------------------------------------------------

    def after_frame(self, output) -> None:
        """Finish the shadows' step once the full-cache stream yielded ``output`` (anchors use its predictions)."""
        frames = output.frame_indices.numel()
        for shadow in self.shadows:
            shadow.cache.end_step(frames)
            if shadow.cache.compressor.bounded and output.depth is not None and output.extrinsics is not None:
                shadow.anchor_state = shadow.policy.after_frame(shadow.cache, shadow.anchor_state, output)

    def results(self) -> dict[str, dict[str, Any]]:
        """Per configuration: ``recall``, ``cache_recall`` and ``retained_recall`` (means over layers and over the
        frames after the first) and the same per layer (``per_layer``, ``per_layer_cache``, ``per_layer_retained``).
        """
        results = {}
        for shadow in self.shadows:
            measured = [max(count, 1) for count in shadow.frames_measured]
            record: dict[str, Any] = {"frames": shadow.frames_measured[0]}
            for key, sums in (
                ("", shadow.recall_sum),
                ("_cache", shadow.cache_recall_sum),
                ("_retained", shadow.retained_recall_sum),
            ):
                per_layer = [total / count for total, count in zip(sums, measured)]
                record["per_layer" + key] = per_layer
                record[(key[1:] + "_recall") if key else "recall"] = sum(per_layer) / len(per_layer)
            results[shadow.name] = record
        return results
