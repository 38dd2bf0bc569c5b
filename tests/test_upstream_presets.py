"""The published policies as presets (`upstream_cache_config`), each against its upstream code's fixture.

`tests/fixtures/policies_tiny/<code>/` holds the upstream code streaming 24 frames through its own inference loop on
the parity_tiny model and weights (README: commits, hyper-parameters, tolerance). Every float output must be within
the README's ``1e-4 * max(1, max|ref|)`` at every frame; budgets, counts and the identity of every token each global
layer and head holds after every frame must be exactly the upstream ones.
"""

from __future__ import annotations

import json

import pytest
import torch
from conftest import FIXTURES_DIR, assert_matches_reference, require_fixture
from safetensors.torch import load_file

from streamcache_vggt import StreamCacheConfig, upstream_cache_config
from streamcache_vggt.upstream_presets import LIFTED_CAMERA_BUDGET, UNBOUNDED_CAMERA_BUDGET

OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
POLICIES_DIR = FIXTURES_DIR / "policies_tiny"


def policy_fixture(code: str) -> tuple[dict, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    folder = require_fixture(POLICIES_DIR / code)
    config = json.loads(require_fixture(folder / "config.json").read_text())
    inputs = load_file(require_fixture(folder / "inputs.safetensors"))
    expected = load_file(require_fixture(folder / "expected.safetensors"))
    return config, inputs, expected


@pytest.fixture(scope="module")
def infinitevggt():
    return policy_fixture("infinitevggt")


@pytest.fixture(scope="module")
def ovggt():
    return policy_fixture("ovggt")


def ovggt_arguments(config: dict, **overrides) -> dict:
    """The fixture's OVGGT arguments by their upstream names (config.json `policy`)."""
    policy = config["policy"]
    arguments = {
        "total_budget": policy["global_total_budget_tokens"]["value"],
        "camera_budget": policy["camera_total_budget_tokens"]["value"],
        "eviction_strategy": policy["scoring_new_tokens"]["value"],
        "spatial_alpha": policy["spatial_smoothing_weight"]["value"],
        "importance_weight": policy["new_token_weight"]["value"],
        "intra_frame_keep_ratio": policy["intra_frame_keep_ratio"]["value"],
        "history_anchor_strategy": policy["history_anchor_strategy"]["value"],
        "anchor_interval": policy["anchor_interval_frames"]["value"],
        "max_anchors": policy["max_history_anchors"]["value"],
        "anchor_keep_ratio": policy["anchor_keep_ratio"]["value"],
        "coverage_threshold": policy["coverage_threshold"]["value"],
    }
    arguments.update(overrides)
    return arguments


def stream_recording(model, images, session):
    """Stream frame by frame; per frame: the outputs, budgets, counts and every layer's token identities."""
    outputs, budgets, counts, identities, kv = [], [], [], [], {}
    cache = session.cache
    with torch.no_grad():
        for index in range(images.shape[1]):
            outputs.append(model(images[:, index : index + 1], session=session))
            budgets.append(list(cache.budgets.budgets) if cache.compressor.bounded else None)
            counts.append(cache.stored_tokens())
            identities.append([cache.token_identities(layer) for layer in range(len(cache.layers))])
            kv[index] = [(layer.stored_keys().clone(), layer.stored_values().clone()) for layer in cache.layers]
    return outputs, budgets, counts, identities, kv


def test_infinitevggt_preset_reproduces_the_upstream_streaming(tiny_model, infinitevggt, single_thread):
    config, inputs, expected = infinitevggt
    total_budget = config["policy"]["global_total_budget_tokens"]["value"]
    session = tiny_model.new_session(upstream_cache_config("infinitevggt", total_budget=total_budget))
    outputs, budgets, counts, identities, kv = stream_recording(tiny_model, inputs["images"], session)
    frames = inputs["images"].shape[1]
    for name in OUTPUTS:
        reference = expected[f"stream.{name}"]
        for index in range(frames):  # every frame within the README's bound of the whole tensor
            assert_matches_reference(
                getattr(outputs[index], name)[:, 0], reference[:, index], f"stream.{name} frame {index}"
            )
    assert torch.tensor(budgets).tolist() == expected["cache.global.budget"].tolist()
    assert torch.tensor(counts).tolist() == expected["cache.global.count"].tolist()
    reference_ids = expected["cache.global.ids"]  # [S, L, H, max], padded with -1
    for index in range(frames):
        for layer, count in enumerate(counts[index]):
            assert identities[index][layer].shape == (1, 2, count)
            assert identities[index][layer][0].tolist() == reference_ids[index, layer, :, :count].tolist(), (
                f"frame {index} layer {layer}"
            )
            assert (reference_ids[index, layer, :, count:] == -1).all()
    # The heads keep different tokens (per-head selection is exercised, not just allowed).
    assert identities[-1][0][0, 0].tolist() != identities[-1][0][0, 1].tolist()
    for index in (4, 10, 23):
        for layer, (keys, values) in enumerate(kv[index]):
            assert_matches_reference(keys, expected[f"cache.frame{index}.keys.global.{layer}"], f"keys {index}/{layer}")
            assert_matches_reference(
                values, expected[f"cache.frame{index}.values.global.{layer}"], f"values {index}/{layer}"
            )
    # The camera caches are unbounded (upstream has no camera policy): one entry per iteration and frame.
    assert session.cache.camera.stored_tokens() == expected["cache.camera.count"][-1].tolist()


def test_ovggt_preset_reproduces_the_upstream_streaming_with_the_camera_budget_lifted(
    tiny_model, ovggt, single_thread
):
    """Global policy on, camera trunk unbounded (the README's tie-free reference, `stream_camfree.*`): depth, points
    and the global caches do not depend on the camera head (byte-identical upstream), the pose is compared with the
    camera-unbounded run at every frame and with the camera-budget run before its first tied frame."""
    config, inputs, expected = ovggt
    arguments = ovggt_arguments(config, camera_budget=LIFTED_CAMERA_BUDGET)
    session = tiny_model.new_session(upstream_cache_config("ovggt", **arguments))
    outputs, budgets, counts, identities, kv = stream_recording(tiny_model, inputs["images"], session)
    frames = inputs["images"].shape[1]
    ties = expected["topk.boundary_ties_per_frame"]
    first_tied = int(ties.nonzero()[0, 0])
    assert first_tied == 16 and ties[:first_tied].sum() == 0
    for name in OUTPUTS:
        reference = expected[f"stream_camfree.{name}" if name == "pose_enc" else f"stream.{name}"]
        for index in range(frames):
            assert_matches_reference(
                getattr(outputs[index], name)[:, 0], reference[:, index], f"{name} frame {index}"
            )
    for index in range(first_tied):
        assert_matches_reference(outputs[index].pose_enc[:, 0], expected["stream.pose_enc"][:, index], f"pose {index}")
    pose_list = torch.stack([torch.cat([o.pose_enc_list[j] for o in outputs], 1) for j in range(4)])
    assert_matches_reference(pose_list, expected["stream_camfree.pose_enc_list"], "stream_camfree.pose_enc_list")
    assert torch.tensor(budgets).tolist() == expected["cache.global.budget"].tolist()
    assert torch.tensor(counts).tolist() == expected["cache.global.count"].tolist()
    reference_ids = expected["cache.global.ids"]
    for index in range(frames):
        for layer, count in enumerate(counts[index]):
            assert identities[index][layer][0].tolist() == reference_ids[index, layer, :, :count].tolist(), (
                f"frame {index} layer {layer}"
            )
            # The protected prefix (frame 0, then the oldest survivors) is the first slots of every head.
            prefix = int(expected["cache.global.protected"][index])
            assert identities[index][layer][0, :, : min(prefix, count)].tolist() == (
                reference_ids[index, layer, :, : min(prefix, count)].tolist()
            )
    # Layer 0 selects per head (no previous layer's scores), layers 1-3 share one selection.
    final = identities[-1]
    assert final[0][0, 0].tolist() != final[0][0, 1].tolist()
    assert all(final[layer][0, 0].tolist() == final[layer][0, 1].tolist() for layer in (1, 2, 3))
    for index in (4, 10, 23):
        for layer, (keys, values) in enumerate(kv[index]):
            assert_matches_reference(keys, expected[f"cache.frame{index}.keys.global.{layer}"], f"keys {index}/{layer}")
            assert_matches_reference(
                values, expected[f"cache.frame{index}.values.global.{layer}"], f"values {index}/{layer}"
            )
    assert session.cache.camera.stored_tokens() == expected["stream_camfree.cache.camera.count"][-1].tolist()


def test_ovggt_prefix_grows_with_the_fixed_interval_anchors(tiny_model, ovggt):
    from streamcache_vggt.cache_selection import prefix_length

    config, _, expected = ovggt
    cache_config = upstream_cache_config("ovggt", **ovggt_arguments(config, camera_budget=LIFTED_CAMERA_BUDGET))
    assert [prefix_length(cache_config, s, 17) for s in range(24)] == expected["cache.global.protected"].tolist()


def test_ovggt_settings_that_are_not_reproduced_are_refused_before_streaming(ovggt):
    config, _, _ = ovggt
    with pytest.raises(ValueError, match="camera_budget=0; expected a positive number of camera entries"):
        upstream_cache_config("ovggt", **ovggt_arguments(config, camera_budget=0))
    with pytest.raises(ValueError, match=r"history_anchor_strategy='adaptive'; known: \['coverage', 'fixed_interval'"):
        upstream_cache_config("ovggt", history_anchor_strategy="adaptive")
    with pytest.raises(ValueError, match=r"intra_frame_keep_ratio=0.0; expected a share in \(0, 1\]"):
        upstream_cache_config("ovggt", **ovggt_arguments(config, camera_budget=LIFTED_CAMERA_BUDGET,
                                                          intra_frame_keep_ratio=0.0))
    strategies = r"eviction_strategy='baseline'; known: \['repr_shift_spatial', 'repr_shift'\]"
    with pytest.raises(ValueError, match=strategies):
        upstream_cache_config("ovggt", **ovggt_arguments(config, camera_budget=LIFTED_CAMERA_BUDGET,
                                                          eviction_strategy="baseline"))
    arguments = r"unknown argument\(s\) \['budget'\]; known: \['total_budget', 'camera_budget'"
    with pytest.raises(TypeError, match=arguments):
        upstream_cache_config("ovggt", budget=10)


def test_infinitevggt_policy_off_is_the_unbounded_reference(tiny_model, infinitevggt, single_thread):
    """The fixture's policy-off run (total_budget 1e9) equals this package's streamvggt preset."""
    _, inputs, expected = infinitevggt
    session = tiny_model.new_session(upstream_cache_config("streamvggt"))
    outputs, _, counts, _, _ = stream_recording(tiny_model, inputs["images"], session)
    for name in OUTPUTS:
        mine = torch.cat([getattr(output, name) for output in outputs], dim=1)
        assert_matches_reference(mine, expected[f"off.{name}"], f"off.{name}")
    assert torch.tensor(counts).tolist() == expected["off.cache.global.count"].tolist()


def test_presets_are_cache_configs_built_from_named_options():
    config = upstream_cache_config("infinitevggt", total_budget=272)
    assert isinstance(config, StreamCacheConfig)
    assert (config.compressor, config.scorer, config.budget_allocation) == ("evict", "key_diversity", "softmax")
    assert (config.head_selection, config.compression_order) == ("per_head", "before_attention")
    assert (config.budget, config.anchor_max, config.camera_budget) == (272, 0, UNBOUNDED_CAMERA_BUDGET)
    assert upstream_cache_config("infinitevggt").budget == 1_200_000  # the upstream constructor's default
    assert upstream_cache_config("streamvggt").compressor == "none"


def test_unknown_presets_and_arguments_are_refused_with_the_known_ones():
    known = r"unknown upstream policy 'infinite'; known: \['infinitevggt', 'ovggt', 'streamvggt'\]"
    with pytest.raises(ValueError, match=known):
        upstream_cache_config("infinite")
    with pytest.raises(TypeError, match=r"unknown argument\(s\) \['budget'\]; known: \['total_budget'\]"):
        upstream_cache_config("infinitevggt", budget=100)
    with pytest.raises(ValueError, match="total_budget=0; expected a positive number"):
        upstream_cache_config("infinitevggt", total_budget=0)


def test_a_before_attention_ordering_needs_a_ranking_without_ffn_scores(tiny_model):
    with pytest.raises(ValueError, match='compression_order="before_attention" ranks before .* got scorer=\'clces\''):
        tiny_model.new_session(StreamCacheConfig(compressor="evict", compression_order="before_attention"))
    with pytest.raises(ValueError, match='head_selection="per_head" .* got compressor=\'merge\''):
        tiny_model.new_session(StreamCacheConfig(compressor="merge", head_selection="per_head"))
    with pytest.raises(ValueError, match="known: \\['after_attention', 'before_attention'\\]"):
        StreamCacheConfig(compression_order="later")


def test_softmax_allocation_is_the_upstream_split(ovggt):
    from streamcache_vggt.cache_budget import SoftmaxBudgetAllocator

    _, _, expected = ovggt
    allocator = SoftmaxBudgetAllocator(272, 4)
    allocator.configure(17, (3, 4))
    assert allocator.budgets == [68] * 4  # no layer observed yet: the equal split
    for frame in range(4, 23):  # the upstream last_scores after frame s give the budgets of frame s + 1
        for layer, score in enumerate(expected["cache.global.last_scores"][frame].tolist()):
            allocator.observe(layer, score)
        allocator.reallocate()
        assert allocator.budgets == expected["cache.global.budget"][frame + 1].tolist(), frame
        assert max(allocator.budgets) <= allocator.max_layer_budget() and sum(allocator.budgets) <= 272
    extreme = SoftmaxBudgetAllocator(68, 4)
    extreme.configure(17, (3, 4))
    for layer, score in enumerate([-1.0, 1.0, 1.0, 1.0]):  # weights e^4 : 1 : 1 : 1, the largest share there is
        extreme.observe(layer, score)
    extreme.reallocate()
    shares = torch.softmax(torch.tensor([4.0, 0.0, 0.0, 0.0]), dim=0) * 68
    assert extreme.budgets == shares.int().tolist() == [64, 1, 1, 1]
    assert extreme.max_layer_budget() >= 64


def test_a_budget_below_the_protected_tokens_keeps_them_only(tiny_model, infinitevggt, single_thread):
    """Where InfiniteVGGT's code crashes (a layer budget below frame 0: a negative top-k), every layer keeps
    frame 0 and the new frame attends to it alone."""
    _, inputs, _ = infinitevggt
    session = tiny_model.new_session(upstream_cache_config("infinitevggt", total_budget=40))  # 10 per layer
    with torch.no_grad():
        for index in range(3):
            tiny_model(inputs["images"][:, index : index + 1], session=session)
            assert session.cache.budgets.budgets == [10] * 4
            assert session.cache.stored_tokens() == [17] * 4
            for layer in range(4):
                assert session.cache.token_identities(layer)[0].tolist() == [list(range(17))] * 2
