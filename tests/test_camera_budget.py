"""The camera-cache budget: 384 tokens by default (design/cache.md §7, §11); `None` scales with the camera head."""

from __future__ import annotations

import pytest

from streamcache_vggt import StreamCacheConfig
from streamcache_vggt.cache_streamvggt import StreamVGGTCache
from streamcache_vggt.configuration_streamvggt import DEFAULT_CAMERA_FRAMES


def test_none_keeps_the_same_frames_in_every_camera_cache(tiny_config):
    caches = tiny_config.camera_trunk_depth * tiny_config.camera_iterations
    assert StreamCacheConfig().camera_budget == 384  # the design's default (design/cache.md §8)
    exact = StreamVGGTCache(tiny_config, StreamCacheConfig(compressor="evict", camera_budget=None))
    assert exact.camera.num_caches == caches and exact.camera_layer_budget == DEFAULT_CAMERA_FRAMES == 256
    # "reference" mode: one cache per trunk block holding every iteration's entry of a frame.
    reference_config = StreamCacheConfig(compressor="evict", camera_cache_mode="reference", camera_budget=None)
    reference = StreamVGGTCache(tiny_config, reference_config)
    assert reference.camera_layer_budget == DEFAULT_CAMERA_FRAMES * tiny_config.camera_iterations
    # An explicit total is still split over the caches, as before.
    explicit = StreamVGGTCache(tiny_config, StreamCacheConfig(compressor="evict", camera_budget=96))
    assert explicit.camera_layer_budget == 96 // caches


def test_camera_budget_must_be_positive_or_none():
    with pytest.raises(ValueError, match="camera_budget.*positive number or None"):
        StreamCacheConfig(camera_budget=0)


def test_saved_configs_keep_their_camera_budget(tmp_path):
    StreamCacheConfig(camera_budget=384).save_pretrained(tmp_path)
    assert StreamCacheConfig.from_pretrained(tmp_path).camera_budget == 384
    StreamCacheConfig(camera_budget=None).save_pretrained(tmp_path)
    assert StreamCacheConfig.from_pretrained(tmp_path).camera_budget is None
