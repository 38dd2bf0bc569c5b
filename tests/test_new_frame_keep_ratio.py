"""OVGGT's two-stage path (`new_frame_keep_ratio`, upstream's ``intra_frame_keep_ratio < 1``) on the fixture model.

Upstream (VAISR/OVGGT @ e58ab59, ``layers/block.py:98-205``): from frame 1 on, each global layer lets the new frame
attend to the whole cache, keeps the top ``max(int(P * r), 1)`` of the frame's tokens by the layer's *own* FFN shift
(spatially smoothed), then evicts with that importance. No fixture records such a run (`benchmarks/upstream_parity.py
--intra-frame-keep-ratio` compares it with the upstream code); here the kept sets are derived from the model's own
FFN scores, smoothed independently of the package.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from conftest import FIXTURES_DIR, assert_matches_reference, require_fixture
from safetensors.torch import load_file

from streamcache_vggt import StreamCacheConfig, upstream_cache_config
from streamcache_vggt.upstream_presets import LIFTED_CAMERA_BUDGET

P, GRID, SPECIAL = 17, (3, 4), 5  # tokens per frame, patch grid, camera + register tokens
KERNEL = torch.tensor([[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]]) / 16


def importance(raw: torch.Tensor, alpha: float = 0.5) -> torch.Tensor:
    """OVGGT's ``SpatialImportanceScorer``: patches ``alpha * (3x3 binomial, zero padded) + (1 - alpha) * raw``, the
    special tokens raw; ``raw [P]`` one frame's FFN-residual norms."""
    patches = raw[SPECIAL:].view(1, 1, *GRID)
    smoothed = F.conv2d(patches, KERNEL.view(1, 1, 3, 3), padding=1).flatten()
    return torch.cat([raw[:SPECIAL], alpha * smoothed + (1 - alpha) * raw[SPECIAL:]])


def top_tokens(raw: torch.Tensor, keep: int) -> list[int]:
    return sorted(importance(raw).topk(keep).indices.tolist())


@pytest.fixture(scope="module")
def images():
    return load_file(require_fixture(FIXTURES_DIR / "policies_tiny" / "ovggt" / "inputs.safetensors"))["images"]


def stream(model, images, config, frames):
    session = model.new_session(config)
    outputs, identities = [], []
    with torch.no_grad():
        for index in range(frames):
            outputs.append(model(images[:, index : index + 1], session=session, output_ffn_scores=True))
            identities.append([session.cache.token_identities(layer)[0] for layer in range(4)])
    return session, outputs, identities


def test_each_layer_keeps_the_top_share_of_a_frame_by_its_own_score(tiny_model, images, single_thread):
    config = upstream_cache_config(
        "ovggt",
        total_budget=272,
        camera_budget=LIFTED_CAMERA_BUDGET,
        history_anchor_strategy="fixed_interval",
        anchor_interval=5,
        anchor_keep_ratio=0.25,
        intra_frame_keep_ratio=0.5,
    )
    assert (config.compression_order, config.new_frame_keep_ratio) == ("after_attention", 0.5)
    session, outputs, identities = stream(tiny_model, images, config, 12)
    keep = int(P * 0.5)  # 8 of 17
    for index in range(4):  # 17 + 8 per frame stay under the 68 tokens per layer: only the intra-frame pruning acts
        assert session.cache is not None
        for layer in range(4):
            expected = list(range(P))
            for frame in range(1, index + 1):
                raw = outputs[frame].ffn_scores[layer][0, 0]
                expected += [frame * P + token for token in top_tokens(raw, keep)]
            assert identities[index][layer].tolist() == [expected, expected], f"frame {index} layer {layer}"
    # Once the budgets bind, a frame's surviving tokens are still among that layer's top 8 of it.
    for index in range(8, 12):
        for layer in range(4):
            held = {token - index * P for token in identities[index][layer][0].tolist() if token // P == index}
            assert held <= set(top_tokens(outputs[index].ffn_scores[layer][0, 0], keep))
    assert session.cache.stored_tokens() == [len(ids[0]) for ids in identities[-1]]
    assert sum(session.cache.stored_tokens()) <= 272


def test_the_new_frame_attends_before_it_is_pruned(tiny_model, images, single_thread):
    """Frame 1 sees frame 0 and itself whole (the pruning comes after its attention): its outputs are the unbounded
    run's; frame 2 sees only 8 of frame 1's tokens, so its outputs differ."""
    pruned = upstream_cache_config(
        "ovggt",
        total_budget=272,
        camera_budget=LIFTED_CAMERA_BUDGET,
        history_anchor_strategy="none",
        intra_frame_keep_ratio=0.5,
    )
    _, outputs, _ = stream(tiny_model, images, pruned, 3)
    _, full, _ = stream(tiny_model, images, upstream_cache_config("streamvggt"), 3)
    for index in (0, 1):
        for name in ("depth", "pose_enc", "world_points"):
            assert_matches_reference(getattr(outputs[index], name), getattr(full[index], name), f"{name} {index}")
    assert (outputs[2].depth - full[2].depth).abs().max() > 1e-3


def test_the_two_stage_option_is_refused_where_it_cannot_run(tiny_model):
    with pytest.raises(ValueError, match=r"new_frame_keep_ratio.*expected a share in \(0, 1\]"):
        StreamCacheConfig(new_frame_keep_ratio=0.0)
    config = StreamCacheConfig(compressor="evict", new_frame_keep_ratio=0.5)  # after attention, shared heads
    with pytest.raises(ValueError, match='new_frame_keep_ratio=0.5 prunes a frame after it attended.*"per_head"'):
        tiny_model.new_session(config)
    with pytest.raises(ValueError, match=r"intra_frame_keep_ratio=1.5; expected a share in \(0, 1\]"):
        upstream_cache_config("ovggt", intra_frame_keep_ratio=1.5)
