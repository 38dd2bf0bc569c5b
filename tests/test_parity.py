"""Parity with the upstream reference outputs (tests/fixtures/parity_tiny)."""

from __future__ import annotations

import pytest
import torch
from conftest import assert_matches_reference

from streamcache_vggt import convert_official_checkpoint

DENSE_OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


@pytest.fixture(scope="module", params=["weights.safetensors", "weights.pt"])
def model_from_file(request, parity_dir, tiny_config):
    return convert_official_checkpoint(parity_dir / request.param, config=tiny_config)


@pytest.mark.parametrize("mode", ["vggt", "causal"])
def test_forward_reproduces_reference(model_from_file, fixture_inputs, reference, mode):
    with torch.no_grad():
        output = model_from_file(fixture_inputs["images"], causal=(mode == "causal"), output_aggregated_tokens=True)
    for name in DENSE_OUTPUTS:
        assert_matches_reference(getattr(output, name), reference[f"{mode}.{name}"], f"{mode}.{name}")
    assert_matches_reference(torch.stack(output.pose_enc_list), reference[f"{mode}.pose_enc_list"], "pose_enc_list")
    num_layers = model_from_file.config.depth
    for layer in range(num_layers):
        name = f"{mode}.aggregated.{layer}"
        assert_matches_reference(output.aggregated_tokens[layer], reference[name], name)


def test_decoded_cameras_match_reference(tiny_model, fixture_inputs, reference):
    with torch.no_grad():
        output = tiny_model(fixture_inputs["images"], causal=False)
    assert_matches_reference(output.extrinsics, reference["vggt.extrinsic"], "extrinsics")
    assert_matches_reference(output.intrinsics, reference["vggt.intrinsic"], "intrinsics")


def test_backbone_patch_tokens_match_reference(tiny_model, fixture_inputs, reference):
    images = fixture_inputs["images"]
    aggregator = tiny_model.aggregator
    with torch.no_grad():
        normalised = (images - aggregator.image_mean) / aggregator.image_std
        tokens = aggregator.patch_embed(normalised.flatten(0, 1))
    expected = reference["vggt.patch_embed.x_norm_patchtokens"]
    assert_matches_reference(tokens.view(expected.shape), expected, "x_norm_patchtokens")


def test_causal_ffn_scores_match_reference(tiny_model, fixture_inputs, reference):
    with torch.no_grad():
        output = tiny_model(fixture_inputs["images"], causal=True, output_ffn_scores=True)
    assert_matches_reference(output.ffn_scores, reference["scores.ffn"], "scores.ffn")


def test_causal_and_bidirectional_differ(tiny_model, fixture_inputs):
    # Guard against a mode switch that silently does nothing.
    with torch.no_grad():
        offline = tiny_model(fixture_inputs["images"], causal=False)
        causal = tiny_model(fixture_inputs["images"], causal=True)
        first_frame_alone = tiny_model(fixture_inputs["images"][:, :1], causal=False)
    assert (offline.pose_enc - causal.pose_enc).abs().max() > 1e-2
    # In the causal mode frame 0 sees only itself: it equals offline VGGT run on frame 0 alone.
    torch.testing.assert_close(first_frame_alone.depth[:, 0], causal.depth[:, 0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(first_frame_alone.pose_enc[:, 0], causal.pose_enc[:, 0], rtol=1e-5, atol=1e-5)


def test_unbatched_input_means_batch_of_one(tiny_model, fixture_inputs):
    images = fixture_inputs["images"]
    with torch.no_grad():
        batched = tiny_model(images, causal=True)
        unbatched = tiny_model(images[0], causal=True)
    assert torch.equal(batched.depth, unbatched.depth)
