"""``streamcache-vggt reconstruct`` over many videos, sharded over the processes of ``accelerate launch``.

Several inputs are a list on the command line, a folder of video files, or a text file of paths / URLs (one a line,
``#`` comments; relative paths are relative to the text file). Video ``i`` of the list goes to process
``i % num_processes``; each process streams its share one video at a time on its device, each video into its own
folder ``OUT/<name>`` (the file stem, made unique) with its own resume state, exactly as ``reconstruct VIDEO --out
OUT/<name>`` would. A video that fails is recorded with the reason and the others go on. At the end process 0 writes
``OUT/summary.json`` and ``OUT/summary.md``: per video its process, frames, time, peak cache and status.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..frame_sources import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, natural_sort_key
from .arguments import printable

if TYPE_CHECKING:
    from ..exports.run import RunOutcome

#: Reconstructs one input (``reconstruct._run``): its exit status and its run's outcome (frames, time, peak cache).
RunOne = Callable[[argparse.Namespace], "tuple[int, RunOutcome]"]

SUMMARY_JSON = "summary.json"
SUMMARY_MARKDOWN = "summary.md"
#: The files a many-input run writes at the top of --out (the summary and its temporary file): no input's folder.
SUMMARY_FILES = (SUMMARY_JSON, SUMMARY_JSON + ".tmp", SUMMARY_MARKDOWN)
LIST_SUFFIX = ".txt"
EXIT_INTERRUPTED = 130


def _video_files(folder: Path) -> list[Path]:
    return sorted(
        (path for path in folder.iterdir() if path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS),
        key=lambda path: natural_sort_key(path.name),
    )


def _has_images(folder: Path) -> bool:
    return any(path.is_file() and path.suffix.lower() in IMAGE_EXTENSIONS for path in folder.iterdir())


def _read_list(path: Path) -> list[str]:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"Cannot read the list of inputs {str(path)!r}: {error}") from None
    entries = []
    for line in lines:
        entry = line.strip()
        if not entry or entry.startswith("#"):
            continue
        if "://" not in entry and entry != "-" and not os.path.isabs(entry):
            entry = str(path.parent / entry)  # relative to the list, not to the current folder
        entries.append(entry)
    if not entries:
        raise ValueError(f"The list of inputs {str(path)!r} names no input (one path or URL a line)")
    return entries


def expand_inputs(specs: list[str]) -> list[str] | None:
    """The inputs of a many-video run, in order; ``None`` when ``specs`` is one ordinary input.

    One spec is many videos when it is a text file (a list of paths / URLs) or a folder holding video files and no
    images (a folder of images stays one input: its frames).
    """
    if len(specs) > 1:
        expanded: list[str] = []
        for spec in specs:
            expanded.extend(expand_inputs([spec]) or [spec])
        return expanded
    spec = specs[0]
    path = Path(spec)
    if path.is_file() and path.suffix.lower() == LIST_SUFFIX:
        return _read_list(path)
    if path.is_dir() and not _has_images(path):
        videos = _video_files(path)
        if videos:
            return [str(video) for video in videos]
    return None


def output_names(inputs: list[str]) -> list[str]:
    """One folder name per input: the file stem (URLs: host and path), made unique by a ``-2``, ``-3``, ... suffix.

    Names never take the run summary's files (a video ``summary.json.mp4`` goes to ``summary.json-2/``), and are unique
    ignoring case, so that two inputs never share a folder on a case-insensitive file system either.
    """
    names: list[str] = []
    used: set[str] = {name.lower() for name in SUMMARY_FILES}
    for spec in inputs:
        if "://" in spec:
            base = spec.split("://", 1)[1].rstrip("/")
        elif spec == "-":
            base = "stdin"
        else:
            base = Path(spec).stem or Path(spec).name
        base = re.sub(r"[^A-Za-z0-9._-]+", "_", base).strip("._") or "input"
        name, count = base, 1
        while name.lower() in used:
            count += 1
            name = f"{base}-{count}"
        used.add(name.lower())
        names.append(name)
    return names


def _status(code: int, error: str | None) -> str:
    if code == 0:
        return "ok"
    if code == EXIT_INTERRUPTED:
        return "interrupted"
    return "failed: " + (error or f"exit status {code}")


def _outcome_error(outcome: RunOutcome) -> str | None:
    """Why a finished run is not ok: its failed exports and the bad frame that ended it (``None``: nothing)."""
    errors = [f"the {name} export failed: {message}" for name, message in outcome.failures.items()]
    if outcome.error is not None:
        errors.append(str(outcome.error))
    return "; ".join(errors) or None


def _run_one(args: argparse.Namespace, run_one: RunOne, spec: str, out: Path, device: str) -> dict[str, Any]:
    """One video as ``reconstruct SPEC --out OUT`` would run it; never raises (a failure is its status)."""
    video_args = copy.copy(args)
    video_args.input, video_args.more_inputs, video_args.out, video_args.device = spec, [], str(out), device
    from ..exports.frame_store import FRAMES_DIRNAME
    from ..exports.run import RUN_STATE_FILENAME

    if args.resume and not (out / FRAMES_DIRNAME / RUN_STATE_FILENAME).is_file():
        video_args.resume = False  # not started by the interrupted run: start it now
    started = time.perf_counter()
    try:
        code, outcome = run_one(video_args)
    except (ValueError, OSError, ImportError, RuntimeError) as error:  # bad input, unreadable video, failed model
        print(f"streamcache-vggt reconstruct: error: {printable(spec)}: {printable(error)}", file=sys.stderr)
        frames, seconds, peak_cache_bytes = 0, time.perf_counter() - started, 0
        status = _status(2, str(error))
    else:
        frames, seconds, peak_cache_bytes = outcome.frames, outcome.seconds, outcome.peak_cache_bytes
        status = _status(code, _outcome_error(outcome))
    return {
        "input": spec,
        "output": out.name,
        "frames": frames,
        "seconds": round(seconds, 3),
        "peak_cache_bytes": peak_cache_bytes,
        "status": status,
    }


def run_many(args: argparse.Namespace, inputs: list[str], run_one: RunOne) -> int:
    """Reconstruct ``inputs`` (sharded over the launched processes) and write the summary; the exit status."""
    from ..eval.distributed import gather, process_state

    if args.rerun:
        raise ValueError("--rerun records one input; with several inputs, record them one at a time")
    out_dir = Path(args.out)
    names = output_names(inputs)
    state = process_state("cpu" if args.device == "cpu" else None)
    # `--device auto` under a launcher: each process takes its own accelerator (cuda:0, cuda:1, ...).
    device = str(state.device) if args.device == "auto" and state.num_processes > 1 else args.device
    if state.is_main_process:
        out_dir.mkdir(parents=True, exist_ok=True)
    state.wait_for_everyone()

    records: list[dict[str, Any]] = []
    interrupted = False
    for index in range(state.process_index, len(inputs), state.num_processes):
        if interrupted:
            record = {"input": inputs[index], "output": names[index], "frames": 0, "seconds": 0.0}
            records.append({**record, "peak_cache_bytes": 0, "status": "not started (interrupted)"})
            continue
        shown = printable(inputs[index])
        print(f"[process {state.process_index}] video {index + 1}/{len(inputs)}: {shown}", flush=True)
        record = _run_one(args, run_one, inputs[index], out_dir / names[index], device)
        records.append({**record, "index": index, "process": state.process_index})
        interrupted = record["status"] == "interrupted"

    gathered = [record for part in gather(records, state) for record in part]
    gathered.sort(key=lambda record: record.get("index", 0))
    if state.is_main_process:
        write_summary(out_dir, gathered, state.num_processes)
        failed = sum(1 for record in gathered if record["status"] != "ok")
        done = len(gathered) - failed
        print(f"{done} of {len(gathered)} videos done, {failed} not; summary: {printable(out_dir / SUMMARY_MARKDOWN)}")
    state.wait_for_everyone()
    if any(record["status"] == "interrupted" for record in records):
        return EXIT_INTERRUPTED
    return 0 if all(record["status"] == "ok" for record in gathered) else 2


def write_summary(out_dir: Path, records: list[dict[str, Any]], num_processes: int) -> None:
    """``summary.json`` (the records) and ``summary.md`` (a table) in ``out_dir``."""
    summary = {"processes": num_processes, "videos": records}
    temporary = out_dir / SUMMARY_FILES[1]
    temporary.write_text(json.dumps(summary, indent=2))
    os.replace(temporary, out_dir / SUMMARY_JSON)
    lines = [
        f"# reconstruct: {len(records)} videos over {num_processes} process{'es' if num_processes > 1 else ''}",
        "",
        "| video | output | process | frames | time (s) | peak cache (MiB) | status |",
        "| --- | --- | ---: | ---: | ---: | ---: | --- |",
    ]
    for record in records:
        lines.append(
            f"| {record['input']} | {record['output']}/ | {record.get('process', '-')} | {record['frames']} | "
            f"{record['seconds']:.2f} | {record['peak_cache_bytes'] / 2**20:.2f} | {record['status']} |"
        )
    (out_dir / SUMMARY_MARKDOWN).write_text("\n".join(lines) + "\n")


__all__ = ["expand_inputs", "output_names", "run_many", "write_summary"]
