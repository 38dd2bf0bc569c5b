"""Unit tests of the cache-compression pieces with hand-checkable numbers (cache.md §4, §5, §7).

Scoring: `normalised_ranks`, `smooth_patch_scores`, `key_diversity`, `min_max_normalise`, `hybrid_ranking`,
`CLCESScorer`. Triage: `rank_slots`, `merge_into_targets`, the compressors' retain / merge / evict split and the
compaction. Budgets: `BudgetAllocator` (uniform, dynamic) and the configuration error for an impossible budget.
Finally a kvpress-style smoke test over the table of `default_compressors.py`.
"""

from __future__ import annotations

import math

import pytest
import torch

from default_compressors import (
    NUM_CAMERA_CACHES,
    NUM_GLOBAL_LAYERS,
    TOKENS_PER_FRAME,
    compressor_cases,
    layer_floor,
    synthetic_stream,
)
from streamcache_vggt import StreamCacheConfig
from streamcache_vggt.cache_budget import BudgetAllocator, anchor_share
from streamcache_vggt.cache_layers import StreamCacheLayer
from streamcache_vggt.cache_streamvggt import StreamVGGTCache, build_compressor, build_scorer
from streamcache_vggt.compress_base import (
    EVICTED,
    MERGED,
    PROTECTED,
    RETAINED,
    NoCompressor,
    merge_into_targets,
    rank_slots,
)
from streamcache_vggt.compress_evict import EvictCompressor
from streamcache_vggt.compress_hybrid import HybridCompressor
from streamcache_vggt.compress_merge import MergeCompressor
from streamcache_vggt.score_base import (
    ScoringContext,
    hybrid_ranking,
    key_diversity,
    min_max_normalise,
    normalised_ranks,
    smooth_patch_scores,
)
from streamcache_vggt.score_clces import CLCESScorer
from streamcache_vggt.score_ffn_norm import FFNNormScorer
from streamcache_vggt.cache_token_meta import TokenMeta

P = TOKENS_PER_FRAME
L = NUM_GLOBAL_LAYERS
SQRT12 = math.sqrt(12.0)


def build_layer(keys, values=None, mass=None, merged=None, protected=None, frame=None) -> StreamCacheLayer:
    """A `StreamCacheLayer` holding exactly the given ``[B, H, T, D]`` tokens; token index = slot index."""
    keys = torch.as_tensor(keys, dtype=torch.float32)
    batch, _, tokens, _ = keys.shape
    values = keys * 10.0 if values is None else torch.as_tensor(values, dtype=torch.float32)

    def field(value, default, dtype):
        if value is None:
            return torch.full((batch, tokens), default, dtype=dtype)
        return torch.as_tensor(value, dtype=dtype).expand(batch, tokens).clone()

    meta = TokenMeta(
        frame=field(frame, 1, torch.long),
        token=torch.arange(tokens).expand(batch, tokens).clone(),
        mass=field(mass, 1.0, torch.float32),
        merged=field(merged, 1, torch.long),
        protected=field(protected, False, torch.bool),
    )
    layer = StreamCacheLayer()
    layer.update(keys, values, token_meta=meta)
    return layer


def stored_tokens(layer: StreamCacheLayer, b: int = 0) -> list[int]:
    return sorted(layer.meta.token[b, : layer.length].tolist())


# ------------------------------------------------------------------------------------------------------------------
# §4.2 ranks
# ------------------------------------------------------------------------------------------------------------------


def test_normalised_ranks_are_ascending_positions_over_p_minus_one():
    scores = torch.tensor([[[0.3, 0.1, 0.2, 0.5]]])
    torch.testing.assert_close(normalised_ranks(scores), torch.tensor([[[2 / 3, 0.0, 1 / 3, 1.0]]]), rtol=0, atol=0)
    # ties keep token order (stable double argsort), each stream and frame on its own
    scores = torch.tensor([[[5.0, 5.0, 1.0]], [[1.0, 2.0, 3.0]]])
    assert normalised_ranks(scores).tolist() == [[[0.5, 1.0, 0.0]], [[0.0, 0.5, 1.0]]]
    # a single token: rank 0, no division by zero
    assert normalised_ranks(torch.tensor([[[7.0]]])).tolist() == [[[0.0]]]


# ------------------------------------------------------------------------------------------------------------------
# §4.3 spatial smoothing
# ------------------------------------------------------------------------------------------------------------------


def test_smoothing_of_a_delta_is_the_binomial_kernel_mixed_with_alpha():
    # 2 special tokens, then a 3x3 patch grid with a single 16 in the middle
    scores = torch.tensor([[[7.0, -3.0] + [0.0] * 4 + [16.0] + [0.0] * 4]])
    out = smooth_patch_scores(scores, (3, 3), patch_start_idx=2, alpha=0.5)
    # smooth(delta) = 16 * kernel = [[1,2,1],[2,4,2],[1,2,1]]; mix: 0.5 * smooth + 0.5 * original
    assert out[0, 0, 2:].view(3, 3).tolist() == [[0.5, 1.0, 0.5], [1.0, 10.0, 1.0], [0.5, 1.0, 0.5]]
    assert out[0, 0, :2].tolist() == [7.0, -3.0]  # camera and register scores untouched
    pure = smooth_patch_scores(scores, (3, 3), patch_start_idx=2, alpha=1.0)
    assert pure[0, 0, 2:].view(3, 3).tolist() == [[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]]
    assert torch.equal(smooth_patch_scores(scores, (3, 3), 2, alpha=0.0), scores)


def test_smoothing_uses_zero_padding_at_the_border():
    ones = torch.ones(1, 1, 1 + 9)
    smoothed = smooth_patch_scores(ones, (3, 3), patch_start_idx=1, alpha=1.0)[0, 0, 1:].view(3, 3)
    # corner: (4 + 2 + 2 + 1) / 16, edge: (4 + 2 + 2 + 2 + 1 + 1) / 16, centre: 16 / 16
    assert smoothed.tolist() == [[9 / 16, 12 / 16, 9 / 16], [12 / 16, 1.0, 12 / 16], [9 / 16, 12 / 16, 9 / 16]]


def test_smoothing_on_a_non_square_grid_and_several_frames():
    # grid 2 x 3 (h x w) of 1..6, one special token, two frames (the second is the first times 2)
    grid = torch.arange(1.0, 7.0)
    scores = torch.stack([torch.cat([torch.tensor([100.0]), grid]), torch.cat([torch.tensor([-1.0]), 2 * grid])])
    out = smooth_patch_scores(scores.unsqueeze(0), (2, 3), patch_start_idx=1, alpha=0.25)[0]
    # smooth at (0, 0): (4*1 + 2*2 + 2*4 + 1*5) / 16 = 21/16; at (1, 1): (2*4... ) computed by hand below
    s00 = (4 * 1 + 2 * 2 + 2 * 4 + 1 * 5) / 16
    s11 = (1 * 1 + 2 * 2 + 1 * 3 + 2 * 4 + 4 * 5 + 2 * 6) / 16
    s02 = (2 * 2 + 4 * 3 + 1 * 5 + 2 * 6) / 16
    expected = torch.tensor([0.25 * s00 + 0.75 * 1, 0.25 * s02 + 0.75 * 3, 0.25 * s11 + 0.75 * 5])
    torch.testing.assert_close(out[0, [1, 3, 5]], expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(out[1, 1:], 2 * out[0, 1:], rtol=0, atol=1e-6)  # linear, per frame
    assert out[:, 0].tolist() == [100.0, -1.0]


# ------------------------------------------------------------------------------------------------------------------
# §4.4 key diversity
# ------------------------------------------------------------------------------------------------------------------


def test_key_diversity_against_the_mean_normalised_candidate_key():
    # one head, D = 2: candidates [2, 0] and [0, 3] (different norms), a non-candidate [1, 1]
    keys = torch.tensor([[[[2.0, 0.0], [0.0, 3.0], [1.0, 1.0]]]])
    candidates = torch.tensor([[True, True, False]])
    d = key_diversity(keys, candidates)
    # mean of the normalised candidates = [0.5, 0.5]: cos = 1/sqrt(2) for both, 1 for the non-candidate [1, 1]
    torch.testing.assert_close(d, torch.tensor([[1 - 2**-0.5, 1 - 2**-0.5, 0.0]]), rtol=0, atol=1e-6)
    # scaling a candidate does not move the mean (keys are normalised first)
    keys_scaled = keys.clone()
    keys_scaled[..., 0, :] *= 100.0
    torch.testing.assert_close(key_diversity(keys_scaled, candidates), d, rtol=0, atol=1e-6)


def test_key_diversity_is_the_mean_over_heads():
    # head 0 as above; head 1: candidates [1, 0] and [1, 0] (mean [1, 0]), the third token [0, 1] orthogonal
    keys = torch.tensor([[[[2.0, 0.0], [0.0, 3.0], [1.0, 1.0]], [[1.0, 0.0], [5.0, 0.0], [0.0, 1.0]]]])
    d = key_diversity(keys, torch.tensor([[True, True, False]]))
    head0 = torch.tensor([1 - 2**-0.5, 1 - 2**-0.5, 0.0])
    head1 = torch.tensor([0.0, 0.0, 1.0])
    torch.testing.assert_close(d[0], (head0 + head1) / 2, rtol=0, atol=1e-6)


# ------------------------------------------------------------------------------------------------------------------
# §4.5 min-max and hybrid ranking
# ------------------------------------------------------------------------------------------------------------------


def test_min_max_normalise_over_the_mask_per_stream():
    values = torch.tensor([[1.0, 3.0, 5.0, 100.0], [2.0, 2.0, 4.0, 0.0]])
    mask = torch.tensor([[True, True, True, False], [True, True, True, False]])
    out = min_max_normalise(values, mask)
    assert out[0, :3].tolist() == [0.0, 0.5, 1.0]  # the unmasked 100 does not stretch the range
    assert out[1, :3].tolist() == [0.0, 0.0, 1.0]


def test_min_max_of_a_single_candidate_or_a_zero_range_is_one():
    values = torch.tensor([[0.3, 9.0, -4.0], [2.5, 2.5, 2.5], [0.0, 0.0, 7.0]])
    mask = torch.tensor([[True, False, False], [True, True, True], [True, True, False]])
    out = min_max_normalise(values, mask)
    assert out[0, 0].item() == 1.0  # a set of size 1
    assert out[1].tolist() == [1.0, 1.0, 1.0]  # zero range
    assert out[2, :2].tolist() == [1.0, 1.0]  # zero range over the mask (the unmasked 7 is ignored)


def test_hybrid_ranking_beta_weights_and_protection():
    #        new: 2, 4, 6 (and a protected new 100) | old: diversity 0.1, 0.3 (and a protected old 9)
    new_scores = torch.tensor([[2.0, 4.0, 6.0, 100.0, 0.0, 0.0, 0.0]])
    diversity = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.1, 0.3, 9.0]])
    is_new = torch.tensor([[True, True, True, True, False, False, False]])
    protected = torch.tensor([[False, False, False, True, False, False, True]])
    r = hybrid_ranking(new_scores, diversity, is_new, protected, beta=0.8)
    inf = float("inf")
    # protected tokens take no part in either min-max set and rank at +inf
    torch.testing.assert_close(r, torch.tensor([[0.0, 0.4, 0.8, inf, 0.0, 0.2, inf]]), rtol=0, atol=1e-6)
    r = hybrid_ranking(new_scores, diversity, is_new, protected, beta=0.5)
    torch.testing.assert_close(r, torch.tensor([[0.0, 0.25, 0.5, inf, 0.0, 0.5, inf]]), rtol=0, atol=1e-6)
    # a lone old candidate normalises to 1 and gets the full (1 - beta)
    lone = protected.clone()
    lone[0, 4] = True
    assert hybrid_ranking(new_scores, diversity, is_new, lone, beta=0.8)[0, 5].item() == pytest.approx(0.2)


# ------------------------------------------------------------------------------------------------------------------
# §4.2 CLCES
# ------------------------------------------------------------------------------------------------------------------


def _enhance_layers(scorer, layers):
    context = ScoringContext(layer_idx=0, tokens_per_frame=layers[0].shape[-1])
    outputs = []
    for index, raw in enumerate(layers):
        context.layer_idx = index
        outputs.append(scorer.enhance(raw, context))
    return outputs, context


def test_clces_needs_two_layers_of_evidence():
    raw = torch.tensor([[[1.0, 2.0, 3.0]]])
    (first,), _ = _enhance_layers(CLCESScorer(window=5, strength=0.5), [raw])
    assert torch.equal(first, raw)  # |W| = 1: Cons = 0
    outputs, _ = _enhance_layers(CLCESScorer(window=1, strength=0.5), [raw, raw, raw])
    assert all(torch.equal(o, raw) for o in outputs)  # a window of one layer never has evidence


def test_clces_two_layers_by_hand():
    # ranks layer 0: [0, .5, 1]; layer 1 (scores 1, 3, 2): [0, 1, .5]. sigma (unbiased, n - 1 = 1) = |diff| / sqrt(2)
    # token 0: sigma 0 -> Cons 1; tokens 1, 2: sigma = 0.3536 -> 1 - 0.3536 * sqrt(12) = -0.22 -> Cons 0
    layer0, layer1 = torch.tensor([[[1.0, 2.0, 3.0]]]), torch.tensor([[[1.0, 3.0, 2.0]]])
    outputs, _ = _enhance_layers(CLCESScorer(window=5, strength=0.5), [layer0, layer1])
    assert outputs[1].tolist() == [[[1.5, 3.0, 2.0]]]  # s * (1 + 0.5 * Cons)


def test_clces_partial_consistency_by_hand():
    # P = 5, ranks / 4: tokens 0 and 1 swap places between the layers (rank difference 0.25)
    layer0, layer1 = torch.tensor([[[1.0, 2.0, 3.0, 4.0, 5.0]]]), torch.tensor([[[2.0, 1.0, 3.0, 4.0, 5.0]]])
    outputs, _ = _enhance_layers(CLCESScorer(window=5, strength=1.0), [layer0, layer1])
    cons = 1 - (0.25 / math.sqrt(2)) * SQRT12  # = 0.38763
    assert cons == pytest.approx(0.387628, abs=1e-6)
    expected = torch.tensor([[[2 * (1 + cons), 1 * (1 + cons), 3 * 2.0, 4 * 2.0, 5 * 2.0]]])
    torch.testing.assert_close(outputs[1], expected, rtol=1e-6, atol=1e-6)


def test_clces_uses_the_unbiased_variance():
    # token 0's normalised rank is 0, .25, .5 over three layers: mean .25, unbiased var (2 * .0625) / 2 = .0625
    # -> sigma .25, Cons = 1 - .25 * sqrt(12) = .1340 (the biased sigma .2041 would give .2929)
    layers = [
        torch.tensor([[[0.0, 1.0, 2.0, 3.0, 4.0]]]),  # token 0 rank 0
        torch.tensor([[[1.5, 1.0, 2.0, 3.0, 4.0]]]),  # token 0 rank 1 (.25)
        torch.tensor([[[2.5, 1.0, 2.0, 3.0, 4.0]]]),  # token 0 rank 2 (.5)
    ]
    outputs, _ = _enhance_layers(CLCESScorer(window=5, strength=1.0), layers)
    cons = 1 - 0.25 * SQRT12
    assert outputs[2][0, 0, 0].item() == pytest.approx(2.5 * (1 + cons), rel=1e-6)


def test_clces_window_keeps_only_the_last_w_layers():
    # layer 0 ranks token 0 last; layers 1 and 2 rank it first: with W = 2 only layers 1-2 count (Cons = 1 for all)
    layers = [
        torch.tensor([[[9.0, 1.0, 2.0]]]),
        torch.tensor([[[0.0, 1.0, 2.0]]]),
        torch.tensor([[[0.5, 1.0, 2.0]]]),
    ]
    outputs, context = _enhance_layers(CLCESScorer(window=2, strength=0.5), layers)
    assert outputs[2].tolist() == [[[0.75, 1.5, 3.0]]]  # every token consistent over the window: x 1.5
    assert len(context.rank_history) == 2
    # W = 3: token 0 ranks 1, 0, 0 (sigma = 0.577: Cons 0); tokens 1, 2 rank 0/.5/.5 and .5/1/1 (sigma = 1/sqrt(12):
    # Cons = 1 - 1 = 0 up to rounding)
    wide, _ = _enhance_layers(CLCESScorer(window=3, strength=0.5), layers)
    torch.testing.assert_close(wide[2], torch.tensor([[[0.5, 1.0, 2.0]]]), rtol=1e-5, atol=1e-5)


def test_clces_lambda_zero_equals_ffn_exactly():
    generator = torch.Generator().manual_seed(0)
    layers = [torch.rand(2, 1, P, generator=generator) for _ in range(4)]
    clces, _ = _enhance_layers(CLCESScorer(window=3, strength=0.0), layers)
    ffn, _ = _enhance_layers(FFNNormScorer(), layers)
    assert all(torch.equal(a, b) for a, b in zip(clces, ffn))
    boosted, _ = _enhance_layers(CLCESScorer(window=3, strength=0.5), layers)
    assert all(bool((b >= a).all()) for a, b in zip(ffn, boosted))  # the boost never lowers a score
    assert not torch.equal(boosted[-1], ffn[-1])


def test_clces_rejects_bad_parameters():
    with pytest.raises(ValueError, match="window"):
        CLCESScorer(window=0)
    with pytest.raises(ValueError, match="lambda"):
        CLCESScorer(strength=-0.1)


def test_scorers_and_compressors_are_built_from_the_config():
    config = StreamCacheConfig(scorer="clces", clces_window=3, clces_lambda=0.25)
    assert build_scorer(config) == CLCESScorer(window=3, strength=0.25)
    assert isinstance(build_scorer(StreamCacheConfig(scorer="ffn")), FFNNormScorer)
    hybrid = build_compressor(StreamCacheConfig(compressor="hybrid", merge_ratio=0.3, merge_into_protected=True))
    assert isinstance(hybrid, HybridCompressor) and hybrid.merge_ratio == 0.3 and hybrid.merge_into_protected
    assert build_compressor(StreamCacheConfig(compressor="merge")).merge_into_protected is False
    assert isinstance(build_compressor(StreamCacheConfig(compressor="evict")), EvictCompressor)
    assert isinstance(build_compressor(StreamCacheConfig(compressor="none")), NoCompressor)


# ------------------------------------------------------------------------------------------------------------------
# §5 triage
# ------------------------------------------------------------------------------------------------------------------


def test_rank_slots_descending_with_stable_ties():
    ranking = torch.tensor([[0.5, float("inf"), 0.1, 0.5], [1.0, 2.0, 3.0, 4.0]])
    assert rank_slots(ranking).tolist() == [[1, 0, 3, 2], [3, 2, 1, 0]]


def _triage_layer(tokens=12, protected_slots=(0, 1), seed=0):
    generator = torch.Generator().manual_seed(seed)
    keys = torch.randn(1, 2, tokens, 4, generator=generator)
    protected = torch.zeros(1, tokens, dtype=torch.bool)
    protected[0, list(protected_slots)] = True
    layer = build_layer(keys, protected=protected, frame=torch.where(protected, 0, 1))
    # distinct ranking scores, a shuffled order; protected at +inf
    ranking = torch.randperm(tokens, generator=generator).float().unsqueeze(0)
    ranking = torch.where(protected, torch.full_like(ranking, float("inf")), ranking)
    return layer, ranking


@pytest.mark.parametrize(
    "compressor,merged",
    [
        (EvictCompressor(), 0),
        (MergeCompressor(), 6),
        (HybridCompressor(merge_ratio=0.0), 0),
        (HybridCompressor(merge_ratio=0.15), 1),  # ceil(0.9)
        (HybridCompressor(merge_ratio=0.5), 3),
        (HybridCompressor(merge_ratio=0.34), 3),  # ceil(2.04)
        (HybridCompressor(merge_ratio=1.0), 6),
    ],
    ids=["evict", "merge", "hybrid0", "hybrid0.15", "hybrid0.5", "hybrid0.34", "hybrid1"],
)
def test_triage_counts_and_which_tokens_go_where(compressor, merged):
    # 12 tokens, 2 protected, budget 6: capacity k = 4, |U| = 10, |out| = 6
    layer, ranking = _triage_layer()
    result = compressor.compress(layer, ranking, budget=6)
    labels = result.labels[0]
    assert (labels == PROTECTED).sum().item() == 2
    assert result.retained.tolist() == [4] and result.merged.tolist() == [merged]
    assert result.evicted.tolist() == [6 - merged]
    # retained = the top 4 unprotected by ranking; merged = the best `merged` of the rest; evicted = the others
    order = [int(i) for i in ranking[0].argsort(descending=True) if not math.isinf(ranking[0, i])]
    assert sorted(torch.nonzero(labels == RETAINED).flatten().tolist()) == sorted(order[:4])
    assert sorted(torch.nonzero(labels == MERGED).flatten().tolist()) == sorted(order[4 : 4 + merged])
    assert sorted(torch.nonzero(labels == EVICTED).flatten().tolist()) == sorted(order[4 + merged :])
    # compaction: the layer now holds exactly the protected and retained tokens
    assert layer.length == 6
    assert stored_tokens(layer) == sorted([0, 1] + order[:4])
    # merged counts: every merged token is now counted by a retained one, protected tokens absorbed nothing
    meta = layer.meta
    assert meta.merged[0, :6].sum().item() == 6 + merged
    assert meta.merged[0, :6][meta.protected[0, :6]].tolist() == [1, 1]


def test_hybrid_merge_count_is_the_exact_ceiling():
    # 0.07 * 100 = 7.000000000000001 in floating point; the ceiling of r_m * |out| is 7, not 8
    layer, ranking = _triage_layer(tokens=110, protected_slots=(0,))
    result = HybridCompressor(merge_ratio=0.07).compress(layer, ranking, budget=10)
    assert result.merged.tolist() == [7] and result.evicted.tolist() == [93] and result.retained.tolist() == [9]
    assert HybridCompressor(merge_ratio=0.15).merge_count(17) == 3  # ceil(2.55)
    assert HybridCompressor(merge_ratio=0.15).merge_count(20) == 3
    assert HybridCompressor(merge_ratio=0.01).merge_count(1) == 1  # any positive ratio merges at least one
    with pytest.raises(ValueError, match="merge_ratio"):
        HybridCompressor(merge_ratio=1.5)


def test_nothing_happens_within_the_budget():
    layer, ranking = _triage_layer()
    keys = layer.keys[:, :, : layer.length].clone()
    for compressor in (EvictCompressor(), MergeCompressor(), HybridCompressor(), NoCompressor()):
        assert compressor.compress(layer, ranking, budget=12) is None
    assert NoCompressor().compress(layer, ranking, budget=3) is None  # `none` has no budget
    assert layer.length == 12 and torch.equal(layer.keys[:, :, :12], keys)


def test_compaction_with_streams_dropping_different_slots():
    # stream 0 keeps slots 0, 1 (nothing moves); stream 1 keeps slots 2, 3 (both move into slots 0, 1);
    # stream 2 keeps slots 1, 2 (one moves)
    keys = torch.arange(3 * 4, dtype=torch.float32).view(3, 1, 4, 1).expand(3, 1, 4, 2).contiguous()
    layer = build_layer(keys)
    ranking = torch.tensor([[4.0, 3.0, 2.0, 1.0], [1.0, 2.0, 3.0, 4.0], [1.0, 4.0, 3.0, 2.0]])
    EvictCompressor().compress(layer, ranking, budget=2)
    assert layer.length == 2
    assert [stored_tokens(layer, b) for b in range(3)] == [[0, 1], [2, 3], [1, 2]]
    for b in range(3):
        tokens = layer.meta.token[b, :2]
        assert layer.keys[b, 0, :2, 0].tolist() == (b * 4 + tokens).float().tolist()  # keys moved with their meta
        assert layer.values[b, 0, :2, 0].tolist() == (10.0 * (b * 4 + tokens)).tolist()


# ------------------------------------------------------------------------------------------------------------------
# §5.1-5.3 merging
# ------------------------------------------------------------------------------------------------------------------


def test_merge_target_is_the_nearest_by_head_averaged_cosine_not_dot_product():
    # target 0: a huge key roughly aligned; target 1: a small key exactly aligned. Dot product picks 0, cosine 1.
    keys = torch.tensor([[[[10.0, 8.0], [0.1, 0.0], [1.0, 0.05]]]])
    layer = build_layer(keys, mass=[1.0, 1.0, 1.0])
    merge_into_targets(layer, torch.tensor([[False, False, True]]), torch.tensor([[True, True, False]]))
    assert layer.meta.merged[0, :2].tolist() == [1, 2]
    torch.testing.assert_close(layer.keys[0, 0, 1], (keys[0, 0, 1] + keys[0, 0, 2]) / 2, rtol=0, atol=1e-7)
    torch.testing.assert_close(layer.keys[0, 0, 0], keys[0, 0, 0], rtol=0, atol=0)


def test_merge_is_independent_per_stream_and_only_into_targets():
    # two streams with mirrored geometry: stream 0 merges into slot 0, stream 1 into slot 1
    keys = torch.tensor([[[[1.0, 0.0], [0.0, 1.0], [1.0, 0.1]]], [[[1.0, 0.0], [0.0, 1.0], [0.1, 1.0]]]])
    values = torch.tensor([[[[1.0], [2.0], [4.0]]], [[[1.0], [2.0], [4.0]]]])
    layer = build_layer(keys, values=values, mass=[1.0, 3.0, 1.0])
    merge_into_targets(layer, torch.tensor([[False, False, True]] * 2), torch.tensor([[True, True, False]] * 2))
    assert layer.values[0, 0, :2, 0].tolist() == [2.5, 2.0]  # (1*1 + 1*4) / 2
    assert layer.values[1, 0, :2, 0].tolist() == [1.0, 2.5]  # (3*2 + 1*4) / 4
    assert layer.meta.mass[:, :2].tolist() == [[2.0, 3.0], [1.0, 4.0]]
    # slot 0 of stream 1 is not a target even though the source is close to it: only `targets` may absorb
    layer = build_layer(keys, values=values, mass=[1.0, 3.0, 1.0])
    merge_into_targets(layer, torch.tensor([[False, False, True]] * 2), torch.tensor([[False, True, False]] * 2))
    assert layer.meta.merged[:, :2].tolist() == [[1, 2], [1, 2]]


def test_merge_compressor_protects_frame0_unless_merge_into_protected():
    # slot 0 protected (frame 0) and identical in direction to the source; slot 1 a retained ordinary token
    keys = torch.tensor([[[[1.0, 0.0], [0.6, 0.8], [2.0, 0.0], [0.6, 0.7]]]])
    protected = torch.tensor([[True, False, False, False]])
    ranking = torch.tensor([[float("inf"), 3.0, 2.0, 1.0]])  # budget 2: keep 0 (protected) and 1; out: 2, 3

    layer = build_layer(keys, mass=[1.0, 1.0, 1.0, 1.0], protected=protected, frame=[0, 1, 1, 1])
    MergeCompressor().compress(layer, ranking.clone(), budget=2)
    assert layer.meta.merged[0, :2].tolist() == [1, 3]  # both out tokens went to the only unprotected target
    assert layer.keys[0, 0, 0].tolist() == [1.0, 0.0] and layer.meta.mass[0, 0].item() == 1.0

    layer = build_layer(keys, mass=[1.0, 1.0, 1.0, 1.0], protected=protected, frame=[0, 1, 1, 1])
    MergeCompressor(merge_into_protected=True).compress(layer, ranking.clone(), budget=2)
    assert layer.meta.merged[0, :2].tolist() == [2, 2]  # slot 2 -> protected slot 0, slot 3 -> slot 1
    assert layer.keys[0, 0, 0].tolist() == [1.5, 0.0] and layer.meta.mass[0, 0].item() == 2.0
    assert bool(layer.meta.protected[0, 0]) and layer.meta.frame[0, 0].item() == 0


def test_merge_conserves_mass_and_averages_keys_and_values_on_random_layers():
    generator = torch.Generator().manual_seed(3)
    batch, heads, tokens, dim = 2, 3, 20, 5
    keys = torch.randn(batch, heads, tokens, dim, generator=generator)
    values = torch.randn(batch, heads, tokens, dim, generator=generator)
    mass = torch.rand(batch, tokens, generator=generator) + 0.1
    merged = torch.randint(1, 4, (batch, tokens), generator=generator)
    layer = build_layer(keys, values=values, mass=mass, merged=merged)
    sources = torch.zeros(batch, tokens, dtype=torch.bool)
    sources[0, 10:] = True
    sources[1, ::2] = True  # 10 sources each, different slots
    targets = ~sources
    merge_into_targets(layer, sources, targets)

    normalised = torch.nn.functional.normalize(keys.double(), dim=-1)
    for b in range(batch):
        similarity = torch.einsum("hid,hjd->ij", normalised[b], normalised[b]) / heads
        similarity[:, ~targets[b]] = -float("inf")
        assignment = similarity.argmax(-1)
        for j in targets[b].nonzero().flatten().tolist():
            members = [j] + [i for i in sources[b].nonzero().flatten().tolist() if assignment[i] == j]
            m = mass[b, members].double()
            expected_k = (keys[b][:, members].double() * m.view(1, -1, 1)).sum(1) / m.sum()
            expected_v = (values[b][:, members].double() * m.view(1, -1, 1)).sum(1) / m.sum()
            torch.testing.assert_close(layer.keys[b, :, j].double(), expected_k, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(layer.values[b, :, j].double(), expected_v, rtol=1e-5, atol=1e-6)
            assert layer.meta.mass[b, j].item() == pytest.approx(m.sum().item(), rel=1e-6)
            assert layer.meta.merged[b, j].item() == merged[b, members].sum().item()
        # total mass of retained + merged is conserved
        assert layer.meta.mass[b, :tokens][targets[b]].sum().item() == pytest.approx(mass[b].sum().item(), rel=1e-6)
        assert layer.meta.merged[b, :tokens][targets[b]].sum().item() == merged[b].sum().item()


# ------------------------------------------------------------------------------------------------------------------
# §7 budgets
# ------------------------------------------------------------------------------------------------------------------


def _allocator(**config) -> BudgetAllocator:
    allocator = BudgetAllocator(StreamCacheConfig(**config), num_layers=L)
    allocator.configure(P, (3, 4))
    return allocator


def test_anchor_share_and_floor():
    assert anchor_share(StreamCacheConfig(anchor_eta=0.05), (3, 4)) == 2  # ceil(0.6) patches + camera
    assert anchor_share(StreamCacheConfig(anchor_eta=0.25), (3, 4)) == 4
    assert _allocator(budget=1000, anchor_max=3).floor == 17 + 3 * 2 + 17 == layer_floor(3)
    assert _allocator(budget=1000, anchor_max=0).floor == 34


def test_uniform_budgets_are_floor_of_budget_over_layers():
    assert _allocator(budget=1000, budget_allocation="uniform").budgets == [250] * 4
    allocator = _allocator(budget=1003, budget_allocation="uniform")
    assert allocator.budgets == [250] * 4 and sum(allocator.budgets) <= 1003
    for layer, score in enumerate([0.1, 0.9, 0.5, 0.5]):  # observations do not move uniform budgets
        allocator.observe(layer, score)
    allocator.reallocate()
    assert allocator.budgets == [250] * 4


def test_dynamic_budgets_by_hand():
    allocator = _allocator(budget=400, budget_allocation="dynamic", budget_temperature=0.5, anchor_max=3)
    assert allocator.floor == 40 and allocator.budgets == [100] * 4  # uniform until every layer was observed
    for layer, score in enumerate([0.2, 0.4, 0.4]):
        allocator.observe(layer, score)
    allocator.reallocate()
    assert allocator.budgets == [100] * 4
    allocator.observe(3, 0.6)
    allocator.reallocate()
    # spare 400 - 4 * 40 = 240 split by softmax((1 - s) / 0.5) = softmax([1.6, 1.2, 1.2, 0.8])
    logits = [1.6, 1.2, 1.2, 0.8]
    weights = [math.exp(x) / sum(math.exp(y) for y in logits) for x in logits]
    assert [round(w, 4) for w in weights] == [0.3584, 0.2403, 0.2403, 0.1611]
    assert allocator.budgets == [40 + math.floor(240 * w) for w in weights] == [126, 97, 97, 78]
    assert sum(allocator.budgets) == 398 <= 400


def test_dynamic_softmax_direction_floors_and_temperature():
    # a lower mean ranking score gets more budget
    allocator = _allocator(budget=1000, budget_allocation="dynamic", anchor_max=0)
    for layer, score in enumerate([0.9, 0.1, 0.5, 0.3]):
        allocator.observe(layer, score)
    allocator.reallocate()
    b = allocator.budgets
    assert b[1] > b[3] > b[2] > b[0]
    # an extreme temperature sends (almost) the whole spare to one layer; no layer drops below its floor
    allocator = _allocator(budget=1000, budget_allocation="dynamic", anchor_max=3, budget_temperature=0.01)
    for layer, score in enumerate([0.0, 1.0, 1.0, 1.0]):
        allocator.observe(layer, score)
    allocator.reallocate()
    assert allocator.budgets[1:] == [40, 40, 40] and allocator.budgets[0] == 1000 - 3 * 40
    # a large temperature is close to uniform
    allocator = _allocator(budget=1000, budget_allocation="dynamic", anchor_max=3, budget_temperature=1000.0)
    for layer, score in enumerate([0.0, 1.0, 1.0, 1.0]):
        allocator.observe(layer, score)
    allocator.reallocate()
    assert max(allocator.budgets) - min(allocator.budgets) <= 1


def test_dynamic_budgets_never_exceed_the_total_and_reset():
    generator = torch.Generator().manual_seed(0)
    for trial in range(200):
        budget = int(torch.randint(160, 5000, (1,), generator=generator))
        temperature = float(torch.rand(1, generator=generator)) * 2 + 0.01
        allocator = _allocator(budget=budget, budget_allocation="dynamic", budget_temperature=temperature)
        for layer in range(L):
            allocator.observe(layer, float(torch.rand(1, generator=generator)))
        allocator.reallocate()
        assert sum(allocator.budgets) <= budget, (trial, budget, allocator.budgets)
        assert min(allocator.budgets) >= allocator.floor == 40
    allocator.reset()
    assert allocator.state() == {"floor": None, "mean_scores": [None] * L, "budgets": []}


def test_dynamic_state_does_not_leak_across_a_cache_reset(tiny_model, fixture_inputs):
    images = fixture_inputs["images"]
    other = images.flip(-1).contiguous()
    options = StreamCacheConfig(compressor="hybrid", budget=L * 34 + 20, anchor_max=0, camera_budget=48)

    def run(cache, frames):
        with torch.no_grad():
            return [tiny_model(frames[:, t : t + 1], cache=cache) for t in range(frames.shape[1])]

    reused = StreamVGGTCache(tiny_model.config, options)
    run(reused, images)
    assert all(s is not None for s in reused.budgets.mean_scores)
    reused.reset()
    assert reused.budgets.state() == {"floor": None, "mean_scores": [None] * L, "budgets": []}
    again = run(reused, other)
    fresh = run(StreamVGGTCache(tiny_model.config, options), other)
    for a, b in zip(again, fresh):
        assert torch.equal(a.depth, b.depth) and torch.equal(a.pose_enc, b.pose_enc)


# ------------------------------------------------------------------------------------------------------------------
# §7 the configuration error for an impossible budget
# ------------------------------------------------------------------------------------------------------------------


def _untouched(cache) -> None:
    assert cache.frames_seen == 0 and cache.num_streams is None and cache.frame_size is None
    assert cache.stored_tokens() == [0] * L and cache.get_seq_length() == 0
    assert all(not layer.is_initialized for layer in cache.layers)
    assert not cache.camera.storage.is_initialized and cache.camera.stored_tokens() == [0] * NUM_CAMERA_CACHES
    assert cache.last_stats == [] and cache.memory_bytes() == 0


@pytest.mark.parametrize(
    "anchor_max,budget,numbers",
    [
        (0, 135, ["cache budget 135", "4 global layers x 34 tokens", "budget >= 136", "got 33 per layer"]),
        (3, 159, ["cache budget 159", "4 global layers x 40 tokens", "3 anchors x 2 protected", "budget >= 160"]),
    ],
)
def test_an_impossible_budget_raises_when_the_stream_starts(tiny_model, fixture_inputs, anchor_max, budget, numbers):
    frame = fixture_inputs["images"][:, :1]
    config = StreamCacheConfig(compressor="evict", budget=budget, anchor_max=anchor_max)
    cache = StreamVGGTCache(tiny_model.config, config)
    _untouched(cache)  # constructing the cache does not check anything yet
    with pytest.raises(ValueError) as error, torch.no_grad():
        tiny_model(frame, cache=cache)
    message = str(error.value)
    for number in numbers:
        assert number in message, message
    _untouched(cache)
    # the same through model.stream, and one token more is accepted
    with pytest.raises(ValueError, match=f"budget >= {budget + 1}"):
        next(tiny_model.stream([frame[:, 0]], compressor="hybrid", budget=budget, anchor_max=anchor_max))
    output = next(tiny_model.stream([frame[:, 0]], compressor="hybrid", budget=budget + 1, anchor_max=anchor_max))
    assert output.cache.frames_seen == 1 and output.cache.budgets.floor == layer_floor(anchor_max)


def test_an_impossible_budget_leaves_the_budget_allocator_untouched(tiny_model, fixture_inputs):
    cache = StreamVGGTCache(tiny_model.config, StreamCacheConfig(compressor="evict", budget=100, anchor_max=0))
    before = cache.budgets.state()
    with pytest.raises(ValueError, match="budget 100"), torch.no_grad():
        tiny_model(fixture_inputs["images"][:, :1], cache=cache)
    assert cache.budgets.state() == before


def test_an_impossible_camera_budget_raises_with_the_numbers(tiny_model, fixture_inputs):
    config = StreamCacheConfig(compressor="merge", budget=1000, anchor_max=1, camera_budget=47)
    cache = StreamVGGTCache(tiny_model.config, config)
    with pytest.raises(ValueError) as error, torch.no_grad():
        tiny_model(fixture_inputs["images"][:, :1], cache=cache)
    message = str(error.value)
    assert "camera_budget 47" in message and "2 tokens per cache" in message and "camera_budget >= 48" in message
    _untouched(cache)


def test_no_budget_check_for_the_unbounded_cache(tiny_model, fixture_inputs):
    output = next(tiny_model.stream([fixture_inputs["images"][:, 0]], compressor="none", budget=1, camera_budget=1))
    assert output.cache.stored_tokens() == [P] * L


# ------------------------------------------------------------------------------------------------------------------
# kvpress-style smoke test over default_compressors.py
# ------------------------------------------------------------------------------------------------------------------

SMOKE_FRAMES = 6


@pytest.fixture(scope="module", autouse=True)
def single_thread():
    """The fixture model's ops are tiny: one intra-op thread is faster (and steadier on a loaded machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
SMOKE_OUTPUTS = ("pose_enc", "extrinsics", "intrinsics", "depth", "depth_conf", "world_points", "world_points_conf")
CASES = list(compressor_cases())


@pytest.fixture(scope="module")
def smoke_stream() -> torch.Tensor:
    return synthetic_stream(SMOKE_FRAMES, seed=7, step=(2, 3))


@pytest.mark.parametrize("options", [c[1] for c in CASES], ids=[c[0] for c in CASES])
def test_default_compressors_hold_their_budgets_and_stay_finite(tiny_model, smoke_stream, options):
    frames = [smoke_stream[:, t] for t in range(SMOKE_FRAMES)]
    bounded = options["compressor"] != "none"
    per_camera_cache = options["camera_budget"] // NUM_CAMERA_CACHES
    for t, output in enumerate(tiny_model.stream(frames, **options)):
        cache = output.cache
        for name in SMOKE_OUTPUTS:
            assert bool(torch.isfinite(getattr(output, name)).all()), f"frame {t}: {name} is not finite"
        stored = cache.stored_tokens()
        if not bounded:
            assert stored == [(t + 1) * P] * L
            continue
        budgets = [cache.budgets.layer_budget(layer) for layer in range(L)]
        assert all(s <= b for s, b in zip(stored, budgets)), (t, stored, budgets)
        assert sum(stored) <= options["budget"] and sum(budgets) <= options["budget"]
        assert all(c <= per_camera_cache for c in cache.camera.stored_tokens())
        assert sum(cache.camera.stored_tokens()) <= options["camera_budget"]
        for layer in cache.layers:  # frame 0 is always fully stored and protected
            frame0 = layer.meta.frame[:, : layer.length] == 0
            assert int(frame0.sum()) == P and bool(layer.meta.protected[:, : layer.length][frame0].all())
    if bounded:
        assert sum(stored) < SMOKE_FRAMES * P * L  # the budget was reached: tokens had to leave
