"""Reconstruct a video, an image folder, a glob of images or a live stream frame by frame and export the result.

Example: ``streamcache-vggt reconstruct video.mp4 --model lch01/StreamVGGT --out out/ --export ply,poses``.
Frames are decoded lazily and streamed through the ``streaming-3d-reconstruction`` pipeline with a bounded KV cache
(``--compressor`` / ``--budget``). Per-frame outputs (depth maps, trajectory lines, point chunks) are written as the
frames arrive; whole-scene outputs (PLY, GLB, COLMAP, depth PNGs, poses.json) are built from them at the end, so
host memory does not grow with the video. Ctrl-C (or SIGTERM) stops after the current frame, writes the outputs of
the frames done and exits with status 130; ``--resume`` continues such a run from its last saved session.
Live inputs (standard input, a stream URL, a camera) are opened by `live_input.open_input`; several inputs go to
`reconstruct_many.run_many`, one `_run` per input.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .arguments import LazyHelp, add_device_arguments, add_threads_argument, positive_int, printable, token_count
from .live_input import LIVE_INPUT_HELP, add_live_arguments, live_fields, live_summary, open_input

if TYPE_CHECKING:
    from ..exports.run import RunOutcome

#: `frame_sources.DEFAULT_MAX_FRAME_PIXELS` (not imported here: the parser is built without the frame sources).
DEFAULT_MAX_FRAME_PIXELS = 8192 * 4320
HELP = "stream a video / image folder through a (Stream)VGGT model and export point clouds, cameras and depth"
DEFAULT_EXPORTS = "ply,poses"
DEFAULT_MAX_POINTS = 1_000_000
DEFAULT_SAVE_EVERY = 100
EXIT_INTERRUPTED = 130
#: Options that shape the outputs: a resumed run must be started with the same values.
RESUME_SETTINGS = (
    "input",
    "model",
    "revision",
    "config",
    "compressor",
    "budget",
    "budget_allocation",
    "stride",
    "start",
    "max_frames",
    "dtype",
    "mode",
    "export",
    "conf_threshold",
    "max_points",
    "voxel_size",
)


def _policy_help() -> str:
    from ..hub.policy_choices import policy_help  # the registered compressors (plug-ins included) and the presets

    return (
        f"memory policy: {policy_help()}; a preset sets every cache option as the upstream code does, with --budget "
        "as its total_budget (default: the model's compressor and budget; docs/cli.md)"
    )


def _export_help() -> str:
    from ..exports import formats_help  # the registered formats, plug-ins included

    return f"comma-separated formats among {formats_help()}, or 'all' (default {DEFAULT_EXPORTS})"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input", help=f"a video file, an image folder, a quoted glob pattern of images, or {LIVE_INPUT_HELP}"
    )
    parser.add_argument(
        "more_inputs",
        nargs="*",
        metavar="INPUT",
        help="more inputs: with several inputs, a folder of videos or a .txt list of paths / URLs, each video goes "
        "to its own folder OUT/<name> (sharded over the processes of accelerate launch / torchrun) and OUT/summary.md "
        "sums them up",
    )
    parser.add_argument(
        "--model",
        required=True,
        help="a converted folder, a Hub repo in this package's format, or an official checkpoint (Hub repo id such as "
        "lch01/StreamVGGT or facebook/VGGT-1B, or a local .pt/.pth/.safetensors file; converted once and cached)",
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--compressor", metavar="POLICY", help=LazyHelp("memory policy", _policy_help))
    parser.add_argument(
        "--budget", type=token_count, help="cache budget in tokens, summed over the global layers (e.g. 200000 or 2e5)"
    )
    parser.add_argument(
        "--budget-allocation",
        choices=("dynamic", "uniform"),
        help="split of --budget over the global layers: dynamic (OVGGT's score-driven split; --compile then sizes "
        "every layer for its largest share) or uniform (budget / layers each: the tightest --compile step); "
        "default: the model's (a preset sets its own)",
    )
    parser.add_argument("--stride", type=int, default=1, help="use every N-th frame (default 1)")
    parser.add_argument("--start", type=int, default=0, help="index of the first frame to use (default 0)")
    parser.add_argument("--max-frames", type=int, help="stop after this many frames")
    parser.add_argument(
        "--max-frame-pixels",
        type=positive_int,
        default=DEFAULT_MAX_FRAME_PIXELS,
        metavar="PIXELS",
        help=f"refuse an input whose frames have more pixels than this, before decoding one (default "
        f"{DEFAULT_MAX_FRAME_PIXELS:,}: 8K video, 8192 x 4320); frames are shrunk to the model's input size as they "
        "are decoded",
    )
    add_live_arguments(parser)
    add_device_arguments(parser)
    add_threads_argument(parser)
    parser.add_argument(
        "--conf-threshold",
        default="50%",
        help="confidence threshold of exported points: a percentile like '50%%' (default) or an absolute value "
        "like 3.0 (1.0 keeps every point)",
    )
    parser.add_argument(
        "--export",
        default=DEFAULT_EXPORTS,
        help=LazyHelp("comma-separated export formats", _export_help),
    )
    parser.add_argument(
        "--max-points",
        type=int,
        default=DEFAULT_MAX_POINTS,
        help=f"at most this many points in points.ply and scene.glb: a seeded uniform subset that bounds the memory "
        f"of the whole-scene exports (default {DEFAULT_MAX_POINTS:,})",
    )
    parser.add_argument("--voxel-size", type=float, help="average the PLY points per voxel of this size (model units)")
    parser.add_argument("--mode", default="crop", choices=("crop", "pad"), help="preprocessing mode (default crop)")
    parser.add_argument(
        "--size",
        type=positive_int,
        help="model input size: frame width (crop) or square side (pad) in pixels, a multiple of the model's patch "
        "size (default: the model's img_size, 518 for VGGT-1B)",
    )
    parser.add_argument(
        "--on-error",
        default="raise",
        choices=("raise", "skip"),
        help="an unreadable or odd-sized image in a folder: stop with an error (raise, default) or skip it (skip)",
    )
    parser.add_argument(
        "--save-every",
        type=int,
        default=DEFAULT_SAVE_EVERY,
        help=f"save the streaming session every N frames, for --resume after a crash (default {DEFAULT_SAVE_EVERY}; "
        "0: only when the run stops early)",
    )
    reuse = parser.add_mutually_exclusive_group()
    reuse.add_argument("--resume", action="store_true", help="continue the interrupted run in --out")
    reuse.add_argument(
        "--overwrite", action="store_true", help="replace the outputs of a previous run in --out (other files stay)"
    )
    parser.add_argument("--rerun", metavar="FILE.rrd", help="log every frame to a Rerun recording (needs rerun-sdk)")
    parser.add_argument("--config", help="official checkpoint's architecture: JSON file or object (default VGGT-1B)")
    parser.add_argument("--revision", help="Hub revision of --model")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile every streaming step after the first (a bounded cache only; static shapes)",
    )


def input_size(size: int | None, config) -> int:
    """``--size`` checked against the model (default: its ``img_size``)."""
    if size is None:
        return config.img_size
    patch = config.patch_size
    if size % patch:
        lower, upper = max(patch, size // patch * patch), (size // patch + 1) * patch
        raise ValueError(
            f"--size {size} is not a multiple of the model's patch size {patch}; use e.g. {lower} or {upper}"
        )
    return size


def _summarise_files(files: list[Path], out_dir: Path) -> list[str]:
    """One line per top-level output: a file, or a folder with its file count."""
    counts: Counter[str] = Counter()
    for file in files:
        relative = Path(file).resolve().relative_to(out_dir.resolve())
        counts[relative.parts[0] + ("/" if len(relative.parts) > 1 else "")] += 1
    return [f"{name} ({count} files)" if name.endswith("/") else name for name, count in counts.items()]


class StopSignals:
    """While active: the first SIGINT / SIGTERM asks the run to stop after the current frame; a second one aborts.

    The first one calls ``on_stop`` (`ReconstructionRun.request_stop`): the run ends after the current frame, so no
    file is left half-written.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_stop: Any = None) -> None:
        self.received: str | None = None
        self.on_stop = on_stop  # called on the first signal (the run stops after the current frame)
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():  # signal handlers live in the main thread
            for number in self.SIGNALS:
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def _handle(self, number: int, frame: Any) -> None:
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signal.Signals(number).name
        if self.on_stop is not None:
            self.on_stop()
        print(
            f"\nstreamcache-vggt reconstruct: {self.received} received: stopping after the current frame and writing "
            "the outputs of the frames done (send it again to abort)",
            file=sys.stderr,
            flush=True,
        )

    def __exit__(self, *exc_info: Any) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous.clear()


def run(args: argparse.Namespace) -> int:
    from .reconstruct_many import expand_inputs, run_many

    if not str(args.out).strip():  # Path("") is the current folder: an empty --out would write there unasked
        raise ValueError("--out is empty; expected an output folder (pass --out . for the current folder)")
    try:
        inputs = expand_inputs([args.input, *getattr(args, "more_inputs", [])])
        if inputs is not None:
            return run_many(args, inputs, _run)
        return _run(args)[0]
    except ImportError as error:  # an optional dependency (PyAV, trimesh, pycolmap, rerun-sdk) is missing
        print(f"streamcache-vggt reconstruct: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before streaming (model loading), or a second Ctrl-C
        print("streamcache-vggt reconstruct: aborted", file=sys.stderr)
        return EXIT_INTERRUPTED


# ---------------------------------------------------------------------------------------------------------------
# Arguments -> a `ReconstructionRun` (exports/run.py owns the run: its state, session, exports and flush).
# ---------------------------------------------------------------------------------------------------------------


def _identity(spec: str | None) -> str | None:
    """An input or model path as an absolute path (so that resuming from another folder compares equal)."""
    if spec is None or not os.path.exists(spec):
        return spec
    return str(Path(spec).resolve())


def run_settings(args: argparse.Namespace, formats: list[str]) -> dict[str, Any]:
    """The options of this command that shape its outputs (`RESUME_SETTINGS`): a resume must repeat them."""
    values = {name: getattr(args, name, None) for name in RESUME_SETTINGS}
    values.update(input=_identity(args.input), model=_identity(args.model), export=list(formats))
    return values


def _check_numbers(args: argparse.Namespace) -> None:
    if args.max_points < 1:
        raise ValueError(f"--max-points must be >= 1, got {args.max_points}")
    if args.save_every < 0:
        raise ValueError(f"--save-every must be >= 0 (0: only when stopped early), got {args.save_every}")
    if args.voxel_size is not None and not args.voxel_size > 0:
        raise ValueError(f"--voxel-size must be > 0, got {args.voxel_size}")
    if args.compressor is not None:
        check_policy_choice(args.compressor, args.budget, args.budget_allocation, args.compile)


def check_policy_choice(name: str, budget: int | None, budget_allocation: str | None, compile: bool) -> None:
    """Refuse, before the model loads, an unknown ``--compressor``, a preset with ``--budget-allocation`` (the preset
    sets its own) or a budget it refuses, and a ``--compile`` the policy cannot run."""
    from ..hub.policy_choices import is_preset, policy_bounds_the_cache, policy_options

    bounded = policy_bounds_the_cache(name)  # an unknown name fails here, naming every choice
    if is_preset(name):
        if budget_allocation is not None:
            raise ValueError(
                f"--budget-allocation {budget_allocation} cannot be combined with --compressor {name}: the upstream "
                "preset sets its own allocation (leave --budget-allocation out)"
            )
        options = policy_options(name, budget)  # a budget the preset refuses fails here
        if compile and options.get("head_selection") == "per_head":
            raise ValueError(
                f"--compile runs shared selection only: --compressor {name} selects per head (eager storage); "
                "stream it without --compile"
            )
    if compile and not bounded:
        raise ValueError(
            f"--compile needs a bounded cache (--compressor evict, merge, hybrid or window): with --compressor "
            f"{name} the cache grows every frame and every step would be compiled again"
        )


def cache_options_of(args: argparse.Namespace, model_budget: int | None) -> dict[str, Any]:
    """The cache options of ``--compressor`` / ``--budget`` / ``--budget-allocation`` as the pipeline takes them: a
    preset's every option (``--budget`` or the model's budget as its total), or the given fields over the model's."""
    from ..hub.policy_choices import is_preset, policy_options

    if args.compressor is not None and is_preset(args.compressor):
        return policy_options(args.compressor, args.budget, model_budget)
    return {
        name: getattr(args, name)
        for name in ("compressor", "budget", "budget_allocation")
        if getattr(args, name) is not None
    }


def _policy_name(chosen: str | None, compressor: str | None) -> str:
    """The policy for the summary line: a preset by its name and compressor (``infinitevggt (evict)``)."""
    if compressor is None:
        return "-"
    return compressor if chosen in (None, compressor) else f"{chosen} ({compressor})"


def _format_options(args: argparse.Namespace, formats: list[str]) -> dict[str, dict[str, Any]]:
    options: dict[str, dict[str, Any]] = {}
    if "ply" in formats:
        options["ply"] = {"max_points": args.max_points, "voxel_size": args.voxel_size}
    if "glb" in formats:
        options["glb"] = {"max_points": args.max_points}
    return options


# ---------------------------------------------------------------------------------------------------------------


def _run(args: argparse.Namespace) -> tuple[int, RunOutcome]:
    """One input into ``--out``: the exit status and the run's outcome (what `run_many` sums up per input)."""
    from ..exports import StreamingExport, parse_formats
    from ..exports.run import ReconstructionRun, format_bytes
    from ..exports.selection import conf_threshold_from_text
    from ..hub.loading import load_model, resolve_device, resolve_dtype
    from ..image_processing_streamvggt import StreamVGGTImageProcessor
    from .arguments import load_config_argument
    from .stream_checks import check_new_stream

    # Validate everything cheap (options, input, output folder, the run to resume) before loading the model.
    formats = parse_formats(args.export)
    conf_threshold = conf_threshold_from_text(args.conf_threshold)
    _check_numbers(args)
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    source = open_input(args)
    if args.rerun:
        from ..exports import check_output_dir
        from .live_view import require_rerun

        require_rerun()  # fail before the (possibly long) model load
        check_output_dir(Path(os.path.abspath(args.rerun)).parent)
    export = StreamingExport(args.out, formats, conf_threshold, options=_format_options(args, formats))
    run = ReconstructionRun(export, settings=run_settings(args, formats), save_every=args.save_every)
    run.open(resume=args.resume, overwrite=args.overwrite)

    model = load_model(
        args.model, device=device, dtype=dtype, config=load_config_argument(args.config), revision=args.revision
    )
    size = input_size(args.size, model.config)
    processor = StreamVGGTImageProcessor.from_model_config(model.config, mode=args.mode, target_size=size)
    cache_options = cache_options_of(args, model.config.cache_config.budget)
    if not args.resume:  # a new run's cache settings must fit the model and input before --overwrite deletes anything
        check_new_stream(model, processor, source, cache_options, compile=args.compile, dtype=dtype)
    session = run.begin(model, source, compile=args.compile, **cache_options)

    recorder = None
    if args.rerun:
        from .live_view import RerunRecorder

        recorder = RerunRecorder(args.rerun, conf_threshold=conf_threshold)
    with StopSignals(on_stop=run.request_stop) as stop:
        bar = None
        if run.remaining is not None and not args.no_progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=run.total_frames, unit="frame", desc="reconstruct", dynamic_ncols=True)
        try:
            for result in run.stream(processor, dtype=dtype, on_error=args.on_error):
                if recorder is not None:
                    recorder.log_frame(result)
                if bar is not None:
                    bar.update(1)
                    cache = format_bytes(session.cache.memory_bytes())
                    bar.set_postfix(cache=cache, **live_fields(run.remaining), refresh=False)
        finally:
            if bar is not None:
                bar.close()
            if recorder is not None:
                recorder.close()
        outcome = run.finish()

    if outcome.error is not None and not outcome.files and not stop.received:  # no frame came: nothing to report
        print(f"streamcache-vggt reconstruct: error: {printable(outcome.error)}", file=sys.stderr)
        return 2, outcome
    resumed = f" (resumed after {outcome.resumed_after} frames)" if outcome.resumed_after else ""
    print(
        f"reconstructed {outcome.streamed} frames{resumed} in {outcome.seconds:.2f} s "
        f"({outcome.streamed / max(outcome.seconds, 1e-9):.2f} frames/s mean) on {device.type}, "
        f"{str(dtype).removeprefix('torch.')}, "
        f"compressor {_policy_name(args.compressor, outcome.compressor)}"
    )
    live_line = live_summary(run.remaining)
    if live_line is not None:
        print(live_line)
    if stop.received:
        print(
            f"interrupted ({stop.received}) after {outcome.frames} frames: the outputs hold them; continue with "
            "--resume"
        )
    elif outcome.error is not None:
        print(f"stopped by an error after {outcome.frames} frames: the outputs hold them (see the error below)")
    print(f"peak cache memory: {format_bytes(outcome.peak_cache_bytes)} ({outcome.peak_cache_bytes:,} bytes)")
    print(f"wrote {len(outcome.files)} files under {printable(run.out_dir)}:")
    for line in _summarise_files(outcome.files, run.out_dir):
        print(f"  {printable(line)}")
    if recorder is not None:
        print(f"  Rerun recording: {printable(args.rerun)}")
    for name, message in outcome.failures.items():
        print(f"streamcache-vggt reconstruct: error: the {name} export failed: {printable(message)}", file=sys.stderr)
    if outcome.error is not None:
        print(f"streamcache-vggt reconstruct: error: {printable(outcome.error)}", file=sys.stderr)
    if stop.received:
        return EXIT_INTERRUPTED, outcome
    return (2 if outcome.failures or outcome.error is not None else 0), outcome
