"""A memory policy is chosen by one name everywhere (issue 29 item 5): the registered compressors and the upstream
presets, in ``reconstruct --compressor``, the web demo, ``eval --compressor``, the fidelity benchmark and the
accelerator run's fidelity stage.

Each surface is checked three ways: what it offers comes from the registry (a compressor registered later is
listed), the chosen policy really drives the session (the cache config the stream ran with, and outputs equal to the
preset's stream through the Python pipeline), and a bad choice is one error line (exit status 2 for a command).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from test_cli_reconstruct import with_fixed_field_of_view, write_video

from streamcache_vggt import StreamingReconstructionPipeline, StreamVGGTModel, upstream_cache_config
from streamcache_vggt.cli.main import build_parser, main
from streamcache_vggt.compress_base import COMPRESSORS
from streamcache_vggt.compress_evict import EvictCompressor
from streamcache_vggt.hub.policy_choices import (
    PRESET_ARGUMENTS,
    cache_option_names,
    policy_bounds_the_cache,
    policy_names,
    policy_options,
)
from streamcache_vggt.upstream_presets import PRESETS

#: The compressors the package registers itself (other test files register more in the same process, so the listed
#: choices are checked against the registry as it is, which must hold these).
BUILT_IN = ("evict", "hybrid", "merge", "none", "window")


def listed_compressors() -> str:
    """The compressor choices as the CLI lists them: every registered name, sorted (the built-ins among them)."""
    names = COMPRESSORS.names()
    assert set(BUILT_IN) <= set(names)
    return ", ".join(names)


BUDGET = 200  # tokens over the 4 global layers of the fixture model: 50 each, about 3 frames of 17 tokens


@pytest.fixture
def plugin_compressor():
    """A compressor registered after the package was imported (a plug-in), removed afterwards."""

    class PluginCompressor(EvictCompressor):
        pass

    COMPRESSORS.register("plugin_evict")(PluginCompressor)
    try:
        yield "plugin_evict"
    finally:
        COMPRESSORS._entries.pop("plugin_evict")


@pytest.fixture(scope="module")
def model_dir(tiny_model, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("model")
    with_fixed_field_of_view(tiny_model).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    write_video(path)
    return path


@pytest.fixture
def sessions(monkeypatch) -> list:
    """Every session `StreamVGGTModel.new_session` builds, in order."""
    built: list = []
    original = StreamVGGTModel.new_session

    def spy(self, *args, **kwargs):
        session = original(self, *args, **kwargs)
        built.append(session)
        return session

    monkeypatch.setattr(StreamVGGTModel, "new_session", spy)
    return built


# -- the choices ------------------------------------------------------------------------------------------------------


def test_the_choices_are_the_registry_and_the_presets(plugin_compressor):
    assert policy_names() == [*COMPRESSORS.names(), *sorted(PRESETS)]
    assert plugin_compressor in policy_names() and {"window", "infinitevggt", "ovggt", "streamvggt"} <= set(
        policy_names()
    )
    assert [policy_bounds_the_cache(name) for name in ("none", "window", "streamvggt", "ovggt")] == [
        False, True, False, True,
    ]  # fmt: skip


def test_a_preset_is_its_upstream_config_at_the_budget():
    options = policy_options("infinitevggt", 500)
    expected = upstream_cache_config("infinitevggt", total_budget=500).to_dict()
    assert options == {key: expected[key] for key in cache_option_names() - {"track_window"}}
    # OVGGT chosen by name: fixed-interval anchors (the coverage anchors need one stream, a seed and no --resume);
    # the rest, its camera-trunk policy with upstream's camera budget included, is upstream's default.
    assert PRESET_ARGUMENTS["ovggt"] == {"history_anchor_strategy": "fixed_interval"}
    ovggt = upstream_cache_config("ovggt", total_budget=500, **PRESET_ARGUMENTS["ovggt"]).to_dict()
    assert policy_options("ovggt", None, model_budget=500) == {key: ovggt[key] for key in options}
    assert policy_options("evict", 300) == {"compressor": "evict", "budget": 300}
    assert policy_options("window") == {"compressor": "window"}
    with pytest.raises(ValueError, match=r"^--compressor 'zip' is not a known memory policy; expected a compressor "
                                         rf"\({re.escape(listed_compressors())}\) or an upstream preset "
                                         r"\(infinitevggt, ovggt, streamvggt\)$"):
        policy_options("zip")


# -- reconstruct ------------------------------------------------------------------------------------------------------


def test_reconstruct_help_lists_the_registry_and_the_presets(plugin_compressor):
    parser = build_parser()
    text = " ".join(parser._subparsers._group_actions[0].choices["reconstruct"].format_help().split())
    assert "plugin_evict" in listed_compressors()
    assert f"--compressor POLICY memory policy: a compressor ({listed_compressors()}) or " \
           "an upstream preset (infinitevggt, ovggt, streamvggt)" in text
    eval_help = " ".join(parser._subparsers._group_actions[0].choices["eval"].format_help().split())
    assert f"({listed_compressors()}) or an upstream preset (infinitevggt, ovggt, streamvggt)" in eval_help


def _poses(out: Path) -> list:
    return json.loads((out / "poses.json").read_text())["frames"]


def test_reconstruct_streams_with_the_chosen_preset(model_dir, video, tmp_path, capsys, sessions, single_thread):
    out = tmp_path / "preset"
    argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(out), "--no-progress",
            "--export", "poses", "--compressor", "infinitevggt", "--budget", str(BUDGET)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "compressor infinitevggt (evict)" in printed
    config = sessions[-1].cache_config
    assert (config.scorer, config.head_selection, config.compression_order, config.budget) == (
        "key_diversity", "per_head", "before_attention", BUDGET,
    )  # fmt: skip
    # The same stream through the Python pipeline with the preset's own config gives the exported cameras.
    pipe = StreamingReconstructionPipeline(model=StreamVGGTModel.from_pretrained(model_dir), device=torch.device("cpu"))
    expected = [result["extrinsics"] for result in pipe(str(video), **policy_options("infinitevggt", BUDGET))]
    assert pipe.session.cache_config.head_selection == "per_head"
    exported = [frame["world_to_camera"][:3] for frame in _poses(out)]
    assert len(exported) == len(expected) == 6
    for mine, theirs in zip(exported, expected):
        assert torch.equal(torch.tensor(mine, dtype=torch.float32), torch.as_tensor(theirs).reshape(3, 4).float())
    # ... and not evict's at the same budget: the preset, not the compressor name alone, drove the stream.
    assert main([*argv[:-4], "--compressor", "evict", "--budget", str(BUDGET), "--out", str(tmp_path / "evict")]) == 0
    assert _poses(tmp_path / "evict") != _poses(out)
    assert sessions[-1].cache_config.head_selection == "shared"


@pytest.mark.parametrize(
    "options, message",
    [
        (["--compressor", "bogus"], "--compressor 'bogus' is not a known memory policy; expected a compressor "
                                    "({compressors}) or an upstream preset (infinitevggt, ovggt, streamvggt)"),
        (["--compressor", "ovggt", "--budget-allocation", "uniform"],
         "--budget-allocation uniform cannot be combined with --compressor ovggt: the upstream preset sets its own"),
        (["--compressor", "infinitevggt", "--compile"], "--compile runs shared selection only: --compressor "
                                                        "infinitevggt selects per head"),
        (["--compressor", "streamvggt", "--compile"], "--compile needs a bounded cache (--compressor evict, merge, "
                                                      "hybrid or window): with --compressor streamvggt"),
    ],
    ids=["unknown", "preset with allocation", "per-head with compile", "unbounded preset with compile"],
)
def test_reconstruct_refuses_a_bad_choice_in_one_line(model_dir, video, tmp_path, capsys, options, message):
    argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(tmp_path / "out"), "--no-progress"]
    assert main([*argv, *options]) == 2
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    message = message.replace("{compressors}", listed_compressors())
    assert len(lines) == 1 and message in lines[0], captured.err
    assert not (tmp_path / "out").exists()


# -- the web demo -----------------------------------------------------------------------------------------------------


def test_the_app_offers_every_policy_and_streams_the_chosen_preset(tiny_model, tmp_path, sessions, single_thread):
    from PIL import Image

    from streamcache_vggt.app.inputs import InputError
    from streamcache_vggt.app.runner import RunOptions, stream_reconstruction

    model = with_fixed_field_of_view(tiny_model)
    options = RunOptions(compressor="ovggt", budget=BUDGET, refresh_every=10, preview_max_points=100)
    assert options.cache_options(1280) == policy_options("ovggt", BUDGET)
    assert RunOptions(compressor="ovggt").cache_options(1280) == policy_options("ovggt", 1280)  # the model's budget
    generator = torch.Generator().manual_seed(0)
    frames = [Image.fromarray((torch.rand(42, 56, 3, generator=generator) * 255).byte().numpy()) for _ in range(4)]
    updates = list(stream_reconstruction(model, frames, options, tmp_path / "run", total_frames=4))
    assert updates[-1].done and updates[-1].frames_done == 4
    assert "compressor ovggt, budget 200 tokens" in updates[-1].status
    config = sessions[-1].cache_config
    assert (config.scorer, config.protection, config.budget) == ("repr_shift", "prefix", BUDGET)
    with pytest.raises(InputError, match=r"^compressor 'zip' is not a known memory policy; expected a compressor "):
        RunOptions(compressor="zip")


def test_the_app_dropdown_lists_the_registry_and_the_presets(tiny_model, plugin_compressor, monkeypatch):
    pytest.importorskip("gradio")
    from streamcache_vggt.app import blocks

    offered = []
    original = blocks.policy_names
    monkeypatch.setattr(blocks, "policy_names", lambda: offered.extend(original()) or original())
    app = blocks.build_app(tiny_model, demo_sequence=False)
    assert offered == policy_names() and plugin_compressor in offered and "infinitevggt" in offered
    dropdowns = [block for block in app.blocks.values() if getattr(block, "label", None) == "Compressor"]
    assert len(dropdowns) == 1 and [choice[0] for choice in dropdowns[0].choices][1:] == policy_names()


# -- eval -------------------------------------------------------------------------------------------------------------


def test_eval_streams_with_the_chosen_preset(model_dir, tmp_path, capsys, sessions, single_thread):
    out = tmp_path / "eval"
    argv = ["eval", "--dataset", "synthetic", "--model", str(model_dir), "--out", str(out), "--compressor",
            "infinitevggt", "--budget", str(BUDGET), "--dataset-option", "num_sequences=1", "--dataset-option",
            "num_frames=4", "--metrics", "depth,pose"]
    assert main(argv) == 0
    assert "1 evaluated" in capsys.readouterr().out
    record = json.loads(next((out / "sequences").iterdir()).read_text())
    expected = policy_options("infinitevggt", BUDGET)
    assert {key: record["signature"]["cache"][key] for key in expected} == expected
    assert sessions[-1].cache_config.head_selection == "per_head" and sessions[-1].cache_config.budget == BUDGET
    assert main([*argv[:8], "bogus"]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and "`compressor` 'bogus' is not a known memory policy" in lines[0]


def test_demo_takes_a_preset_and_refuses_a_bad_choice(tmp_path, capsys, sessions, single_thread):
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--frames", "3", "--no-progress", "--export", "poses", "--compressor", "ovggt"]
    assert main(argv) == 0
    config = sessions[-1].cache_config
    assert (config.scorer, config.protection, config.budget) == ("repr_shift", "prefix", 1280)  # the model's budget
    assert json.loads((out / "metrics.json").read_text())["budget"] == 1280
    capsys.readouterr()
    assert main([*argv[:-1], "zip"]) == 2  # refused before the model loads
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and "--compressor 'zip' is not a known memory policy" in lines[0]
