"""Cache policies plug in through their registries alone (issue 10 item 3).

A cache validates its config's policy names by asking the registries when it is built (the config imports none of
them), so a compressor and a scorer defined and registered in this test file — no package edit — are accepted by
name and used when streaming.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch
from default_compressors import GRID, NUM_GLOBAL_LAYERS, TOKENS_PER_FRAME, layer_floor, synthetic_stream

from streamcache_vggt import StreamCacheConfig, StreamVGGTCache
from streamcache_vggt.cache_policies import BUDGET_ALLOCATORS, COMPRESSORS, SCORERS, check_policy_names
from streamcache_vggt.compress_base import Compressor
from streamcache_vggt.configuration_streamvggt import StreamVGGTConfig
from streamcache_vggt.score_base import MIN_MASS, ScoringContext, TokenScorer, smooth_patch_scores

P = TOKENS_PER_FRAME
L = NUM_GLOBAL_LAYERS


def test_config_names_are_validated_by_the_registries(tiny_model):
    for field, registry in (("compressor", COMPRESSORS), ("scorer", SCORERS), ("budget_allocation", BUDGET_ALLOCATORS)):
        for name in registry.names():
            assert getattr(StreamVGGTCache(tiny_model.config, StreamCacheConfig(**{field: name})).cache_config,
                           field) == name
        with pytest.raises(ValueError, match=f"`{field}`") as error:
            StreamVGGTCache(tiny_model.config, StreamCacheConfig(**{field: "not-registered"}))
        assert str(registry.names()) in str(error.value)  # the message lists what is known
    assert {"none", "evict", "merge", "hybrid", "window"} <= set(COMPRESSORS.names())
    assert {"ffn", "clces", "key_diversity"} <= set(SCORERS.names())
    assert BUDGET_ALLOCATORS.names() == ["dynamic", "softmax", "uniform"]


# -- a compressor and a scorer defined here, registered by name, nothing else edited ---------------------------------

with pytest.raises(ValueError, match="`compressor`"):  # not a known name before it is registered
    check_policy_names(StreamCacheConfig(compressor="test_merge_half"))


@COMPRESSORS.register("test_merge_half")
@dataclass
class MergeHalfCompressor(Compressor):
    """Merges half of the tokens that leave (rounded down) and evicts the rest; its ratio comes from the config."""

    into_protected: bool = False

    @classmethod
    def from_cache_config(cls, cache_config: StreamCacheConfig) -> "MergeHalfCompressor":
        return cls(into_protected=cache_config.merge_into_protected)

    @property
    def merge_into_protected(self) -> bool:  # type: ignore[override]
        return self.into_protected

    def merge_count(self, num_out: int) -> int:
        return num_out // 2


@SCORERS.register("test_inverse_ffn")
@dataclass
class InverseFFNScorer(TokenScorer):
    """Prefers the tokens with the *smallest* FFN residual (the opposite of ``ffn``)."""

    offset: float = 1e-3

    def enhance(self, raw_scores: torch.Tensor, context: ScoringContext) -> torch.Tensor:
        return 1.0 / (raw_scores + self.offset)


def test_a_compressor_and_a_scorer_registered_in_a_test_file_stream_by_name(tiny_model):
    frames = synthetic_stream(8, seed=3)
    layer_budget = layer_floor(0) + P  # three frames per layer
    options = dict(
        compressor="test_merge_half",
        scorer="test_inverse_ffn",
        budget=L * layer_budget,
        budget_allocation="uniform",
        anchor_max=0,
        camera_budget=16 * 4,
    )
    session = tiny_model.new_session(**options)
    assert isinstance(session.cache.compressor, MergeHalfCompressor)
    assert isinstance(session.cache.ranker.scorer, InverseFFNScorer)
    previous = [0] * L
    with torch.no_grad():
        for t in range(frames.shape[1]):
            output = tiny_model(frames[:, t : t + 1], session=session, output_ffn_scores=True)
            cache = session.cache
            for layer_idx, (layer, stats) in enumerate(zip(cache.layers, cache.last_stats)):
                left = previous[layer_idx] + P - layer.length
                assert layer.length == min(previous[layer_idx] + P, layer_budget)
                assert (stats.merged, stats.evicted) == (left // 2, left - left // 2)  # the policy's split
                previous[layer_idx] = layer.length
            if t == 0:
                # nothing left yet: the new tokens' masses are the registered scorer's smoothed scores
                raw = output.ffn_scores[:, :, 0]  # [L, B, P]
                for layer_idx, layer in enumerate(cache.layers):
                    expected = smooth_patch_scores(1.0 / (raw[layer_idx].unsqueeze(1) + 1e-3), GRID, 5, 0.5)
                    torch.testing.assert_close(layer.meta.mass[:, :P], expected[:, 0].clamp_min(MIN_MASS))
    assert sum(s.merged for s in cache.last_stats) == L * (P // 2)
    # the names travel with the config (a saved session resumes with the same policies)
    assert StreamCacheConfig.from_options(session.cache_config.to_dict()).compressor == "test_merge_half"


def test_registered_names_work_in_the_model_config_and_sessions(tiny_model, tmp_path):
    config = StreamVGGTConfig(embed_dim=64, num_heads=2, cache_config={"compressor": "test_merge_half"})
    assert config.cache_config.compressor == "test_merge_half"
    session = tiny_model.new_session(compressor="test_merge_half", scorer="test_inverse_ffn", budget=10_000)
    with torch.no_grad():
        tiny_model(synthetic_stream(1, seed=0), session=session)
    session.save(tmp_path / "custom.safetensors")
    resumed = tiny_model.load_session(tmp_path / "custom.safetensors")
    assert isinstance(resumed.cache.compressor, MergeHalfCompressor)
    assert isinstance(resumed.cache.ranker.scorer, InverseFFNScorer)
