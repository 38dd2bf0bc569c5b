"""Helpers shared by the benchmark scripts (tiny models, synthetic moving-texture streams, timing)."""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path

import torch
import torch.nn.functional as F

REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURES = REPO_ROOT / "tests" / "fixtures" / "parity_tiny"


def tiny_model(use_fixture_weights: bool = True, enable_track: bool = False):
    """The parity-fixture model (random official-layout weights whose outputs depend on the images) when the
    fixtures are present, else a seeded random tiny model of the same shape."""
    import sys

    sys.path.insert(0, str(REPO_ROOT / "tests"))
    from conftest import config_from_fixture  # noqa: E402  (benchmarks are scripts, not package code)

    from streamcache_vggt import convert_official_checkpoint

    if use_fixture_weights and FIXTURES.exists():
        config = config_from_fixture(json.loads((FIXTURES / "config.json").read_text()), enable_track=enable_track)
        from safetensors.torch import load_file

        return convert_official_checkpoint(load_file(FIXTURES / "weights.safetensors"), config=config)
    raise FileNotFoundError(f"benchmarks use the parity fixture model; {FIXTURES} is missing")


def moving_texture_stream(num_frames: int, height: int, width: int, seed: int = 0, speed: float = 2.0):
    """Frames ``[1, 3, H, W]`` in [0, 1]: crops of a smooth random canvas sliding along a slow Lissajous path."""
    generator = torch.Generator().manual_seed(seed)
    canvas_h, canvas_w = 3 * height, 3 * width
    coarse = torch.rand(1, 3, canvas_h // 8, canvas_w // 8, generator=generator)
    canvas = F.interpolate(coarse, size=(canvas_h, canvas_w), mode="bicubic", align_corners=False).clamp(0, 1)
    for index in range(num_frames):
        phase = index * speed / max(height, width)
        top = int((1 + torch.sin(torch.tensor(phase * 1.3)).item()) * height)
        left = int((1 + torch.cos(torch.tensor(phase)).item()) * width)
        yield canvas[:, :, top : top + height, left : left + width].contiguous()


def rss_bytes() -> int:
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class Timer:
    def __init__(self):
        self.times: list[float] = []

    def __enter__(self):
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.times.append(time.perf_counter() - self.start)

    def median_around(self, frame: int, window: int = 10) -> float:
        """Median latency of the ``window`` frames ending at ``frame`` (1-based), in ms."""
        chunk = self.times[max(0, frame - window) : frame]
        return 1000 * statistics.median(chunk)
