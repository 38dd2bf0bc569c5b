"""The CLI's error contract: every user error is one ``error:`` line naming the culprit, exit 2, nothing lost.

Covers devices that are not there, empty / truncated / damaged / unsafe checkpoints, malformed or unknown
``--config`` content, convert's output folder, an offline or unreachable Hub, ``--debug``, and the attention mode
``convert`` picks (``--causal`` / ``--no-causal``) and the warning of streaming a non-causal model.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import save_file

from streamcache_vggt import StreamVGGTConfig, convert_official_checkpoint, stream_loop
from streamcache_vggt.cli.main import main
from streamcache_vggt.hub import loading

WIDTH, HEIGHT = 56, 42  # the tiny model's img_size is 56


def error_lines(captured) -> list[str]:
    """The lines of stderr that are errors (transformers' loading bars are on stderr too)."""
    return [line for line in captured.err.splitlines() if "error" in line.lower() or "Traceback" in line]


def assert_one_error(capsys, *fragments: str) -> str:
    captured = capsys.readouterr()
    errors = error_lines(captured)
    assert len(errors) == 1 and errors[0].startswith("streamcache-vggt "), captured.err
    assert "Traceback" not in captured.err
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module")
def tiny_config_file(tiny_config, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("config") / "tiny.json"
    path.write_text(json.dumps(tiny_config.to_dict()))
    return path


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("frames")
    rows, columns = np.mgrid[0:HEIGHT, 0:WIDTH]
    for index in range(2):
        image = np.stack([(columns * 4 + index * 9) % 256, rows * 5 % 256, (columns + rows) % 256], axis=-1)
        Image.fromarray(image.astype(np.uint8)).save(folder / f"frame_{index}.png")
    return folder


@pytest.fixture(scope="module")
def bad_checkpoints(fixture_weights, tmp_path_factory) -> dict[str, Path]:
    """Broken official checkpoints, each named by what is wrong with it."""
    import argparse

    folder = tmp_path_factory.mktemp("bad")
    good_pt, good_safetensors = folder / "good.pt", folder / "good.safetensors"
    torch.save(fixture_weights, good_pt)
    save_file({key: value.contiguous() for key, value in fixture_weights.items()}, good_safetensors)
    files = {"empty.pt": b"", "empty.safetensors": b""}
    files["truncated.pt"] = good_pt.read_bytes()[: good_pt.stat().st_size // 2]
    files["truncated.safetensors"] = good_safetensors.read_bytes()[: good_safetensors.stat().st_size // 2]
    for name, data in files.items():
        (folder / name).write_bytes(data)
    # A pickle that carries a Python object: the weights-only unpickler must refuse it.
    torch.save({"weights": argparse.Namespace(payload=1)}, folder / "unsafe.pt")
    return {path.stem + path.suffix: path for path in folder.iterdir()}


# ----------------------------------------------------------------------------------------------------------------
# devices
# ----------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("device", ["cuda", "mps", "cuda:1"])
def test_reconstruct_on_a_missing_device(model_dir, frames, tmp_path, capsys, monkeypatch, device):
    monkeypatch.setattr(torch.accelerator, "is_available", lambda: False)
    out = tmp_path / "out"
    argv = ["reconstruct", str(frames), "--model", str(model_dir), "--out", str(out), "--device", device]
    assert main(argv) == 2
    assert_one_error(capsys, f"Device '{device}' is not available", "no accelerator", "'cpu'")
    assert not out.exists()


def test_device_index_beyond_the_machine(monkeypatch):
    monkeypatch.setattr(torch.accelerator, "is_available", lambda: True)
    monkeypatch.setattr(torch.accelerator, "current_accelerator", lambda: torch.device("cuda", 0))
    monkeypatch.setattr(torch.accelerator, "device_count", lambda: 2)
    assert loading.resolve_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(ValueError, match=r"'cuda:2' is not available: this machine has 2 cuda device\(s\)"):
        loading.resolve_device("cuda:2")
    with pytest.raises(ValueError, match="'mps' is not available: this machine's accelerator is cuda"):
        loading.resolve_device("mps")
    assert loading.resolve_device("cpu") == torch.device("cpu")


def test_eval_on_a_missing_device(model_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.accelerator, "is_available", lambda: False)
    argv = ["eval", "--dataset", "synthetic", "--model", str(model_dir), "--out", str(tmp_path / "out")]
    assert main([*argv, "--device", "cuda"]) == 2
    assert_one_error(capsys, "'cuda' is not available")
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------------------------------------------
# checkpoints
# ----------------------------------------------------------------------------------------------------------------

CHECKPOINT_MESSAGES = {
    "empty.pt": "is empty (0 bytes)",
    "empty.safetensors": "is empty (0 bytes)",
    "truncated.pt": "not a complete PyTorch checkpoint",
    "truncated.safetensors": "not a complete .safetensors file",
    "unsafe.pt": "for safety",
}


@pytest.mark.parametrize("name", sorted(CHECKPOINT_MESSAGES))
def test_convert_a_broken_checkpoint(bad_checkpoints, tiny_config_file, tmp_path, capsys, name):
    out = tmp_path / "converted"
    out.mkdir()
    (out / "keep.txt").write_text("earlier output")
    argv = ["convert", str(bad_checkpoints[name]), str(out), "--config", str(tiny_config_file)]
    assert main(argv) == 2
    line = assert_one_error(capsys, str(bad_checkpoints[name]), CHECKPOINT_MESSAGES[name])
    assert "weights_only" not in line  # never a hint to turn the safe unpickler off
    assert [path.name for path in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "earlier output"


def test_unsafe_pickle_names_the_refused_object(bad_checkpoints, tiny_config_file, tmp_path, capsys):
    argv = ["convert", str(bad_checkpoints["unsafe.pt"]), str(tmp_path / "out"), "--config", str(tiny_config_file)]
    assert main(argv) == 2
    captured = capsys.readouterr()
    line = error_lines(captured)[0]
    assert "Refused to load" in line and "argparse.Namespace" in line and "could run code" in line
    assert "weights_only" not in captured.err and "trust the source" not in captured.err


@pytest.mark.parametrize("name", ["empty.pt", "truncated.safetensors", "unsafe.pt"])
def test_reconstruct_with_a_broken_checkpoint(
    bad_checkpoints, tiny_config_file, frames, tmp_path, capsys, monkeypatch, name
):
    monkeypatch.setenv(loading.CACHE_ENV_VAR, str(tmp_path / "cache"))
    out = tmp_path / "out"
    argv = ["reconstruct", str(frames), "--model", str(bad_checkpoints[name]), "--out", str(out)]
    assert main([*argv, "--config", str(tiny_config_file), "--no-progress"]) == 2
    assert_one_error(capsys, CHECKPOINT_MESSAGES[name])
    assert not out.exists()
    converted = tmp_path / "cache" / "converted"
    assert not converted.exists() or not any(converted.iterdir())  # no half-written cache entry


def test_reconstruct_with_a_damaged_converted_folder(model_dir, frames, tmp_path, capsys):
    damaged = tmp_path / "damaged"
    shutil.copytree(model_dir, damaged)
    weights = damaged / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    argv = ["reconstruct", str(frames), "--model", str(damaged), "--out", str(tmp_path / "out"), "--no-progress"]
    assert main(argv) == 2
    assert_one_error(capsys, str(damaged), "not a complete .safetensors file", "fetch or convert it again")


# ----------------------------------------------------------------------------------------------------------------
# --config
# ----------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "content, fragments",
    [
        ('{"depth": 4,', ["is not valid JSON", "at line 1, column 13"]),
        ("[1, 2]", ["must hold a JSON object", "got list"]),
        ('{"bogus_field": 1}', ["unknown StreamVGGTConfig field 'bogus_field'"]),
        ('{"dept": 4}', ["did you mean 'depth'?"]),
        ('{"cache_config": {"budgett": 5}}', ["(cache_config): unknown StreamCacheConfig field 'budgett'"]),
        ('{"img_size": 60}', ["`img_size`", "60 is not a multiple of patch_size 14"]),
    ],
)
def test_convert_with_a_bad_config_file(parity_dir, tmp_path, capsys, content, fragments):
    config = tmp_path / "bad.json"
    config.write_text(content)
    out = tmp_path / "out"
    assert main(["convert", str(parity_dir / "weights.safetensors"), str(out), "--config", str(config)]) == 2
    assert_one_error(capsys, str(config), *fragments)
    assert not out.exists()


def test_inline_config_errors(parity_dir, model_dir, frames, tmp_path, capsys):
    checkpoint = str(parity_dir / "weights.safetensors")
    assert main(["convert", checkpoint, str(tmp_path / "out"), "--config", "{depth: 4}"]) == 2
    assert_one_error(capsys, "--config must be a JSON file or a JSON object", "'{depth: 4}' is neither")
    argv = ["reconstruct", str(frames), "--model", checkpoint, "--out", str(tmp_path / "out"), "--no-progress"]
    assert main([*argv, "--config", '{"bogus_field": true}']) == 2
    assert_one_error(capsys, "--config: unknown StreamVGGTConfig field 'bogus_field'")
    assert not (tmp_path / "out").exists()


def test_saved_config_json_is_accepted_as_is(parity_dir, tiny_model, tmp_path, capsys):
    # A config.json written by save_pretrained carries bookkeeping keys (model_type, architectures, ...).
    tiny_model.config.save_pretrained(tmp_path / "saved")
    config = tmp_path / "saved" / "config.json"
    assert {"model_type", "transformers_version"} <= set(json.loads(config.read_text()))
    out = tmp_path / "out"
    assert main(["convert", str(parity_dir / "weights.safetensors"), str(out), "--config", str(config)]) == 0
    saved = json.loads((out / "config.json").read_text())
    assert "bogus_field" not in saved and saved["depth"] == tiny_model.config.depth


# ----------------------------------------------------------------------------------------------------------------
# convert's output folder
# ----------------------------------------------------------------------------------------------------------------


def test_convert_refuses_an_existing_file_as_output(parity_dir, tiny_config_file, tmp_path, capsys):
    target = tmp_path / "model.bin"
    target.write_text("not a folder")
    argv = ["convert", str(parity_dir / "weights.safetensors"), str(target), "--config", str(tiny_config_file)]
    assert main(argv) == 2
    assert_one_error(capsys, str(target), "is an existing file", "expected a folder")
    assert target.read_text() == "not a folder"
    assert capsys.readouterr().out == ""  # no "wrote" line


def test_convert_output_under_a_file_or_unwritable(parity_dir, tiny_config_file, tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    base = ["convert", str(parity_dir / "weights.safetensors")]
    assert main([*base, str(blocker / "sub"), "--config", str(tiny_config_file)]) == 2
    assert_one_error(capsys, f"Cannot create OUT_DIR {blocker / 'sub'}", f"{blocker} is a file")
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: False if Path(path) == locked else real_access(path, mode))
    assert main([*base, str(locked / "out"), "--config", str(tiny_config_file)]) == 2
    assert_one_error(capsys, f"the folder {locked} is not writable")
    assert not (locked / "out").exists()


# ----------------------------------------------------------------------------------------------------------------
# the Hub: offline, unreachable
# ----------------------------------------------------------------------------------------------------------------


def test_offline_hub_is_one_message(tmp_path, capsys, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    assert main(["convert", "facebook/VGGT-1B", str(tmp_path / "out")]) == 2
    assert_one_error(capsys, "'facebook/VGGT-1B'", "'model.pt'", "HF_HUB_OFFLINE=1")
    assert not (tmp_path / "out").exists()


def _closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]  # nothing listens on it once the socket is closed


def _convert_against_an_unreachable_hub(tmp_path: Path, *argv: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, HF_ENDPOINT=f"http://127.0.0.1:{_closed_port()}", HF_HUB_CACHE=str(tmp_path / "hub"))
    env.pop("HF_HUB_OFFLINE", None)
    command = [sys.executable, "-m", "streamcache_vggt.cli.main", "convert", *argv]
    return subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)


def test_unreachable_hub_fails_at_once_with_one_line(tmp_path):
    completed = _convert_against_an_unreachable_hub(tmp_path, "facebook/VGGT-1B", str(tmp_path / "out"))
    assert completed.returncode == 2, completed.stderr
    lines = completed.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("streamcache-vggt convert: error: "), completed.stderr
    assert "cannot be reached" in lines[0] and "'model.pt'" in lines[0] and "not in its local cache" in lines[0]
    assert "Retrying" not in completed.stderr  # no 30 s of retries


def test_unreachable_hub_uses_the_cached_file_with_one_warning(fixture_weights, tiny_config_file, tmp_path):
    # A Hugging Face cache entry as hf_hub_download leaves it: refs/main -> snapshots/<commit>/<file>.
    commit = "0123456789abcdef0123456789abcdef01234567"
    repo = tmp_path / "hub" / "models--someone--tiny-vggt"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    (repo / "snapshots" / commit).mkdir(parents=True)
    weights = {key: value.contiguous() for key, value in fixture_weights.items()}
    save_file(weights, repo / "snapshots" / commit / "model.safetensors")
    out = tmp_path / "out"
    completed = _convert_against_an_unreachable_hub(
        tmp_path, "someone/tiny-vggt", str(out), "--config", str(tiny_config_file)
    )
    assert completed.returncode == 0, completed.stderr
    assert completed.stderr.count("cannot be reached") == 1, completed.stderr  # printed once, not twice
    assert "Retrying" not in completed.stderr
    assert (out / "model.safetensors").is_file() and f"wrote {out}" in completed.stdout


def test_hub_warnings_are_printed_once():
    # huggingface_hub has its own stderr handler; the CLI's root handler must not print its records a second time.
    script = (
        "import logging; from streamcache_vggt.cli.main import _configure_logging; _configure_logging(False); "
        "logging.getLogger('huggingface_hub.file_download').warning('hub-warning-probe')"
    )
    completed = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=240)
    assert completed.returncode == 0, completed.stderr
    assert completed.stderr.count("hub-warning-probe") == 1, completed.stderr


# ----------------------------------------------------------------------------------------------------------------
# --debug
# ----------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("position", ["before", "after"])
def test_debug_shows_the_traceback(bad_checkpoints, tmp_path, capsys, position):
    argv = ["convert", str(bad_checkpoints["empty.pt"]), str(tmp_path / "out")]
    argv = ["--debug", *argv] if position == "before" else [*argv, "--debug"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "CheckpointError" in err
    assert err.strip().splitlines()[-1].startswith("streamcache-vggt convert: error: Checkpoint")


# ----------------------------------------------------------------------------------------------------------------
# the attention mode
# ----------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "file_name, flags, causal, reason",
    [
        ("weights.safetensors", [], False, "nothing in"),
        ("checkpoints.pth", [], True, "the file is checkpoints.pth, StreamVGGT's checkpoint"),
        ("weights.safetensors", ["--causal"], True, "as --causal asked"),
        ("checkpoints.pth", ["--no-causal"], False, "as --no-causal asked"),
    ],
)
def test_convert_says_which_attention_it_chose_and_why(
    fixture_weights, tiny_config_file, tmp_path, capsys, file_name, flags, causal, reason
):
    checkpoint = tmp_path / file_name
    if file_name.endswith(".pth"):
        torch.save(fixture_weights, checkpoint)
    else:
        save_file({key: value.contiguous() for key, value in fixture_weights.items()}, checkpoint)
    out = tmp_path / "out"
    assert main(["convert", str(checkpoint), str(out), "--config", str(tiny_config_file), *flags]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith(f"wrote {out}")
    assert lines[1].startswith(f"attention: {'frame-causal' if causal else 'bidirectional'}") and reason in lines[1]
    if not flags:  # a default names the flag that overrides it
        assert ("--no-causal" if causal else "--causal") in lines[1]
    assert json.loads((out / "config.json").read_text())["causal"] is causal


def test_streaming_a_non_causal_model_warns_once(tiny_model, tiny_config, fixture_weights, caplog):
    assert tiny_model.config.causal is False
    stream_loop._warn_once.cache_clear()
    frames = torch.rand(2, 3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(0))
    with caplog.at_level(logging.WARNING, logger="streamcache_vggt.stream_loop"):
        list(tiny_model.stream(frames, compressor="none"))
        list(tiny_model.stream(frames, compressor="none"))
    warnings = [record.getMessage() for record in caplog.records if "non-causal" in record.getMessage()]
    assert warnings == [stream_loop.NON_CAUSAL_STREAM_WARNING]
    assert "were not trained for" in warnings[0]

    causal = convert_official_checkpoint(fixture_weights, config=StreamVGGTConfig(**tiny_config.to_dict()), causal=True)
    stream_loop._warn_once.cache_clear()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="streamcache_vggt.stream_loop"):
        list(causal.stream(frames, compressor="none"))
    assert not [record for record in caplog.records if "non-causal" in record.getMessage()]


# ----------------------------------------------------------------------------------------------------------------
# crafted model folders: sizes checked against the weights' header before anything is allocated; strict weights
# ----------------------------------------------------------------------------------------------------------------


def _demo_copy(folder: Path, **config_edits) -> Path:
    """A copy of the shipped demo model with ``config_edits`` written into its config.json."""
    from streamcache_vggt import DEMO_MODEL

    shutil.copytree(DEMO_MODEL, folder)
    config = json.loads((folder / "config.json").read_text())
    config.update(config_edits)
    (folder / "config.json").write_text(json.dumps(config))
    return folder


@pytest.mark.parametrize(
    "edit, fragments",
    [
        # 1400 px is above the bound (8 x the 98 px position table: 784) yet small enough to run fast unchecked.
        ({"img_size": 1400}, ["img_size 1400 is not a plausible input size", "at most 8x that, 784 px"]),
        ({"embed_dim": 10_000_000}, ["embed_dim 10000000 does not match", "aggregator.camera_token has 64"]),
        ({"depth": 6}, ["depth 6 does not match the weights", "holds 4 aggregator.frame_blocks blocks"]),
        ({"patch_embed_img_size": 112}, ["patch_embed_img_size 112 does not match", "has 50 entries, not 1 + 8x8"]),
    ],
)
def test_a_crafted_model_config_is_refused_before_loading(frames, tmp_path, capsys, monkeypatch, edit, fragments):
    import streamcache_vggt.modeling_streamvggt as modeling

    folder = _demo_copy(tmp_path / "crafted", **edit)
    built = []
    monkeypatch.setattr(modeling.StreamVGGTModel, "from_pretrained", lambda *a, **k: built.append(a) or None)
    out = tmp_path / "out"
    argv = ["reconstruct", str(frames), "--model", str(folder), "--out", str(out), "--max-frames", "1"]
    assert main([*argv, "--no-progress"]) == 2
    assert_one_error(capsys, str(folder / "config.json"), *fragments)
    assert built == [] and not out.exists()  # refused before any network was built


def _rewrite_weights(folder: Path, drop: str, add: str) -> None:
    from safetensors.torch import load_file

    weights = load_file(folder / "model.safetensors")
    weights.pop(drop)
    weights[add] = torch.zeros(3)
    save_file(weights, folder / "model.safetensors")


def test_inference_loading_refuses_missing_or_unexpected_weights(frames, tmp_path, capsys, caplog):
    folder = _demo_copy(tmp_path / "partial")
    _rewrite_weights(folder, drop="camera_head.embed_pose.bias", add="extra_head.weight")
    out = tmp_path / "out"
    argv = ["reconstruct", str(frames), "--model", str(folder), "--out", str(out), "--no-progress"]
    assert main(argv) == 2
    assert_one_error(
        capsys, "does not fit its config", "1 weight(s) the config needs are missing (camera_head.embed_pose.bias)",
        "1 weight(s) are not part of the model (extra_head.weight)", "--init-partial",
    )
    assert not out.exists()
    with pytest.raises(ValueError, match="missing"):
        loading.load_model(folder, device="cpu")
    # A training run may start from the partial checkpoint: the missing weight is initialised and named.
    with caplog.at_level(logging.WARNING, logger="streamcache_vggt.hub.loading"):
        model = loading.load_model(folder, device="cpu", strict=False)
    assert model.camera_head.embed_pose.bias.shape == (128,)
    assert any("camera_head.embed_pose.bias" in record.getMessage() for record in caplog.records)


# ----------------------------------------------------------------------------------------------------------------
# --overwrite: every option is checked before the previous run's outputs are deleted
# ----------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def previous_run(frames, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("previous") / "out"
    assert main(["reconstruct", str(frames), "--model", "demo", "--out", str(out), "--no-progress"]) == 0
    return out


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(path.relative_to(folder)): path.read_bytes() for path in sorted(folder.rglob("*")) if path.is_file()}


@pytest.mark.parametrize(
    "option, fragments",
    [
        ("--budget=300", ["cache budget 300 is too small for this stream", "budget >= 356"]),
        ("--conf-threshold=150%", ["--conf-threshold '150%'", "must lie in [0, 100], got 150.0"]),
        ("--conf-threshold=-5%", ["--conf-threshold '-5%'", "must lie in [0, 100], got -5.0"]),
        ("--compressor=bogus", ["--compressor 'bogus' is not a known memory policy; expected a compressor ("]),
    ],
)
def test_overwrite_with_a_bad_option_keeps_the_previous_run(previous_run, frames, tmp_path, capsys, option, fragments):
    out = tmp_path / "out"
    shutil.copytree(previous_run, out)
    before = _snapshot(out)
    assert {"points.ply", "poses.json"} <= set(before)
    argv = ["reconstruct", str(frames), "--model", "demo", "--out", str(out), "--no-progress", "--overwrite", option]
    capsys.readouterr()
    assert main(argv) == 2
    captured_out = capsys.readouterr()
    assert "reconstructed" not in captured_out.out  # refused before streaming
    line = [line for line in captured_out.err.splitlines() if "error" in line]
    assert len(line) == 1 and all(fragment in line[0] for fragment in fragments), captured_out.err
    assert _snapshot(out) == before  # nothing deleted, nothing written


def test_an_unsafe_plain_pickle_is_refused_without_torch_warnings(tmp_path, capsys):
    import pickle
    import warnings

    class Payload:
        def __reduce__(self):
            return (os.system, ("echo should never run",))

    checkpoint = tmp_path / "raw.pt"
    with checkpoint.open("wb") as handle:
        pickle.dump({"weights": Payload()}, handle)  # pickle protocol 4: torch.load warns about it
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["convert", str(checkpoint), str(tmp_path / "out")]) == 2
    assert [str(warning.message) for warning in caught] == []
    line = assert_one_error(capsys, f"Refused to load {checkpoint} for safety")
    assert "should never run" not in line
