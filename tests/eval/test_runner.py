"""End-to-end tests of the benchmark runner (`streamcache_vggt.eval.run`, `streamcache-vggt eval`).

Synthetic sequences are written in the 7-Scenes layout and evaluated with the tiny parity-fixture model: single
process (JSON + Markdown, finite metrics, one row per sequence, resume), and under
`accelerate launch --num_processes 2 --cpu`, which must give the same metric table.

Bitwise-equal tables need equal thread counts: the L1 (IRLS) depth scale and summation order in the model depend
on how reductions are split over threads, so every run here uses one intra-op thread.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from streamcache_vggt.cli.main import main as cli_main
from streamcache_vggt.eval.registry import build_dataset, get_dataset_class
from streamcache_vggt.eval.report import TABLE_COLUMNS
from streamcache_vggt.eval.results import sequence_file_name
from streamcache_vggt.eval.run import EvaluationConfig, run_evaluation
from streamcache_vggt.eval.scene_renderer import make_sequence, write_7scenes_layout
from streamcache_vggt.eval.sequence import model_input_size

# Three 7-Scenes test-split sequences, so the loader's default split finds them.
SEQUENCES = (("chess", "seq-03"), ("fire", "seq-03"), ("heads", "seq-01"))
NUM_FRAMES = 5
# 64x48 frames with the field of view of 7-Scenes' fixed intrinsics (fx = 525 at 640 px), so the loader's
# intrinsics are exact; the runner crop-resizes them to the tiny model's 56x42.
FOV_DEG = float(np.degrees(2 * np.arctan(320 / 525)))
METRIC_HEADERS = [header for columns in TABLE_COLUMNS.values() for _, header in columns]


@pytest.fixture(scope="module")
def model_dir(tiny_model, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("tiny_model")
    tiny_model.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("seven_scenes")
    for seed, (scene, sequence) in enumerate(SEQUENCES):
        data = make_sequence(num_frames=NUM_FRAMES, height=48, width=64, seed=10 + seed, fov_deg=FOV_DEG)
        write_7scenes_layout(data, root, scene=scene, sequence_name=sequence)
    return root


def _config(root: Path, model: Path, out: Path, **overrides) -> EvaluationConfig:
    values = dict(
        dataset="7scenes",
        root=str(root),
        model=str(model),
        out_dir=str(out),
        compressor="none",  # the fixture model's default "hybrid" compressor is not available in every build
        stride=1,
        frames=NUM_FRAMES,
        crop_size="full",  # the 224 crop does not fit 56x42 frames
        metrics=("recon", "depth", "pose"),  # 7-Scenes reports recon only; the synthetic data supports all three
    )
    values.update(overrides)
    return EvaluationConfig(**values)


@pytest.fixture(scope="module")
def single_run(single_thread, dataset_root, model_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("single") / "out"
    config = _config(dataset_root, model_dir, out)
    return config, run_evaluation(config)


def parse_table(text: str) -> tuple[list[str], dict[str, list[str]]]:
    """Markdown table -> (headers, {first cell: cells})."""
    rows = [line for line in text.splitlines() if line.startswith("|")]
    split = [[cell.strip() for cell in row.strip("|").split("|")] for row in rows]
    headers, body = split[0], split[2:]
    return headers, {cells[0]: cells for cells in body}


def metric_columns(text: str) -> dict[str, dict[str, str]]:
    headers, rows = parse_table(text)
    keep = [index for index, header in enumerate(headers) if header in METRIC_HEADERS or header == "Frames"]
    return {name: {headers[index]: cells[index] for index in keep} for name, cells in rows.items()}


# ----------------------------------------------------------------------------------------------------------------
# single process
# ----------------------------------------------------------------------------------------------------------------


def test_single_process_writes_json_and_table(single_run):
    config, result = single_run
    out = Path(config.out_dir)
    names = [f"{scene}/{sequence}" for scene, sequence in SEQUENCES]
    assert result.evaluated == names and not result.skipped and not result.failed

    for name in names:
        record = json.loads((out / "sequences" / sequence_file_name(name)).read_text())
        assert record["sequence"] == name and record["num_frames"] == NUM_FRAMES
        assert record["input_size"] == record["gt_size"] == [42, 56]
        for group, columns in TABLE_COLUMNS.items():
            for key, _ in columns:
                value = record["metrics"][group][key]
                assert math.isfinite(value), (name, group, key, value)
        assert record["peak_cache_bytes"] > 0 and record["fps"] > 0
        assert record["signature"]["cache"]["compressor"] == "none"
        assert record["signature"]["dataset"]["stride"] == 1
        assert record["signature"]["evaluation"]["crop_size"] is None

    summary = json.loads((out / "results.json").read_text())
    assert list(summary["sequences"]) == names
    mean_acc = np.mean([summary["sequences"][name]["recon"]["acc"] for name in names])
    assert summary["mean"]["recon"]["acc"] == pytest.approx(mean_acc)  # reconstruction: unweighted mean
    assert not summary["failed"] and not summary["missing"]

    table = (out / "results.md").read_text()
    assert table == result.table
    headers, rows = parse_table(table)
    assert headers[:2] == ["Sequence", "Frames"] and headers[-2:] == ["Peak cache (MiB)", "FPS"]
    assert [header for header in headers if header in METRIC_HEADERS] == METRIC_HEADERS  # recon, depth, pose
    assert list(rows) == names + ["**Mean**"]  # one row per sequence, in protocol order, then the mean
    for cells in rows.values():
        assert all(math.isfinite(float(cell)) for cell in cells[1:])


def test_resume_skips_finished_sequences(single_run, tmp_path):
    config, first = single_run
    out = tmp_path / "out"
    shutil.copytree(config.out_dir, out)
    resumed_config = _config(Path(config.root), Path(config.model), out)
    before = {path.name: path.read_text() for path in (out / "sequences").iterdir()}

    resumed = run_evaluation(resumed_config)
    assert resumed.evaluated == [] and resumed.skipped == first.evaluated
    assert {path.name: path.read_text() for path in (out / "sequences").iterdir()} == before
    assert metric_columns(resumed.table) == metric_columns(first.table)

    # A lost result is the only one evaluated again, and gives the same numbers.
    (out / "sequences" / sequence_file_name("fire/seq-03")).unlink()
    partial = run_evaluation(resumed_config)
    assert partial.evaluated == ["fire/seq-03"] and len(partial.skipped) == 2
    assert metric_columns(partial.table) == metric_columns(first.table)


def test_resume_refuses_results_of_other_settings(single_run, tmp_path):
    config, _ = single_run
    out = tmp_path / "out"
    shutil.copytree(config.out_dir, out)
    with pytest.raises(ValueError, match="other settings"):
        run_evaluation(_config(Path(config.root), Path(config.model), out, icp_threshold=0.2))
    rerun = run_evaluation(_config(Path(config.root), Path(config.model), out, icp_threshold=0.2, overwrite=True))
    assert len(rerun.evaluated) == len(SEQUENCES) and not rerun.skipped


# ----------------------------------------------------------------------------------------------------------------
# accelerate launch, 2 CPU processes
# ----------------------------------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _cli_eval_command(config: EvaluationConfig, out: Path) -> list[str]:
    return [
        "-m", "streamcache_vggt.cli.main", "eval",
        "--dataset", "7scenes", "--root", config.root, "--model", config.model, "--out", str(out),
        "--compressor", "none", "--stride", "1", "--frames", str(NUM_FRAMES), "--crop-size", "full",
        "--metrics", "recon,depth,pose",
    ]  # fmt: skip


def _run(command: list[str]) -> None:
    # One intra-op thread in every process, so single- and multi-process runs reduce in the same order.
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", ACCELERATE_USE_CPU="true", CUDA_VISIBLE_DEVICES="")
    completed = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-3000:]


def _metric_values(out: Path) -> dict[str, dict[str, float]]:
    values = {}
    for path in sorted((out / "sequences").iterdir()):
        record = json.loads(path.read_text())
        values[record["sequence"]] = {
            f"{group}/{key}": record["metrics"][group][key]
            for group, columns in TABLE_COLUMNS.items()
            for key, _ in columns
        }
    return values


def test_accelerate_two_processes_match_single_process(single_run, tmp_path):
    config, in_process = single_run
    single_out, multi_out = tmp_path / "single", tmp_path / "multi"
    _run([sys.executable] + _cli_eval_command(config, single_out))
    _run(
        [
            sys.executable, "-m", "accelerate.commands.launch",
            # `--cpu --num_processes 2` would start a single process (accelerate's multi-CPU path needs mpirun);
            # `--multi_gpu` runs torchrun, and the runner forms a gloo CPU group since no accelerator is visible.
            "--multi_gpu", "--num_processes", "2", "--num_machines", "1", "--mixed_precision", "no",
            "--dynamo_backend", "no", "--main_process_port", str(_free_port()),
        ]  # fmt: skip
        + _cli_eval_command(config, multi_out)
    )

    records = [json.loads(path.read_text()) for path in (multi_out / "sequences").iterdir()]
    assert {record["process_index"] for record in records} == {0, 1}  # really sharded over two processes
    assert "processes: 2" in (multi_out / "results.md").read_text()
    # Same environment, one or two processes: identical metric columns and bitwise-equal metric values.
    single_table, multi_table = (single_out / "results.md").read_text(), (multi_out / "results.md").read_text()
    assert metric_columns(multi_table) == metric_columns(single_table)
    assert _metric_values(multi_out) == _metric_values(single_out)
    signatures = {json.dumps(json.loads(path.read_text())["signature"]) for path in (multi_out / "sequences").iterdir()}
    assert len(signatures) == 1

    # Against the in-process run: pytest's process settings (deterministic algorithms) may move a last float bit.
    reference = _metric_values(Path(config.out_dir))
    for name, values in _metric_values(multi_out).items():
        assert values == pytest.approx(reference[name], rel=1e-6, abs=1e-6), name
    assert list(metric_columns(multi_table)) == list(metric_columns(in_process.table))


# ----------------------------------------------------------------------------------------------------------------
# the synthetic dataset, the CLI and the helpers
# ----------------------------------------------------------------------------------------------------------------


def test_cli_synthetic_dataset_all_metric_groups(single_thread, model_dir, tmp_path, capsys):
    out = tmp_path / "out"
    argv = [
        "eval", "--dataset", "synthetic", "--model", str(model_dir), "--out", str(out), "--compressor", "none",
        "--dataset-option", "num_sequences=2", "--dataset-option", "num_frames=4",
    ]  # fmt: skip
    assert cli_main(argv) == 0
    printed = capsys.readouterr().out
    assert "2 evaluated, 0 skipped, 0 failed" in printed
    headers, rows = parse_table((out / "results.md").read_text())
    assert [header for header in headers if header in METRIC_HEADERS] == METRIC_HEADERS  # recon, depth, pose
    assert list(rows) == ["seq-000", "seq-001", "**Mean**"]
    summary = json.loads((out / "results.json").read_text())
    depth = [json.loads((out / "sequences" / f"seq-00{i}.json").read_text())["metrics"]["depth"] for i in range(2)]
    for metrics in summary["sequences"].values():
        assert math.isfinite(metrics["depth"]["Abs Rel"]) and math.isfinite(metrics["pose"]["ATE"])
    # Video depth averages weight sequences by their valid-pixel counts.
    expected = np.average([d["Abs Rel"] for d in depth], weights=[d["valid_pixels"] for d in depth])
    assert summary["mean"]["depth"]["Abs Rel"] == pytest.approx(expected)
    assert cli_main(argv) == 0 and "0 evaluated, 2 skipped" in capsys.readouterr().out


def test_cli_reports_user_errors(model_dir, tmp_path, capsys):
    assert cli_main(["eval", "--dataset", "7scenes", "--model", str(model_dir), "--out", str(tmp_path)]) == 2
    assert "needs `root`" in capsys.readouterr().err
    assert cli_main(["eval", "--dataset", "nope", "--root", str(tmp_path), "--model", str(model_dir)]) == 2
    assert "Unknown dataset 'nope'" in capsys.readouterr().err


def test_synthetic_dataset_is_registered_and_deterministic():
    assert get_dataset_class("synthetic").name == "synthetic"
    first = build_dataset("synthetic", None, num_sequences=2, num_frames=4, stride=2)
    second = build_dataset("synthetic", None, num_sequences=2, num_frames=4, stride=2)
    assert first.sequence_names() == ["seq-000", "seq-001"]
    a, b = first.load_sequence("seq-001"), second.load_sequence("seq-001")
    assert len(a) == 2 and np.array_equal(a.images, b.images) and np.array_equal(a.depths, b.depths)
    assert not np.array_equal(a.images, first.load_sequence("seq-000").images)
    with pytest.raises(ValueError, match="num_sequences"):
        build_dataset("synthetic", None, num_sequences=0)


def test_config_validation_and_helpers():
    assert model_input_size(480, 640, 518, 14) == (378, 518)  # the video-depth protocol's 640x480 -> 518x378
    assert model_input_size(392, 518, 518, 14) == (392, 518)  # crop-resized recon frames are fed unchanged
    assert sequence_file_name("chess/seq-03") == "chess__seq-03.json"
    with pytest.raises(ValueError, match="metric groups"):
        EvaluationConfig(dataset="synthetic", metrics=("recon", "flow"))
    with pytest.raises(ValueError, match="crop_size"):
        EvaluationConfig(dataset="synthetic", crop_size=0)
    with pytest.raises(ValueError, match="dtype"):
        EvaluationConfig(dataset="synthetic", dtype="float8")
    with pytest.raises(ValueError, match="own option"):
        EvaluationConfig(dataset="synthetic", cache_options={"budget": 10})


def test_mismatched_options_raise(single_thread, tiny_model, dataset_root, tmp_path):
    with pytest.raises(ValueError, match="no frame stride option"):
        run_evaluation(EvaluationConfig(dataset="kitti", root=str(dataset_root), stride=2), model=tiny_model)
    with pytest.raises(ValueError, match="does not fit"):  # 224 crop on 56x42 frames: refused before streaming
        run_evaluation(_config(dataset_root, Path("unused"), tmp_path / "a", crop_size=None), model=tiny_model)


def test_failing_sequence_is_reported_not_written(single_thread, model_dir, tmp_path, capsys):
    out = tmp_path / "out"
    argv = [
        "eval", "--dataset", "synthetic", "--model", str(model_dir), "--out", str(out), "--compressor", "none",
        "--dataset-option", "num_sequences=1", "--dataset-option", "num_frames=2", "--metrics", "pose",
    ]  # fmt: skip
    assert cli_main(argv) == 1  # two frames are too few for ATE / RPE
    captured = capsys.readouterr()
    assert "seq-000 failed" in captured.err and "at least 3" in captured.err
    assert not (out / "sequences" / "seq-000.json").exists()  # so that the next run retries it
    summary = json.loads((out / "results.json").read_text())
    assert list(summary["failed"]) == ["seq-000"] and summary["missing"] == ["seq-000"]
    assert "failed (not in the table)" in (out / "results.md").read_text()
