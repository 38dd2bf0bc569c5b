"""The report of a run: dataset means (:func:`summarize`) and the Markdown table in the papers' shape."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .metrics import RECON_METRIC_KEYS, weighted_average

__all__ = ["TABLE_COLUMNS", "format_markdown_table", "report_notes", "summarize"]

#: Markdown table columns per metric group: (result key, header). Arrows say which direction is better.
TABLE_COLUMNS: dict[str, tuple[tuple[str, str], ...]] = {
    "recon": (
        ("acc", "Acc ↓"),
        ("acc_med", "Acc med ↓"),
        ("comp", "Comp ↓"),
        ("comp_med", "Comp med ↓"),
        ("nc", "NC ↑"),
        ("nc_med", "NC med ↑"),
    ),
    "depth": (("Abs Rel", "Abs Rel ↓"), ("δ < 1.25", "δ < 1.25 ↑")),
    "pose": (("ATE", "ATE ↓"), ("RPE_trans", "RPE trans ↓"), ("RPE_rot_deg", "RPE rot (°) ↓")),
}

_POSE_KEYS: tuple[str, ...] = ("ATE", "RPE_trans", "RPE_rot_deg")


def summarize(records: Sequence[Mapping[str, Any]], groups: Sequence[str]) -> dict[str, dict[str, float]]:
    """Dataset scores: reconstruction and pose as unweighted means over sequences, video depth weighted by each
    sequence's valid-pixel count (evaluation_protocol.md §1.8, §3.4, §8.3).

    Parameters
    ----------
    records : sequence of dict
        Per-sequence records (``record["metrics"][group]``).
    groups : sequence of str
        Metric groups to aggregate.

    Returns
    -------
    dict
        ``group -> {metric: value}`` plus ``"run"`` with total frames, total seconds, overall FPS and the peak
        cache memory over sequences.
    """
    if not records:
        return {}
    mean: dict[str, dict[str, float]] = {}
    if "recon" in groups:
        recon = [record["metrics"]["recon"] for record in records]
        mean["recon"] = {key: float(np.mean([item[key] for item in recon])) for key in RECON_METRIC_KEYS}
    if "depth" in groups:
        mean["depth"] = weighted_average([record["metrics"]["depth"] for record in records])
    if "pose" in groups:
        pose = [record["metrics"]["pose"] for record in records]
        mean["pose"] = {key: float(np.mean([item[key] for item in pose])) for key in _POSE_KEYS}
    frames = sum(int(record["num_frames"]) for record in records)
    seconds = sum(float(record["seconds"]) for record in records)
    mean["run"] = {
        "num_frames": frames,
        "seconds": seconds,
        "fps": frames / seconds if seconds > 0 else float("nan"),
        "peak_cache_bytes": max(int(record["peak_cache_bytes"]) for record in records),
        "peak_stored_tokens": max(int(record["peak_stored_tokens"]) for record in records),
    }
    return mean


def _cell(value: Any, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}f}"


def format_markdown_table(
    records: Sequence[Mapping[str, Any]],
    groups: Sequence[str],
    mean: Mapping[str, Mapping[str, float]],
    title: str | None = None,
    notes: Sequence[str] = (),
) -> str:
    """Markdown table in the papers' shape: one row per sequence, a mean row, peak cache memory and FPS columns.

    Parameters
    ----------
    records : sequence of dict
        Per-sequence records in table order.
    groups : sequence of str
        Metric groups (columns from :data:`TABLE_COLUMNS`).
    mean : dict
        Output of :func:`summarize`.
    title : str, optional
        Heading line.
    notes : sequence of str
        Bullet lines written between the title and the table (settings).

    Returns
    -------
    str
        The Markdown text.
    """
    columns = [(group, key, header) for group in groups for key, header in TABLE_COLUMNS[group]]
    headers = ["Sequence", "Frames"] + [header for _, _, header in columns] + ["Peak cache (MiB)", "FPS"]
    align = [":--", "--:"] + ["--:"] * (len(headers) - 2)
    lines = [f"# {title}", ""] if title else []
    lines += [f"- {note}" for note in notes]
    if notes:
        lines.append("")
    lines += ["| " + " | ".join(headers) + " |", "|" + "|".join(align) + "|"]
    for record in records:
        cells = [str(record["sequence"]), str(record["num_frames"])]
        cells += [_cell(record["metrics"][group][key]) for group, key, _ in columns]
        cells += [_cell(record["peak_cache_bytes"] / 2**20, 2), _cell(record["fps"], 2)]
        lines.append("| " + " | ".join(cells) + " |")
    if records:
        run = mean["run"]
        cells = ["**Mean**", str(run["num_frames"])]
        cells += [_cell(mean[group][key]) for group, key, _ in columns]
        cells += [_cell(run["peak_cache_bytes"] / 2**20, 2), _cell(run["fps"], 2)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Mean row: reconstruction and pose metrics are unweighted means over sequences; video-depth metrics are "
        "weighted by valid-pixel count. Peak cache = largest KV-cache size over the sequences; FPS = frames / "
        "streaming seconds (model forward and host copies, metrics excluded).",
    ]
    return "\n".join(lines) + "\n"


def report_notes(
    signature: Mapping[str, Any],
    device: Any,
    num_processes: int,
    dataset_protocol: Mapping[str, Any],
    failed: Mapping[str, str],
) -> list[str]:
    """The settings lines written above the table: model, device, cache, dataset protocol, evaluation, failures."""
    cache = signature["cache"]
    notes = [
        f"model: `{signature['model']}` ({signature['dtype']}), device: {device}, processes: {num_processes}",
        f"cache: compressor={cache.get('compressor')}, budget={cache.get('budget')}",
        "dataset protocol: " + ", ".join(f"{key}={value}" for key, value in dataset_protocol.items()),
        "evaluation: " + ", ".join(f"{key}={value}" for key, value in signature["evaluation"].items()),
    ]
    if failed:
        failures = "; ".join(f"{name}: {message}" for name, message in failed.items())
        notes.append(f"failed (not in the table): {failures}")
    return notes
