"""Import cost of ``import streamcache_vggt`` and ``streamcache-vggt --help``, against ``import torch, transformers``.

Each command runs ``--repeats`` times in a fresh interpreter, the commands interleaved (round robin) so that machine
load hits them alike; the table gives the median and minimum wall time of the whole process (interpreter start-up
included), its median CPU time (user + system, steadier than the wall clock on a busy machine), its peak RSS, and
the ratio of CPU medians to ``import torch, transformers`` measured in the same run (issue 21 asks for <= 1.3).
``--baseline-src DIR`` adds the same two package rows for another checkout's ``src`` folder (e.g. an older commit
exported with ``git archive``), imported through ``PYTHONPATH``.

    python benchmarks/import_time.py --repeats 7 --baseline-src /tmp/base/src
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

REPORT_USAGE = (
    "import resource, sys; usage = resource.getrusage(resource.RUSAGE_SELF); "
    "sys.stdout.write(f'{usage.ru_maxrss} {usage.ru_utime + usage.ru_stime}')"
)
REFERENCE = "import torch, transformers"
HELP = "from streamcache_vggt.cli.main import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"


def commands(baseline_src: str | None) -> dict[str, tuple[str, dict[str, str]]]:
    """Row label -> (``python -c`` script, extra environment)."""
    table = {
        REFERENCE: (REFERENCE, {}),
        "import transformers.modeling_utils": ("import transformers.modeling_utils", {}),
        "import streamcache_vggt": ("import streamcache_vggt", {}),
        "streamcache-vggt --help": (HELP, {}),
    }
    if baseline_src:
        env = {"PYTHONPATH": os.pathsep.join([baseline_src, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
        table["import streamcache_vggt (baseline)"] = ("import streamcache_vggt", env)
        table["streamcache-vggt --help (baseline)"] = (HELP, env)
    return table


def run_once(script: str, extra_env: dict[str, str]) -> tuple[float, float, int]:
    """Wall seconds and CPU seconds of one fresh interpreter running ``script``, and its peak RSS in bytes."""
    env = {**os.environ, **extra_env}
    start = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-c", f"{script}\n{REPORT_USAGE}"], env=env, capture_output=True, text=True, check=True
    )
    elapsed = time.perf_counter() - start
    peak_kib, cpu = result.stdout.strip().splitlines()[-1].split()
    return elapsed, float(cpu), int(peak_kib) * 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--baseline-src", help="another checkout's src folder to compare with")
    args = parser.parse_args()
    table = commands(args.baseline_src)
    times: dict[str, list[float]] = {label: [] for label in table}
    cpu_times: dict[str, list[float]] = {label: [] for label in table}
    peaks: dict[str, list[int]] = {label: [] for label in table}
    for _ in range(args.repeats):
        for label, (script, env) in table.items():
            elapsed, cpu, peak = run_once(script, env)
            times[label].append(elapsed)
            cpu_times[label].append(cpu)
            peaks[label].append(peak)
    reference = statistics.median(cpu_times[REFERENCE])
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{args.repeats} fresh processes per row, interleaved; load average {load:.1f}, {os.cpu_count()} CPUs\n")
    print("| command | median s | min s | CPU median s | peak RSS MB | CPU / `import torch, transformers` |")
    print("|---|---:|---:|---:|---:|---:|")
    for label in table:
        cpu = statistics.median(cpu_times[label])
        print(
            f"| `{label}` | {statistics.median(times[label]):.2f} | {min(times[label]):.2f} | {cpu:.2f} "
            f"| {statistics.median(peaks[label]) / 2**20:.0f} | {cpu / reference:.2f} |"
        )


if __name__ == "__main__":
    main()
