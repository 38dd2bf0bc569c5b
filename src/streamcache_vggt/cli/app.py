"""Serve the web demo: a Gradio page that streams an uploaded video into a live 3D view beside the cache's state.

Example: ``streamcache-vggt app --model demo --port 7860`` then open http://127.0.0.1:7860. ``--model`` takes anything
``reconstruct`` takes (a converted folder, a Hub repo, an official checkpoint); the default is the bundled demo model.
Needs the ``app`` extra: ``pip install 'streamcache-vggt[app]'``.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from typing import Any

from .arguments import add_device_arguments, add_threads_argument

HELP = "serve the Gradio web demo (upload a video, watch the point cloud and the cache grow, download the exports)"
DEFAULT_MODEL = "demo"
#: Exit status after SIGTERM (128 + its number, as a shell reports a process it terminated).
EXIT_TERMINATED = 128 + signal.SIGTERM


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model",
        default=DEFAULT_MODEL,
        help="a converted folder, a Hub repo or an official checkpoint, as for `reconstruct` (default: the bundled "
        "demo model, 'demo')",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0: all)")
    parser.add_argument("--port", type=int, default=7860, help="port (default 7860)")
    parser.add_argument("--share", action="store_true", help="also open a public gradio.live link (needs internet)")
    add_device_arguments(parser)
    add_threads_argument(parser)
    parser.add_argument("--max-frames", type=int, default=300, help="largest 'max frames' a user can choose (300)")
    parser.add_argument(
        "--max-concurrent-runs", type=int, default=1, help="runs using the model at once (default 1; others wait)"
    )
    parser.add_argument(
        "--max-upload-size",
        default="500MB",
        metavar="SIZE",
        help="largest file a client may upload, e.g. 500MB (default) or 2GiB: Gradio refuses a larger one before "
        "storing it",
    )
    parser.add_argument("--config", help="official checkpoint's architecture: JSON file or object (default VGGT-1B)")
    parser.add_argument("--revision", help="Hub revision of --model")


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except ImportError as error:  # Gradio (or PyAV, trimesh) is missing
        print(f"streamcache-vggt app: error: {error}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if not 1 <= args.port <= 65535:
        raise ValueError(f"--port must be in 1..65535, got {args.port}")
    if args.max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")
    if args.max_concurrent_runs < 1:
        raise ValueError(f"--max-concurrent-runs must be >= 1, got {args.max_concurrent_runs}")
    from ..app.inputs import parse_size

    try:
        max_upload_bytes = parse_size(args.max_upload_size)
    except ValueError as error:
        raise ValueError(f"--max-upload-size: {error}") from None
    # Gradio's usage statistics and update check would call out to the internet; the demo works offline.
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    from ..app.blocks import _import_gradio, build_app
    from ..hub.loading import load_model, resolve_device, resolve_dtype
    from .convert import load_config_argument

    _import_gradio()  # fail before the (possibly long) model load
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    model = load_model(
        args.model, device=device, dtype=dtype, config=load_config_argument(args.config), revision=args.revision
    )
    blocks = build_app(
        model,
        dtype=str(dtype).removeprefix("torch."),
        max_frames_limit=args.max_frames,
        max_concurrent_runs=args.max_concurrent_runs,
        max_upload_bytes=max_upload_bytes,
    )
    print(f"serving {args.model} on {device.type}, {str(dtype).removeprefix('torch.')} (Ctrl+C to stop)", flush=True)
    with StopOnTerminate() as stop:
        try:
            blocks.queue().launch(
                server_name=args.host, server_port=args.port, share=args.share, max_file_size=max_upload_bytes
            )
        except KeyboardInterrupt:  # a signal before Gradio's own loop took over
            pass
    return EXIT_TERMINATED if stop.received else 0


class StopOnTerminate:
    """While active, SIGTERM stops the server as Ctrl+C does (Gradio closes it and `launch` returns), so that the
    interpreter exits normally and the app's temporary folder is removed (its ``atexit`` clean-up never runs when
    SIGTERM's default action kills the process)."""

    def __init__(self) -> None:
        self.received = False
        self._previous: Any = None

    def __enter__(self) -> StopOnTerminate:
        if threading.current_thread() is threading.main_thread():  # signal handlers live in the main thread
            self._previous = signal.signal(signal.SIGTERM, self._handle)
        return self

    def _handle(self, number: int, frame: Any) -> None:
        self.received = True
        raise KeyboardInterrupt

    def __exit__(self, *exc_info: Any) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)
            self._previous = None
