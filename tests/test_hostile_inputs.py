"""Hostile and careless inputs, round three (issue 30): each refusal is one line, exit 2, no traceback, and leaves
``--out`` as it was.

Live sources that never give a first frame, nonsense confidence thresholds, output paths that are empty or hold
terminal control characters, budgets that are not integers or would reserve more memory than the device has, and an
interrupted run's session whose cache settings were edited. The memory cases (huge frames in a tiny file) are in
tests/test_hostile_frames.py, run in a subprocess under a capped address space.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from streamcache_vggt.cli.main import main

OPTIONS = ["--compressor", "none", "--no-progress", "--export", "poses"]


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("frames")
    rows, columns = np.mgrid[0:48, 0:64]
    for index in range(3):
        image = np.stack([(columns * 4 + index * 9) % 256, rows * 5 % 256, (columns + rows) % 256], axis=-1)
        Image.fromarray(image.astype(np.uint8)).save(folder / f"frame_{index}.png")
    return folder


def one_error(capsys, *fragments: str) -> str:
    captured = capsys.readouterr()
    errors = [line for line in captured.err.splitlines() if "error" in line.lower() or "Traceback" in line]
    assert len(errors) == 1 and errors[0].startswith("streamcache-vggt "), captured.err
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    return errors[0]


def _stdin_of(monkeypatch, path: str | os.PathLike[str]) -> None:
    handle = open(path, "rb")  # noqa: SIM115  # closed by the monkeypatch's undo below
    monkeypatch.setattr(sys, "stdin", handle)
    monkeypatch.setattr(handle, "buffer", handle, raising=False)


@pytest.mark.parametrize("kind", ["closed stdin", "garbage on stdin", "no sender"])
def test_a_live_source_that_never_delivers_leaves_out_reusable(kind, model_dir, monkeypatch, tmp_path, capsys):
    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    spec = "-"
    if kind == "closed stdin":
        _stdin_of(monkeypatch, os.devnull)
    elif kind == "garbage on stdin":
        _stdin_of(monkeypatch, garbage)
    else:
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            spec = f"udp://127.0.0.1:{probe.getsockname()[1]}"
    empty = tmp_path / "empty"
    empty.mkdir()
    for out in (tmp_path / "o" / "x", empty):
        for _ in range(2):  # the second run into the same folder is refused for the same reason, not a previous run
            argv = ["reconstruct", spec, "--model", str(model_dir), "--out", str(out), "--start-timeout", "0.5"]
            assert main([*argv, *OPTIONS]) == 2
            error = one_error(capsys)
            assert "previous run" not in error
        assert not (tmp_path / "o").exists() if out != empty else list(empty.iterdir()) == []


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e400", "nan%"])
def test_a_confidence_threshold_that_is_not_finite_is_refused(value, model_dir, frames, tmp_path, capsys):
    out = tmp_path / "o"
    argv = ["reconstruct", str(frames), "--model", str(model_dir), "--out", str(out), f"--conf-threshold={value}"]
    assert main([*argv, *OPTIONS]) == 2
    one_error(capsys, "--conf-threshold", repr(value))
    assert not out.exists()


def test_an_empty_out_is_refused_and_control_characters_are_never_echoed(
    model_dir, frames, monkeypatch, tmp_path, capsys
):
    monkeypatch.chdir(tmp_path)  # an empty --out would have meant this folder
    for more in ([], [str(frames)]):  # one input, and several
        assert main(["reconstruct", str(frames), *more, "--model", str(model_dir), "--out", "", *OPTIONS]) == 2
        one_error(capsys, "--out is empty")
        assert list(tmp_path.iterdir()) == []
    hostile = tmp_path / "a\x1b[2J\u202egnp.exe\nb"
    argv = ["reconstruct", str(frames), "--model", str(model_dir), "--out", str(hostile), *OPTIONS]
    assert main(argv) == 0
    printed = capsys.readouterr()
    assert "a\\x1b[2J\\u202egnp.exe\\nb" in printed.out
    assert not any(char in printed.out + printed.err for char in "\x1b\u202e")
    assert main(argv) == 2  # a second run: refused, the folder named with its escapes
    error = one_error(capsys, "already holds the outputs")
    assert "\x1b" not in error and "\u202e" not in error


@pytest.mark.parametrize("budget", ["1000000000000", "1e12"])
def test_a_budget_whose_static_buffers_exceed_the_device_is_refused_before_allocating(
    budget, model_dir, frames, tiny_model, tmp_path, capsys
):
    out = tmp_path / "o"
    argv = ["reconstruct", str(frames), "--model", str(model_dir), "--out", str(out), "--budget", budget]
    argv += ["--budget-allocation", "uniform", "--compile", "--compressor", "evict", "--no-progress"]
    assert main(argv) == 2  # under the 5 GiB address-space cap of the memory tests this would die allocating
    error = one_error(capsys, "--budget 1,000,000,000,000 with --compile (uniform allocation) would reserve")
    config = tiny_model.config
    layers = len(tiny_model.new_session(compressor="evict").cache.layers)  # the global attention layers
    tokens_per_frame = config.patch_start_idx + (42 // config.patch_size) * (56 // config.patch_size)
    expected = layers * 2 * (10**12 // layers + tokens_per_frame) * config.embed_dim * 4  # keys + values, float32
    assert f"{expected:,} bytes of static cache buffers" in error
    assert not out.exists()


@pytest.mark.parametrize(
    "budget, expected",
    [("big", "'big'; expected an integer"), (None, "None; expected an integer"), (1.5, "1.5; expected an integer"),
     (True, "True; expected an integer"), (1e30, "expected a positive number of tokens <= 2**48")],
)  # fmt: skip
def test_a_config_json_budget_that_is_not_a_token_count_is_one_line(
    budget, expected, model_dir, frames, tmp_path, capsys
):
    import json
    import shutil

    edited = tmp_path / "model"
    shutil.copytree(model_dir, edited)
    config = json.loads((edited / "config.json").read_text())
    config["cache_config"]["budget"] = budget
    (edited / "config.json").write_text(json.dumps(config))
    out = tmp_path / "o"
    argv = ["reconstruct", str(frames), "--model", str(edited), "--out", str(out), "--no-progress"]
    assert main([*argv, "--budget-allocation", "uniform", "--compile", "--compressor", "evict"]) == 2
    one_error(capsys, "config.json: Invalid value for `budget`", expected)
    assert not out.exists()


def test_a_whole_float_budget_in_a_config_json_is_a_token_count(model_dir, frames, tmp_path, capsys):
    import json
    import shutil

    edited = tmp_path / "model"
    shutil.copytree(model_dir, edited)
    config = json.loads((edited / "config.json").read_text())
    config["cache_config"]["budget"] = 2e5  # was a `zeros(): got float` traceback
    (edited / "config.json").write_text(json.dumps(config))
    argv = ["reconstruct", str(frames), "--model", str(edited), "--out", str(tmp_path / "o"), "--compressor", "evict"]
    assert main([*argv, "--no-progress", "--export", "poses"]) == 0
    assert "compressor evict" in capsys.readouterr().out


def test_an_interrupted_runs_session_with_edited_cache_settings_is_refused_on_resume(
    model_dir, frames, tmp_path, capsys
):
    import json
    import shutil

    from safetensors import safe_open
    from safetensors.torch import save_file

    inputs = tmp_path / "in"
    shutil.copytree(frames, inputs)
    (inputs / "frame_3.png").write_bytes(b"not a png")  # ends the run after 3 frames, its session saved
    out = tmp_path / "o"
    argv = ["reconstruct", str(inputs), "--model", str(model_dir), "--out", str(out), "--no-progress"]
    argv += ["--compressor", "evict", "--budget", "4000", "--export", "poses"]
    assert main(argv) == 2
    capsys.readouterr()
    session_file = out / "frame_store" / "session.safetensors"
    with safe_open(session_file, framework="pt") as handle:
        metadata = json.loads(handle.metadata()["streamvggt_session"])
        tensors = {name: handle.get_tensor(name) for name in handle.keys()}
    assert metadata["cache_config"]["budget"] == 4000
    before = {path.relative_to(out): path.read_bytes() for path in out.rglob("*") if path.is_file()}
    for field, value in (("budget", 10**12), ("compressor", "none"), ("anchor_max", 0)):
        edited = json.loads(json.dumps(metadata))
        edited["cache_config"][field] = value
        save_file(tensors, session_file, metadata={"streamvggt_session": json.dumps(edited)})
        assert main([*argv, "--resume"]) == 2
        one_error(capsys, "--resume: the saved session", f"{field} {value!r} (session) vs")
    save_file(tensors, session_file, metadata={"streamvggt_session": json.dumps(metadata)})
    assert {path.relative_to(out): path.read_bytes() for path in out.rglob("*") if path.is_file()} == before
    shutil.copy(frames / "frame_0.png", inputs / "frame_3.png")  # the untouched session resumes
    assert main([*argv, "--resume"]) == 0
    assert len(json.loads((out / "poses.json").read_text())["frames"]) == 4
