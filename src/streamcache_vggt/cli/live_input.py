"""The live-source options of ``streamcache-vggt reconstruct`` and how its loop reports them.

The source itself (decoding thread, bounded queue, real-time dropping, stall timeout) is
`streamcache_vggt.live.LiveFrameSource`; this module only maps the command line onto it and formats its
counters for the progress bar and the closing lines.
"""

from __future__ import annotations

import argparse
from typing import Any

LIVE_INPUT_HELP = "'-' (standard input), a stream URL (rtsp, udp, tcp, http(s), ...) or a camera (/dev/video0)"


def add_live_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="live sources: keep up with the source, dropping the oldest waiting frame when the model is slower "
        "(the newest is kept; dropped frames are counted); default: every frame is processed",
    )
    parser.add_argument(
        "--stall-timeout",
        type=float,
        metavar="SECONDS",
        help="live sources: end the run, writing its outputs, when no frame arrives for this many seconds (default 10)",
    )
    parser.add_argument(
        "--start-timeout",
        type=float,
        metavar="SECONDS",
        help="live sources: give up when the first frame has not arrived after this many seconds (default 60)",
    )


def open_input(args: argparse.Namespace, spec: str | None = None) -> Any:
    """The frame source of ``spec`` (default ``args.input``): a file / folder / glob, or a live source."""
    from ..frame_sources import DEFAULT_MAX_FRAME_PIXELS, open_frame_source

    live_options: dict[str, Any] = {"realtime": True} if args.realtime else {}
    for option, value in (("--stall-timeout", args.stall_timeout), ("--start-timeout", args.start_timeout)):
        if value is not None and not value > 0:
            raise ValueError(f"{option} must be > 0 seconds, got {value:g}")
        if value is not None:
            live_options[option[2:].replace("-", "_")] = value
    source = args.input if spec is None else spec
    try:
        return open_frame_source(
            source, stride=args.stride, start=args.start, max_frames=args.max_frames, on_error=args.on_error,
            max_frame_pixels=getattr(args, "max_frame_pixels", DEFAULT_MAX_FRAME_PIXELS), **live_options,
        )  # fmt: skip
    except ValueError as error:
        if live_options and "apply to live sources" in str(error):  # name the flags, not the keyword arguments
            raise ValueError(
                "--realtime, --stall-timeout and --start-timeout apply to live sources ('-', a stream URL or a "
                f"camera), not to {source!r}"
            ) from None
        raise


def live_fields(source: Any) -> dict[str, int]:
    """Progress-bar fields of a live source (frames received, dropped); nothing for files."""
    from ..live import LiveFrameSource, progress_fields

    return progress_fields(source) if isinstance(source, LiveFrameSource) else {}


def live_summary(source: Any) -> str | None:
    """The closing line of a live source (``None`` for files)."""
    from ..live import LiveFrameSource, summary_line

    return summary_line(source) if isinstance(source, LiveFrameSource) else None
