"""CI-sized run of benchmarks/training_memory.py (the `test` preset, 2 frames of 28x42): both modes run in their
own processes, the checkpointed step reproduces the plain step's loss and gradients, and the JSON is consistent.
No memory saving is asserted at this size (the interpreter's own RSS noise is of the same order)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "training_memory.py"


def test_training_memory_benchmark_runs_both_modes(tmp_path):
    out = tmp_path / "memory.json"
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--preset", "test", "--image-size", "28", "42", "--frames", "2", "--batch", "1",
         "--json", str(out)],
        capture_output=True, text=True, timeout=600, check=False,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "same gradients: True" in result.stdout
    data = json.loads(out.read_text())
    off, on = data["results"]["off"], data["results"]["on"]
    assert (off["mode"], on["mode"]) == ("off", "on")
    assert off["loss"] == on["loss"] and off["loss"] > 0
    assert abs(off["grad_norm"] - on["grad_norm"]) <= 1e-4 * off["grad_norm"]
    for row in (off, on):
        assert row["peak_rss"] >= row["baseline_rss"] > 0 and row["step_bytes"] == row["peak_rss"] - row["baseline_rss"]
