"""A kvpress-style table of cache-compression configurations, for parametrized smoke tests.

Every entry of `default_compressors` names a compressor and two sets of `StreamCacheConfig` keyword arguments: an
"easy" one (mild settings, a budget with room to spare) and a "hard" one (extreme parameters and the smallest budget
the configuration check accepts). They are crossed with the scorers of `scorers` and with dynamic anchors off / on
(`anchors`, ``anchor_max = 0`` vs ``> 0`` with a small ``anchor_min_interval`` so that anchors can actually fire in a
short stream). `compressor_cases()` yields the cross product as ``(case_id, options)`` with the budgets filled in.

Also here: `synthetic_stream`, the seeded moving-texture video used by the cache tests.

Numbers are for the fixture model: frames 42x56 (H x W), patch 14 -> grid 3x4, P = 1 camera + 4 registers + 12
patches = 17 tokens per frame, 4 global layers, 4 x 4 camera caches (refinement iterations x trunk blocks).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

TOKENS_PER_FRAME = 17
GRID = (3, 4)
NUM_GLOBAL_LAYERS = 4
NUM_CAMERA_CACHES = 16
FRAME_HEIGHT, FRAME_WIDTH = 42, 56


def anchor_share(anchor_eta: float = 0.05) -> int:
    """Tokens one history anchor protects per layer (design/cache.md §6: top eta of the patches + the camera token)."""
    return math.ceil(anchor_eta * GRID[0] * GRID[1]) + 1


def layer_floor(anchor_max: int, anchor_eta: float = 0.05) -> int:
    """Smallest per-layer budget the configuration check accepts: frame 0 + anchors' shares + one frame."""
    return TOKENS_PER_FRAME + anchor_max * anchor_share(anchor_eta) + TOKENS_PER_FRAME


def minimum_budget(anchor_max: int, anchor_eta: float = 0.05) -> int:
    return NUM_GLOBAL_LAYERS * layer_floor(anchor_max, anchor_eta)


def minimum_camera_budget(anchor_max: int) -> int:
    """Frame 0 + anchors + one new frame, one entry each, in every camera cache ("exact" mode)."""
    return NUM_CAMERA_CACHES * (1 + anchor_max + 1)


# compressor -> [easy kwargs, hard kwargs]
default_compressors = [
    {"compressor": "none", "kwargs": [{}, {"spatial_alpha": 1.0}]},
    {
        "compressor": "evict",
        "kwargs": [
            {"budget_allocation": "uniform"},
            {"budget_allocation": "dynamic", "budget_temperature": 0.05, "hybrid_beta": 1.0, "spatial_alpha": 1.0},
        ],
    },
    {
        "compressor": "merge",
        "kwargs": [
            {"budget_allocation": "uniform"},
            {"budget_allocation": "dynamic", "merge_into_protected": True, "hybrid_beta": 0.0, "spatial_alpha": 0.0},
        ],
    },
    {
        "compressor": "hybrid",
        "kwargs": [
            {"merge_ratio": 0.15},
            {"merge_ratio": 0.9, "hybrid_beta": 0.1, "budget_temperature": 5.0, "merge_into_protected": True},
        ],
    },
]

scorers = [
    {"scorer": "ffn"},
    {"scorer": "clces", "clces_window": 2, "clces_lambda": 1.0},
]

anchors = [
    {"anchor_max": 0},
    {"anchor_max": 2, "anchor_min_interval": 2},
]

DIFFICULTIES = ("easy", "hard")


def compressor_cases():
    """``(case_id, StreamCacheConfig kwargs)`` for every compressor config x scorer x anchors setting."""
    for entry in default_compressors:
        for difficulty, kwargs in zip(DIFFICULTIES, entry["kwargs"]):
            for scorer in scorers:
                for anchor in anchors:
                    anchor_max = anchor["anchor_max"]
                    spare_frames = 2 if difficulty == "easy" else 0
                    options = {
                        "compressor": entry["compressor"],
                        "budget": minimum_budget(anchor_max) + NUM_GLOBAL_LAYERS * spare_frames * TOKENS_PER_FRAME,
                        "camera_budget": minimum_camera_budget(anchor_max) + NUM_CAMERA_CACHES * spare_frames,
                        **kwargs,
                        **scorer,
                        **anchor,
                    }
                    case_id = f"{entry['compressor']}-{difficulty}-{scorer['scorer']}-anchors{anchor_max}"
                    yield case_id, options


def synthetic_stream(
    num_frames: int, seed: int, batch: int = 1, step: tuple[int, int] = (1, 2), cell: int = 7
) -> torch.Tensor:
    """``[B, S, 3, 42, 56]`` in [0, 1]: a smooth random texture moving across the frames.

    A seeded low-resolution noise canvas is upsampled bicubically (one texture element about ``cell`` pixels) and
    frame ``t`` is the 42x56 crop at offset ``(step[0] * t, step[1] * t)``, so consecutive frames overlap heavily
    and content slowly scrolls out of view (what a bounded cache must cope with). Deterministic on CPU.
    """
    generator = torch.Generator().manual_seed(seed)
    dy, dx = step
    height, width = FRAME_HEIGHT + dy * num_frames, FRAME_WIDTH + dx * num_frames
    low = torch.rand(batch, 3, max(4, height // cell), max(4, width // cell), generator=generator)
    canvas = F.interpolate(low, size=(height, width), mode="bicubic", align_corners=False).clamp(0.0, 1.0)
    frames = [canvas[:, :, dy * t : dy * t + FRAME_HEIGHT, dx * t : dx * t + FRAME_WIDTH] for t in range(num_frames)]
    return torch.stack(frames, dim=1).contiguous()


__all__ = [
    "DIFFICULTIES",
    "GRID",
    "NUM_CAMERA_CACHES",
    "NUM_GLOBAL_LAYERS",
    "TOKENS_PER_FRAME",
    "anchor_share",
    "anchors",
    "compressor_cases",
    "default_compressors",
    "layer_floor",
    "minimum_budget",
    "minimum_camera_budget",
    "scorers",
    "synthetic_stream",
]
