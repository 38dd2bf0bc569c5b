"""`cache.token_identities` on every storage strategy, and the ``window`` baseline's exact kept set at every frame."""

from __future__ import annotations

import pytest
import torch
from conftest import FIXTURES_DIR, require_fixture
from safetensors.torch import load_file

from streamcache_vggt import StreamCacheConfig
from streamcache_vggt.cache_layer_growing import GrowingLayer
from streamcache_vggt.cache_layer_per_head import PerHeadLayer
from streamcache_vggt.cache_layer_pooled import PooledLayer
from streamcache_vggt.cache_layer_static import StaticWindowLayer

P = 17  # tokens per frame of the fixture model (42x56 frames, patch 14, 1 camera + 4 register tokens)
LAYERS, HEADS, FRAMES = 4, 2, 9


@pytest.fixture(scope="module")
def images():
    """The first frames of the policies' 24-frame stream (the parity_tiny model's frame size)."""
    path = require_fixture(FIXTURES_DIR / "policies_tiny" / "infinitevggt" / "inputs.safetensors")
    return load_file(path)["images"][:, :FRAMES]


def stream(model, images, cache_config, static=False):
    """Stream ``images`` frame by frame; per frame, every global layer's `token_identities`."""
    session = model.new_session(cache_config)
    session.cache.static_shapes = static  # what compile=True selects, here without compiling
    recorded = []
    with torch.no_grad():
        for index in range(images.shape[1]):
            model(images[:, index : index + 1], session=session)
            recorded.append([session.cache.token_identities(layer) for layer in range(LAYERS)])
    return session, recorded


def frame_ids(*frames):
    return sorted(frame * P + token for frame in frames for token in range(P))


def test_identities_of_an_unbounded_cache_are_every_token_in_order(tiny_model, images, single_thread):
    session, recorded = stream(tiny_model, images, StreamCacheConfig(compressor="none"))
    assert all(isinstance(layer, GrowingLayer) for layer in session.cache.layers)
    for index, layers in enumerate(recorded):
        for identities in layers:
            assert identities.dtype == torch.long and identities.shape == (1, HEADS, (index + 1) * P)
            assert identities[0, 0].tolist() == identities[0, 1].tolist() == list(range((index + 1) * P))


@pytest.mark.parametrize("static", [False, True], ids=["pooled", "static-window"])
def test_identities_agree_with_the_stored_metadata_on_bounded_storage(tiny_model, images, static, single_thread):
    config = StreamCacheConfig(compressor="evict", scorer="ffn", budget=LAYERS * 60, budget_allocation="uniform",
                               anchor_max=0)
    session, recorded = stream(tiny_model, images, config, static=static)
    kind = StaticWindowLayer if static else PooledLayer
    assert all(isinstance(layer, kind) for layer in session.cache.layers)
    for index, layers in enumerate(recorded):
        for identities in layers:
            expected_count = min((index + 1) * P, 60)
            assert identities.shape == (1, HEADS, expected_count)
            assert identities[0, 0].tolist() == identities[0, 1].tolist()  # shared selection
            assert set(range(P)) <= set(identities[0, 0].tolist())  # frame 0 is protected
            assert len(set(identities[0, 0].tolist())) == expected_count  # every token once
    held = session.cache.layers[0].export_tokens()
    assert held is not None
    _, _, meta = held
    assert recorded[-1][0][0, 0].tolist() == (meta.frame.long() * P + meta.token.long())[0].tolist()


def test_static_and_pooled_storage_keep_the_same_tokens(tiny_model, images, single_thread):
    config = StreamCacheConfig(compressor="evict", scorer="ffn", budget=LAYERS * 60, budget_allocation="uniform",
                               anchor_max=0)
    _, pooled = stream(tiny_model, images, config)
    _, static = stream(tiny_model, images, config, static=True)
    for pooled_layers, static_layers in zip(pooled, static):
        for mine, theirs in zip(pooled_layers, static_layers):
            assert sorted(mine[0, 0].tolist()) == sorted(theirs[0, 0].tolist())


# -- the window baseline ---------------------------------------------------------------------------------------------

# 78 tokens per layer: frame 0 (17, protected) + room 61 = 3 whole frames (51) and 10 tokens no frame fits in.
WINDOW_BUDGET = LAYERS * 78
WINDOW_FRAMES = 3


def expected_window(index):
    return frame_ids(0, *range(max(1, index - WINDOW_FRAMES + 1), index + 1))


@pytest.mark.parametrize(
    ("options", "static"),
    [
        ({}, False),
        ({}, True),
        ({"compression_order": "before_attention"}, False),
        ({"compression_order": "before_attention", "head_selection": "per_head"}, False),
    ],
    ids=["after-attention-pooled", "after-attention-static", "before-attention", "before-attention-per-head"],
)
def test_window_keeps_frame_zero_and_the_latest_whole_frames(tiny_model, images, options, static, single_thread):
    config = StreamCacheConfig(compressor="window", budget=WINDOW_BUDGET, budget_allocation="uniform", anchor_max=0,
                               **options)
    session, recorded = stream(tiny_model, images, config, static=static)
    if options.get("head_selection") == "per_head":
        assert all(isinstance(layer, PerHeadLayer) for layer in session.cache.layers)
    for index, layers in enumerate(recorded):
        for identities in layers:
            for head in range(HEADS):
                assert sorted(identities[0, head].tolist()) == expected_window(index), f"frame {index}"


def test_window_ordering_decides_what_the_new_frame_sees(tiny_model, images, single_thread):
    """Same kept sets, but compressing before attention hides the evicted frame from the new one: outputs differ
    from the first compressed frame on, and are equal before it."""
    base = dict(compressor="window", budget=WINDOW_BUDGET, budget_allocation="uniform", anchor_max=0)
    outputs = {}
    for order in ("after_attention", "before_attention"):
        session = tiny_model.new_session(StreamCacheConfig(compression_order=order, **base))
        with torch.no_grad():
            outputs[order] = [tiny_model(images[:, i : i + 1], session=session).depth for i in range(FRAMES)]
    first_compressed = 1 + WINDOW_FRAMES  # frame 4 is the first that finds 5 frames in a 4-frame window
    for index in range(first_compressed):
        assert torch.equal(outputs["after_attention"][index], outputs["before_attention"][index])
    after, before = outputs["after_attention"][first_compressed], outputs["before_attention"][first_compressed]
    assert not torch.allclose(after, before)


def test_before_attention_streams_one_frame_per_call_and_per_head_storage_is_eager(tiny_model, images):
    config = StreamCacheConfig(compressor="window", budget=WINDOW_BUDGET, budget_allocation="uniform", anchor_max=0,
                               compression_order="before_attention")
    session = tiny_model.new_session(config)
    with pytest.raises(ValueError, match='compression_order="before_attention" streams one frame per call.* got 2'):
        tiny_model(images[:, :2], session=session)
    assert session.cache.frames_seen == 0  # refused before any state changed
    per_head = tiny_model.new_session(StreamCacheConfig(compressor="evict", head_selection="per_head"))
    with pytest.raises(ValueError, match='head_selection="per_head" runs with eager storage only'):
        per_head.cache.enable_static_shapes()
