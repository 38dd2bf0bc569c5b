"""Attention recall (`streamcache_vggt.eval.attention_recall`): the replayed weights are the model's attention, and
recall is 1 exactly when nothing is dropped."""

from __future__ import annotations

import pytest
import torch

from streamcache_vggt import StreamCacheConfig
from streamcache_vggt.eval.attention_recall import AttentionRecall, attention_weights

FRAMES = 8


def _frames():
    generator = torch.Generator().manual_seed(0)
    return [torch.rand(3, 42, 56, generator=generator) for _ in range(FRAMES)]


def _config(model, **options) -> StreamCacheConfig:
    return StreamCacheConfig.from_options(model.config.cache_config.to_dict() | options)


def test_weights_reproduce_the_global_attention(tiny_model):
    attention = tiny_model.aggregator.global_blocks[1].attn
    captured, errors = {}, []

    def check(module, args, output):
        cache = args[3]
        weights = attention_weights(captured["query"], args[1], cache.layers[1].stored_keys())
        assert torch.allclose(weights.sum(-1), torch.ones(()), atol=1e-5)
        mixed = (weights @ cache.layers[1].stored_values()).transpose(1, 2).reshape(output.shape)
        errors.append(float((module.proj(mixed) - output).abs().max()))

    handles = [
        attention.q_norm.register_forward_hook(lambda module, args, output: captured.update(query=output)),
        attention.register_forward_hook(check),
    ]
    try:
        for _ in tiny_model.stream(_frames()[:3], compressor="none"):
            pass
    finally:
        for handle in handles:
            handle.remove()
    assert len(errors) == 3 and max(errors) < 1e-5


def test_recall_is_one_when_nothing_is_dropped(tiny_model):
    tokens = 5 + 12  # 56x42 frames: a 3x4 grid
    layers = tiny_model.config.depth
    small = layers * (2 * tokens + 3 * 2)  # 2 frames per layer (+ the anchors' room)
    configs = {
        "holds everything": _config(tiny_model, compressor="evict", budget=layers * tokens * (FRAMES + 4)),
        "evict": _config(tiny_model, compressor="evict", scorer="ffn", budget=small),
        "hybrid": _config(tiny_model, compressor="hybrid", budget=small),
        "merge": _config(tiny_model, compressor="merge", budget=small),
    }
    recall = AttentionRecall(tiny_model, configs)
    with recall:
        for output in tiny_model.stream(_frames(), compressor="none"):
            recall.after_frame(output)
    results = recall.results()
    full = results["holds everything"]
    assert full["frames"] == FRAMES - 1  # every frame after the first
    assert full["recall"] == full["cache_recall"] == full["retained_recall"] == 1.0
    assert full["per_layer_cache"] == [1.0] * layers
    evict, hybrid, merge = results["evict"], results["hybrid"], results["merge"]
    assert 0.0 < evict["cache_recall"] < 1.0 and evict["cache_recall"] == evict["retained_recall"]
    assert evict["cache_recall"] < evict["recall"] < 1.0  # the frame's own tokens are always kept
    # Merged tokens count with their target: merge keeps every token's mass, hybrid some of it.
    assert merge["cache_recall"] == 1.0 and merge["retained_recall"] < 1.0
    assert hybrid["retained_recall"] <= hybrid["cache_recall"] and hybrid["cache_recall"] > evict["cache_recall"]
    # The shadows are replays: the full-cache stream itself was not compressed.
    assert all(len(values) == layers for values in (evict["per_layer"], merge["per_layer_retained"]))


def test_recall_needs_the_full_cache_stream(tiny_model):
    recall = AttentionRecall(tiny_model, {"evict": _config(tiny_model, compressor="evict", budget=10**6)})
    with recall, pytest.raises(ValueError, match="stream with compressor='none'"):
        next(iter(tiny_model.stream(_frames()[:1], compressor="evict", budget=10**6)))


def test_recall_from_token_identities_is_the_ownership_recall_of_an_evicting_policy(tiny_model, monkeypatch):
    """The per-head / before-attention / window shadows read what they keep from their token identities; for a policy
    that only evicts, that is what ownership says: one evict config measured both ways gives the same recall, up to
    the float32 rounding of two orders of summing at most ``FRAMES * 17`` weights of at most 1."""
    from float_budget import UNIT_ROUNDOFF

    tokens = 5 + 12
    config = _config(tiny_model, compressor="evict", scorer="ffn", budget=tiny_model.config.depth * (2 * tokens + 6))
    recall = AttentionRecall(tiny_model, {"ownership": config, "identities": config})
    original = recall._new_shadows

    def with_one_identity_shadow(full_cache):
        original(full_cache)
        shadow = recall.shadows[1]
        shadow.by_identity = True
        shadow.cache.compressor = shadow.cache.compressor.inner  # no ownership bookkeeping for this one

    monkeypatch.setattr(recall, "_new_shadows", with_one_identity_shadow)
    with recall:
        for output in tiny_model.stream(_frames(), compressor="none"):
            recall.after_frame(output)
    results = recall.results()
    owned, identified = results["ownership"], results["identities"]
    assert 0.0 < owned["cache_recall"] < 1.0 and identified["frames"] == owned["frames"] == FRAMES - 1
    bound = 2 * FRAMES * tokens * UNIT_ROUNDOFF
    for key in ("per_layer", "per_layer_cache", "per_layer_retained"):
        assert identified[key] == pytest.approx(owned[key], abs=bound, rel=0), key
