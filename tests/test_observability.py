"""Per-layer statistics, triage maps and their rendering (the registry/config names: `test_cache_policies.py`)."""

from __future__ import annotations

import numpy as np
import torch

from streamcache_vggt.compress_base import EVICTED, MERGED, PROTECTED, RETAINED
from streamcache_vggt.configuration_streamvggt import StreamCacheConfig
from streamcache_vggt.exports.visualization import render_triage_map


def test_stats_and_triage_maps_account_for_every_token(tiny_model, fixture_inputs, tmp_path):
    images = fixture_inputs["images"]
    config = StreamCacheConfig(
        compressor="hybrid",
        merge_ratio=0.5,
        budget=4 * 17 * 3,
        budget_allocation="uniform",
        anchor_max=0,
        camera_budget=48,
    )
    session = tiny_model.new_session(config)
    cache = session.cache
    cache.triage_layer = 1
    with torch.no_grad():
        for step in range(6):
            tiny_model(images[:, step % 3 : step % 3 + 1].roll(step, -1), session=session)
            stats = cache.last_stats
            assert [s.layer for s in stats] == [0, 1, 2, 3]
            for s in stats:
                assert s.stored <= s.budget
                assert s.bytes == cache.layers[s.layer].memory_bytes()
            labels = cache.last_triage_map
            assert labels.shape == (1, 1, 3, 4)
            if step == 0:
                assert (labels == PROTECTED).all()  # frame 0 is protected
            if step >= 3:  # the budget (3 frames per layer) is full: 17 tokens leave per layer and step
                assert sum(s.merged + s.evicted for s in stats[:1]) == 17
                assert stats[0].merged == 9 and stats[0].evicted == 8  # ceil(0.5 * 17) merged
    assert set(labels.unique().tolist()) <= {RETAINED, MERGED, EVICTED}
    picture = render_triage_map(images[0, 0], labels[0, 0])
    assert picture.size == (56, 42)
    pixels = np.asarray(picture)
    assert pixels.dtype == np.uint8 and pixels.shape == (42, 56, 3)
    picture.save(tmp_path / "triage.png")
    assert (tmp_path / "triage.png").stat().st_size > 0
