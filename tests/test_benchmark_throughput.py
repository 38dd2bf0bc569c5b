"""CI-sized smoke test of benchmarks/throughput.py (tiny, 3 frames): it runs and writes a consistent table, plot and
per-frame record. No timing is asserted."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from PIL import Image

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "throughput.py"


def run_benchmark(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=600, check=False
    )


def test_tiny_three_frames_writes_table_plot_and_json(tmp_path):
    budget = 4 * 200  # 4 global layers x 200 tokens (>= frame 0 + anchors + one 85-token frame, < 3 frames)
    result = run_benchmark(
        "--size",
        "tiny",
        "--frames",
        "3",
        "--warmup",
        "1",
        "--modes",
        "eager",
        "--compressors",
        "none,hybrid",
        "--budget",
        str(budget),
        "--device",
        "cpu",
        "--threads",
        "1",
        "--out-dir",
        str(tmp_path),
    )
    assert result.returncode == 0, result.stderr
    record = json.loads((tmp_path / "throughput_tiny.json").read_text())
    assert record["resolution"] == "140x112" and record["tokens_per_frame"] == 85 and record["budget"] == budget
    assert record["device"] == "cpu" and record["timing"] == "wall clock" and record["compile"] is None
    assert [row["variant"] for row in record["summary"]] == ["eager / none", "eager / hybrid"]
    unbounded, bounded = (record["per_frame"][name] for name in ("eager / none", "eager / hybrid"))
    assert unbounded["stored_tokens"] == [4 * 85, 8 * 85, 12 * 85]  # every token of every layer is kept
    assert all(tokens <= budget for tokens in bounded["stored_tokens"]) and bounded["stored_tokens"][-1] < 12 * 85
    for row in record["summary"]:
        assert row["frames_per_s"] > 0 and 0 < row["p50_ms"] <= row["p90_ms"] <= row["p99_ms"] <= row["max_ms"]
        assert row["frame_10_ms"] is None  # three frames do not reach frame 10
        assert row["cache_bytes"] > 0 and row["device_peak_bytes"] is None
    assert record["process_peak_rss_bytes"] > 0
    table = (tmp_path / "throughput_tiny.md").read_text()
    assert "| eager / hybrid |" in table and "| eager / none |" in table
    assert Image.open(tmp_path / "throughput_tiny.png").size == (960, 540)
    assert "wrote" in result.stdout and "| variant | frames/s |" in result.stdout


def test_bad_arguments_are_one_error_line():
    result = run_benchmark("--resolution", "518by392")
    assert result.returncode == 2
    assert "error: argument --resolution: expected WIDTHxHEIGHT" in result.stderr


def test_a_configuration_error_is_reported_without_a_traceback(tmp_path):
    result = run_benchmark(
        "--frames",
        "1",
        "--modes",
        "eager",
        "--compressors",
        "hybrid",
        "--budget",
        "10",
        "--device",
        "cpu",
        "--out-dir",
        str(tmp_path),
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("throughput.py: error: cache budget 10 is too small")


def test_static_mode_runs_the_static_shape_cache_eagerly_and_compiled_none_is_skipped(tmp_path):
    budget = 4 * 200
    result = run_benchmark(
        "--size", "tiny", "--frames", "3", "--warmup", "1", "--modes", "eager,static", "--compressors", "none,evict",
        "--budget", str(budget), "--budget-allocation", "uniform", "--device", "cpu", "--threads", "1",
        "--out-dir", str(tmp_path),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    record = json.loads((tmp_path / "throughput_tiny.json").read_text())
    assert [row["variant"] for row in record["summary"]] == ["eager / none", "eager / evict", "static / evict"]
    assert record["skipped"] == ["static / none: not run (static needs a bounded cache)"]
    assert record["budget_allocation"] == "uniform"
    eager, static = (record["per_frame"][name] for name in ("eager / evict", "static / evict"))
    assert static["stored_tokens"] == eager["stored_tokens"]  # the same tokens kept
    # Static shapes reserve their final capacity on frame 1; eager buffers grow toward it (issue 21: reserve what
    # is used), so eager bytes start below and never pass the static reservation.
    assert len(set(static["cache_bytes"])) == 1
    assert eager["cache_bytes"] == sorted(eager["cache_bytes"]) and eager["cache_bytes"][0] < static["cache_bytes"][0]
    assert max(eager["cache_bytes"]) <= static["cache_bytes"][0]
    assert "static / none: not run" in (tmp_path / "throughput_tiny.md").read_text()


def test_time_budget_stops_every_variant_after_the_same_frame(tmp_path, single_thread, monkeypatch):
    import importlib.util

    spec = importlib.util.spec_from_file_location("throughput_benchmark", SCRIPT)
    throughput = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, throughput)  # its dataclasses look their module up
    spec.loader.exec_module(throughput)
    args = throughput.parse_args([
        "--size", "tiny", "--frames", "100000", "--warmup", "1", "--modes", "eager", "--compressors", "none,hybrid",
        "--budget", "800", "--device", "cpu", "--threads", "1", "--time-budget", "0.5", "--out-dir", str(tmp_path),
    ])  # fmt: skip
    record = throughput.run(args)
    done = record["frames"]
    assert 2 <= done < 100000 and record["frames_requested"] == 100000 and record["time_budget_s"] == 0.5
    assert all(len(values["latency_ms"]) == done for values in record["per_frame"].values())
    assert f"stopped by --time-budget 0.5 s after {done} of 100000 frames." in throughput.markdown(record)
