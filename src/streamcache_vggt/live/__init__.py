"""Live frame sources: capture devices, network streams, standard input and frames pushed by the caller.

Not part of the hub core: a model folder written by `hub.export.export_for_hub` streams files, folders, globs,
images and `FrameSource` objects, and carries no thread, capture device or network code. The installed package adds
the live sources here: ``import streamcache_vggt`` registers `open_live_source` with `frame_sources.open_frame_source`
as soon as `frame_sources` is imported (a post-import hook: the hub core never imports this package), so that
``"-"``, a stream URL or a camera opens like a file::

    source = open_frame_source("udp://127.0.0.1:5000", realtime=True, stall_timeout=5)

Modules: `stream_source` (`LiveFrameSource`, a decoding thread), `pushed_source` (`PushedFrameSource`),
`frame_queue` (the bounded queue and the counters they share), `reporting` (progress fields, the closing line).
"""

from __future__ import annotations

from .frame_queue import FrameQueue, LiveStats
from .pushed_source import PushedFrameSource
from .reporting import progress_fields, summary_line
from .stream_source import (
    CAPTURE_FORMATS,
    DEFAULT_STALL_TIMEOUT,
    DEFAULT_START_TIMEOUT,
    LIVE_OPTIONS,
    NETWORK_SCHEMES,
    LiveFrameSource,
    is_live_source,
    open_live_source,
)

__all__ = [
    "CAPTURE_FORMATS",
    "DEFAULT_START_TIMEOUT",
    "DEFAULT_STALL_TIMEOUT",
    "LIVE_OPTIONS",
    "NETWORK_SCHEMES",
    "FrameQueue",
    "LiveFrameSource",
    "LiveStats",
    "PushedFrameSource",
    "is_live_source",
    "open_live_source",
    "progress_fields",
    "summary_line",
]
