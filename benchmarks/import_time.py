"""Import cost of ``import streamcache_vggt`` and ``streamcache-vggt --help``, against transformers' modeling code.

Each command runs ``--repeats`` times in a fresh interpreter, the commands interleaved (round robin) so that machine
load hits them alike; the table gives the median and minimum wall time of the whole process (interpreter start-up
included), its peak RSS, and the ratio of medians to ``import transformers.modeling_utils`` measured in the same
run. ``--baseline-src DIR`` adds the same two package rows for another checkout's ``src`` folder (e.g. an older
commit exported with ``git archive``), imported through ``PYTHONPATH``.

    python benchmarks/import_time.py --repeats 7 --baseline-src /tmp/base/src
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

REPORT_RSS = "import resource, sys; sys.stdout.write(str(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))"
HELP = "from streamcache_vggt.cli.main import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"


def commands(baseline_src: str | None) -> dict[str, tuple[str, dict[str, str]]]:
    """Row label -> (``python -c`` script, extra environment)."""
    table = {
        "import transformers.modeling_utils": ("import transformers.modeling_utils", {}),
        "import streamcache_vggt": ("import streamcache_vggt", {}),
        "streamcache-vggt --help": (HELP, {}),
    }
    if baseline_src:
        env = {"PYTHONPATH": os.pathsep.join([baseline_src, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
        table["import streamcache_vggt (baseline)"] = ("import streamcache_vggt", env)
        table["streamcache-vggt --help (baseline)"] = (HELP, env)
    return table


def run_once(script: str, extra_env: dict[str, str]) -> tuple[float, int]:
    """Wall seconds of one fresh interpreter running ``script``, and its peak RSS in bytes."""
    env = {**os.environ, **extra_env}
    start = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-c", f"{script}\n{REPORT_RSS}"], env=env, capture_output=True, text=True, check=True
    )
    elapsed = time.perf_counter() - start
    peak_kib = int(result.stdout.strip().splitlines()[-1])
    return elapsed, peak_kib * 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--baseline-src", help="another checkout's src folder to compare with")
    args = parser.parse_args()
    table = commands(args.baseline_src)
    times: dict[str, list[float]] = {label: [] for label in table}
    peaks: dict[str, list[int]] = {label: [] for label in table}
    for _ in range(args.repeats):
        for label, (script, env) in table.items():
            elapsed, peak = run_once(script, env)
            times[label].append(elapsed)
            peaks[label].append(peak)
    reference = statistics.median(times["import transformers.modeling_utils"])
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{args.repeats} fresh processes per row, interleaved; load average {load:.1f}, {os.cpu_count()} CPUs\n")
    print("| command | median s | min s | peak RSS MB | median / modeling_utils |")
    print("|---|---:|---:|---:|---:|")
    for label in table:
        median = statistics.median(times[label])
        print(
            f"| `{label}` | {median:.2f} | {min(times[label]):.2f} | {statistics.median(peaks[label]) / 2**20:.0f} "
            f"| {median / reference:.2f} |"
        )


if __name__ == "__main__":
    main()
