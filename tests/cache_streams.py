"""The streams of the cache-invariant tests and what a run records (shared by `test_cache_invariants.py`).

Two streams of the fixture model (frames 42x56, P = 17 tokens per frame, 4 global layers, 4 x 4 camera caches), with
tiny budgets, and `run_stream` / `cached_run`, which stream one and record the cache after every frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
import torch
from default_compressors import (
    NUM_CAMERA_CACHES,
    NUM_GLOBAL_LAYERS,
    TOKENS_PER_FRAME,
    layer_floor,
    synthetic_stream,
)

from streamcache_vggt.cache_layers import StreamCacheLayer
from streamcache_vggt.stream_loop import resolve_cache_config

P = TOKENS_PER_FRAME
L = NUM_GLOBAL_LAYERS
OUTPUT_NAMES = (
    "pose_enc",
    "pose_enc_list",
    "extrinsics",
    "intrinsics",
    "depth",
    "depth_conf",
    "world_points",
    "world_points_conf",
)
# Raw network outputs compared with a tolerance between a batch of two and a single stream. `intrinsics` and
# `extrinsics` are closed-form functions of `pose_enc` (the focal length is W / (2 tan(FoV / 2)), badly conditioned
# for the tiny random model's small FoVs), so comparing `pose_enc` covers them.
RAW_OUTPUTS = ("pose_enc", "pose_enc_list", "depth", "depth_conf", "world_points", "world_points_conf")
SYNTHETIC_FRAMES = 30


# ------------------------------------------------------------------------------------------------------------------
# Streams and their budgets
# ------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamCase:
    name: str
    images: torch.Tensor  # [1, S, 3, 42, 56]
    other: torch.Tensor  # a second, different stream of the same length (batch independence)
    anchors: dict  # anchor settings of every run on this stream
    tight: dict  # tiny budgets: every compressor works at (almost) every frame

    @property
    def frames(self) -> int:
        return self.images.shape[1]

    @property
    def floor(self) -> int:
        return layer_floor(self.anchors["anchor_max"])

    def everything(self) -> dict:
        """Budgets holding every token the stream will ever produce (global layers and camera caches)."""
        return {"budget": L * self.frames * P, "camera_budget": NUM_CAMERA_CACHES * self.frames, **self.anchors}

    def tight_options(self, **options) -> dict:
        return {**self.tight, **self.anchors, **options}


def fixture_case(fixture_inputs) -> StreamCase:
    images = fixture_inputs["images"][:, [0, 1, 2, 1, 0]].contiguous()
    anchors = {"anchor_max": 0}
    floor = layer_floor(0)  # 34 = frame 0 + one frame
    return StreamCase(
        name="fixture",
        images=images,
        other=images.flip(-1).roll(1, dims=1).contiguous(),
        anchors=anchors,
        # B_l = 36 (uniform) / 34 + dynamic share of 8 spare tokens; 3 entries per camera cache (53 // 16).
        tight={"budget": L * floor + 8, "camera_budget": NUM_CAMERA_CACHES * 3 + 5},
    )


def synthetic_case() -> StreamCase:
    anchors = {"anchor_max": 2, "anchor_min_interval": 4}
    floor = layer_floor(2)  # 38 = frame 0 + 2 anchors x 2 tokens + one frame
    return StreamCase(
        name="synthetic",
        images=synthetic_stream(SYNTHETIC_FRAMES, seed=0),
        other=synthetic_stream(SYNTHETIC_FRAMES, seed=1, step=(0, 3)),
        anchors=anchors,
        # uniform B_l = 57 (about 3.4 frames); 6 entries per camera cache (103 // 16).
        tight={"budget": L * (floor + P) + 10, "camera_budget": NUM_CAMERA_CACHES * 6 + 7},
    )


# ------------------------------------------------------------------------------------------------------------------
# Running a stream and recording the cache after every frame
# ------------------------------------------------------------------------------------------------------------------


@dataclass
class FrameRecord:
    """The cache right after one frame."""

    frames_seen: int
    seq_length: int
    stored: list[int]
    budgets: list[int | None]
    stats: list  # LayerStats per global layer
    protected: list[int]  # protected stored tokens per layer (summed over streams)
    camera_stored: list[int]
    memory: int
    frame0: list[list[dict]]  # [layer][stream] -> frame-0 slots sorted by token index
    camera_frame0: list[list[dict]]


@dataclass
class StreamRun:
    outputs: list[dict[str, torch.Tensor]]
    records: list[FrameRecord]
    cache: object
    options: dict = field(default_factory=dict)


def frame0_contents(layer: StreamCacheLayer) -> list[dict]:
    """Per stream (row): the slots of frame 0 (found via meta.frame == 0), ordered by their token index."""
    stored, meta = layer.length, layer.meta
    is_frame0 = meta.frame[:, :stored] == 0
    count = int(is_frame0[0].sum())
    assert bool((is_frame0.sum(-1) == count).all()), "streams hold different numbers of frame-0 tokens"
    # frame-0 slots first, by token index; every other slot sorts after them
    order = torch.where(is_frame0, meta.token[:, :stored], stored + meta.token.new_tensor(10**6))
    slots = order.argsort(dim=-1, stable=True)[:, :count]  # [B, count]
    rows = torch.arange(slots.shape[0]).unsqueeze(1)
    gathered = {
        "token": meta.token[rows, slots],
        "keys": layer.keys[rows, :, slots],  # [B, count, H, D]
        "values": layer.values[rows, :, slots],
        "mass": meta.mass[rows, slots],
        "merged": meta.merged[rows, slots],
        "protected": meta.protected[rows, slots],
    }
    return [{name: tensor[b].clone() for name, tensor in gathered.items()} for b in range(slots.shape[0])]


def record(cache) -> FrameRecord:
    return FrameRecord(
        frames_seen=cache.frames_seen,
        seq_length=cache.get_seq_length(),
        stored=cache.stored_tokens(),
        budgets=[stats.budget for stats in cache.last_stats],
        stats=list(cache.last_stats),
        protected=[int(layer.meta.protected[:, : layer.length].sum()) for layer in cache.layers],
        camera_stored=cache.camera.stored_tokens(),
        memory=cache.memory_bytes(),
        frame0=[frame0_contents(layer) for layer in cache.layers],
        camera_frame0=[frame0_contents(cache.camera.storage)],  # rows: cache c of stream b is row c * B + b
    )


def snapshot(output) -> dict[str, torch.Tensor]:
    values = {}
    for name in OUTPUT_NAMES:
        value = getattr(output, name)
        values[name] = torch.stack(list(value)) if isinstance(value, (list, tuple)) else value.clone()
    return values


def run_stream(model, images: torch.Tensor, session=None, **options) -> StreamRun:
    session = session if session is not None else model.new_session(**options)
    frames = [images[:, t] for t in range(images.shape[1])]
    outputs, records = [], []
    for output in model.stream(frames, session=session):
        outputs.append(snapshot(output))
        records.append(record(output.cache))
    return StreamRun(outputs=outputs, records=records, cache=session.cache, options=options)


_RUNS: dict = {}


def cached_run(model, case: StreamCase, which: str = "images", **options) -> StreamRun:
    """`run_stream`, memoised per (stream, resolved cache config): several invariants read the same run."""
    resolved = resolve_cache_config(model.config.cache_config, **options).to_dict()
    key = (case.name, which, tuple(sorted((k, repr(v)) for k, v in resolved.items())))
    if key not in _RUNS:
        _RUNS[key] = run_stream(model, getattr(case, which), **options)
    return _RUNS[key]


def assert_outputs_equal(mine: StreamRun, reference: StreamRun, label: str) -> None:
    assert len(mine.outputs) == len(reference.outputs)
    for t, (a, b) in enumerate(zip(mine.outputs, reference.outputs)):
        for name in OUTPUT_NAMES:
            if not torch.equal(a[name], b[name]):
                diff = max_diff(a[name], b[name]) if a[name].shape == b[name].shape else "shape"
                pytest.fail(f"{label}: frame {t} {name} differs (max abs diff {diff})")


def max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a.double() - b.double()).abs().max().item()


def _layer_tensors(layer: StreamCacheLayer) -> dict[str, torch.Tensor]:
    stored = layer.length
    tensors = {"keys": layer.keys[:, :, :stored], "values": layer.values[:, :, :stored]}
    tensors.update({f"meta.{name}": t[:, :stored] for name, t in layer.meta.items()})
    return tensors


def assert_caches_equal(mine, reference, label: str, protection: bool = True, masses: bool = True) -> None:
    """Stored keys, values and metadata equal bit for bit (``protection=False``: except the protected flags;
    ``masses=False``: except the masses)."""
    assert mine.stored_tokens() == reference.stored_tokens(), label
    assert mine.camera.stored_tokens() == reference.camera.stored_tokens(), label
    pairs = list(zip(mine.layers, reference.layers)) + [(mine.camera.storage, reference.camera.storage)]
    for index, (a, b) in enumerate(pairs):
        ta, tb = _layer_tensors(a), _layer_tensors(b)
        for name in ta:
            if (name == "meta.protected" and not protection) or (name == "meta.mass" and not masses):
                continue
            assert torch.equal(ta[name], tb[name]), f"{label}: cache layer {index} {name} differs"


def outputs_differ(a: StreamRun, b: StreamRun) -> bool:
    return any(not torch.equal(x[n], y[n]) for x, y in zip(a.outputs, b.outputs) for n in OUTPUT_NAMES)


def cache_differs(a, b) -> bool:
    for la, lb in zip(a.layers, b.layers):
        ta, tb = _layer_tensors(la), _layer_tensors(lb)
        if any(ta[n].shape != tb[n].shape or not torch.equal(ta[n], tb[n]) for n in ta):
            return True
    return False
