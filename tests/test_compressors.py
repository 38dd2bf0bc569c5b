"""Unit tests of the compressors with hand-checkable numbers (design/cache.md §5): `rank_slots`, the retain /
merge / evict split of every compressor, the compaction, `merge_into_targets`; and a kvpress-style smoke test over
the table of `default_compressors.py`.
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
    synthetic_stream,
)

from streamcache_vggt import StreamCacheConfig
from streamcache_vggt.cache_layer_growing import GrowingLayer
from streamcache_vggt.cache_layers import StreamCacheLayer
from streamcache_vggt.cache_policies import COMPRESSORS
from streamcache_vggt.cache_token_meta import TokenMeta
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

P = TOKENS_PER_FRAME
L = NUM_GLOBAL_LAYERS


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
    layer = GrowingLayer()  # own buffers holding exactly these tokens
    layer.update(keys, values, token_meta=meta)
    return layer


def stored_tokens(layer: StreamCacheLayer, b: int = 0) -> list[int]:
    return sorted(layer.meta.token[b, : layer.length].tolist())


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


def test_compressors_are_built_from_the_config():
    config = StreamCacheConfig(compressor="hybrid", merge_ratio=0.3, merge_into_protected=True)
    hybrid = COMPRESSORS.from_cache_config(config.compressor, config)
    assert isinstance(hybrid, HybridCompressor) and hybrid.merge_ratio == 0.3 and hybrid.merge_into_protected
    assert COMPRESSORS.from_cache_config("merge", StreamCacheConfig(compressor="merge")).merge_into_protected is False
    assert isinstance(COMPRESSORS.from_cache_config("evict", StreamCacheConfig(compressor="evict")), EvictCompressor)
    assert isinstance(COMPRESSORS.from_cache_config("none", StreamCacheConfig(compressor="none")), NoCompressor)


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
# kvpress-style smoke test over default_compressors.py
# ------------------------------------------------------------------------------------------------------------------

SMOKE_FRAMES = 6


pytestmark = pytest.mark.usefixtures("single_thread")  # conftest: one intra-op thread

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
        budgets = cache.budgets.budgets
        assert all(s <= b for s, b in zip(stored, budgets)), (t, stored, budgets)
        assert sum(stored) <= options["budget"] and sum(budgets) <= options["budget"]
        assert all(c <= per_camera_cache for c in cache.camera.stored_tokens())
        assert sum(cache.camera.stored_tokens()) <= options["camera_budget"]
        for layer in cache.layers:  # frame 0 is always fully stored and protected
            frame0 = layer.meta.frame[:, : layer.length] == 0
            assert int(frame0.sum()) == P and bool(layer.meta.protected[:, : layer.length][frame0].all())
    if bounded:
        assert sum(stored) < SMOKE_FRAMES * P * L  # the budget was reached: tokens had to leave
