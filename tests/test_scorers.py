"""Unit tests of the scoring steps with hand-checkable numbers (design/cache.md §4): `normalised_ranks`,
`smooth_patch_scores`, `key_diversity`, `min_max_normalise`, `hybrid_ranking`, the scorers (`FFNNormScorer`,
`CLCESScorer`) and the `TokenRanker` that chains them.
"""

from __future__ import annotations

import math

import pytest
import torch
from default_compressors import TOKENS_PER_FRAME

from streamcache_vggt import StreamCacheConfig
from streamcache_vggt.cache_policies import SCORERS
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
from streamcache_vggt.score_ranking import TokenRanker

P = TOKENS_PER_FRAME
SQRT12 = math.sqrt(12.0)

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


def test_scorers_are_built_from_the_config():
    config = StreamCacheConfig(scorer="clces", clces_window=3, clces_lambda=0.25)
    assert SCORERS.from_cache_config(config.scorer, config) == CLCESScorer(window=3, strength=0.25)
    assert isinstance(SCORERS.from_cache_config("ffn", StreamCacheConfig(scorer="ffn")), FFNNormScorer)


# ------------------------------------------------------------------------------------------------------------------
# the ranking pipeline (TokenRanker)
# ------------------------------------------------------------------------------------------------------------------


def test_ranker_is_built_from_the_config():
    config = StreamCacheConfig(scorer="clces", clces_window=2, clces_lambda=1.0, spatial_alpha=0.25, hybrid_beta=0.7)
    ranker = TokenRanker.from_cache_config(config)
    assert ranker == TokenRanker(scorer=CLCESScorer(window=2, strength=1.0), spatial_alpha=0.25, hybrid_beta=0.7)


def test_ranker_chains_enhance_smoothing_diversity_and_hybrid_ranking():
    """The ranker's output equals the steps of design/cache.md §4 applied by hand, in order, over a step's layers."""
    generator = torch.Generator().manual_seed(5)
    grid, start, frames = (3, 4), 5, 1
    tokens_per_frame = start + grid[0] * grid[1]
    ranker = TokenRanker(scorer=CLCESScorer(window=3, strength=0.5), spatial_alpha=0.5, hybrid_beta=0.6)
    ranker.begin_step(tokens_per_frame, grid, start)
    scorer = CLCESScorer(window=3, strength=0.5)
    context = ScoringContext(layer_idx=0, tokens_per_frame=tokens_per_frame)
    stored = 2 * tokens_per_frame
    for layer_idx in range(3):
        raw = torch.rand(2, frames * tokens_per_frame, generator=generator)
        context.layer_idx = layer_idx
        enhanced = scorer.enhance(raw.view(2, frames, tokens_per_frame), context)
        expected_new = smooth_patch_scores(enhanced, grid, start, 0.5).reshape(2, -1)
        new_scores = ranker.new_token_scores(layer_idx, raw)
        assert torch.equal(new_scores, expected_new)

        keys = torch.randn(2, 2, stored + tokens_per_frame, 4, generator=generator)
        protected = torch.zeros(2, stored + tokens_per_frame, dtype=torch.bool)
        protected[:, :3] = True
        is_new = torch.zeros_like(protected)
        is_new[:, stored:] = True
        diversity = key_diversity(keys, ~is_new & ~protected)
        padded = torch.zeros(2, stored + tokens_per_frame)
        padded[:, stored:] = expected_new
        expected = hybrid_ranking(padded, diversity, is_new, protected, 0.6)
        assert torch.equal(ranker.rank(keys, protected, padded, is_new[:1]), expected)
        # static shapes: unfilled slots after the filled ones change nothing else and rank at -inf
        spare = torch.randn(2, 2, 4, 4, generator=generator)
        padded_keys = torch.cat([keys, spare], dim=2)
        padded_protected = torch.cat([protected, torch.tensor([[True, False, True, False]] * 2)], dim=1)
        valid = torch.arange(stored + tokens_per_frame + 4).unsqueeze(0) < stored + tokens_per_frame
        scores = torch.cat([padded, torch.full((2, 4), 99.0)], dim=1)
        new_slots = torch.cat([is_new[:1], torch.zeros(1, 4, dtype=torch.bool)], dim=1)
        static = ranker.rank(padded_keys, padded_protected, scores, new_slots, valid)
        torch.testing.assert_close(static[:, : stored + tokens_per_frame], expected, rtol=0, atol=1e-6)
        assert bool((static[:, stored + tokens_per_frame :] == float("-inf")).all())
    ranker.end_step()
    with pytest.raises(RuntimeError, match="begin_step"):
        ranker.new_token_scores(0, torch.rand(1, tokens_per_frame))


def test_rank_by_diversity_protects_with_infinity():
    keys = torch.tensor([[[[2.0, 0.0], [0.0, 3.0], [1.0, 1.0]]]])
    protected = torch.tensor([[False, False, True]])
    ranking = TokenRanker.rank_by_diversity(keys, protected)
    torch.testing.assert_close(ranking[0, :2], key_diversity(keys, ~protected)[0, :2], rtol=0, atol=0)
    assert math.isinf(ranking[0, 2].item())


def test_the_smoothing_kernel_is_real_data_when_first_imported_under_a_meta_device():
    """The package imports its scoring modules lazily, possibly first inside transformers' meta-device model
    construction: a module-level tensor created there would have no data (seen: "Cannot copy out of meta tensor")."""
    import subprocess
    import sys

    code = (
        "import torch\n"
        "with torch.device('meta'):\n"
        "    from streamcache_vggt.score_base import BINOMIAL_KERNEL\n"
        "assert BINOMIAL_KERNEL.device.type == 'cpu', BINOMIAL_KERNEL.device\n"
        "assert BINOMIAL_KERNEL.sum().item() == 1.0\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
