"""benchmarks/accelerator_run.py: its CPU dry run goes through every stage of the accelerator run and leaves the
same outputs (so the script cannot rot while no accelerator is lent), and a stage that overruns or fails costs only
itself."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from streamcache_vggt import StreamVGGTModel

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "accelerator_run.py"


@pytest.fixture
def runner(monkeypatch):
    spec = importlib.util.spec_from_file_location("accelerator_run", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_dry_run_goes_through_every_stage_and_returns_at_most_eight_files(runner, tmp_path, monkeypatch):
    monkeypatch.delenv("STREAMCACHE_VGGT_TEST_DEVICE", raising=False)
    out, work = tmp_path / "out", tmp_path / "work"
    # --max-file-mib 0.2: the 0.27 MiB float32 test model comes back as its bf16 copy, as a large model would
    extra = """--config-overrides '{"loss_point_weight": 1.0, "loss_camera_weight": 7}'"""
    assert runner.main(["--dry-run", "--out", str(out), "--work-dir", str(work), "--max-file-mib", "0.2",
                        "--train-extra", extra]) == 0

    # What the device tool brings back: at most 8 files, 2 folders deep, names of letters, digits and ._- only.
    files = sorted(str(path.relative_to(out)) for path in out.rglob("*") if path.is_file())
    assert files == ["model/config.json", "model/model.safetensors", "model/preprocessor_config.json",
                     "results.tar.gz", "run.log", "summary.json", "summary.md"]
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+", part) for name in files for part in name.split("/"))

    summary = json.loads((out / "summary.json").read_text())
    stages = {record["stage"]: record for record in summary["stages"]}
    assert list(stages) == list(runner.STAGE_NAMES)
    assert {name: record["status"] for name, record in stages.items()} == dict.fromkeys(runner.STAGE_NAMES, "ok")
    assert summary["problems"] == [] and summary["finished"].startswith("finished: 9 ok")
    assert all(0 < record["seconds"] <= record["limit_s"] for record in stages.values())

    environment = stages["environment"]["result"]
    assert environment["torch"] == torch.__version__ and environment["requirement_problems"] == []
    tests = stages["device_tests"]["result"]
    assert tests["tests"] == 5 and tests["failures"] == tests["errors"] == 0
    if not torch.accelerator.is_available():
        assert tests["skipped"] == 5 and {case["outcome"] for case in tests["cases"]} == {"skipped"}
    train = stages["train"]["result"]
    assert train["logged_steps"] == 3 and train["last_loss_camera_constant"] > 0
    assert train["camera_loss_below_constant"] == (train["last_loss_camera"] < train["last_loss_camera_constant"])
    assert "eval_abs_rel" in train["final_eval"]
    command = (work / "train" / "run" / "command.txt").read_text()
    assert "--time-budget 150" in command and "--cache-dir" in command  # the accelerator's options, tiny sizes
    assert json.loads((out / "model" / "config.json").read_text())["loss_camera_weight"] == 7  # --train-extra won
    assert list((work / "train" / "clip_cache").glob("*.npz"))
    quality = stages["demo_quality"]["result"]
    assert quality["image_size"] == [28, 42]
    assert quality["beats_pose_baselines"] == (quality["ratio"]["ate"] < 1 and quality["ratio"]["rpe_rot_deg"] < 1)
    expected = {"throughput_eager_dynamic": (["eager / none", "eager / hybrid"], "dynamic"),
                "throughput_eager_uniform": (["eager / hybrid"], "uniform"),
                "throughput_compiled_uniform": (["static / hybrid"], "uniform"),  # the dry run's stand-in
                "throughput_compiled_dynamic": (["static / hybrid"], "dynamic")}
    for name, (variants, allocation) in expected.items():
        result = stages[name]["result"]
        assert [row["variant"] for row in result["rows"]] == variants and result["budget_allocation"] == allocation
        assert result["frames"] == result["frames_requested"] == 4
        assert all(row["frames_per_s"] > 0 and row["cache_bytes"] > 0 for row in result["rows"])
    assert stages["fidelity"]["result"]["results"] == "fidelity/results.md"

    with tarfile.open(out / "results.tar.gz") as archive:
        names = set(archive.getnames())
        results_md = archive.extractfile("fidelity/fidelity/results.md").read().decode()
    assert {f"{name}/log.txt" for name in runner.STAGE_NAMES} <= names
    assert {"train/run/metrics.csv", "demo_quality/demo_quality.json", "device_tests/junit.xml",
            "throughput_eager_dynamic/throughput_tiny.md"} <= names
    assert not [name for name in names if name.endswith((".safetensors", ".pt"))]
    assert f"- model: {work / 'train' / 'run'}" in results_md  # fidelity ran on the model just trained
    assert "| ∞ | none |" in results_md and "| 2 | hybrid (ffn) |" in results_md

    assert summary["model"]["dtype"].startswith("bfloat16") and summary["model"]["bytes"] < 0.2 * 2**20
    trained = load_file(work / "train" / "run" / "model.safetensors")
    returned = StreamVGGTModel.from_pretrained(out / "model", dtype=torch.float32).state_dict()
    for key, value in trained.items():
        assert returned[key].dtype == torch.float32
        torch.testing.assert_close(returned[key], value.to(torch.bfloat16).float(), rtol=0, atol=0)

    table = (out / "summary.md").read_text()
    assert "| stage | status | seconds | limit s | result |" in table and "| fidelity | ok |" in table
    assert "## throughput_eager_dynamic (4 of 4 frames, dynamic allocation" in table


def _sleeper(ctx, folder, limit):
    grandchild = subprocess.Popen(["sleep", "60"])
    (folder / "grandchild.pid").write_text(str(grandchild.pid))
    time.sleep(60)
    return {"never": "reached"}


def _broken(ctx, folder, limit):
    raise ValueError("boom")


def _quick(ctx, folder, limit):
    return {"answer": 42}


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except FileNotFoundError:
        return True
    return state == "Z"  # killed, waiting to be reaped


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc to see the killed process")
def test_a_stage_that_overruns_or_fails_costs_only_itself(runner, tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "STAGES", [
        runner.Stage("sleeper", 60, 2, _sleeper, "sleeps past its limit"),
        runner.Stage("broken", 60, 5, _broken, "raises"),
        runner.Stage("quick", 60, 5, _quick, "answers"),
    ])  # fmt: skip
    monkeypatch.setattr(runner, "MIN_STAGE_SECONDS", 1.0)
    out, work = tmp_path / "out", tmp_path / "work"
    started = time.monotonic()
    assert runner.main(["--dry-run", "--out", str(out), "--work-dir", str(work)]) == 1
    assert time.monotonic() - started < 20
    stages = {record["stage"]: record for record in json.loads((out / "summary.json").read_text())["stages"]}
    assert stages["sleeper"]["status"] == "timed_out" and stages["sleeper"]["seconds"] < 6
    assert stages["sleeper"]["result"] is None
    assert stages["broken"]["status"] == "failed" and stages["broken"]["result"] == {"error": "ValueError: boom"}
    assert "ValueError: boom" in "\n".join(stages["broken"]["log_tail"])
    assert stages["quick"]["status"] == "ok" and stages["quick"]["result"] == {"answer": 42}
    # what the overrunning stage started went with it
    pid = int((work / "sleeper" / "grandchild.pid").read_text())
    deadline = time.monotonic() + 10
    while not _gone(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _gone(pid)


def test_bad_arguments_are_one_error_line(runner, capsys):
    with pytest.raises(SystemExit) as exit_:
        runner.main(["--stages", "train,warp"])
    assert exit_.value.code == 2
    assert "--stages: unknown stage(s) warp; known: environment, device_tests, train" in capsys.readouterr().err


def test_requirement_problems_name_what_is_missing_or_too_old(runner, monkeypatch):
    from importlib import metadata

    real = metadata.version

    def version(name: str) -> str:
        if name == "transformers":
            return "5.16.1"  # below the supported range (the accelerator image's 5.17.0 is its floor)
        if name == "accelerate":
            raise metadata.PackageNotFoundError(name)
        return real(name)

    monkeypatch.setattr(metadata, "version", version)
    problems = runner.requirement_problems()
    assert "transformers 5.16.1 does not satisfy <6,>=5.17" in problems
    assert "accelerate is missing (needs >=1.10)" in problems
    assert len(problems) == 2


def test_the_accelerator_settings_parse_and_fit_what_comes_back(runner):
    """What only runs on a GPU is at least well-formed here: the train recipe and the throughput options parse, and
    the recipe's model comes back from the device (a file of at most 16 MiB: its bf16 copy)."""
    from streamcache_vggt.cli.main import build_parser
    from streamcache_vggt.training import preset_config

    args = build_parser().parse_args(["train", "--out", "run", *runner.TRAIN_RECIPE, "--time-budget", "150"])
    assert args.preset == "small" and args.bf16 and args.batch_size == 32 and tuple(args.image_size) == (98, 140)
    assert json.loads(args.config_overrides) == {"loss_camera_weight": 10.0, "loss_point_weight": 1.0}
    with torch.device("meta"):
        model = StreamVGGTModel(preset_config(args.preset, args.image_size[1]))
    parameters = sum(parameter.numel() for parameter in model.parameters())
    assert 4 * parameters > 15 * 2**20 > 2 * parameters  # float32 too large to come back, bf16 fits
    throughput = runner.load_script("throughput")
    options = throughput.parse_args([*runner.THROUGHPUT, "--device", "cpu", "--modes", "eager,compiled",
                                     "--compressors", "none,hybrid", "--budget-allocation", "uniform"])
    assert (options.size, options.resolution, options.dtype, options.budget, options.frames) == (
        "vggt-1b", (518, 392), "bfloat16", 200_000, 300)


@pytest.mark.skipif(torch.accelerator.is_available(), reason="this machine has an accelerator")
def test_without_an_accelerator_the_real_run_stops_after_the_environment(runner, tmp_path):
    out = tmp_path / "out"
    assert runner.main(["--out", str(out), "--work-dir", str(tmp_path / "work")]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert [record["stage"] for record in summary["stages"]] == ["environment"]
    assert "no accelerator found (torch.accelerator): use --dry-run on a CPU" in summary["problems"]


def test_the_fidelity_stage_compares_the_published_policies(runner, tiny_model, tmp_path):
    """The stage's own code path (what the accelerator runs, on the dry run's CPU sizes): fidelity.py with the
    policy comparison, every policy in its table; the accelerator's command line differs only in size and device."""
    model_dir = tmp_path / "model"
    tiny_model.save_pretrained(model_dir)
    ctx = runner.Context(dry_run=True, work=tmp_path, train_seconds=0, train_extra=[], fidelity="always",
                         deadline=time.monotonic() + 600, results={"train": {"result": {"model_dir": str(model_dir)}}})
    folder = tmp_path / "stage"
    folder.mkdir()
    result = runner.stage_fidelity(ctx, folder, 90)
    assert runner.FIDELITY_POLICIES == "none,window,infinitevggt,ovggt,evict,merge,hybrid"
    rows = [line.split("|")[1:3] for line in result["policies_table"].splitlines() if line.startswith("| ")]
    assert [[cell.strip() for cell in row] for row in rows[1:]] == [["∞", "none"]] + [
        ["2", name] for name in runner.FIDELITY_POLICIES.split(",")[1:]
    ]
    accelerator = runner.fidelity_arguments(
        runner.Context(dry_run=False, work=tmp_path, train_seconds=0, train_extra=[], fidelity="always",
                       deadline=0.0, accelerator="cuda:0"), model_dir, folder, 300)
    assert accelerator[accelerator.index("--policies") + 1] == runner.FIDELITY_POLICIES
    assert accelerator[accelerator.index("--budgets") + 1] == "2,4,8" and "--no-recall" in accelerator
