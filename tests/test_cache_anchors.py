"""Dynamic anchor protection (design/cache.md §6): `AnchorPolicy` coverage, protected tokens, anchor placement with the
minimum interval and the FIFO of at most ``K_max`` anchors, and `AnchorState` persistence — on hand-built camera
predictions with hand-checkable numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest
import torch

from streamcache_vggt import StreamCacheConfig
from streamcache_vggt.cache_anchors import NO_FRAME, AnchorPolicy, AnchorState

HEIGHT = WIDTH = 10
FOCAL, CENTRE = 10.0, 4.5


@dataclass
class Predictions:
    """A stand-in for `StreamVGGTOutput` (the `FramePredictions` protocol): one frame per step."""

    depth: torch.Tensor
    depth_conf: torch.Tensor
    extrinsics: torch.Tensor
    intrinsics: torch.Tensor
    frame_indices: torch.Tensor


def predictions(frame: int, shift_x: list[float], depth: float = 2.0, conf: torch.Tensor | None = None) -> Predictions:
    """Constant ``depth`` seen by pinhole cameras translated by ``shift_x[b]`` along x (world units), one per stream."""
    batch = len(shift_x)
    intrinsics = torch.tensor([[FOCAL, 0.0, CENTRE], [0.0, FOCAL, CENTRE], [0.0, 0.0, 1.0]]).expand(batch, 1, 3, 3)
    extrinsics = torch.zeros(batch, 1, 3, 4)
    extrinsics[:, 0, :3, :3] = torch.eye(3)
    extrinsics[:, 0, 0, 3] = -torch.tensor(shift_x)  # camera-from-world: x_cam = x_world - shift
    return Predictions(
        depth=torch.full((batch, 1, HEIGHT, WIDTH, 1), depth),
        depth_conf=conf if conf is not None else torch.ones(batch, 1, HEIGHT, WIDTH),
        extrinsics=extrinsics,
        intrinsics=intrinsics.clone(),
        frame_indices=torch.tensor([frame]),
    )


@dataclass
class CacheConfig:
    patch_size: int = 2
    patch_start_idx: int = 5


@dataclass
class RecordingCache:
    """A stand-in for `StreamVGGTCache` (the `ProtectableCache` protocol) that records what the policy asks."""

    config: CacheConfig = field(default_factory=CacheConfig)
    protected: list[tuple[list[int], torch.Tensor]] = field(default_factory=list)
    released: list[list[int]] = field(default_factory=list)

    def protect(self, frames: torch.Tensor, token_mask: torch.Tensor) -> None:
        self.protected.append((frames.tolist(), token_mask.clone()))

    def release(self, frames: torch.Tensor) -> None:
        self.released.append(frames.tolist())


def test_policy_is_built_from_the_config():
    config = StreamCacheConfig(anchor_tau=0.3, anchor_eta=0.1, anchor_max=2, anchor_min_interval=7)
    assert AnchorPolicy.from_cache_config(config) == AnchorPolicy(tau=0.3, eta=0.1, max_anchors=2, min_interval=7)
    assert not AnchorPolicy(max_anchors=0).enabled and AnchorPolicy().enabled


def test_coverage_by_hand():
    # 10 x 10 pixels at depth 2 with f = 10: a shift of 1 world unit moves every pixel by f * 1 / 2 = 5 columns, so
    # half of the reference's columns stay inside; a shift of 2 moves all of them out; the same camera sees all.
    policy = AnchorPolicy(stride=1)
    state = policy.after_frame(RecordingCache(), None, predictions(0, [0.0, 0.0, 0.0]))
    assert state is not None and state.reference_points.shape == (3, HEIGHT * WIDTH, 3)
    coverage = policy.coverage(state, predictions(1, [0.0, 1.0, 2.0]), 0)
    assert coverage.tolist() == [1.0, 0.5, 0.0]
    # invalid depths (here: the left half of the reference) take no part in the coverage
    reference = predictions(0, [0.0])
    reference.depth[..., : WIDTH // 2, :] = float("nan")
    state = policy.after_frame(RecordingCache(), None, reference)
    assert int(state.reference_valid.sum()) == HEIGHT * WIDTH // 2
    # the valid right half (columns 5..9) moves to columns 0..4 with a shift of 1 (all inside), and to 10..14 with a
    # shift of -1 (all outside)
    assert policy.coverage(state, predictions(1, [1.0]), 0).tolist() == [1.0]
    assert policy.coverage(state, predictions(1, [-1.0]), 0).tolist() == [0.0]
    # the default subsampling takes every 10th valid pixel: 10 of the 100 samples of a full frame
    assert AnchorPolicy().after_frame(RecordingCache(), None, predictions(0, [0.0])).reference_points.shape[1] == 10


def test_protected_tokens_are_the_camera_and_the_top_eta_patches_by_confidence():
    # 2x2 patches over 10x10 pixels: a 5x5 patch grid; confidence highest in patches 7 and 18
    conf = torch.ones(1, 1, HEIGHT, WIDTH)
    conf[0, 0, 2:4, 4:6] = 9.0  # patch (1, 2) -> index 7
    conf[0, 0, 6:8, 6:8] = 5.0  # patch (3, 3) -> index 18
    conf[0, 0, 0, 0] = 4.0  # one pixel of patch 0: its patch average is 1.75
    policy = AnchorPolicy(eta=0.08)  # ceil(0.08 * 25) = 2 patches
    mask = policy.protected_tokens(predictions(5, [0.0], conf=conf), 0, patch_size=2, patch_start_idx=5)
    assert mask.shape == (1, 5 + 25)
    assert sorted(mask[0].nonzero().flatten().tolist()) == [0, 5 + 7, 5 + 18]  # camera token + two patches
    # the default eta 0.05 also rounds up to ceil(1.25) = 2 patches
    default_mask = AnchorPolicy(eta=0.05).protected_tokens(predictions(5, [0.0], conf=conf), 0, 2, 5)
    assert math.ceil(0.05 * 25) == 2 and torch.equal(default_mask, mask)


def test_anchors_respect_the_minimum_interval_and_the_fifo():
    """Coverage drops below tau at every frame of stream 0 (its camera runs away); stream 1 never moves."""
    cache = RecordingCache()
    policy = AnchorPolicy(tau=0.2, max_anchors=2, min_interval=3, stride=1)
    state = None
    for frame in range(12):
        # stream 0 jumps 3 world units per frame (out of the last anchor's view), stream 1 stands still
        state = policy.after_frame(cache, state, predictions(frame, [3.0 * frame, 0.0]))
    assert state is not None
    # anchors of stream 0 every 3 frames: 3, 6, 9; at most 2 kept (FIFO): 6, 9; stream 1: none
    assert state.anchors.tolist() == [[6, 9], [NO_FRAME, NO_FRAME]]
    assert state.last_anchor.tolist() == [9, 0]
    # from frame min_interval on, every frame asks the cache (no host decision; frames of -1 are no-ops); before it
    # no stream can place an anchor, so nothing runs at all
    assert len(cache.protected) == len(cache.released) == 12 - 3
    placed = [(frame, frames) for frame, (frames, _) in enumerate(cache.protected, start=3) if frames != [-1, -1]]
    assert placed == [(3, [3, NO_FRAME]), (6, [6, NO_FRAME]), (9, [9, NO_FRAME])]
    released = [(frame, frames) for frame, frames in enumerate(cache.released, start=3) if frames != [-1, -1]]
    assert released == [(9, [3, NO_FRAME])]  # adding anchor 9 released the oldest one, 3
    mask = cache.protected[0][1]
    assert mask.shape == (2, 5 + 25) and bool(mask[:, 0].all())  # the camera token is always protected


def test_disabled_anchors_never_protect():
    cache = RecordingCache()
    policy = AnchorPolicy(max_anchors=0, min_interval=1)
    state = None
    for frame in range(5):
        state = policy.after_frame(cache, state, predictions(frame, [3.0 * frame]))
    assert state is not None and state.anchors.shape == (1, 0)
    assert cache.protected == [] and cache.released == []  # not even no-op calls


def test_a_missing_prediction_is_a_clear_error():
    incomplete = predictions(0, [0.0])
    incomplete.depth = None  # type: ignore[assignment]
    with pytest.raises(ValueError, match="predicted depth"):
        AnchorPolicy().after_frame(RecordingCache(), None, incomplete)


def test_anchor_state_round_trips_through_a_dict():
    state = AnchorState(
        reference_points=torch.rand(2, 4, 3),
        reference_valid=torch.tensor([[True, False, True, True], [True, True, True, False]]),
        last_anchor=torch.tensor([3, 0]),
        anchors=torch.tensor([[3, NO_FRAME], [NO_FRAME, NO_FRAME]]),
    )
    values = state.to_dict()
    assert sorted(values) == ["anchors.anchors", "anchors.last_anchor", "anchors.reference_points",
                              "anchors.reference_valid"]
    restored = AnchorState.from_dict({**values, "tracker.other": torch.zeros(1)})
    assert restored is not None
    for name, tensor in state.to_dict().items():
        assert torch.equal(restored.to_dict()[name], tensor)
    assert AnchorState.from_dict({"tracker.other": torch.zeros(1)}) is None
