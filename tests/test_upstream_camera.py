"""OVGGT's camera-trunk policy (``camera_budget_allocation="softmax"``, `cache_camera_per_layer`) against its fixture.

`tests/fixtures/policies_tiny/ovggt/` streams 24 frames through the upstream OVGGT code with its camera budget (256
entries over the 4 trunk blocks). Its camera caches are cut from frame 16 on, and from then on the upstream
``torch.topk`` meets exact ``0.0 = 0.0`` ties at the keep/evict boundary (README, "Ties"; `checks.json`
``torch_topk_calls.tie_rows``): one new entry per call normalises to 0, as does the least diverse old entry. This
package breaks such a tie by keeping the older entry; upstream kept either, with no index rule. So: everything exact
up to frame 15, and at frame 16 (the first tied frame) the kept sets differ from upstream's exactly by the ties
upstream broke the other way. Depth, points and the global caches do not depend on the camera head: exact at every
frame.
"""

from __future__ import annotations

import json

import pytest
import torch
from conftest import assert_matches_reference
from test_upstream_presets import OUTPUTS, POLICIES_DIR, ovggt_arguments, policy_fixture

from streamcache_vggt import StreamCacheConfig, upstream_cache_config
from streamcache_vggt.cache_budget import SoftmaxBudgetAllocator
from streamcache_vggt.cache_camera_per_layer import PerLayerCameraCache, anchor_reordering

ITERATIONS, TRUNK_DEPTH = 4, 4


@pytest.fixture(scope="module")
def ovggt():
    return policy_fixture("ovggt")


@pytest.fixture(scope="module")
def camera_run(tiny_model, ovggt):
    """The preset with the fixture's arguments (camera budget 256), streamed frame by frame, recording per frame the
    outputs, the global layers' identities and the camera caches' budgets, counts, prefix, scores and identities."""
    config, inputs, _ = ovggt
    session = tiny_model.new_session(upstream_cache_config("ovggt", **ovggt_arguments(config)))
    cache, camera = session.cache, session.cache.camera
    assert isinstance(camera, PerLayerCameraCache)
    run: dict[str, list] = {key: [] for key in ("outputs", "global_ids", "budgets", "counts", "prefix", "scores",
                                                "camera_ids")}
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            for index in range(inputs["images"].shape[1]):
                run["prefix"].append(camera.prefix(index))
                run["outputs"].append(tiny_model(inputs["images"][:, index : index + 1], session=session))
                run["global_ids"].append([cache.token_identities(layer) for layer in range(len(cache.layers))])
                run["budgets"].append(camera.layer_budgets)
                run["counts"].append(camera.stored_tokens())
                run["scores"].append(camera.last_scores)
                run["camera_ids"].append([camera.token_identities(layer)[0] for layer in range(TRUNK_DEPTH)])
    finally:
        torch.set_num_threads(previous)
    return run


def first_tied_frame(expected: dict[str, torch.Tensor]) -> int:
    ties = expected["topk.boundary_ties_per_frame"]
    first = int(ties.nonzero()[0, 0])
    assert first == 16 and ties[:first].sum() == 0  # the README's frame; the global eviction has no tie
    return first


def test_camera_policy_equals_upstream_up_to_the_first_tied_frame(camera_run, ovggt):
    _, _, expected = ovggt
    first = first_tied_frame(expected)
    assert camera_run["prefix"] == expected["cache.camera.protected"].tolist()  # [4, ..., 8, ..., 16]
    for index in range(first + 1):  # the budgets of the tied frame come from the scores before it
        assert camera_run["budgets"][index] == expected["cache.camera.budget"][index].tolist(), index
    for index in range(first):
        assert camera_run["counts"][index] == expected["cache.camera.count"][index].tolist(), index
        # float32 scores stored as upstream stores them; before frame 16 no camera cache was cut, so they are 0
        scores = torch.tensor(camera_run["scores"][index], dtype=torch.float32)
        assert scores.tolist() == expected["cache.camera.last_scores"][index].tolist(), index
        for layer in range(TRUNK_DEPTH):
            count = camera_run["counts"][index][layer]
            reference = expected["cache.camera.ids"][index, layer]  # [heads, max], frame * 4 + iteration, -1 padded
            assert camera_run["camera_ids"][index][layer].tolist() == reference[:, :count].tolist(), (index, layer)
            assert (reference[:, count:] == -1).all()
        assert_matches_reference(
            camera_run["outputs"][index].pose_enc[:, 0], expected["stream.pose_enc"][:, index], f"pose {index}"
        )
    # The anchor reorderings happened (frames 5, 10, 15): frame 15's entries sit right after the earlier anchors'.
    assert camera_run["camera_ids"][15][0][0, 12:16].tolist() == [60, 61, 62, 63]


def test_the_first_tied_frame_differs_only_by_the_ties_upstream_broke_toward_the_new_entry(camera_run, ovggt):
    """At frame 16 every trunk block evicts in every iteration (16 camera ``topk`` calls, block by block within an
    iteration). Block 0 ranks per head by key diversity (no tie); blocks 1-3 meet one ``0.0 = 0.0`` tie per call
    between the call's new entry and the least diverse old one. Where upstream kept the new entry, this package kept
    the old one, and nothing else differs."""
    _, _, expected = ovggt
    checks = json.loads((POLICIES_DIR / "ovggt" / "checks.json").read_text())
    first = first_tied_frame(expected)
    calls = checks["topk_calls_per_frame"]
    ties_before = sum(call["boundary_ties"] for frame in calls[:first] for call in frame)
    camera_calls = calls[first][TRUNK_DEPTH:]  # after the 4 global layers' calls
    assert ties_before == 0 and len(camera_calls) == ITERATIONS * TRUNK_DEPTH
    rows = iter(checks["torch_topk_calls"]["tie_rows"])
    upstream_kept_new: dict[int, set[int]] = {layer: set() for layer in range(TRUNK_DEPTH)}
    for call_index, call in enumerate(camera_calls):
        iteration, layer = divmod(call_index, TRUNK_DEPTH)
        assert call["boundary_ties"] == (0 if layer == 0 else 1)
        if call["boundary_ties"]:
            row = next(rows)
            assert row["value"] == 0.0 and row["positions"][1] == row["last_index"] == call["n"] - 1  # the new entry
            if row["kept"] == [False, True]:
                upstream_kept_new[layer].add(first * ITERATIONS + iteration)
    assert sum(map(len, upstream_kept_new.values())) == 4  # README: upstream kept the new entry 4 times here
    assert camera_run["counts"][first] == expected["cache.camera.count"][first].tolist()  # every block at 64
    for layer in range(TRUNK_DEPTH):
        mine = camera_run["camera_ids"][first][layer]
        reference = expected["cache.camera.ids"][first, layer]
        if layer == 0:  # per head, tie-free: exact, and the heads keep different entries
            assert mine.tolist() == reference[:, : mine.shape[-1]].tolist()
            assert mine[0].tolist() != mine[1].tolist()
            continue
        assert mine[0].tolist() == mine[1].tolist()  # blocks 1-3: one selection for both heads
        kept, upstream = set(mine[0].tolist()), {int(i) for i in reference[0] if i >= 0}
        assert upstream - kept == upstream_kept_new[layer], layer
        older = kept - upstream  # the old entries this package kept instead, one per such tie
        assert len(older) == len(upstream_kept_new[layer]) and all(i < first * ITERATIONS for i in older), layer


def test_camera_policy_leaves_depth_points_and_global_caches_exact(camera_run, ovggt):
    _, inputs, expected = ovggt
    for name in OUTPUTS:
        if name == "pose_enc":
            continue
        for index in range(inputs["images"].shape[1]):
            assert_matches_reference(
                getattr(camera_run["outputs"][index], name)[:, 0], expected[f"stream.{name}"][:, index],
                f"{name} frame {index}",
            )
    reference = expected["cache.global.ids"]
    for index, layers in enumerate(camera_run["global_ids"]):
        for layer, ids in enumerate(layers):
            assert ids[0].tolist() == reference[index, layer, :, : ids.shape[-1]].tolist(), (index, layer)


def test_camera_budgets_are_the_upstream_split_of_the_last_scores(ovggt):
    """Upstream's camera ``last_scores`` after frame s give its camera budgets of frame s + 1 (all frames, the tied
    ones included: the split itself has no tie)."""
    config, _, expected = ovggt
    allocator = SoftmaxBudgetAllocator(config["policy"]["camera_total_budget_tokens"]["value"], TRUNK_DEPTH,
                                       anchor_max=0)
    allocator.configure(ITERATIONS, (0, 0))
    for frame in range(23):
        for layer, score in enumerate(expected["cache.camera.last_scores"][frame].tolist()):
            allocator.observe(layer, score)
        allocator.reallocate()
        assert allocator.budgets == expected["cache.camera.budget"][frame + 1].tolist(), frame


def test_anchor_reordering_moves_the_newest_entries_into_the_prefix():
    # a registration (zone 8 after it): frame 0's 4 entries, then the newest 4, then the rest in order
    assert anchor_reordering(12, 8, 4, fifo=False).tolist() == [0, 1, 2, 3, 8, 9, 10, 11, 4, 5, 6, 7]
    # FIFO (zone 16, full): the oldest history anchor (slots 4-7) leaves for the end, the newest 4 join the zone
    order = anchor_reordering(24, 16, 4, fifo=True).tolist()
    assert order == [0, 1, 2, 3, *range(8, 16), *range(20, 24), *range(16, 20), 4, 5, 6, 7]
    # barely longer than the zone: Python slicing, as upstream (the newest entries appear twice)
    assert anchor_reordering(18, 16, 4, fifo=True).tolist() == [0, 1, 2, 3, *range(8, 16), *range(14, 18), 4, 5, 6, 7]


def test_a_camera_budget_below_the_prefix_keeps_the_prefix_where_upstream_crashes(tiny_model, ovggt, single_thread):
    """``camera_budget=64`` (16 per block at first): upstream fails with a negative split size once a block's budget
    (7) falls below its prefix (12) while its cache is shorter than the prefix (frame 10, block 0). Here a call whose
    budget is at most the prefix keeps the prefix's entries, all of the cache when it is shorter."""
    config, inputs, _ = ovggt
    session = tiny_model.new_session(upstream_cache_config("ovggt", **ovggt_arguments(config, camera_budget=64)))
    camera = session.cache.camera
    crashed_upstream = []
    with torch.no_grad():
        for index in range(inputs["images"].shape[1]):
            before = camera.stored_tokens()
            output = tiny_model(inputs["images"][:, index : index + 1], session=session)
            budgets, prefix, counts = camera.layer_budgets, camera.prefix(index), camera.stored_tokens()
            assert torch.isfinite(output.pose_enc).all()
            for layer in range(TRUNK_DEPTH):
                if index > 0 and budgets[layer] < prefix and before[layer] + 1 < prefix:
                    crashed_upstream.append((index, layer))
                # + one frame's entries at an anchor frame: a FIFO reordering of a cache barely longer than the
                # prefix repeats its newest entries, as upstream's slicing does
                anchor_frame = index > 0 and index % config["policy"]["anchor_interval_frames"]["value"] == 0
                assert counts[layer] <= max(budgets[layer], prefix) + anchor_frame * ITERATIONS, (index, layer)
    assert crashed_upstream[0] == (10, 0)
    assert camera.stored_tokens()[0] == 16 and camera.layer_budgets[0] < 16  # block 0 holds its prefix only


def test_the_camera_policy_needs_the_shared_iteration_caches_and_eager_storage(tiny_model):
    with pytest.raises(ValueError, match='expected camera_cache_mode="reference", got \'exact\''):
        StreamCacheConfig(camera_budget_allocation="softmax")
    with pytest.raises(ValueError, match="camera_budget_allocation.*known: \\['uniform', 'softmax'\\]"):
        StreamCacheConfig(camera_budget_allocation="dynamic")
    config = StreamCacheConfig(compressor="evict", camera_budget_allocation="softmax", camera_cache_mode="reference")
    with pytest.raises(ValueError, match='camera_budget_allocation="softmax" runs with eager storage only'):
        tiny_model.new_session(config, compile=True)
    camera = tiny_model.new_session(config).cache.camera
    with pytest.raises(ValueError, match="runs with eager storage only"):
        camera.reserve(64, 1, static_shapes=True)


def test_upstream_defaults_build():
    """``OVGGT()`` + ``inference(frames)``: camera budget 384 over the trunk blocks, coverage anchors (threshold 0.2,
    `test_prefix_coverage.py`)."""
    config = upstream_cache_config("ovggt")
    assert (config.camera_budget, config.camera_budget_allocation, config.camera_cache_mode) == (
        384, "softmax", "reference")
    assert (config.prefix_anchor_coverage, config.prefix_anchor_keep_ratio, config.budget) == (0.2, 0.05, 200_000)
