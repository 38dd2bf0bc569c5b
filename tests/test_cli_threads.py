"""``--threads N`` on the commands that run the model: parsed, checked, applied before the command runs."""

from __future__ import annotations

import importlib

import pytest
import torch

from streamcache_vggt.cli import main as cli_main

MODEL_COMMANDS = {"reconstruct": "reconstruct", "demo": "demo", "app": "app", "eval": "evaluate", "train": "train"}


@pytest.mark.parametrize("command", sorted(MODEL_COMMANDS))
def test_threads_is_applied_before_the_command_runs(command, monkeypatch):
    seen: list[int] = []
    module = importlib.import_module(f"streamcache_vggt.cli.{MODEL_COMMANDS[command]}")
    monkeypatch.setattr(module, "run", lambda args: seen.append(torch.get_num_threads()) or 0)
    monkeypatch.setattr(torch, "set_num_threads", lambda n: seen.append(-n))  # leave the test process alone
    required = {
        "reconstruct": ["input.mp4", "--model", "demo", "--out", "x"],
        "demo": ["--out", "x"],
        "train": ["--out", "x"],
        "eval": ["--dataset", "synthetic", "--model", "demo"],
    }
    assert cli_main.main([command, *required.get(command, []), "--threads", "3"]) == 0
    assert seen[0] == -3  # set_num_threads(3) ran first, then the command


def test_threads_default_leaves_torch_alone(monkeypatch):
    calls: list[int] = []
    module = importlib.import_module("streamcache_vggt.cli.demo")
    monkeypatch.setattr(module, "run", lambda args: 0)
    monkeypatch.setattr(torch, "set_num_threads", calls.append)
    assert cli_main.main(["demo", "--out", "x"]) == 0
    assert calls == []


def test_threads_must_be_positive(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli_main.main(["demo", "--out", "x", "--threads", "0"])
    assert exit_info.value.code == 2
    assert "--threads: expected a positive integer, got '0'" in capsys.readouterr().err
