"""The example scripts run end to end on a local tiny model and a generated clip (no network)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import trimesh
from test_cli_reconstruct import with_fixed_field_of_view, write_video

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load_example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def inputs(tiny_model, tmp_path_factory):
    root = tmp_path_factory.mktemp("examples")
    with_fixed_field_of_view(tiny_model).save_pretrained(root / "model")
    write_video(root / "clip.mp4", num_frames=3)
    return root / "model", root / "clip.mp4"


def test_stream_video(inputs, capsys):
    model, video = inputs
    load_example("stream_video").main([str(video), "--model", str(model), "--compressor", "evict", "--budget", "200"])
    out = capsys.readouterr().out
    assert "3 frames in" in out and "compressor evict, budget 200" in out
    assert out.count("clip_00000") == 3


def test_compare_compressors(inputs, capsys):
    model, video = inputs
    argv = [str(video), "--model", str(model), "--budget", "180", "--compressors", "none,hybrid"]
    load_example("compare_compressors").main(argv)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert lines[0].startswith("| compressor |")
    assert [line.split("|")[1].strip() for line in lines[1:]] == ["none", "hybrid"]
    none_row = lines[1].split("|")
    assert float(none_row[4]) == 0.0 and float(none_row[5]) == 0.0  # the reference against itself


def test_export_reconstruction(inputs, tmp_path, capsys):
    model, video = inputs
    load_example("export_reconstruction").main(
        [str(video), "--model", str(model), "--out", str(tmp_path), "--formats", "ply,glb", "--compressor", "none"]
    )
    assert "3 frames (56x42)" in capsys.readouterr().out
    assert len(trimesh.load(tmp_path / "points.ply").vertices) > 0
    assert (tmp_path / "scene.glb").is_file()


def test_train_tiny(tmp_path, capsys):
    from streamcache_vggt import StreamVGGTModel

    out = tmp_path / "run"
    losses = load_example("train_tiny").main(["--out", str(out), "--steps", "6"])
    # A few optimiser steps already lower VGGT's loss on held-out scenes (seeded, deterministic).
    assert losses["after"] < 0.95 * losses["before"]
    assert "6 steps of a 64,864-parameter 'test' model" in capsys.readouterr().out
    loaded = StreamVGGTModel.from_pretrained(out)
    assert loaded.config.causal and loaded.config.loss_camera_weight == 10.0
