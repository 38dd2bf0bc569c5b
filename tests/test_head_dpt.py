"""DPT head: cached per-size position tables equal the reference embedding; in-place ReLUs keep outputs and grads."""

from __future__ import annotations

import copy

import pytest
import torch

from streamcache_vggt import head_dpt
from streamcache_vggt.head_dpt import (
    POS_EMBED_RATIO,
    ResidualConvUnit,
    add_uv_position_embedding,
    sincos_embedding,
    uv_grid,
    uv_position_tables,
)


def reference_uv_embedding(features: torch.Tensor, image_height: int, image_width: int) -> torch.Tensor:
    """The reference formula: the full ``[C, h, w]`` embedding built from the flattened grid, then added."""
    _, channels, height, width = features.shape
    grid = uv_grid(height, width, image_width / image_height, features.dtype, features.device).reshape(-1, 2)
    embedding = torch.cat([sincos_embedding(grid[:, 0], channels // 2), sincos_embedding(grid[:, 1], channels // 2)], 1)
    embedding = embedding.view(height, width, channels).permute(2, 0, 1).to(features.dtype)
    return features + POS_EMBED_RATIO * embedding.unsqueeze(0)


@pytest.mark.parametrize(
    "shape, image_size",
    [((2, 8, 4, 5), (56, 70)), ((1, 16, 9, 7), (126, 98)), ((3, 4, 1, 1), (14, 14)), ((1, 32, 37, 28), (518, 392))],
)
def test_separable_tables_equal_the_reference_embedding_bit_for_bit(shape, image_size):
    features = torch.randn(shape, generator=torch.Generator().manual_seed(0))
    before = features.clone()
    result = add_uv_position_embedding(features, *image_size)
    assert torch.equal(result, reference_uv_embedding(features, *image_size))
    assert torch.equal(features, before)  # the public function does not modify its input
    x_table, y_table = uv_position_tables(shape[1], shape[2], shape[3], *image_size, torch.float32, features.device)
    assert x_table.shape == (shape[1] // 2, 1, shape[3]) and y_table.shape == (shape[1] // 2, shape[2], 1)


def test_tables_reject_a_channel_count_not_divisible_by_four():
    with pytest.raises(ValueError, match="divisible by 4"):
        uv_position_tables(6, 4, 4, 56, 56, torch.float32, torch.device("cpu"))


def test_head_builds_its_tables_once_per_image_size(tiny_model, fixture_inputs, monkeypatch):
    head = copy.deepcopy(tiny_model.depth_head)
    aggregator = tiny_model.aggregator
    images = fixture_inputs["images"][:, :2]
    with torch.no_grad():
        tokens = aggregator(images).aggregated_tokens
    image_size = tuple(images.shape[-2:])
    calls = []
    original = head_dpt.uv_position_tables
    monkeypatch.setattr(head_dpt, "uv_position_tables", lambda *args: calls.append(args) or original(*args))
    head.position_tables.clear()
    # Five embeddings per forward (four stages + the fused map); stages of equal width share their tables.
    distinct = len(set(head.settings.out_channels)) + 1
    with torch.no_grad():
        first = head(tokens, image_size, aggregator.patch_start_idx)
        assert len(calls) == distinct == len(head.position_tables) and distinct >= 3
        second = head(tokens, image_size, aggregator.patch_start_idx)
    assert len(calls) == distinct  # the second frame reuses every table
    for a, b in zip(first, second):
        assert torch.equal(a, b)
    with torch.inference_mode():
        head(tokens, image_size, aggregator.patch_start_idx)
    assert len(calls) == 2 * distinct  # inference-mode tensors are kept apart from the autograd-capable ones


def test_residual_unit_matches_the_out_of_place_formula_and_backpropagates():
    torch.manual_seed(0)
    unit = ResidualConvUnit(8)
    inputs = torch.randn(2, 8, 6, 5)
    activated = inputs.relu()
    expected = unit.conv2(unit.conv1(activated).relu()) + activated
    leaf = inputs.clone().requires_grad_(True)
    output = unit(leaf * 1.0)  # the unit overwrites its input in place, as the reference does
    assert torch.equal(output, expected)
    output.square().sum().backward()
    reference_leaf = inputs.clone().requires_grad_(True)
    reference_activated = reference_leaf.relu()
    (unit.conv2(unit.conv1(reference_activated).relu()) + reference_activated).square().sum().backward()
    torch.testing.assert_close(leaf.grad, reference_leaf.grad, rtol=0, atol=0)


def test_dense_head_gradients_flow_with_cached_tables(tiny_model, fixture_inputs):
    head = copy.deepcopy(tiny_model.depth_head)
    images = fixture_inputs["images"][:, :2]
    with torch.no_grad():
        tokens = tiny_model.aggregator(images).aggregated_tokens
    leaves = tuple(t.clone().requires_grad_(True) if t is not None else None for t in tokens)
    for _ in range(2):  # the second pass uses the cached tables
        depth, conf = head(leaves, tuple(images.shape[-2:]), tiny_model.aggregator.patch_start_idx)
        (depth.sum() + conf.sum()).backward()
    read = head.layers_read
    assert all(leaves[layer].grad is not None and leaves[layer].grad.abs().sum() > 0 for layer in read)
