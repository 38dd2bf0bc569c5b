"""Official checkpoint conversion: file formats, strict key checks, the `convert` CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from streamcache_vggt import StreamVGGTModel, convert_official_checkpoint
from streamcache_vggt.cli.main import main as cli_main


@pytest.mark.parametrize("filename", ["weights.pt", "weights.safetensors"])
def test_converts_files_and_state_dicts_identically(parity_dir, tiny_config, fixture_weights, filename):
    from_file = convert_official_checkpoint(parity_dir / filename, config=tiny_config)
    from_dict = convert_official_checkpoint(fixture_weights, config=tiny_config)
    assert isinstance(from_file, StreamVGGTModel)
    assert not from_file.training
    for key, value in from_dict.state_dict().items():
        assert torch.equal(value, from_file.state_dict()[key]), key
        if key in fixture_weights:
            assert torch.equal(value, fixture_weights[key]), key


def test_track_keys_are_ignored_with_one_log_line(fixture_weights, tiny_config, caplog):
    assert any(k.startswith("track_head.") for k in fixture_weights)
    config = type(tiny_config)(**{**tiny_config.to_dict(), "enable_track": False})
    with caplog.at_level("INFO", logger="streamcache_vggt.hub.conversion"):
        model = convert_official_checkpoint(fixture_weights, config=config)
    messages = [r.getMessage() for r in caplog.records if "track_head" in r.getMessage()]
    assert len(messages) == 1 and "enable_track=False" in messages[0]
    assert model.track_head is None
    assert convert_official_checkpoint(fixture_weights, config=tiny_config).track_head is not None


def test_missing_and_unexpected_keys_are_listed(fixture_weights, tiny_config):
    broken = dict(fixture_weights)
    broken.pop("aggregator.camera_token")
    broken["aggregator.bogus.weight"] = torch.zeros(1)
    with pytest.raises(ValueError) as error:
        convert_official_checkpoint(broken, config=tiny_config)
    message = str(error.value)
    assert "aggregator.camera_token" in message and "aggregator.bogus.weight" in message
    assert "config" in message


def test_mismatched_config_is_explained(fixture_weights, tiny_config):
    config = type(tiny_config)(**{**tiny_config.to_dict(), "depth": 3, "dpt_intermediate_layer_idx": [0, 1, 2, 2]})
    with pytest.raises(ValueError, match="unexpected keys .*global_blocks.3"):
        convert_official_checkpoint(fixture_weights, config=config)


def test_causal_default_follows_the_checkpoint_name(parity_dir, tmp_path, fixture_weights, tiny_config):
    torch.save(fixture_weights, tmp_path / "checkpoints.pth")  # StreamVGGT's file name
    assert convert_official_checkpoint(tmp_path / "checkpoints.pth", config=tiny_config).config.causal is True
    assert convert_official_checkpoint(parity_dir / "weights.pt", config=tiny_config).config.causal is False


def test_pickles_load_with_weights_only(tmp_path, fixture_weights, tiny_config):
    import argparse
    import pickle

    # An arbitrary object in a pickle must be refused by the weights_only unpickler, never executed or loaded.
    torch.save({"weights": argparse.Namespace(payload=1)}, tmp_path / "evil.pt")
    with pytest.raises(pickle.UnpicklingError, match="Refused to load .* for safety"):
        convert_official_checkpoint(tmp_path / "evil.pt", config=tiny_config)


def test_cli_convert_writes_a_loadable_directory(parity_dir, tiny_config, fixture_inputs, tmp_path, tiny_model):
    config_json = tmp_path / "config.json"
    config_json.write_text(json.dumps(tiny_config.to_dict()))
    out_dir = tmp_path / "converted"
    assert (
        cli_main(["convert", str(parity_dir / "weights.safetensors"), str(out_dir), "--config", str(config_json)]) == 0
    )
    assert (out_dir / "model.safetensors").exists() and (out_dir / "config.json").exists()
    model = StreamVGGTModel.from_pretrained(out_dir)
    with torch.no_grad():
        assert torch.equal(model(fixture_inputs["images"]).depth, tiny_model(fixture_inputs["images"]).depth)


def test_cli_reports_user_errors_without_traceback(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "streamcache_vggt.cli.main", "convert", str(tmp_path / "missing.pt"), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert "not found" in result.stderr and "Traceback" not in result.stderr
