"""The results store: per-sequence JSON files, the run summary, and resuming from what a folder already holds.

Layout of an output folder: ``sequences/<name>.json`` per sequence (with its signature), ``results.json`` (the
summary) and ``results.md`` (the table, :mod:`.report`). Files are written with write-then-rename, so an
interrupted run never leaves a truncated file that a resume would trust.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
import re
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "RESULT_FORMAT_VERSION",
    "jsonable",
    "load_finished",
    "read_records",
    "sequence_file_name",
    "sequence_path",
    "write_json",
    "write_summary",
]

logger = logging.getLogger(__name__)

#: Bumped when the layout of the result files changes (stored in every file). 2: loaders' shared ``stride`` name.
RESULT_FORMAT_VERSION = 2

SEQUENCES_DIR = "sequences"
SUMMARY_FILE = "results.json"
TABLE_FILE = "results.md"
_RUN_KEYS = ("num_frames", "seconds", "fps", "peak_cache_bytes", "peak_stored_tokens")


def jsonable(value: Any) -> Any:
    """Nested numpy / torch / tuple values -> plain JSON types (non-finite floats become ``None``)."""
    if isinstance(value, Mapping):
        return {str(key): jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(item) for item in value]
    if isinstance(value, (np.ndarray, torch.Tensor)):
        return jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def sequence_file_name(name: str) -> str:
    """File name of a sequence's JSON: path separators and unusual characters become ``_`` (``/`` -> ``__``)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", name.replace("/", "__")) + ".json"


def sequence_path(out_dir: Path, name: str) -> Path:
    """``out_dir/sequences/<file name of name>``."""
    return out_dir / SEQUENCES_DIR / sequence_file_name(name)


def write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` (made JSON-safe) to ``path`` through a temporary file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps(jsonable(payload), indent=2, ensure_ascii=False) + "\n")
    os.replace(temporary, path)


def load_finished(
    out_dir: Path, names: Sequence[str], signature: Mapping[str, Any], overwrite: bool
) -> tuple[dict[str, dict[str, Any]], str | None]:
    """Finished records whose signature matches; an error message when a result of another setting is in the way.

    Parameters
    ----------
    out_dir : Path
        The run's output folder.
    names : sequence of str
        The dataset's sequences.
    signature : dict
        The run's signature (``protocol.run_signature``).
    overwrite : bool
        Ignore what is there (nothing is finished, nothing is in the way).

    Returns
    -------
    tuple
        ``(name -> record, None)``, or with an error message as second item when the folder holds results of other
        settings. Unreadable files are ignored with a warning (the sequence is evaluated again).
    """
    done: dict[str, dict[str, Any]] = {}
    if overwrite:
        return done, None
    mismatched = []
    for name in names:
        path = sequence_path(out_dir, name)
        if not path.is_file():
            continue
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            logger.warning("Ignoring unreadable result %s (%s); the sequence is evaluated again.", path, error)
            continue
        if record.get("signature") != signature or record.get("sequence") != name:
            mismatched.append(name)
            continue
        done[name] = record
    if mismatched:
        return done, (
            f"{out_dir} already holds results for {', '.join(mismatched)} computed with other settings (protocol, "
            "model or cache); use another output folder or `overwrite` (CLI: --overwrite)."
        )
    return done, None


def read_records(out_dir: Path, names: Sequence[str], failed: Collection[str] = ()) -> list[dict[str, Any]]:
    """The per-sequence records in ``out_dir``, in the order of ``names`` (without the ``failed`` ones)."""
    records = []
    for name in names:
        path = sequence_path(out_dir, name)
        if path.is_file() and name not in failed:
            records.append(json.loads(path.read_text()))
    return records


def write_summary(
    out_dir: Path,
    config: Mapping[str, Any],
    signature: Mapping[str, Any],
    records: Sequence[Mapping[str, Any]],
    mean: Mapping[str, Any],
    failed: Mapping[str, str],
    names: Sequence[str],
) -> Path:
    """Write ``results.json``: per-sequence metrics (without the bulky ICP / alignment details), the mean, the
    configuration and signature, failures and missing sequences. Returns its path."""
    sequences = {record["sequence"]: copy.deepcopy(record["metrics"]) for record in records}
    # The bulky ICP / alignment details stay in the per-sequence files.
    for metrics in sequences.values():
        for group in metrics.values():
            for key in ("intermediates", "debug", "alignment"):
                group.pop(key, None)
    finished = {record["sequence"] for record in records}
    summary = {
        "format_version": RESULT_FORMAT_VERSION,
        "config": dict(config),
        "signature": signature,
        "sequences": sequences,
        "per_sequence_run": {
            record["sequence"]: {key: record[key] for key in _RUN_KEYS} for record in records
        },
        "mean": mean,
        "failed": dict(failed),
        "missing": [name for name in names if name not in finished],
    }
    path = out_dir / SUMMARY_FILE
    write_json(path, summary)
    return path
