"""The global layers' shared KV pool of an eager bounded cache (`cache_pool.SharedKVPool`, issue 21).

What must hold: every layer always finds exactly its stored tokens, in order, whatever path its step took (a view
of the pool, a detour through a transient buffer, a repack); the segments never overlap; the pool stays at
budget + one step (+ slack) once the stream is full; where a segment lies never changes what the model computes;
and a saved session restores the layout slot for slot.
"""

from __future__ import annotations

import random

import pytest
import torch
from default_compressors import NUM_GLOBAL_LAYERS, TOKENS_PER_FRAME, synthetic_stream

from streamcache_vggt.cache_pool import SharedKVPool
from streamcache_vggt.cache_token_meta import TokenMeta
from streamcache_vggt.session_checks import check_cache_metadata

P = TOKENS_PER_FRAME
L = NUM_GLOBAL_LAYERS
OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")

pytestmark = pytest.mark.usefixtures("single_thread")


# ------------------------------------------------------------------------------------------------------------------
# the pool on its own: token ids as keys, a reference list per layer
# ------------------------------------------------------------------------------------------------------------------


def _ids(pool: SharedKVPool, layer: int) -> list[int]:
    keys, values, meta = pool.gather(layer)
    assert torch.equal(keys, values) and keys[0, 0, :, 0].tolist() == meta.token[0].tolist()
    return [int(v) for v in keys[0, 0, :, 0].tolist()]


def _assert_disjoint(pool: SharedKVPool) -> None:
    owner = [-1] * pool.capacity
    for layer in range(pool.num_layers):
        for start, stop in pool.pieces(layer):
            for slot in range(start, stop):
                assert owner[slot] == -1, f"slot {slot} held by layers {owner[slot]} and {layer}"
                owner[slot] = layer
    assert sum(pool.slots(layer) for layer in range(pool.num_layers)) == pool.capacity


def _step(pool: SharedKVPool, layer: int, new_ids: list[int], kept: int, reference: list[list[int]],
          rng: random.Random) -> None:
    """One layer step as the cache does it: open, write the new tokens, keep ``kept`` (survivors at the end), close."""
    new = torch.tensor(new_ids, dtype=torch.float32).view(1, 1, -1, 1)
    working = pool.open(layer, len(new_ids), new, torch.float32)
    stored = working.stored
    assert [int(v) for v in working.keys[0, 0, :stored, 0].tolist()] == reference[layer]
    working.keys[:, :, stored:] = new
    working.values[:, :, stored:] = new
    working.meta.token[:, stored:] = torch.tensor(new_ids, dtype=torch.int32)
    everything = reference[layer] + new_ids
    survivors = sorted(rng.sample(range(len(everything)), kept))
    order = torch.tensor(survivors)
    total = len(everything)
    for buffer in (working.keys, working.values):
        buffer[:, :, total - kept :] = buffer[:, :, order].clone()
    working.meta.token[:, total - kept :] = working.meta.token[:, order].clone()
    pool.close(layer, kept)
    reference[layer] = [everything[i] for i in survivors]


@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_every_layer_keeps_exactly_its_tokens_through_views_detours_and_repacks(seed, moving):
    """Random budgets (moving ones jump by up to two frames between steps), random survivors, frames of 1-2 steps:
    after every step each layer reads back exactly its tokens in order, no two segments share a slot, and all
    three paths were taken."""
    rng = random.Random(seed)
    layers, tokens, budget = 3, 5, 60
    pool = SharedKVPool(layers)
    reference: list[list[int]] = [[] for _ in range(layers)]
    next_id = 1
    for _ in range(80):
        frames = rng.choice([1, 1, 1, 2])
        step = frames * tokens
        if moving:
            cut = sorted(rng.sample(range(1, budget), layers - 1))
            budgets = [b - a for a, b in zip([0, *cut], [*cut, budget])]
            budgets = [max(b, step) for b in budgets]
        else:
            budgets = [budget // layers] * layers
        pool.begin_step(budgets, step, sum(budgets), moving)
        for layer in range(layers):
            new_ids = list(range(next_id, next_id + step))
            next_id += step
            kept = min(len(reference[layer]) + step, budgets[layer])
            _step(pool, layer, new_ids, kept, reference, rng)
            _assert_disjoint(pool)
            assert _ids(pool, layer) == reference[layer]
        for layer in range(layers):
            assert _ids(pool, layer) == reference[layer]
        pool.shrink_if_oversized()
        _assert_disjoint(pool)
    assert pool.detours > 0 and pool.repacks > 0
    assert pool.capacity <= pool.limit + pool.slack + 2 * tokens


def test_a_wrapped_segment_reads_and_protects_in_two_pieces():
    pool = SharedKVPool(2)
    keys = torch.arange(1, 5, dtype=torch.float32).view(1, 1, 4, 1)
    meta = TokenMeta.empty(1, 4, "cpu")
    meta.token[:] = torch.arange(1, 5)
    pool.prepare_restore({"capacity": 10, "starts": [8, 0], "members": [0, 1]}, [4, 0], keys)
    pool.fill(0, keys, keys.clone(), meta)  # slots 8, 9, 0, 1
    assert pool.pieces(0) == [(8, 10), (0, 2)]
    assert _ids(pool, 0) == [1, 2, 3, 4]
    for piece in pool.meta_pieces(0):
        piece.protected.fill_(True)
    assert pool.meta.protected[0].tolist() == [True, True] + [False] * 6 + [True, True]


def test_an_abandoned_step_leaves_the_pool_as_it_was():
    """A step that failed after a layer's update (never compressed): the next step finds the layer unchanged."""
    pool = SharedKVPool(1)
    pool.begin_step([8], 4, 8, False)
    reference = [[]]
    _step(pool, 0, [1, 2, 3, 4], 4, reference, random.Random(0))
    new = torch.ones(1, 1, 4, 1)
    pool.open(0, 4, new, torch.float32)  # ... and the model raised before `close`
    working = pool.open(0, 4, new, torch.float32)
    assert working.stored == 4 and [int(v) for v in working.keys[0, 0, :4, 0].tolist()] == [1, 2, 3, 4]


def test_an_inconsistent_saved_pool_layout_is_refused():
    from streamcache_vggt.session_checks import _check_pool_layout

    _check_pool_layout({"capacity": 10, "starts": [8, 2]}, [4, 6])  # 8, 9, 0, 1 and 2..7: fits exactly
    with pytest.raises(ValueError, match="overlap"):
        _check_pool_layout({"capacity": 10, "starts": [8, 1]}, [4, 6])
    with pytest.raises(ValueError, match="smaller than"):
        _check_pool_layout({"capacity": 9, "starts": [8, 1]}, [4, 6])
    with pytest.raises(ValueError, match="outside"):
        _check_pool_layout({"capacity": 10, "starts": [10, 0]}, [4, 6])
    assert callable(check_cache_metadata)


# ------------------------------------------------------------------------------------------------------------------
# the pool in the model
# ------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stream() -> torch.Tensor:
    return synthetic_stream(14, seed=7, step=(1, 2))


def _options(compressor: str, allocation: str) -> dict:
    return dict(compressor=compressor, budget=L * 4 * P, budget_allocation=allocation, anchor_max=1,
                camera_budget=16 * 6)


def _run(model, stream, session=None, frames=None, **options):
    session = session or model.new_session(**options)
    results = []
    with torch.no_grad():
        for output in model.stream([stream[:, t] for t in frames or range(stream.shape[1])], session=session):
            results.append({name: getattr(output, name).clone() for name in OUTPUTS})
    return results, session


@pytest.mark.parametrize("compressor, allocation", [("hybrid", "dynamic"), ("evict", "uniform"),
                                                    ("merge", "dynamic")])
def test_where_the_tokens_lie_never_changes_the_results(tiny_model, stream, compressor, allocation, monkeypatch):
    """The same stream with every step detoured through a transient buffer (another layout at every frame) gives
    bit-identical outputs: the tokens a layer attends to are [stored | new] in the same order either way."""
    options = _options(compressor, allocation)
    normal, session = _run(tiny_model, stream, **options)
    pool = session.cache.pool
    views = stream.shape[1] * L - pool.detours
    assert pool.detours > 0 and views > pool.detours  # both paths taken; most steps are views
    monkeypatch.setattr(SharedKVPool, "_fits_view", lambda self, layer, new_tokens: False)
    detoured, session = _run(tiny_model, stream, **options)
    assert session.cache.pool.detours == stream.shape[1] * L
    for t, (a, b) in enumerate(zip(normal, detoured)):
        for name in OUTPUTS:
            assert torch.equal(a[name], b[name]), (t, name)


def test_the_demo_budget_pool_stays_at_budget_plus_one_frame(tiny_model, stream):
    """Uniform budgets, 14 frames: the pool is repacked twice while the stream fills and then holds exactly
    budget + P slots; each layer stores its budget."""
    _, session = _run(tiny_model, stream, **_options("hybrid", "uniform"))
    cache = session.cache
    assert cache.pool.capacity == L * 4 * P + P and cache.pool.repacks == 2
    assert cache.stored_tokens() == [4 * P] * L


def test_a_saved_session_restores_the_pool_slot_for_slot(tiny_model, stream, tmp_path):
    options = _options("hybrid", "dynamic")
    reference, _ = _run(tiny_model, stream, **options)
    _, session = _run(tiny_model, stream, frames=range(9), **options)
    session.save(tmp_path / "session.safetensors")
    pool = session.cache.pool
    resumed = tiny_model.load_session(tmp_path / "session.safetensors")
    restored = resumed.cache.pool
    assert restored is not None and restored.capacity == pool.capacity and restored.starts == pool.starts
    assert restored.lengths == pool.lengths
    for layer in range(L):
        for saved, loaded in zip(pool.gather(layer), restored.gather(layer)):
            if isinstance(saved, TokenMeta):
                assert all(torch.equal(a, b) for (_, a), (_, b) in zip(saved.items(), loaded.items()))
            else:
                assert torch.equal(saved, loaded)
    continued, _ = _run(tiny_model, stream, session=resumed, frames=range(9, stream.shape[1]))
    for a, b in zip(continued, reference[9:]):
        for name in OUTPUTS:
            assert torch.equal(a[name], b[name]), name


def test_a_layer_on_another_device_keeps_buffers_of_its_own(tiny_model, stream, monkeypatch, tmp_path):
    """With a device_map the global blocks may run on different devices: a layer whose keys are not on the pool's
    device leaves it at its first update and keeps bounded buffers of its own (simulated here by a pool that refuses
    layer 2); the others keep flowing, the results are the pooled ones to float rounding, and a saved session
    restores the split."""
    options = _options("hybrid", "dynamic")
    reference, _ = _run(tiny_model, stream, **options)
    accepts = SharedKVPool.accepts
    refused = {"calls": 0}

    def refuse_layer_2(self, keys):  # the layers' first updates come in order 0, 1, 2, 3
        refused["calls"] += 1
        return accepts(self, keys) and refused["calls"] != 3

    monkeypatch.setattr(SharedKVPool, "accepts", refuse_layer_2)
    split, session = _run(tiny_model, stream, **options)
    cache = session.cache
    assert cache.pool.members == [0, 1, 3] and cache.layers[2].pool is None
    assert cache.pool.lengths[2] == 0 and cache.layers[2].length == cache.stored_tokens()[2] > 0
    for a, b in zip(split, reference):
        for name in OUTPUTS:
            torch.testing.assert_close(a[name], b[name], rtol=1e-5, atol=1e-5)
    assert cache.memory_bytes() == cache.pool.nbytes() + cache.layers[2].memory_bytes() + cache.camera.memory_bytes()
    session.save(tmp_path / "split.safetensors")
    resumed = tiny_model.load_session(tmp_path / "split.safetensors")
    assert resumed.cache.pool.members == [0, 1, 3] and resumed.cache.layers[2].pool is None
    assert resumed.cache.stored_tokens() == cache.stored_tokens()
