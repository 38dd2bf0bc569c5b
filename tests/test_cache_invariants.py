"""The invariants of docs/design/cache.md §10, each pinned by a test, on the fixture model.

Every invariant runs on two streams of the fixture model (`cache_streams.py`: frames 42x56, P = 17 tokens per frame,
4 global layers, 4 x 4 camera caches):

* ``fixture``: the fixture's three frames played forward and back (0, 1, 2, 1, 0), so that compression at frames 2
  and 3 changes what frames 3 and 4 attend to (with only three frames the first compression would happen at the
  last frame and could not reach any output);
* ``synthetic``: 30 frames of a seeded smooth random texture moving across the view (`synthetic_stream`), with
  dynamic anchors enabled (``anchor_max = 2``, ``anchor_min_interval = 4``).

Budgets are tiny (about three frames per layer), so every compressor works at almost every frame.

§10.7 (memory and per-frame time stop growing once the budget is reached) is a benchmark
(``benchmarks/long_stream.py``), not a timed test; only its deterministic half, the cache's byte count, is pinned
here (`test_memory_stops_growing_once_the_budget_is_reached`).
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from cache_streams import (
    RAW_OUTPUTS,
    L,
    P,
    StreamCase,
    StreamRun,
    assert_caches_equal,
    assert_outputs_equal,
    cache_differs,
    cached_run,
    fixture_case,
    max_diff,
    outputs_differ,
    run_stream,
    synthetic_case,
)
from default_compressors import NUM_CAMERA_CACHES

from streamcache_vggt.cache_layer_growing import GrowingLayer
from streamcache_vggt.cache_layers import StreamCacheLayer
from streamcache_vggt.cache_token_meta import TokenMeta
from streamcache_vggt.compress_base import EVICTED, MERGED, PROTECTED, RETAINED, merge_into_targets

pytestmark = pytest.mark.usefixtures("single_thread")  # conftest: one intra-op thread


# The synthetic case is a 30-frame stream: its tests carry the declared `slow` marker (they still run by default).
@pytest.fixture(scope="module", params=["fixture", pytest.param("synthetic", marks=pytest.mark.slow)])
def case(request, fixture_inputs) -> StreamCase:
    return fixture_case(fixture_inputs) if request.param == "fixture" else synthetic_case()


# ------------------------------------------------------------------------------------------------------------------
# §10.1  budget >= everything seen  =>  every compressor equals `none` bit for bit
# ------------------------------------------------------------------------------------------------------------------

# every compressor, both scorers and both allocations appear at least once
COVERING_COMBOS = [
    ("evict", "ffn", "uniform"),
    ("merge", "clces", "dynamic"),
    ("hybrid", "clces", "uniform"),
]


@pytest.mark.parametrize("compressor,scorer,allocation", COVERING_COMBOS, ids=["-".join(c) for c in COVERING_COMBOS])
def test_budget_covering_the_whole_stream_equals_none_bit_for_bit(tiny_model, case, compressor, scorer, allocation):
    # Budget exactly the stream's tokens: B_l = S * P per layer and S entries per camera cache (the boundary case).
    options = dict(scorer=scorer, budget_allocation=allocation, **case.everything())
    reference = cached_run(tiny_model, case, compressor="none", scorer=scorer, **case.anchors)
    bounded = cached_run(tiny_model, case, compressor=compressor, **options)
    assert_outputs_equal(bounded, reference, f"{compressor} with a covering budget vs none")
    # History anchors are only placed when the cache is bounded (session.after_step), so protection flags may
    # differ from `none`; and `none` computes no scores (issue 14), so its tokens keep the unit mass they are written
    # with. Everything else in the cache is bit-identical.
    label = f"{compressor} with a covering budget vs none"
    assert_caches_equal(bounded.cache, reference.cache, label, protection=False, masses=False)
    last = bounded.records[-1]
    assert last.stored == [case.frames * P] * L  # the budget was exactly filled, nothing left
    assert last.budgets == [case.frames * P] * L
    assert all(s.merged == 0 and s.evicted == 0 for r in bounded.records for s in r.stats)


# ------------------------------------------------------------------------------------------------------------------
# §10.2  after every frame: stored per layer <= B_l, sum <= budget; camera caches <= camera_budget
# ------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("allocation", ["uniform", "dynamic"])
@pytest.mark.parametrize("compressor", ["evict", "merge", "hybrid"])
def test_budgets_hold_after_every_frame(tiny_model, case, compressor, allocation):
    options = case.tight_options(compressor=compressor, budget_allocation=allocation)
    run = cached_run(tiny_model, case, **options)
    budget, camera_budget = options["budget"], options["camera_budget"]
    per_camera_cache = camera_budget // NUM_CAMERA_CACHES
    previous = [0] * L
    previous_camera = [0] * NUM_CAMERA_CACHES
    squeezed = 0
    for t, rec in enumerate(run.records):
        where = f"frame {t}"
        assert rec.frames_seen == t + 1 and rec.seq_length == (t + 1) * P, where
        assert len(rec.budgets) == L and all(b is not None for b in rec.budgets), where
        if allocation == "uniform":
            assert rec.budgets == [budget // L] * L, where
        assert sum(rec.budgets) <= budget, where
        assert all(b >= case.floor for b in rec.budgets), where
        assert sum(rec.stored) <= budget, where
        for layer, (stored, layer_budget, stats) in enumerate(zip(rec.stored, rec.budgets, rec.stats)):
            assert stored <= layer_budget, f"{where} layer {layer}: {stored} > B_l = {layer_budget}"
            # attend, then compress: the layer holds what it had plus this frame, cut back to B_l
            before = previous[layer] + P
            assert stored == min(before, layer_budget), f"{where} layer {layer}"
            assert stats.stored == stored and stats.layer == layer
            squeezed += before - stored
        assert all(c <= per_camera_cache for c in rec.camera_stored), where
        assert sum(rec.camera_stored) <= camera_budget, where
        assert rec.camera_stored == [min(c + 1, per_camera_cache) for c in previous_camera], where
        previous, previous_camera = rec.stored, rec.camera_stored
    # not vacuous: the budget was reached and tokens had to leave
    assert squeezed > 0
    assert run.records[-1].stored == run.records[-1].budgets
    assert run.records[-1].camera_stored == [per_camera_cache] * NUM_CAMERA_CACHES


@pytest.mark.parametrize("compressor", ["evict", "merge", "hybrid"])
def test_layer_stats_account_for_every_token(tiny_model, case, compressor):
    """LayerStats (§9): retained + protected = stored, merged + evicted = what had to leave, split per policy."""
    # Stats describe the compression step; dynamic anchors are decided after the heads and would protect tokens
    # that the step counted as retained, so they are disabled here.
    options = case.tight_options(compressor=compressor, budget_allocation="uniform", anchor_max=0)
    run = cached_run(tiny_model, case, **options)
    previous = [0] * L
    for t, rec in enumerate(run.records):
        for layer, (stored, stats) in enumerate(zip(rec.stored, rec.stats)):
            where = f"frame {t} layer {layer}: {stats}, {rec.protected[layer]} protected"
            left = previous[layer] + P - stored
            assert stats.merged + stats.evicted == left, where
            assert stats.retained + rec.protected[layer] == stored, where
            if compressor == "evict":
                assert stats.merged == 0, where
            elif compressor == "merge":
                assert stats.evicted == 0, where
            else:
                assert stats.merged == math.ceil(0.15 * left - 1e-9), where
        previous = rec.stored


@pytest.mark.slow
def test_dynamic_allocation_actually_moves_budget_between_layers(tiny_model):
    case = synthetic_case()
    run = cached_run(tiny_model, case, **case.tight_options(compressor="hybrid", budget_allocation="dynamic"))
    assert any(len(set(rec.budgets)) > 1 for rec in run.records), "dynamic budgets never differed between layers"


# ------------------------------------------------------------------------------------------------------------------
# §10.3  frame-0 keys/values never change (unless merge_into_protected)
# ------------------------------------------------------------------------------------------------------------------


def _frame0_changes(run: StreamRun) -> list[str]:
    """Where the frame-0 slots (found by meta.frame == 0, ordered by meta.token) differ from right after frame 0."""
    first = run.records[0]
    changes = []
    for t, rec in enumerate(run.records[1:], start=1):
        for group in ("frame0", "camera_frame0"):
            for layer, (now, then) in enumerate(zip(getattr(rec, group), getattr(first, group))):
                for b, (slots_now, slots_then) in enumerate(zip(now, then)):
                    for name in ("token", "keys", "values", "mass", "merged", "protected"):
                        a, c = slots_now[name], slots_then[name]
                        if a.shape != c.shape or not torch.equal(a, c):
                            changes.append(f"frame {t} {group}[{layer}] stream {b} {name}")
    return changes


@pytest.mark.parametrize("allocation", ["uniform", "dynamic"])
@pytest.mark.parametrize("compressor", ["evict", "merge", "hybrid"])
def test_frame0_keys_and_values_never_change(tiny_model, case, compressor, allocation):
    run = cached_run(tiny_model, case, **case.tight_options(compressor=compressor, budget_allocation=allocation))
    first = run.records[0]
    for layer_slots in first.frame0:
        assert layer_slots[0]["token"].tolist() == list(range(P))
        assert bool(layer_slots[0]["protected"].all()) and layer_slots[0]["merged"].tolist() == [1] * P
    camera_rows = first.camera_frame0[0]
    assert len(camera_rows) == NUM_CAMERA_CACHES and all(row["token"].tolist() == [0] for row in camera_rows)
    assert _frame0_changes(run) == []
    # not vacuous: tokens had to leave every layer (and the camera caches) many times
    assert all(stored < case.frames * P for stored in run.records[-1].stored)
    assert run.records[-1].camera_stored[0] < case.frames


@pytest.mark.slow
def test_merge_into_protected_may_change_frame0(tiny_model):
    """The exception of §10.3: with merge_into_protected, frame-0 tokens absorb merged tokens (but never leave)."""
    case = synthetic_case()
    run = cached_run(tiny_model, case, **case.tight_options(compressor="merge", merge_into_protected=True))
    changes = _frame0_changes(run)
    assert any("keys" in c for c in changes) and any("values" in c for c in changes)
    assert not any("token" in c or "protected" in c for c in changes)  # all 17 frame-0 tokens stay, protected
    last, first = run.records[-1], run.records[0]
    grown = [bool((now[0]["mass"] > then[0]["mass"]).any()) for now, then in zip(last.frame0, first.frame0)]
    assert any(grown)
    assert all(bool((now[0]["mass"] >= then[0]["mass"]).all()) for now, then in zip(last.frame0, first.frame0))


# ------------------------------------------------------------------------------------------------------------------
# §10.4  hybrid r_m = 0 == evict; r_m = 1 == merge; clces lambda = 0 == ffn (bit for bit)
# ------------------------------------------------------------------------------------------------------------------

EQUIVALENCES = {
    "hybrid-rm0-vs-evict": ({"compressor": "hybrid", "merge_ratio": 0.0}, {"compressor": "evict"}),
    "hybrid-rm1-vs-merge": ({"compressor": "hybrid", "merge_ratio": 1.0}, {"compressor": "merge"}),
    "clces-lambda0-vs-ffn": (
        {"compressor": "hybrid", "scorer": "clces", "clces_lambda": 0.0},
        {"compressor": "hybrid", "scorer": "ffn"},
    ),
}


@pytest.mark.parametrize("pair", list(EQUIVALENCES), ids=list(EQUIVALENCES))
def test_equivalent_configurations_are_bit_identical(tiny_model, case, pair):
    left, right = EQUIVALENCES[pair]
    a = cached_run(tiny_model, case, **case.tight_options(**left))
    b = cached_run(tiny_model, case, **case.tight_options(**right))
    assert_outputs_equal(a, b, pair)
    assert_caches_equal(a.cache, b.cache, pair)
    for rec_a, rec_b in zip(a.records, b.records):
        assert [(s.retained, s.merged, s.evicted, s.stored) for s in rec_a.stats] == [
            (s.retained, s.merged, s.evicted, s.stored) for s in rec_b.stats
        ]


@pytest.mark.slow
def test_the_equivalences_are_not_vacuous(tiny_model, fixture_inputs):
    """evict, merge and a default hybrid really differ on these streams, and lambda > 0 really changes the scores."""
    for case in (fixture_case(fixture_inputs), synthetic_case()):
        evict = cached_run(tiny_model, case, **case.tight_options(compressor="evict"))
        merge = cached_run(tiny_model, case, **case.tight_options(compressor="merge"))
        hybrid = cached_run(tiny_model, case, **case.tight_options(compressor="hybrid"))
        assert outputs_differ(evict, merge), case.name
        assert cache_differs(evict.cache, hybrid.cache) and cache_differs(merge.cache, hybrid.cache), case.name
        ffn = cached_run(tiny_model, case, **case.tight_options(compressor="hybrid", scorer="ffn"))
        clces = cached_run(tiny_model, case, **case.tight_options(compressor="hybrid", scorer="clces"))
        assert cache_differs(ffn.cache, clces.cache), case.name  # the masses are the enhanced scores


# ------------------------------------------------------------------------------------------------------------------
# §10.5  merge conserves total mass; a merged key/value is the mass-weighted mean of its members
# ------------------------------------------------------------------------------------------------------------------


def build_layer(keys, values, mass, merged=None, protected=None) -> StreamCacheLayer:
    """A `StreamCacheLayer` holding exactly the given ``[B, H, T, D]`` tokens (frame 1, token = slot index)."""
    batch, _, tokens, _ = keys.shape
    meta = TokenMeta(
        frame=torch.ones(batch, tokens, dtype=torch.long),
        token=torch.arange(tokens).expand(batch, tokens).clone(),
        mass=torch.as_tensor(mass, dtype=torch.float32).expand(batch, tokens).clone(),
        merged=(torch.ones(batch, tokens, dtype=torch.long) if merged is None else torch.as_tensor(merged)),
        protected=(torch.zeros(batch, tokens, dtype=torch.bool) if protected is None else torch.as_tensor(protected)),
    )
    layer = GrowingLayer()  # own buffers holding exactly these tokens
    layer.update(keys.float(), values.float(), token_meta=meta)
    return layer


def test_merge_into_targets_hand_built_layer():
    # B = 1, H = 2 heads, D = 2. Slots: 0 = target A, 1 = target B, 2-4 = sources, 5 = a protected token.
    keys = torch.tensor(
        [
            [[1.0, 0.0], [0.0, 2.0], [3.0, 0.0], [1.0, 0.2], [0.5, 0.0], [1.0, 0.0]],  # head 0
            [[1.0, 0.0], [0.0, 2.0], [2.0, 0.2], [0.1, 1.0], [1.0, 0.0], [2.0, 0.2]],  # head 1
        ]
    ).unsqueeze(0)
    values = torch.tensor(
        [
            [[1.0, 2.0], [10.0, 0.0], [4.0, 5.0], [1.0, 1.0], [-2.0, -2.0], [7.0, 7.0]],
            [[3.0, 4.0], [0.0, 10.0], [6.0, 7.0], [2.0, 2.0], [-2.0, -2.0], [7.0, 7.0]],
        ]
    ).unsqueeze(0)
    mass = [1.0, 2.0, 3.0, 1.0, 0.5, 5.0]
    merged = torch.tensor([[1, 1, 2, 1, 1, 1]])
    protected = torch.tensor([[False, False, False, False, False, True]])
    layer = build_layer(keys, values, mass, merged, protected)
    sources = torch.tensor([[False, False, True, True, True, False]])
    targets = torch.tensor([[True, True, False, False, False, False]])
    merge_into_targets(layer, sources, targets)

    # Slot 3 is closer to B only on the head average: cos_A = (0.981 + 0.100) / 2 = 0.540 < cos_B = (0.196 + 0.995) / 2.
    # A absorbs slots 2 and 4 (masses 3 and 0.5), B absorbs slot 3 (mass 1). The protected slot 5 (cos 1 with
    # slot 2 in both heads) is not a target.
    expected_a_keys = (1.0 * keys[0, :, 0] + 3.0 * keys[0, :, 2] + 0.5 * keys[0, :, 4]) / 4.5
    expected_b_keys = (2.0 * keys[0, :, 1] + 1.0 * keys[0, :, 3]) / 3.0
    assert torch.allclose(expected_a_keys, torch.tensor([[10.25 / 4.5, 0.0], [7.5 / 4.5, 0.6 / 4.5]]))
    assert torch.allclose(expected_b_keys, torch.tensor([[1 / 3, 4.2 / 3], [0.1 / 3, 5.0 / 3]]))
    torch.testing.assert_close(layer.keys[0, :, 0], expected_a_keys, rtol=0, atol=1e-6)
    torch.testing.assert_close(layer.keys[0, :, 1], expected_b_keys, rtol=0, atol=1e-6)
    expected_a_values = (values[0, :, 0] + 3.0 * values[0, :, 2] + 0.5 * values[0, :, 4]) / 4.5
    expected_b_values = (2.0 * values[0, :, 1] + values[0, :, 3]) / 3.0
    torch.testing.assert_close(layer.values[0, :, 0], expected_a_values, rtol=0, atol=1e-6)
    torch.testing.assert_close(layer.values[0, :, 1], expected_b_values, rtol=0, atol=1e-6)
    assert layer.meta.mass[0, :2].tolist() == [4.5, 3.0]
    assert layer.meta.merged[0, :2].tolist() == [1 + 2 + 1, 1 + 1]
    # total mass of retained + merged is conserved (the sources' mass now lives in their targets)
    assert layer.meta.mass[0, :2].sum().item() == pytest.approx(sum(mass[:5]))
    # sources and the protected token are untouched (the sources are dropped later by compaction)
    torch.testing.assert_close(layer.keys[0, :, 2:6], keys[0, :, 2:6], rtol=0, atol=0)
    assert layer.meta.mass[0, 2:6].tolist() == mass[2:6]


class MemberLedger:
    """Independent bookkeeping, beside a running cache, of the original tokens every stored slot stands for.

    For every stored (stream, frame, token) it keeps the running sums of ``m * k`` and ``m * v`` (float64) over the
    original tokens merged into it, their mass and their count; merge targets are recomputed here from the pre-merge
    keys (argmax of the head-averaged cosine over the allowed targets). After every layer's compression the cache must
    hold exactly the mass-weighted means of the members, their total mass and their count.
    """

    def __init__(self, cache):
        self.cache = cache
        self.into_protected = cache.compressor.merge_into_protected
        self.entries: dict[int, list[dict]] = {}
        self.seen: dict[int, list[float]] = {}
        self.evicted: dict[int, list[float]] = {}
        self.merges = 0
        self.checks = 0
        self._ran = False
        self._compress_layer, self._compress = cache.compress, cache.compressor.compress
        cache.compress = self.compress_layer
        cache.compressor.compress = self.compress

    def _register(self, layer_idx: int, layer: StreamCacheLayer) -> None:
        batch = layer.keys.shape[0]
        entries = self.entries.setdefault(layer_idx, [{} for _ in range(batch)])
        seen = self.seen.setdefault(layer_idx, [0.0] * batch)
        self.evicted.setdefault(layer_idx, [0.0] * batch)
        meta = layer.meta
        for b in range(batch):
            for slot in range(layer.length):
                identity = (int(meta.frame[b, slot]), int(meta.token[b, slot]))
                if identity in entries[b]:
                    continue
                m = float(meta.mass[b, slot])
                entries[b][identity] = {
                    "mk": m * layer.keys[b, :, slot].double(),
                    "mv": m * layer.values[b, :, slot].double(),
                    "mass": m,
                    "count": 1,
                }
                seen[b] += m

    def compress(self, layer, ranking, budget):
        layer_idx = next(i for i, candidate in enumerate(self.cache.layers) if candidate is layer)
        self._register(layer_idx, layer)
        stored = layer.length
        keys = layer.keys[:, :, :stored].double().clone()
        frames, tokens = layer.meta.frame[:, :stored].clone(), layer.meta.token[:, :stored].clone()
        result = self._compress(layer, ranking, budget)
        self._ran = True
        if result is None:
            return result
        labels = result.labels
        for b in range(keys.shape[0]):
            entries = self.entries[layer_idx][b]
            allowed = labels[b] == RETAINED
            if self.into_protected:
                allowed |= labels[b] == PROTECTED
            normalised = F.normalize(keys[b], dim=-1)  # [H, T, D]
            for source in (labels[b] == MERGED).nonzero().flatten().tolist():
                similarity = (normalised[:, source : source + 1] * normalised).sum(-1).mean(0)
                target = int(similarity.masked_fill(~allowed, float("-inf")).argmax())
                src = entries.pop((int(frames[b, source]), int(tokens[b, source])))
                dst = entries[(int(frames[b, target]), int(tokens[b, target]))]
                for name in ("mk", "mv", "mass", "count"):
                    dst[name] = dst[name] + src[name]
                self.merges += 1
            for slot in (labels[b] == EVICTED).nonzero().flatten().tolist():
                self.evicted[layer_idx][b] += entries.pop((int(frames[b, slot]), int(tokens[b, slot])))["mass"]
        return result

    def compress_layer(self, layer_idx, raw_scores):
        self._ran = False
        self._compress_layer(layer_idx, raw_scores)
        layer = self.cache.layers[layer_idx]
        if not self._ran:
            self._register(layer_idx, layer)  # nothing was compressed: this step's tokens are stored as they are
        self.check(layer_idx, layer)

    def check(self, layer_idx: int, layer: StreamCacheLayer) -> None:
        meta, stored = layer.meta, layer.length
        for b, entries in enumerate(self.entries[layer_idx]):
            identities = [(int(f), int(t)) for f, t in zip(meta.frame[b, :stored], meta.token[b, :stored])]
            assert sorted(identities) == sorted(entries), f"layer {layer_idx}: stored tokens differ from the ledger"
            members = [entries[i] for i in identities]
            total = torch.tensor([e["mass"] for e in members], dtype=torch.float64)
            mean_keys = torch.stack([e["mk"] for e in members], dim=1) / total.view(1, -1, 1)
            mean_values = torch.stack([e["mv"] for e in members], dim=1) / total.view(1, -1, 1)
            where = f"layer {layer_idx} stream {b} after frame {self.cache.frames_seen}"
            close = dict(rtol=1e-5, atol=1e-6, msg=where)
            torch.testing.assert_close(layer.keys[b, :, :stored].double(), mean_keys, **close)
            torch.testing.assert_close(layer.values[b, :, :stored].double(), mean_values, **close)
            torch.testing.assert_close(meta.mass[b, :stored].double(), total, rtol=1e-5, atol=0, msg=where)
            assert meta.merged[b, :stored].tolist() == [e["count"] for e in members], where
            # mass conservation: what is stored is everything seen minus what was evicted
            stored_mass = meta.mass[b, :stored].double().sum().item()
            expected = self.seen[layer_idx][b] - self.evicted[layer_idx][b]
            assert stored_mass == pytest.approx(expected, rel=1e-5), where
            self.checks += 1


@pytest.mark.parametrize(
    "options",
    [
        {"compressor": "merge"},
        {"compressor": "hybrid", "merge_ratio": 0.5, "merge_into_protected": True},
    ],
    ids=["merge", "hybrid-rm0.5-into-protected"],
)
def test_merged_tokens_are_mass_weighted_means_of_their_members(tiny_model, case, options):
    session = tiny_model.new_session(**case.tight_options(**options))
    ledger = MemberLedger(session.cache)
    run_stream(tiny_model, case.images, session=session)
    assert ledger.merges > 0 and ledger.checks == case.frames * L
    if options["compressor"] == "merge":
        # nothing is ever evicted: the stored mass is the mass of every token ever seen
        assert all(v == 0.0 for per_layer in ledger.evicted.values() for v in per_layer)
        counts = [int(layer.meta.merged[:, : layer.length].sum()) for layer in session.cache.layers]
        assert counts == [case.frames * P] * L


# ------------------------------------------------------------------------------------------------------------------
# §10.6  streams in a batch are independent under compression
# ------------------------------------------------------------------------------------------------------------------


def assert_close_to_scale(mine: torch.Tensor, reference: torch.Tensor, label: str, tol: float = 1e-5) -> None:
    bound = tol * max(1.0, reference.abs().max().item())
    diff = max_diff(mine, reference)
    assert diff <= bound, f"{label}: max abs diff {diff:.3e} > {bound:.3e}"


def _identities(layer: StreamCacheLayer, b: int) -> list[tuple[int, int]]:
    stored = layer.length
    return sorted(zip(layer.meta.frame[b, :stored].tolist(), layer.meta.token[b, :stored].tolist()))


def assert_batch_matches_alone(pair: StreamRun, alone: list[StreamRun], label: str) -> None:
    for b, single in enumerate(alone):
        for t, (both, one) in enumerate(zip(pair.outputs, single.outputs)):
            for name in RAW_OUTPUTS:
                index = (slice(None), slice(b, b + 1)) if name == "pose_enc_list" else slice(b, b + 1)
                assert_close_to_scale(both[name][index], one[name], f"{label}: stream {b} frame {t} {name}")
        # the same tokens were kept, merged and evicted
        for layer_idx, (layer, single_layer) in enumerate(zip(pair.cache.layers, single.cache.layers)):
            assert _identities(layer, b) == _identities(single_layer, 0), f"{label}: stream {b} layer {layer_idx}"
        for rec, single_rec in zip(pair.records, single.records):
            assert rec.stored == single_rec.stored and rec.camera_stored == single_rec.camera_stored


BATCH_CASES = [("fixture", "evict"), ("fixture", "merge"), ("fixture", "hybrid"), ("synthetic", "evict"),
               ("synthetic", "hybrid")]  # (merging on the long stream runs through hybrid)


@pytest.mark.parametrize(
    "stream,compressor",
    [pytest.param(*c, marks=pytest.mark.slow) if c[0] == "synthetic" else c for c in BATCH_CASES],
    ids=["-".join(c) for c in BATCH_CASES],
)
def test_streams_in_a_batch_are_independent(tiny_model, fixture_inputs, stream, compressor):
    case = fixture_case(fixture_inputs) if stream == "fixture" else synthetic_case()
    # Uniform budgets: the dynamic split is shared by the batch (batch-mean layer scores, design/cache.md §7), so only
    # uniform allocation makes B_l independent of the other streams.
    options = case.tight_options(compressor=compressor, budget_allocation="uniform")
    pair = run_stream(tiny_model, torch.cat([case.images, case.other]), **options)
    alone = [cached_run(tiny_model, case, "images", **options), cached_run(tiny_model, case, "other", **options)]
    assert_batch_matches_alone(pair, alone, f"{compressor} batch of 2")


@pytest.mark.slow
def test_a_duplicated_stream_under_dynamic_budgets_matches_running_it_alone(tiny_model):
    """With the batch-shared dynamic split, two copies of one stream must still each equal the stream alone."""
    case = synthetic_case()
    options = case.tight_options(compressor="hybrid", budget_allocation="dynamic")
    pair = run_stream(tiny_model, torch.cat([case.images, case.images]), **options)
    single = cached_run(tiny_model, case, **options)
    assert_batch_matches_alone(pair, [single, single], "duplicated stream, dynamic budgets")


# ------------------------------------------------------------------------------------------------------------------
# §10.7  memory stops growing once the budget is reached (the byte count only; timing is the benchmark's)
# ------------------------------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("compressor", ["evict", "merge", "hybrid"])
def test_memory_stops_growing_once_the_budget_is_reached(tiny_model, compressor):
    case = synthetic_case()
    options = case.tight_options(compressor=compressor, budget_allocation="uniform")
    run = cached_run(tiny_model, case, **options)
    layer_budget, camera_budget = options["budget"] // L, options["camera_budget"] // NUM_CAMERA_CACHES
    # the first frame at which every layer and camera cache had to compress (peak storage B_l + one frame)
    first_full = max(math.ceil((layer_budget + 1) / P) - 1, camera_budget)
    assert first_full < case.frames - 10
    plateau = {rec.memory for rec in run.records[first_full:]}
    assert len(plateau) == 1, f"cache bytes kept changing after frame {first_full}: {sorted(plateau)}"
    # The plateau is exact (issues 14 and 21): the layers' shared pool holds L x B_l + one frame of P slots (uniform
    # budgets move nothing, so no slack), each camera cache budget + 1 entries; before it the pool grows toward it
    # and never shrinks.
    layer, camera = run.cache.layers[0], run.cache.camera.storage
    expected = (L * layer_budget + P) * layer.bytes_per_slot() + NUM_CAMERA_CACHES * (camera_budget + 1) * (
        camera.bytes_per_slot()
    )
    assert plateau == {expected}
    growth = [rec.memory for rec in run.records[: first_full + 1]]
    assert growth == sorted(growth) and growth[0] < expected


def test_streams_in_a_batch_are_independent_at_the_minimum_camera_budget(tiny_model, fixture_inputs):
    """The smallest accepted camera budget (frame 0 + one frame per camera cache) must not break §10.6 either.

    With one unprotected slot per camera cache, every eviction chooses between exactly two candidates whose key
    diversities are mathematically equal (both are equally far from the mean of the two normalised keys), so the
    decision must not depend on float rounding that changes with the batch composition.
    """
    case = fixture_case(fixture_inputs)
    options = case.tight_options(compressor="evict", budget_allocation="uniform", camera_budget=NUM_CAMERA_CACHES * 2)
    pair = run_stream(tiny_model, torch.cat([case.images, case.other]), **options)
    alone = [cached_run(tiny_model, case, "images", **options), cached_run(tiny_model, case, "other", **options)]
    assert_batch_matches_alone(pair, alone, "batch of 2, minimum camera budget")
