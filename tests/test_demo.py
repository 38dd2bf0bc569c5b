"""The shipped demo model: package data, offline loading in a fresh process, `--model demo`, `streamcache-vggt demo`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import streamcache_vggt
from streamcache_vggt import StreamVGGTModel
from streamcache_vggt.hub.loading import resolve_model_source

DEMO = Path(streamcache_vggt.DEMO_MODEL)


def test_demo_model_is_package_data_within_budget() -> None:
    files = {path.name: path.stat().st_size for path in DEMO.iterdir()}
    assert {"config.json", "model.safetensors", "preprocessor_config.json"} <= set(files)
    assert sum(files.values()) <= 25 * 2**20
    config = json.loads((DEMO / "config.json").read_text())
    assert config["model_type"] == "streamvggt" and config["causal"] is True
    assert config["img_size"] == config["patch_embed_img_size"] == 98 and not config["enable_track"]
    processor = json.loads((DEMO / "preprocessor_config.json").read_text())
    assert processor["target_size"] == 98 and processor["patch_size"] == 14
    pyproject = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    assert '"demo_model/*.safetensors"' in pyproject and '"demo_model/*.json"' in pyproject


def test_demo_model_loads_offline_in_a_fresh_process(tmp_path) -> None:
    code = (
        "import streamcache_vggt, torch\n"
        "from streamcache_vggt import StreamVGGTModel\n"
        "model = StreamVGGTModel.from_pretrained(streamcache_vggt.DEMO_MODEL).eval()\n"
        "pixels = torch.rand(1, 2, 3, 70, 98, generator=torch.Generator().manual_seed(0))\n"
        "out = model(pixels)\n"
        "import json\n"
        "print(json.dumps({'parameters': sum(p.numel() for p in model.parameters()), 'causal': model.config.causal,"
        " 'shape': list(out.depth.shape), 'finite': bool(torch.isfinite(out.depth).all())}))\n"
    )
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"),
           "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300,
                            cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report == {"parameters": report["parameters"], "causal": True, "shape": [1, 2, 70, 98, 1], "finite": True}
    assert 1_000_000 < report["parameters"] < 25 * 2**20 / 4


def test_model_demo_resolves_to_the_package_folder() -> None:
    source = resolve_model_source("demo")
    assert source.kind == "pretrained" and source.is_local and Path(source.location) == DEMO


def test_demo_command_end_to_end(tmp_path) -> None:
    from streamcache_vggt.cli.main import main

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--frames", "8", "--no-progress"]) == 0
    for name in ("demo.png", "metrics.json", "points.ply", "poses.json", "trajectory_tum.txt"):
        assert (out / name).is_file(), name
    # the exports' default names, frame_<index:06d> (docs/exports.md)
    depth_files = sorted(path.name for path in (out / "depth").glob("frame_*.npy"))
    assert depth_files[:3] == ["frame_000000.npy", "frame_000000_conf.npy", "frame_000001.npy"]
    assert len(list((out / "depth").glob("frame_??????.npy"))) == 8
    report = json.loads((out / "metrics.json").read_text())
    assert report["frames"] == 8 and report["seed"] >= 1_000_000  # a held-out scene
    assert report["compressor"] == "hybrid"  # the model's default bounded cache
    for part in ("model", "baseline"):
        assert all(np.isfinite(report[part][key]) for key in ("abs_rel", "ate", "rpe_rot_deg"))
    # The shipped weights on the demo's default held-out scene (8 frames): depth AbsRel 0.102 against 0.199 for a
    # constant per-frame depth (model_cards/demo.md). The camera is not learned, so no pose bound is asserted.
    assert report["model"]["abs_rel"] < 0.7 * report["baseline"]["abs_rel"]
    assert report["model"]["abs_rel"] == pytest.approx(0.102, abs=0.01)
    with Image.open(out / "demo.png") as image:
        assert image.size[0] > 3 * 98 and image.size[1] > 4 * 70


def test_demo_command_reports_bad_input(capsys) -> None:
    from streamcache_vggt.cli.main import main

    assert main(["demo", "--out", "unused", "--frames", "1"]) == 2
    assert "error: --frames must be >= 2" in capsys.readouterr().err


def test_the_demo_models_default_budget_compresses_a_32_frame_stream():
    """Issue 21: the shipped config carries a budget sized to the model, so the defaults show the compressor."""
    model = StreamVGGTModel.from_pretrained(streamcache_vggt.DEMO_MODEL).eval()
    cache_config = model.config.cache_config
    assert (cache_config.budget, cache_config.compressor, cache_config.budget_allocation) == (1280, "hybrid", "dynamic")
    frames = torch.rand(32, 1, 3, 70, 98, generator=torch.Generator().manual_seed(0))
    merged = evicted = 0
    with torch.no_grad():
        for index, output in enumerate(model.stream(iter(frames))):
            stats = output.cache.last_stats
            merged += sum(layer.merged for layer in stats)
            evicted += sum(layer.evicted for layer in stats)
            stored = output.cache.stored_tokens()
            if index < 8:  # 8 frames of 40 tokens fill the 320 tokens of a layer
                assert stored == [40 * (index + 1)] * 4 and merged == evicted == 0
    cache = output.cache
    assert cache.tokens_per_frame == 40 and cache.frames_seen == 32
    assert sum(cache.stored_tokens()) <= 1280 and min(cache.stored_tokens()) >= 89  # within budget, above the floor
    # 4 layers x (32 - 8) frames x 40 tokens left the layers, 15 % of them merged (hybrid's merge_ratio), give or take
    # the per-layer rounding and the dynamic split's moving budgets.
    assert merged + evicted == 4 * 32 * 40 - sum(cache.stored_tokens())
    assert 0.10 < merged / (merged + evicted) < 0.20
    # Memory that is what is stored: the global layers' pool holds the budget, one frame of room for all layers and a
    # slack for the moving dynamic budgets of at most (1,280 + 40) // 40 = 33 slots (29: sized when it was last
    # repacked, from what the layers held then).
    assert cache.pool is not None and cache.pool.capacity == 1280 + 40 + 29
