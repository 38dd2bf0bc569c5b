"""How a live source's counters are shown: the progress bar's fields and the closing line of a run."""

from __future__ import annotations

from typing import Any


def progress_fields(source: Any) -> dict[str, int]:
    """Fields for a progress bar: frames received and, in real-time mode, dropped so far."""
    values = {"received": source.stats.received}
    if source.realtime:
        values["dropped"] = source.stats.dropped
    return values


def summary_line(source: Any) -> str:
    """One line about a finished (or running) live source: received / processed / dropped and why it ended."""
    stats = source.stats
    rate = stats.source_fps
    text = f"live source: received {stats.received} frames"
    if rate is not None:
        text += f" ({rate:.1f} frames/s)"
    text += f", processed {stats.delivered}"
    if stats.processed_fps is not None:
        text += f" ({stats.processed_fps:.1f} frames/s)"
    if source.realtime:
        text += f", dropped {stats.dropped} (--realtime)"
    if stats.ended_by is not None and stats.unprocessed:  # received = processed + dropped + these
        text += f", {stats.unprocessed} still queued when it stopped"
    return text + f"; ended by: {stats.ended_by or 'running'}"


__all__ = ["progress_fields", "summary_line"]
