"""One prepared accelerator run: device tests, the VGGT-1B throughput table, a pose-capable demo model trained for a
fixed time, its held-out quality, and the fidelity benchmark when the model earns it — in under nine minutes.

Every stage runs in a child process of its own under its own time limit; a stage that overruns is killed with
everything it started and costs only itself. The children are forked from a fork server: a fresh interpreter that
has imported torch, transformers and the package once and run nothing, so a stage starts in a fraction of a second,
and forking stays safe when the caller (pytest, a notebook) has already used OpenMP or CUDA, where a child forked
from the caller itself can hang in its first parallel region.

After every stage the results so far are written to the output folder (``--out``, else ``$OUT``, else
``outputs/accelerator_run``), which holds at most these files:

    summary.json  summary.md  run.log  results.tar.gz  model/config.json  model/model.safetensors
    model/preprocessor_config.json

``results.tar.gz`` holds every stage's folder (its log, its outputs; no optimiser states); ``model/`` the trained
weights (a bf16 copy when the float32 file would exceed ``--max-file-mib``; load it with ``dtype=torch.float32``).
Stages (limits in seconds; each is also cut to the time left before ``--total-seconds``):

| stage | limit | what |
|---|---:|---|
| environment | 15 | device, torch / CUDA / cuDNN versions, packages against pyproject's requirements, nvidia-smi |
| device_tests | 60 | ``pytest -m device tests/test_device.py`` (bounded stream = CPU, autocast, device_map, compile) |
| train | 200 | ``streamcache-vggt train`` for ``--train-seconds`` (150) of the recipe `TRAIN_RECIPE`, bf16 |
| demo_quality | 30 | ``benchmarks/demo_quality.py`` of the trained model on 5 held-out rooms (issue 11's bar) |
| throughput_eager_dynamic | 55 | ``throughput.py``: VGGT-1B, 518x392, bf16, budget 200,000, 300 frames, eager |
|  |  | ``none`` and ``hybrid``, dynamic allocation |
| throughput_eager_uniform | 30 | the same, eager hybrid, uniform allocation |
| throughput_compiled_uniform | 130 | compiled hybrid, uniform allocation (the compilation is in the limit) |
| fidelity | the rest | ``fidelity.py`` on the trained model, sized to the time left, if it beats the pose baselines |
| throughput_compiled_dynamic | 130 | compiled hybrid, dynamic allocation, in the time left (else a second call) |

The throughput stages pass ``--time-budget`` (their limit less a margin), so a slow one still writes its table for
the frames it did. ``--dry-run`` runs the same stages and outputs on the CPU with tiny sizes and a few steps
(``tests/test_accelerator_run.py`` runs it), so that the script cannot rot while no accelerator is lent.

Packages: the package supports the accelerator image's own (transformers 5.17, huggingface_hub 1.33, torch 2.11 when
last read; README, "Supported versions"), so nothing is carried. A package still missing or outside the supported
range is reported in summary.json and the run stops there, in seconds. See docs/performance.md, "The accelerator run".

    python benchmarks/accelerator_run.py                            # on the accelerator machine
    python benchmarks/accelerator_run.py --dry-run --out /tmp/dry    # anywhere, CPU, about a minute
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import multiprocessing
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parent
REPO_ROOT = BENCHMARKS.parent
MODEL_FILES = ("config.json", "model.safetensors", "preprocessor_config.json")
TAR_SKIP_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin", ".npz")  # weights, optimiser states, clip caches
TAR_MAX_MEMBER_BYTES = 4 * 2**20

# The training recipe on the accelerator (see docs/training.md, "On an accelerator"): a 6.3 M-parameter model (the
# `small` preset: embed 128, depth 6), 98x140 inputs, 8-frame clips of new rooms, every loss (camera x10, depth,
# points), bf16, batch 32, cosine decay over the time budget to 5 %. Rendering the rooms on the CPU is the
# bottleneck (about 0.24 CPU-s per 98x140 clip), so the clips are rendered by one worker per spare core into a
# cache and later epochs reuse them. `--train-extra` appends options (the last occurrence of an option wins).
TRAIN_RECIPE = [
    "--preset", "small", "--image-size", "98", "140", "--clip-frames", "8", "--path-frames", "40",
    "--stride", "1", "3", "--max-start", "12", "--scene-style", "varied", "--color-jitter", "0.2",
    "--num-clips", "6000", "--data-seed", "600000",
    "--config-overrides", '{"loss_camera_weight": 10.0, "loss_point_weight": 1.0}',
    "--max-steps", "100000", "--batch-size", "32", "--lr", "1e-3", "--warmup-steps", "30", "--min-lr-rate", "0.05",
    "--logging-steps", "10", "--save-steps", "100", "--save-total-limit", "2", "--eval-steps", "100000",
    "--eval-seeds", "4", "--eval-frames", "32", "--bf16", "--seed", "0", "--no-progress",
]  # fmt: skip
DRY_TRAIN_RECIPE = [
    "--preset", "test", "--image-size", "28", "42", "--clip-frames", "2", "--path-frames", "40",
    "--num-clips", "100", "--max-steps", "3", "--batch-size", "2", "--warmup-steps", "1", "--logging-steps", "1",
    "--save-steps", "2", "--save-total-limit", "2", "--eval-steps", "100000", "--eval-seeds", "1",
    "--eval-frames", "3", "--workers", "0", "--seed", "0", "--no-progress",
    "--config-overrides", '{"loss_point_weight": 1.0}',
]  # fmt: skip
THROUGHPUT = ["--size", "vggt-1b", "--dtype", "bfloat16", "--budget", "200000", "--frames", "300", "--warmup", "10"]
DRY_THROUGHPUT = ["--size", "tiny", "--device", "cpu", "--threads", "1", "--budget", "800", "--frames", "4",
                  "--warmup", "1"]


@dataclass
class Context:
    """What the stages share: the settings, the work folder and the results of the stages before."""

    dry_run: bool
    work: Path
    train_seconds: float
    train_extra: list[str]
    fidelity: str
    deadline: float
    accelerator: str | None = None
    results: dict[str, dict] = field(default_factory=dict)

    def remaining(self) -> float:
        return self.deadline - time.monotonic()

    @property
    def model_dir(self) -> Path | None:
        train = self.results.get("train", {}).get("result") or {}
        return Path(train["model_dir"]) if train.get("model_dir") else None


@dataclass(frozen=True)
class Stage:
    name: str
    limit_s: float  # on the accelerator
    dry_limit_s: float  # in the dry run
    run: Callable[[Context, Path, float], dict]
    describe: str


# --- stages (each runs in its own child process; returns a JSON-able summary) ---------------------------------------


def stage_environment(ctx: Context, folder: Path, limit: float) -> dict:
    import platform

    import torch

    info: dict = {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
        "packages": package_versions(),
        "requirement_problems": requirement_problems(),
    }
    accelerator = torch.accelerator.current_accelerator() if torch.accelerator.is_available() else None
    info["accelerator"] = accelerator.type if accelerator is not None else None
    if accelerator is not None:
        module = getattr(torch, accelerator.type)
        info["device_count"] = torch.accelerator.device_count()
        with contextlib.suppress(AttributeError, RuntimeError):
            info["device_name"] = module.get_device_name(0)
        with contextlib.suppress(AttributeError, RuntimeError):
            properties = module.get_device_properties(0)
            info["total_memory_bytes"] = int(properties.total_memory)
            info["multiprocessors"] = int(getattr(properties, "multi_processor_count", 0)) or None
            info["capability"] = f"{properties.major}.{properties.minor}" if hasattr(properties, "major") else None
    if shutil.which("nvidia-smi"):
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            smi = subprocess.run(["nvidia-smi"], capture_output=True, text=True, timeout=15)
            (folder / "nvidia-smi.txt").write_text(smi.stdout + smi.stderr)
            info["nvidia_smi"] = "nvidia-smi.txt"
    (folder / "environment.json").write_text(json.dumps(info, indent=1))
    print(json.dumps(info, indent=1))
    return info


def stage_device_tests(ctx: Context, folder: Path, limit: float) -> dict:
    import pytest

    junit = folder / "junit.xml"
    code = pytest.main([
        "-q", "-rs", "-m", "device", "-p", "no:cacheprovider", f"--junitxml={junit}",
        str(REPO_ROOT / "tests" / "test_device.py"),
    ])  # fmt: skip
    counts = junit_counts(junit)
    if int(code) not in (0, 5):  # 5: nothing collected
        raise StageFailure(f"pytest exited with {int(code)}: {counts}", counts)
    return counts


def stage_train(ctx: Context, folder: Path, limit: float) -> dict:
    from streamcache_vggt.cli.main import main

    run_dir = folder / "run"
    argv = ["train", "--out", str(run_dir)]
    if ctx.dry_run:  # the same options as on the accelerator, tiny; the step limit ends it before the time budget
        argv += DRY_TRAIN_RECIPE
    else:
        argv += TRAIN_RECIPE + ["--workers", str(max(1, (os.cpu_count() or 2) - 2))]
    argv += ["--cache-dir", str(folder / "clip_cache"), "--time-budget", f"{ctx.train_seconds:g}"] + ctx.train_extra
    sys.argv = ["streamcache-vggt", *argv]  # what train records in command.txt (this is the stage's own process)
    code = main(argv)
    if code != 0:
        raise StageFailure(f"streamcache-vggt train exited with {code}", {})
    return training_summary(run_dir)


def stage_demo_quality(ctx: Context, folder: Path, limit: float) -> dict:
    model_dir = require_model(ctx)
    config = json.loads((model_dir / "config.json").read_text())
    width = int(config["img_size"])
    height = training_height(model_dir) or width * 5 // 7 // 14 * 14
    quality = load_script("demo_quality")
    seeds, frames = ("1", "4") if ctx.dry_run else ("5", "32")
    out = folder / "demo_quality.json"
    code = quality.main(["--model", str(model_dir), "--seeds", seeds, "--frames", frames, "--height", str(height),
                         "--width", str(width), "--path-frames", "40", "--json", str(out)])
    if code != 0:
        raise StageFailure(f"demo_quality.py exited with {code}", {})
    data = json.loads(out.read_text())
    ratio = data["ratio"]
    return {
        "mean": data["mean"], "baseline": data["baseline"], "ratio": ratio, "passed": data["passed"],
        "beats_pose_baselines": ratio["ate"] < 1.0 and ratio["rpe_rot_deg"] < 1.0,
        "meets_issue_11_bar": all(data["passed"].values()),
        "image_size": [height, width],
    }  # fmt: skip


@dataclass(frozen=True)
class ThroughputStage:
    """A throughput.py stage (a class, not a closure: a stage travels to its process by pickle)."""

    modes: str
    compressors: str
    allocation: str

    def __call__(self, ctx: Context, folder: Path, limit: float) -> dict:
        modes, compressors, allocation = self.modes, self.compressors, self.allocation
        throughput = load_script("throughput")
        if ctx.dry_run:  # no compiler on the CPU dry run: "static" runs the compiled step's static-shape cache
            argv = DRY_THROUGHPUT + ["--modes", modes.replace("compiled", "static")]
        else:
            argv = THROUGHPUT + ["--device", ctx.accelerator or "auto", "--modes", modes]
        margin = 5.0 if ctx.dry_run else 25.0  # building the model before the stream, writing the outputs after
        argv += ["--compressors", compressors, "--budget-allocation", allocation, "--out-dir", str(folder),
                 "--time-budget", f"{max(1.0, limit - margin):.0f}"]
        throughput.main(argv)
        (record_path,) = folder.glob("throughput_*.json")
        record = json.loads(record_path.read_text())
        rows = [{key: row.get(key) for key in ("variant", "frames_per_s", "p50_ms", "p90_ms", "frame_10_ms",
                                               "first_frame_ms", "cache_bytes", "stored_tokens", "device_peak_bytes",
                                               "flops_per_frame", "achieved_flops_per_s", "gemm_fraction")}
                for row in record["summary"]]
        return {"frames": record["frames"], "frames_requested": record.get("frames_requested"),
                "gemm_rate": record.get("gemm_rate"), "precisions": record.get("precisions"),
                "timing": record["timing"], "device_name": record["device_name"], "compile": record["compile"],
                "budget_allocation": record["budget_allocation"], "skipped": record["skipped"], "rows": rows,
                "table": (folder / record_path.name.replace(".json", ".md")).name}


#: The fidelity stage's policy comparison (`benchmarks/fidelity.py --policies`): every published policy and the
#: package's own at equal budgets (`policy_choices` names; the presets go through `upstream_cache_config`).
FIDELITY_POLICIES = "none,window,infinitevggt,ovggt,evict,merge,hybrid"


def fidelity_arguments(ctx: Context, model_dir: Path, folder: Path, limit: float) -> list[str]:
    """The `benchmarks/fidelity.py` command line of the fidelity stage (the dry run's: tiny, CPU)."""
    if ctx.dry_run:
        argv = ["--frames", "6", "--paths", "loop", "--budgets", "2", "--device", "cpu", "--threads", "1"]
    else:
        # Frames per sequence from the time left. Unmeasured guess: 0.9 s per frame index for the 3 paths x about 29
        # cache settings (none + 6 methods x 3 budgets + the policy comparison's window / infinitevggt / ovggt /
        # evict / merge x 3 budgets, less the runs it shares with the methods) and their metrics.
        frames = int(min(300, max(40, (limit - 30) / 0.9)))
        argv = ["--frames", str(frames), "--paths", "loop,sweep,return", "--budgets", "2,4,8",
                "--device", ctx.accelerator or "cuda"]
    return argv + ["--model", str(model_dir), "--out", str(folder / "fidelity"), "--sweeps", "none", "--no-recall",
                   "--recon-backend", "numpy", "--policies", FIDELITY_POLICIES]


def stage_fidelity(ctx: Context, folder: Path, limit: float) -> dict:
    model_dir = require_model(ctx)
    fidelity = load_script("fidelity")
    argv = fidelity_arguments(ctx, model_dir, folder, limit)
    code = fidelity.main(argv)
    if code != 0:
        raise StageFailure(f"fidelity.py exited with {code}", {})
    results = folder / "fidelity" / "results.md"
    text = results.read_text() if results.exists() else ""
    policies = text.split("## Memory policies at equal budgets", 1)[1].split("\n## ", 1)[0] if text else ""
    return {"frames": int(argv[1]), "results": "fidelity/results.md", "tables_head": text[:2000] or None,
            "policies_table": policies.strip()[:3000] or None}


STAGES = [
    Stage("environment", 15, 30, stage_environment, "device, versions, packages"),
    Stage("device_tests", 60, 60, stage_device_tests, "pytest -m device tests/test_device.py"),
    Stage("train", 200, 90, stage_train, "streamcache-vggt train for --train-seconds"),
    Stage("demo_quality", 30, 60, stage_demo_quality, "benchmarks/demo_quality.py on held-out rooms"),
    Stage("throughput_eager_dynamic", 55, 30, ThroughputStage("eager", "none,hybrid", "dynamic"),
          "VGGT-1B eager none + hybrid, dynamic allocation"),
    Stage("throughput_eager_uniform", 30, 30, ThroughputStage("eager", "hybrid", "uniform"),
          "VGGT-1B eager hybrid, uniform allocation"),
    Stage("throughput_compiled_uniform", 130, 30, ThroughputStage("compiled", "hybrid", "uniform"),
          "VGGT-1B compiled hybrid, uniform allocation"),
    Stage("fidelity", math.inf, 90, stage_fidelity, "benchmarks/fidelity.py on the trained model"),
    Stage("throughput_compiled_dynamic", 130, 30, ThroughputStage("compiled", "hybrid", "dynamic"),
          "VGGT-1B compiled hybrid, dynamic allocation (what time is left)"),
]
STAGE_NAMES = tuple(stage.name for stage in STAGES)
MIN_STAGE_SECONDS = 10.0
RESERVE_SECONDS = 10.0  # kept back for the final packing


class StageFailure(RuntimeError):
    def __init__(self, message: str, result: dict):
        super().__init__(message)
        self.result = result


# --- helpers -------------------------------------------------------------------------------------------------------


def load_script(name: str):
    """A benchmarks/ script as a module (they import `_common` from their own folder)."""
    import importlib.util

    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    module_name = f"accelerator_run_{name}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    spec = importlib.util.spec_from_file_location(module_name, BENCHMARKS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def require_model(ctx: Context) -> Path:
    model_dir = ctx.model_dir
    if model_dir is None or not (model_dir / "model.safetensors").is_file():
        raise StageFailure("no trained model: the train stage did not produce one", {})
    return model_dir


def training_height(model_dir: Path) -> int | None:
    """The training image height, from the train command recorded in the run folder."""
    command = model_dir / "command.txt"
    if not command.is_file():
        command = model_dir.parent / "command.txt"
    if not command.is_file():
        return None
    words = command.read_text().split()
    heights = [int(words[i + 1]) for i, word in enumerate(words[:-1]) if word == "--image-size"]
    return heights[-1] if heights else None


def latest_model_dir(run_dir: Path) -> Path | None:
    """The final model of a train run, else its newest checkpoint."""
    if (run_dir / "model.safetensors").is_file():
        return run_dir
    checkpoints = sorted(run_dir.glob("checkpoint-*"), key=lambda path: int(path.name.split("-")[-1]))
    for checkpoint in reversed(checkpoints):
        if (checkpoint / "model.safetensors").is_file():
            return checkpoint
    return None


def training_summary(run_dir: Path) -> dict:
    """Steps, the last logged losses against the constant-predictor camera baseline, and the final evaluation."""
    import csv

    summary: dict = {"run_dir": str(run_dir)}
    model_dir = latest_model_dir(run_dir)
    summary["model_dir"] = str(model_dir) if model_dir is not None else None
    metrics = run_dir / "metrics.csv"
    if metrics.is_file():
        rows = [row for row in csv.DictReader(metrics.open()) if row.get("loss")]
        summary["logged_steps"] = int(rows[-1]["step"]) if rows else 0
        last = rows[-5:]
        for key in ("loss", "loss_camera", "loss_camera_constant", "loss_R", "loss_R_constant", "learning_rate"):
            values = [float(row[key]) for row in last if row.get(key)]
            if values:
                summary[f"last_{key}"] = sum(values) / len(values)
        if "last_loss_camera" in summary and "last_loss_camera_constant" in summary:
            summary["camera_loss_below_constant"] = summary["last_loss_camera"] < summary["last_loss_camera_constant"]
    final = run_dir / "final_eval.json"
    if final.is_file():
        summary["final_eval"] = json.loads(final.read_text())
    return summary


def junit_counts(path: Path) -> dict:
    import xml.etree.ElementTree as ElementTree

    if not path.is_file():
        return {"tests": 0, "failures": 0, "errors": 0, "skipped": 0}
    root = ElementTree.parse(path).getroot()
    suite = root if root.tag == "testsuite" else root.find("testsuite")
    assert suite is not None
    counts = {key: int(suite.get(key, 0)) for key in ("tests", "failures", "errors", "skipped")}
    counts["passed"] = counts["tests"] - counts["failures"] - counts["errors"] - counts["skipped"]
    counts["cases"] = [
        {"name": case.get("name"), "time_s": float(case.get("time", 0)),
         "outcome": next((child.tag for child in case if child.tag in ("failure", "error", "skipped")), "passed")}
        for case in suite.iter("testcase")
    ]  # fmt: skip
    return counts


def read_requirements() -> list[str]:
    try:
        import tomllib
    except ImportError:  # Python 3.10
        return []
    with (REPO_ROOT / "pyproject.toml").open("rb") as handle:
        return list(tomllib.load(handle)["project"]["dependencies"])


def package_versions() -> dict[str, str | None]:
    from importlib import metadata

    names = ["torch", "transformers", "huggingface_hub", "accelerate", "safetensors", "numpy", "pillow", "scipy",
             "tokenizers", "triton", "pytest"]
    versions: dict[str, str | None] = {}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def requirement_problems() -> list[str]:
    """Each core requirement of pyproject.toml that is missing or not satisfied here, in words."""
    from importlib import metadata

    try:
        from packaging.requirements import Requirement
    except ImportError:
        return ["cannot check the requirements: the 'packaging' package is missing"]
    problems = []
    for text in read_requirements():
        requirement = Requirement(text)
        try:
            version = metadata.version(requirement.name)
        except metadata.PackageNotFoundError:
            problems.append(f"{requirement.name} is missing (needs {requirement.specifier or 'any version'})")
            continue
        base = version.split("+")[0]
        if requirement.specifier and not requirement.specifier.contains(base, prereleases=True):
            problems.append(f"{requirement.name} {version} does not satisfy {requirement.specifier}")
    return problems


# --- running stages ------------------------------------------------------------------------------------------------


# What the fork server imports before it forks the first stage (a failed import here is only slower, not fatal).
FORK_SERVER_PRELOAD = ["torch", "transformers", "streamcache_vggt", "streamcache_vggt.cli.main",
                       "streamcache_vggt.training"]


def stage_processes() -> multiprocessing.context.BaseContext:
    """Where the stage processes come from: a fork server where the platform has one, else fresh interpreters.

    Not a fork of this process: a child forked after the parent ran an OpenMP region (any torch op on the CPU, as
    pytest does before it calls ``main``) hangs in its own first one (GNU libgomp is not fork-safe), and one forked
    after CUDA was initialised cannot use the device."""
    if str(BENCHMARKS) not in sys.path:  # a child imports this module by name to unpickle its stage
        sys.path.insert(0, str(BENCHMARKS))
    if "forkserver" in multiprocessing.get_all_start_methods():
        processes = multiprocessing.get_context("forkserver")
        processes.set_forkserver_preload(FORK_SERVER_PRELOAD)
        return processes
    return multiprocessing.get_context("spawn")


def _child(stage: Stage, ctx: Context, folder: Path, limit: float) -> None:
    """The stage's process: its own process group (so a timeout kills what it started too), its output in
    ``log.txt``, its summary in ``result.json``; leaves with os._exit so nothing of the parent runs again."""
    code = 1
    try:
        os.setpgid(0, 0)
        log = open(folder / "log.txt", "a", buffering=1)
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        sys.stdout = sys.stderr = log
        os.chdir(REPO_ROOT)
        try:
            result, code = stage.run(ctx, folder, limit), 0
        except StageFailure as failure:
            result = {**failure.result, "error": str(failure)}
            traceback.print_exc()
        except SystemExit as exit_:  # a script's main() ending with sys.exit / argparse errors
            code = exit_.code if isinstance(exit_.code, int) else 1
            result = {"error": f"exited with {exit_.code}"}
        except BaseException as error:  # noqa: BLE001 - everything is reported, nothing escapes the stage
            traceback.print_exc()
            result = {"error": f"{type(error).__name__}: {error}"}
        (folder / "result.json").write_text(json.dumps(result, indent=1, default=str))
        sys.stdout.flush()
    finally:
        os._exit(code)


def run_stage(stage: Stage, ctx: Context, log: Callable[[str], None]) -> dict:
    folder = ctx.work / stage.name
    folder.mkdir(parents=True, exist_ok=True)
    planned = stage.dry_limit_s if ctx.dry_run else stage.limit_s
    limit = min(planned, ctx.remaining() - RESERVE_SECONDS)
    record: dict = {"stage": stage.name, "what": stage.describe, "limit_s": round(limit, 1),
                    "planned_limit_s": planned if math.isfinite(planned) else "the rest"}
    if limit < MIN_STAGE_SECONDS:
        return {**record, "status": "skipped", "reason": f"only {max(0.0, ctx.remaining()):.0f} s left"}
    log(f"stage {stage.name}: started, limit {limit:.0f} s")
    started = time.monotonic()
    process = stage_processes().Process(target=_child, args=(stage, ctx, folder, limit))
    process.start()
    process.join(limit)
    timed_out = process.is_alive()
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(process.pid, signal.SIGKILL)  # the stage and anything it started (loader workers, compilers)
    process.join()
    seconds = time.monotonic() - started
    result_path = folder / "result.json"
    result = json.loads(result_path.read_text()) if result_path.is_file() else None
    if timed_out:
        status = "timed_out"
    elif process.exitcode == 0 and result is not None:
        status = "ok"
    else:
        status = "failed"
    record.update(status=status, seconds=round(seconds, 1), exit_code=process.exitcode, result=result,
                  log="results.tar.gz:" + f"{stage.name}/log.txt", log_tail=tail(folder / "log.txt", 12))
    log(f"stage {stage.name}: {status} in {seconds:.0f} s")
    return record


def tail(path: Path, lines: int) -> list[str]:
    if not path.is_file():
        return []
    return path.read_text(errors="replace").splitlines()[-lines:]


# --- outputs -------------------------------------------------------------------------------------------------------


def atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_bytes(data)
    os.replace(partial, path)


def pack_results(work: Path, destination: Path) -> list[str]:
    """Every small file of the stage folders into one tar.gz; returns what was left out (and why)."""
    left_out = []
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
        for path in sorted(work.rglob("*")):
            if not path.is_file() or "clip_cache" in path.parts:
                continue
            relative = path.relative_to(work)
            if path.suffix in TAR_SKIP_SUFFIXES or "rng_state" in path.name:
                continue
            if path.stat().st_size > TAR_MAX_MEMBER_BYTES:
                left_out.append(f"{relative} ({path.stat().st_size / 2**20:.1f} MiB)")
                continue
            archive.add(path, arcname=str(relative))
    atomic_write(destination, buffer.getvalue())
    return left_out


def export_model(model_dir: Path, destination: Path, max_bytes: int) -> dict:
    """config.json, preprocessor_config.json and model.safetensors (a bf16 copy when float32 exceeds max_bytes)."""
    from safetensors.torch import load_file, save_file

    destination.mkdir(parents=True, exist_ok=True)
    for name in ("config.json", "preprocessor_config.json"):
        if (model_dir / name).is_file():
            atomic_write(destination / name, (model_dir / name).read_bytes())
    weights = model_dir / "model.safetensors"
    info = {"from": str(model_dir), "float32_bytes": weights.stat().st_size, "dtype": "float32"}
    if weights.stat().st_size <= max_bytes:
        atomic_write(destination / "model.safetensors", weights.read_bytes())
    else:
        import torch

        tensors = {key: value.to(torch.bfloat16) if value.is_floating_point() else value
                   for key, value in load_file(weights).items()}
        partial = destination / "model.safetensors.partial"
        save_file(tensors, partial, metadata={"format": "pt"})
        os.replace(partial, destination / "model.safetensors")
        info["dtype"] = "bfloat16 (load with dtype=torch.float32)"
    info["bytes"] = (destination / "model.safetensors").stat().st_size
    return info


def markdown_summary(summary: dict) -> str:
    lines = [
        f"# Accelerator run ({'dry run, CPU' if summary['dry_run'] else summary.get('device') or 'no accelerator'})",
        "",
        f"{summary['elapsed_s']:.0f} s of {summary['total_seconds']:.0f}; {summary['finished']}.",
        "",
        "| stage | status | seconds | limit s | result |",
        "|---|---|---:|---:|---|",
    ]
    for record in summary["stages"]:
        lines.append(f"| {record['stage']} | {record['status']} | {record.get('seconds', '')} | "
                     f"{record.get('limit_s', '')} | {one_line(record)} |")
    for problem in summary.get("problems", []):
        lines.append(f"\n**problem**: {problem}")
    for record in summary["stages"]:
        result = record.get("result") or {}
        if record["stage"].startswith("throughput") and result.get("rows"):
            rate = result.get("gemm_rate") or {}
            lines += ["", f"## {record['stage']} ({result['frames']} of {result['frames_requested']} frames, "
                      f"{result['budget_allocation']} allocation, {result['timing']}, {result['device_name']})", "",
                      f"precision: {result.get('precisions')}; GEMM rate ({rate.get('shape')}): "
                      f"{gflops(rate.get('flops_per_s'))} GFLOP/s.", "",
                      "| variant | frames/s | p50 ms | p90 ms | frame 10 ms | first frame ms | cache MB | "
                      "peak device MB | GFLOP / frame | GFLOP/s | of GEMM rate |",
                      "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
            for row in result["rows"]:
                fraction = row.get("gemm_fraction")
                lines.append(f"| {row['variant']} | {row['frames_per_s']:.3g} | {fmt(row['p50_ms'])} | "
                             f"{fmt(row['p90_ms'])} | {fmt(row['frame_10_ms'])} | {fmt(row['first_frame_ms'])} | "
                             f"{mib(row['cache_bytes'])} | {mib(row['device_peak_bytes'])} | "
                             f"{gflops(row.get('flops_per_frame'))} | {gflops(row.get('achieved_flops_per_s'))} | "
                             f"{'n/a' if fraction is None else f'{100 * fraction:.0f} %'} |")
    if summary.get("model"):
        lines += ["", f"model: {json.dumps(summary['model'])}"]
    return "\n".join(lines) + "\n"


def one_line(record: dict) -> str:
    result = record.get("result") or {}
    if record["status"] == "skipped":
        return record.get("reason", "")
    if result.get("error"):
        return str(result["error"]).replace("|", "/")[:200]
    name = record["stage"]
    if name == "environment":
        return f"{result.get('device_name') or result.get('accelerator') or 'cpu'}, torch {result.get('torch')}, " \
               f"CUDA {result.get('cuda')}, {len(result.get('requirement_problems', []))} requirement problem(s)"
    if name == "device_tests":
        return f"{result.get('passed')} passed, {result.get('failures')} failed, {result.get('errors')} errors, " \
               f"{result.get('skipped')} skipped"
    if name == "train":
        return (f"{result.get('logged_steps')} steps; camera loss {fmt(result.get('last_loss_camera'), 4)} vs "
                f"constant {fmt(result.get('last_loss_camera_constant'), 4)}; rotation part "
                f"{fmt(result.get('last_loss_R'), 4)} vs {fmt(result.get('last_loss_R_constant'), 4)}")
    if name == "demo_quality" and "ratio" in result:
        ratio = result["ratio"]
        return (f"ratios AbsRel {ratio['abs_rel']:.2f}, ATE {ratio['ate']:.2f}, RPE-rot {ratio['rpe_rot_deg']:.2f}; "
                f"beats pose baselines: {result['beats_pose_baselines']}; issue-11 bar: {result['meets_issue_11_bar']}")
    if name.startswith("throughput") and result.get("rows"):
        return "; ".join(f"{row['variant']} {row['frames_per_s']:.3g} frames/s"
                         + (f" ({100 * row['gemm_fraction']:.0f} % of GEMM)" if row.get("gemm_fraction") else "")
                         for row in result["rows"])
    if name == "fidelity":
        return f"{result.get('frames')} frames per sequence; {result.get('results')}"
    return ""


def fmt(value, digits: int = 1) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def gflops(value) -> str:
    return "n/a" if value is None else f"{value / 1e9:,.1f}"


def mib(value) -> str:
    return "n/a" if value is None else f"{value / 2**20:,.1f}"


# --- main ----------------------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, help="results folder (default: $OUT, else outputs/accelerator_run)")
    parser.add_argument("--work-dir", type=Path, help="the stages' working folder (default: a temporary one)")
    parser.add_argument("--dry-run", action="store_true", help="CPU, tiny sizes, a few steps: the same stages")
    parser.add_argument("--total-seconds", type=float, help="wall-time budget of the run (default 540; dry 300)")
    parser.add_argument("--train-seconds", type=float, default=150.0, help="training time budget (accelerator)")
    parser.add_argument("--train-extra", default="", help="options appended to the train command (quoted string)")
    parser.add_argument("--stages", help=f"comma-separated subset of: {', '.join(STAGE_NAMES)}")
    parser.add_argument("--fidelity", choices=("if-pose", "always", "never"),
                        help="when to run the fidelity stage (default: if-pose; the dry run: always)")
    parser.add_argument("--max-file-mib", type=float, default=15.0, help="largest file written to the output folder")
    args = parser.parse_args(argv)
    if args.stages:
        args.stages = [name.strip() for name in args.stages.split(",") if name.strip()]
        unknown = sorted(set(args.stages) - set(STAGE_NAMES))
        if unknown or not args.stages:
            parser.error(f"--stages: unknown stage(s) {', '.join(unknown) or '(none given)'}; known: "
                         f"{', '.join(STAGE_NAMES)}")
    if args.total_seconds is None:
        args.total_seconds = 300.0 if args.dry_run else 540.0
    if not args.total_seconds > 0 or not args.train_seconds > 0:
        parser.error("--total-seconds and --train-seconds must be positive")
    if args.fidelity is None:
        args.fidelity = "always" if args.dry_run else "if-pose"
    return args


def use_this_checkout() -> None:
    """Import the package from this checkout's ``src`` (the accelerator machine has it uninstalled), and make CUDA's
    availability check go through NVML: the process that runs the stages has no reason to initialise CUDA."""
    source = str(REPO_ROOT / "src")
    if (REPO_ROOT / "src" / "streamcache_vggt").is_dir() and source not in sys.path:
        sys.path.insert(0, source)
        os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [source, os.environ.get("PYTHONPATH")]))
    os.environ.setdefault("PYTORCH_NVML_BASED_CUDA_CHECK", "1")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    started = time.monotonic()
    use_this_checkout()
    out = args.out or Path(os.environ.get("OUT") or REPO_ROOT / "outputs" / "accelerator_run")
    out.mkdir(parents=True, exist_ok=True)
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="accelerator_run_"))
    work.mkdir(parents=True, exist_ok=True)
    log_lines: list[str] = []

    def log(message: str) -> None:
        line = f"[{time.monotonic() - started:6.1f} s] {message}"
        print(line, flush=True)
        log_lines.append(line)
        atomic_write(out / "run.log", ("\n".join(log_lines) + "\n").encode())

    summary: dict = {"dry_run": args.dry_run, "total_seconds": args.total_seconds, "train_seconds":
                     args.train_seconds, "work_dir": str(work), "stages": [], "problems": [], "finished": "running"}

    def write_summary() -> None:
        summary["elapsed_s"] = time.monotonic() - started
        left_out = pack_results(work, out / "results.tar.gz")
        if left_out:
            summary["left_out_of_results"] = left_out
        atomic_write(out / "summary.json", json.dumps(summary, indent=1, default=str).encode())
        atomic_write(out / "summary.md", markdown_summary(summary).encode())

    log(f"accelerator run{' (dry run)' if args.dry_run else ''}: out {out}, work {work}, "
        f"{args.total_seconds:.0f} s in all")
    summary["problems"] += requirement_problems()
    try:  # fail in seconds, with a clear message, when the package does not import (the stages import it again)
        import torch  # noqa: F401
        import transformers  # noqa: F401

        import streamcache_vggt  # noqa: F401
        from streamcache_vggt.cli import main as _cli  # noqa: F401
        from streamcache_vggt.training import StreamVGGTTrainer  # noqa: F401
    except Exception as error:  # noqa: BLE001 - reported in the summary, then the run stops
        summary["problems"].append(f"cannot import the package: {type(error).__name__}: {error} (supported "
                                   "versions: README)")
        summary["finished"] = "stopped: the package does not import"
        log(summary["problems"][-1])
        write_summary()
        print(markdown_summary(summary))
        return 2
    for problem in summary["problems"]:
        log(f"requirement: {problem}")

    ctx = Context(dry_run=args.dry_run, work=work, train_seconds=args.train_seconds,
                  train_extra=shlex.split(args.train_extra), fidelity=args.fidelity,
                  deadline=started + args.total_seconds)
    selected = [stage for stage in STAGES if args.stages is None or stage.name in args.stages]
    for stage in selected:
        if stage.name == "fidelity":
            verdict = (ctx.results.get("demo_quality", {}).get("result") or {}).get("beats_pose_baselines")
            if args.fidelity == "never" or (args.fidelity == "if-pose" and not verdict):
                reason = "--fidelity never" if args.fidelity == "never" else (
                    "the trained model does not beat the pose baselines" if verdict is False
                    else "no demo_quality verdict")
                summary["stages"].append({"stage": stage.name, "status": "skipped", "reason": reason})
                write_summary()
                continue
        record = run_stage(stage, ctx, log)
        ctx.results[stage.name] = record
        summary["stages"].append(record)
        if stage.name == "environment" and record["status"] == "ok":
            ctx.accelerator = record["result"].get("accelerator")
            summary["device"] = record["result"].get("device_name") or ctx.accelerator
            if ctx.accelerator is None and not args.dry_run:
                summary["problems"].append("no accelerator found (torch.accelerator): use --dry-run on a CPU")
                write_summary()
                break
        if stage.name == "train" and ctx.model_dir is not None:
            summary["model"] = export_model(ctx.model_dir, out / "model", int(args.max_file_mib * 2**20))
        elif stage.name == "train":  # killed or failed: the newest checkpoint, if any
            fallback = latest_model_dir(work / "train" / "run")
            if fallback is not None:
                record["result"] = {**(record.get("result") or {}), "model_dir": str(fallback)}
                summary["model"] = export_model(fallback, out / "model", int(args.max_file_mib * 2**20))
        write_summary()
    statuses = [record["status"] for record in summary["stages"]]
    summary["finished"] = (f"finished: {statuses.count('ok')} ok, {statuses.count('failed')} failed, "
                           f"{statuses.count('timed_out')} timed out, {statuses.count('skipped')} skipped")
    write_summary()
    log(summary["finished"])
    print(markdown_summary(summary))
    return 0 if not summary["problems"] and all(status in ("ok", "skipped") for status in statuses) else 1


if __name__ == "__main__":
    sys.exit(main())
