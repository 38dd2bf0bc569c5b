"""OVGGT's coverage history anchors (`prefix_anchor_coverage`, `cache_prefix_anchors.py`).

Upstream (VAISR/OVGGT @ e58ab59, `utils/history_anchor.py:117-120`) samples the anchor's pixels with
``torch.randperm`` on torch's default generator; the port makes the same draw in the same order, so equality with
upstream needs the same ``torch.manual_seed`` before both runs (`benchmarks/upstream_parity.py --history-anchor-strategy
coverage` checks it against the upstream code). Here: the coverage on constructed cameras, the draw itself, the
decisions and their FIFO cap, and a streamed run on the fixture model (determinism, the prefix, the camera caches'
reordering at each registration).
"""

from __future__ import annotations

import math

import pytest
import torch
from conftest import FIXTURES_DIR, require_fixture
from safetensors.torch import load_file

from streamcache_vggt import StreamCacheConfig, upstream_cache_config
from streamcache_vggt.cache_prefix_anchors import CoverageAnchors, coverage
from streamcache_vggt.cache_selection import prefix_length

HEIGHT, WIDTH = 4, 8
IDENTITY = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, math.pi / 2, math.pi / 2])  # t, quat XYZW, fov h/w


def shifted(tx: float) -> torch.Tensor:
    """The identity camera moved by ``-tx`` along x (camera-from-world translation ``tx``)."""
    pose = IDENTITY.clone()
    pose[0] = tx
    return pose


def test_coverage_on_constructed_cameras():
    # fov pi/2 -> fx = W/2 = 4, fy = H/2 = 2; depth 1 everywhere. Every pixel is sampled (ratio 1: no draw).
    depth = torch.ones(HEIGHT, WIDTH)
    assert coverage(depth, IDENTITY, IDENTITY, 1.0) == 1.0
    # Moving by 1 at depth 1 shifts every pixel by fx = 4 columns: u' = u - 4, so the columns 4..7 stay inside.
    assert coverage(depth, IDENTITY, shifted(-1.0), 1.0) == 0.5
    assert coverage(depth, IDENTITY, shifted(-0.25), 1.0) == 7 / 8  # one column leaves
    assert coverage(depth, IDENTITY, shifted(-3.0), 1.0) == 0.0
    # Pixels without depth are never sampled; no valid pixel at all gives coverage 0.
    partial = depth.clone()
    partial[:, :4] = 0.0
    assert coverage(partial, IDENTITY, shifted(-1.0), 1.0) == 1.0  # only the columns 4..7, which stay inside
    assert coverage(torch.zeros(HEIGHT, WIDTH), IDENTITY, IDENTITY, 1.0) == 0.0


def test_coverage_draws_upstreams_randperm_from_the_default_generator():
    generator = torch.Generator().manual_seed(5)
    depth = torch.rand(HEIGHT * 4, WIDTH * 4, generator=generator) + 0.5
    depth[0, :7] = 0.0  # 7 invalid pixels: the draw is over the 505 valid ones
    pose = shifted(-0.3)
    torch.manual_seed(11)
    value = coverage(depth, IDENTITY, pose, 0.1)
    after = torch.rand(3)
    # What upstream does: randperm over the valid pixels, the first int(H * W * 0.1) of them, and nothing else drawn.
    torch.manual_seed(11)
    valid = torch.nonzero((depth > 1e-6).flatten()).squeeze(-1)
    chosen = valid[torch.randperm(valid.numel())[: int(depth.numel() * 0.1)]]
    assert torch.equal(torch.rand(3), after)
    mask = torch.zeros(depth.numel())
    mask[chosen] = 1.0
    only_chosen = torch.where(mask.reshape(depth.shape) > 0, depth, torch.zeros_like(depth))
    assert value == coverage(only_chosen, IDENTITY, pose, 1.0)  # the same pixels, all sampled
    torch.manual_seed(11)
    assert coverage(depth, IDENTITY, pose, 0.1) == value  # same seed, same value
    values = set()
    for seed in range(4):
        torch.manual_seed(seed)
        values.add(coverage(depth, IDENTITY, pose, 0.1))
    assert len(values) > 1  # the sample is random: other seeds, other pixels


def test_anchor_decisions_and_the_fifo_cap():
    depth = torch.ones(HEIGHT, WIDTH)
    anchors = CoverageAnchors(threshold=0.6, max_anchors=2, sample_ratio=1.0)
    assert anchors.after_frame(0, depth, IDENTITY) is None  # frame 0: the first reference
    assert anchors.after_frame(1, depth, shifted(-0.25)) is None  # 7/8 of the reference still seen
    assert anchors.after_frame(2, depth, shifted(-1.0)) is False  # 1/2 < 0.6: registers, below the cap
    # The reference is now frame 2: the same camera again covers it fully.
    assert anchors.after_frame(3, depth, shifted(-1.0)) is None
    assert anchors.after_frame(4, depth, shifted(-2.0)) is False
    assert anchors.after_frame(5, depth, shifted(-3.0)) is True  # at the cap: FIFO, the count stays
    assert (anchors.registered, anchors.registered_frames) == (2, [2, 4, 5])
    anchors.reset()
    assert (anchors.registered, anchors.registered_frames, anchors.reference) == (0, [], None)


def test_the_preset_maps_coverage_to_the_option():
    config = upstream_cache_config("ovggt")  # upstream's defaults: coverage anchors, threshold 0.2
    assert (config.protection, config.prefix_anchor_coverage, config.prefix_anchor_interval) == ("prefix", 0.2, 0)
    fixed = upstream_cache_config("ovggt", history_anchor_strategy="fixed_interval", anchor_interval=7)
    assert (fixed.prefix_anchor_coverage, fixed.prefix_anchor_interval) == (0.0, 7)
    with pytest.raises(ValueError, match=r"coverage_threshold=1.5; expected a share in \[0, 1\]"):
        upstream_cache_config("ovggt", coverage_threshold=1.5)
    with pytest.raises(ValueError, match="prefix_anchor_coverage.*expected one of them"):
        StreamCacheConfig(protection="prefix", prefix_anchor_coverage=0.2, prefix_anchor_interval=5)


def stream(model, images, config, seed):
    session = model.new_session(config)
    torch.manual_seed(seed)
    outputs, prefixes, camera_ids = [], [], []
    with torch.no_grad():
        for index in range(images.shape[1]):
            prefixes.append(prefix_length(config, index, 17, session.cache.prefix_anchors))
            outputs.append(model(images[:, index : index + 1], session=session))
            camera_ids.append(session.cache.camera.token_identities(0)[0, 0].tolist())
    return session, outputs, prefixes, camera_ids


def test_streamed_coverage_anchors_grow_the_prefix_and_reorder_the_camera_caches(tiny_model, single_thread):
    images = load_file(require_fixture(FIXTURES_DIR / "policies_tiny" / "ovggt" / "inputs.safetensors"))["images"]
    images = images[:, :12]
    config = upstream_cache_config(
        "ovggt", total_budget=272, camera_budget=256, anchor_keep_ratio=0.25, coverage_threshold=0.5
    )
    session, outputs, prefixes, camera_ids = stream(tiny_model, images, config, seed=0)
    again, outputs_again, _, _ = stream(tiny_model, images, config, seed=0)
    frames = session.cache.prefix_anchors.registered_frames
    assert again.cache.prefix_anchors.registered_frames == frames  # same seed, same decisions, same outputs
    assert all(
        torch.equal(a.pose_enc, b.pose_enc) and torch.equal(a.depth, b.depth) for a, b in zip(outputs, outputs_again)
    )
    # The prefix of frame s counts the anchors registered after frames < s (at most 3), 17 * 0.25 tokens each.
    for index, prefix in enumerate(prefixes):
        count = min(sum(frame < index for frame in frames), 3)
        assert prefix == 17 + int(count * 17 * 0.25)
    # Camera block 0 holds its 4 entries per frame uncompressed up to 12 frames (48 < its 64): each registration
    # moves the frame's 4 entries into the zone at once, FIFO beyond 3 anchors (upstream's sync_anchor_change).
    zone = [0, 1, 2, 3]  # frame 0's entries
    fifo_seen = False
    for frame in frames:
        entries = [4 * frame + i for i in range(4)]
        if len(zone) < 16:
            zone = zone + entries
        else:
            fifo_seen = True
            zone = zone[:4] + zone[8:] + entries
        assert camera_ids[frame][: len(zone)] == zone, f"registration at frame {frame}"
    assert len(frames) >= 4 and fifo_seen  # this sequence and threshold exercise both kinds of registration


def test_coverage_anchors_stream_one_video_per_session(tiny_model):
    session = tiny_model.new_session(upstream_cache_config("ovggt", total_budget=272))
    with pytest.raises(ValueError, match="prefix_anchor_coverage registers anchors per stream.*got batch size 2"):
        tiny_model(torch.rand(2, 1, 3, 42, 56), session=session)
    assert session.cache.frames_seen == 0


def test_a_session_with_coverage_anchors_is_not_saved(tiny_model, tmp_path):
    config = StreamCacheConfig(
        compressor="evict", scorer="key_diversity", protection="prefix", budget=272, prefix_anchor_coverage=0.2
    )
    session = tiny_model.new_session(config)
    with torch.no_grad():
        tiny_model(torch.rand(1, 1, 3, 42, 56), session=session)
    assert session.cache.prefix_anchors.reference is not None  # the state the format would lose
    with pytest.raises(ValueError, match="prefix_anchor_coverage cannot be saved"):
        session.save(tmp_path / "session.safetensors")
    assert not (tmp_path / "session.safetensors").exists()
