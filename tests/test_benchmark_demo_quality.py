"""benchmarks/demo_quality.py on a CI-sized run (1 held-out room, 4 frames): the table and JSON are consistent, the
seed block is selectable (checkpoint selection uses rooms disjoint from the reported ones) and stays held out."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "demo_quality.py"


def load_benchmark():
    spec = importlib.util.spec_from_file_location("demo_quality", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_demo_quality_seed_block_and_report(tmp_path, capsys):
    benchmark = load_benchmark()
    out = tmp_path / "quality.json"
    assert benchmark.main(["--seeds", "1", "--frames", "4", "--first-seed", "1003000", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert [row["seed"] for row in data["rows"]] == [1003000]
    for key in ("abs_rel", "ate", "rpe_rot_deg"):
        assert data["ratio"][key] == data["mean"][key] / data["baseline"][key]
        assert data["passed"][key] == (data["ratio"][key] <= benchmark.BAR)
    assert " 1003000 | " in capsys.readouterr().out


def test_demo_quality_refuses_training_seeds(capsys):
    assert load_benchmark().main(["--seeds", "1", "--first-seed", "999999"]) == 2
    assert capsys.readouterr().err.startswith("error: --first-seed must be >= 1000000")
