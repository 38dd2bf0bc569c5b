"""The per-layer budgets (design/cache.md §7): `UniformBudgetAllocator`, `DynamicBudgetAllocator` by hand, their state
across a cache reset, and the configuration error for an impossible budget.
"""

from __future__ import annotations

import math

import pytest
import torch
from default_compressors import NUM_CAMERA_CACHES, NUM_GLOBAL_LAYERS, TOKENS_PER_FRAME, layer_floor

from streamcache_vggt import StreamCacheConfig
from streamcache_vggt.cache_budget import BUDGET_ALLOCATORS, BudgetAllocator, anchor_share

P = TOKENS_PER_FRAME
L = NUM_GLOBAL_LAYERS


# ------------------------------------------------------------------------------------------------------------------
# §7 budgets
# ------------------------------------------------------------------------------------------------------------------


def _allocator(**config) -> BudgetAllocator:
    cache_config = StreamCacheConfig(**config)
    allocator = BUDGET_ALLOCATORS.from_cache_config(cache_config.budget_allocation, cache_config, L)
    allocator.configure(P, (3, 4))
    return allocator


def test_anchor_share_and_floor():
    assert anchor_share(StreamCacheConfig(anchor_eta=0.05).anchor_eta, (3, 4)) == 2  # ceil(0.6) patches + camera
    assert anchor_share(StreamCacheConfig(anchor_eta=0.25).anchor_eta, (3, 4)) == 4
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

    def run(session, frames):
        with torch.no_grad():
            return [tiny_model(frames[:, t : t + 1], session=session) for t in range(frames.shape[1])]

    session = tiny_model.new_session(options)
    reused = session.cache
    run(session, images)
    assert all(s is not None for s in reused.budgets.mean_scores)
    reused.reset()
    assert reused.budgets.state() == {"floor": None, "mean_scores": [None] * L, "budgets": []}
    again = run(session, other)
    fresh = run(tiny_model.new_session(options), other)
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
    session = tiny_model.new_session(config)
    cache = session.cache
    _untouched(cache)  # constructing the cache does not check anything yet
    with pytest.raises(ValueError) as error, torch.no_grad():
        tiny_model(frame, session=session)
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
    session = tiny_model.new_session(StreamCacheConfig(compressor="evict", budget=100, anchor_max=0))
    cache = session.cache
    before = cache.budgets.state()
    with pytest.raises(ValueError, match="budget 100"), torch.no_grad():
        tiny_model(fixture_inputs["images"][:, :1], session=session)
    assert cache.budgets.state() == before


def test_an_impossible_camera_budget_raises_with_the_numbers(tiny_model, fixture_inputs):
    config = StreamCacheConfig(compressor="merge", budget=1000, anchor_max=1, camera_budget=47)
    session = tiny_model.new_session(config)
    cache = session.cache
    with pytest.raises(ValueError) as error, torch.no_grad():
        tiny_model(fixture_inputs["images"][:, :1], session=session)
    message = str(error.value)
    assert "camera_budget 47" in message and "2 tokens per cache" in message and "camera_budget >= 48" in message
    _untouched(cache)


def test_no_budget_check_for_the_unbounded_cache(tiny_model, fixture_inputs):
    output = next(tiny_model.stream([fixture_inputs["images"][:, 0]], compressor="none", budget=1, camera_budget=1))
    assert output.cache.stored_tokens() == [P] * L


# ------------------------------------------------------------------------------------------------------------------
# a new allocator is one registered class: this file alone adds one and streams with it (issue 28 item 2)
# ------------------------------------------------------------------------------------------------------------------


class RampBudgetAllocator(BudgetAllocator):
    """Layer ``l`` keeps its floor plus ``(l + 1) / (1 + ... + L)`` of the spare: deeper layers keep more."""

    moving = False  # fixed budgets: the storage keeps no slack for them

    def split(self, floor: int) -> list[int]:
        spare, weights = self.budget - self.num_layers * floor, self.num_layers * (self.num_layers + 1) // 2
        return [floor + spare * (layer + 1) // weights for layer in range(self.num_layers)]

    def max_layer_budget(self) -> int:
        return self.split(self._configured_floor())[-1]

    def min_layer_budget(self) -> int:
        return self.split(self._configured_floor())[0]


@pytest.fixture
def ramp(monkeypatch):
    """"ramp" registered for one test (and gone after it, so the built-in names elsewhere stay the built-in ones)."""
    monkeypatch.setitem(BUDGET_ALLOCATORS._entries, "ramp", RampBudgetAllocator)


@pytest.mark.parametrize("static", [False, True])
def test_an_allocator_registered_here_alone_bounds_a_stream(tiny_model, ramp, static):
    """Budget 4 x 4 x 17 = 272, floor 17 + 2 + 17 = 36 (one anchor of 2 tokens): the spare 128 splits 1:2:3:4, so the
    layers keep 36 + 12, + 25, + 38, + 51 = 48, 61, 74, 87 tokens. Eager: one shared pool holding them within its
    limit budget + P = 289 slots (fixed budgets: no slack; a step that does not fit the view detours); static shapes:
    a window of the largest budget + P = 104 slots per layer."""
    from default_compressors import synthetic_stream

    budgets = [48, 61, 74, 87]
    session = tiny_model.new_session(compressor="evict", budget=L * 4 * P, budget_allocation="ramp", anchor_max=1,
                                     camera_budget=NUM_CAMERA_CACHES * 6)
    session.cache.static_shapes = static  # what compile=True selects, here without compiling
    assert isinstance(session.cache.budgets, RampBudgetAllocator)
    images = synthetic_stream(10, seed=0)
    with torch.no_grad():
        for t, output in enumerate(tiny_model.stream([images[:, i] for i in range(images.shape[1])], session=session)):
            cache = output.cache
            assert [stats.budget for stats in cache.last_stats] == budgets
            assert cache.stored_tokens() == [min((t + 1) * P, budget) for budget in budgets], t
            assert torch.isfinite(output.depth).all()
    if static:
        assert cache.pool is None and cache.capacity_tokens() == [87 + P] * L
    else:
        assert cache.pool is not None and sum(budgets) <= cache.pool.capacity <= L * 4 * P + P
