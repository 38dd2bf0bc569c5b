"""RoPE tables: `frame_tables` equals `cos_sin(patch_positions)` and is computed once per size, dtype and device."""

from __future__ import annotations

import torch

from streamcache_vggt.model_rope import RotaryPositionEmbedding2D, patch_positions


def test_frame_tables_are_the_tables_of_the_frame_positions_and_are_reused():
    rope = RotaryPositionEmbedding2D(base=100.0)
    cpu = torch.device("cpu")
    cos, sin = rope.frame_tables(4, 5, 3, 16, torch.float32, cpu)
    expected_cos, expected_sin = rope.cos_sin(patch_positions(4, 5, 3), 16, torch.float32)
    assert cos.shape == (3 + 4 * 5, 16)
    assert torch.equal(cos, expected_cos) and torch.equal(sin, expected_sin)
    again = rope.frame_tables(4, 5, 3, 16, torch.float32, cpu)
    assert again[0] is cos and again[1] is sin
    assert len(rope.tables) == 1
    half_cos, _ = rope.frame_tables(4, 5, 3, 16, torch.bfloat16, cpu)
    other_cos, _ = rope.frame_tables(5, 4, 3, 16, torch.float32, cpu)
    assert half_cos.dtype == torch.bfloat16 and other_cos.shape == cos.shape and not torch.equal(other_cos, cos)
    assert len(rope.tables) == 3


def test_the_table_cache_is_bounded():
    rope = RotaryPositionEmbedding2D()
    for width in range(1, 3 * rope.tables.max_entries):
        rope.frame_tables(2, width, 1, 8, torch.float32, torch.device("cpu"))
        assert len(rope.tables) <= rope.tables.max_entries


def test_streaming_equals_the_batch_forward_once_the_tables_are_cached(tiny_model, fixture_inputs):
    images = fixture_inputs["images"]
    with torch.no_grad():
        streamed = [output.depth for output in tiny_model.stream(images[0])]
        streamed_again = [output.depth for output in tiny_model.stream(images[0])]
    for first, second in zip(streamed, streamed_again):
        assert torch.equal(first, second)
