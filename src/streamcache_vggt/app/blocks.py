"""`build_app`: the Gradio page of the web demo (upload, controls, live 3D view, cache panel, downloads).

The page is a thin layer over `runner.stream_reconstruction`: one generator event per run, whose updates go to the
status line (with a progress bar), the 3D viewer, the depth map, the cache panel and, at the end, the download
buttons. Errors a user can fix (a bad upload, a budget too small for the frames, ...) are shown in the status line
and as a notice, with the message ``streamcache-vggt reconstruct`` would print; never a traceback.
"""

# No `from __future__ import annotations` here: Gradio recognises the `gr.Request` parameter of the event handler by
# its annotation, which must then be the class itself, not a string naming a local variable.
import atexit
import logging
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import torch

from ..exports import EXPORTERS
from ..hub.policy_choices import policy_names
from .inputs import (
    DEFAULT_MAX_UPLOAD_BYTES,
    DEMO_SEQUENCE_FRAMES,
    InputError,
    open_demo_sequence,
    open_uploads,
    user_message,
)
from .live_blocks import add_live_inputs, download_updates, wire_live
from .runner import LAYER_TABLE_HEADERS, OFFERED_FORMATS, RunOptions, check_input_size, stream_reconstruction

logger = logging.getLogger(__name__)

BUSY_MESSAGE = (
    "A reconstruction is already running in this browser session; wait for it to finish (or press Stop) before "
    "starting another one."
)
WAITING_MESSAGE = "Waiting for the model: another session's reconstruction is running; this one starts after it."
MODEL_DEFAULT = "model default"
DOWNLOAD_LABELS = {name: EXPORTERS[name].label for name in OFFERED_FORMATS}  # declared with the formats
USER_ERRORS = (InputError, ValueError, FileNotFoundError, OSError, ImportError)
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def _import_gradio():
    try:
        import gradio as gr
    except ImportError as error:
        raise ImportError(
            "The web demo needs Gradio, which is not installed: `pip install 'streamcache-vggt[app]'`."
        ) from error
    return gr


class RunGuard:
    """One run at a time per browser session, and at most ``max_concurrent_runs`` runs on the model at once."""

    def __init__(self, max_concurrent_runs: int = 1) -> None:
        if max_concurrent_runs < 1:
            raise ValueError(f"`max_concurrent_runs` must be >= 1, got {max_concurrent_runs}.")
        self._lock = threading.Lock()
        self._sessions: set[str] = set()
        self.slots = threading.BoundedSemaphore(max_concurrent_runs)

    def claim(self, session: str) -> bool:
        """Mark ``session`` as running; ``False`` when it already is."""
        with self._lock:
            if session in self._sessions:
                return False
            self._sessions.add(session)
            return True

    def release(self, session: str) -> None:
        with self._lock:
            self._sessions.discard(session)

    def is_running(self, session: str) -> bool:
        with self._lock:
            return session in self._sessions


def is_demo_model(model) -> bool:
    """Whether ``model`` was loaded from the bundled demo model's folder (`streamcache_vggt.DEMO_MODEL`)."""
    from .. import DEMO_MODEL

    location = getattr(model, "name_or_path", "") or getattr(model.config, "_name_or_path", "")
    try:
        return bool(location) and Path(location).resolve() == Path(DEMO_MODEL).resolve()
    except OSError:  # a Hub id or an unreadable path: not the bundled folder
        return False


def _parse_options(
    model_config,
    compressor: str | None,
    budget: float | None,
    stride: float,
    max_frames: float | None,
    input_size: float | None,
    conf_threshold: str | None,
    dtype: torch.dtype,
    refresh_every: int,
    preview_max_points: int,
) -> RunOptions:
    from ..exports.selection import conf_threshold_from_text as parse_conf_threshold  # the CLI's rule and message

    def as_int(value: float | None, what: str) -> int | None:
        if value is None or value == "":
            return None
        if float(value) != int(float(value)):
            raise InputError(f"The {what} must be a whole number, got {value}.")
        return int(float(value))

    budget_value = as_int(budget, "cache budget")
    return RunOptions(
        compressor=None if compressor in (None, "", MODEL_DEFAULT) else compressor,
        budget=None if budget_value in (None, 0) else budget_value,
        stride=as_int(stride, "stride") or 1,
        max_frames=as_int(max_frames, "maximum number of frames"),
        input_size=check_input_size(model_config, as_int(input_size, "input size")),
        conf_threshold=parse_conf_threshold(conf_threshold or "none"),
        refresh_every=refresh_every,
        preview_max_points=preview_max_points,
        dtype=dtype,
    )


def build_app(
    model,
    *,
    title: str = "StreamCacheVGGT: streaming 3D reconstruction with a bounded cache",
    dtype: str | torch.dtype = "float32",
    max_frames_limit: int = 300,
    default_max_frames: int | None = None,
    refresh_every: int = 5,
    preview_max_points: int = 100_000,
    max_concurrent_runs: int = 1,
    demo_sequence: bool = True,
    demo_sequence_selected: bool | None = None,
    work_dir: str | os.PathLike[str] | None = None,
    delete_cache: tuple[int, int] | None = (3600, 3600),
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
):
    """Build the web demo for ``model`` as a `gradio.Blocks` (launch it, or mount it in a FastAPI app or a Space).

    Parameters
    ----------
    model : StreamVGGTModel
        The model, on the device it should run on (it is used as it is, in eval mode).
    title : str
        Page title and heading.
    dtype : {"float32", "bfloat16", "float16"} or torch.dtype
        The compute dtype: a model already in it runs as it is (the CLI loads it so); a float32 model runs its
        aggregator under autocast to it (the heads float32); float32 runs without autocast.
    max_frames_limit : int
        Largest value of the "max frames" control.
    default_max_frames : int, optional
        Its initial value; default ``min(60, max_frames_limit)``.
    refresh_every : int
        The 3D view is rewritten every this many frames (and after the last one).
    preview_max_points : int
        Cap of the points in the live 3D view (downloads keep every confident point).
    max_concurrent_runs : int
        Runs that may use the model at the same time (other sessions wait, with a message); one run per session.
    demo_sequence : bool
        Offer the bundled synthetic demo sequence (rendered on first use) as an input.
    demo_sequence_selected : bool, optional
        Whether the demo sequence starts ticked; default: when ``model`` is the bundled demo model (whose config
        carries a budget sized for it, so Reconstruct at once shows the compressor at work).
    work_dir : str or Path, optional
        Where runs write their temporary files (one folder per run, removed when the run ends); default a new
        folder in the system's temporary directory, removed at exit. Gradio serves files from the temporary
        directory; a folder elsewhere must be passed to ``launch(allowed_paths=[...])``.
    delete_cache : (int, int) or None
        Gradio's cache clean-up ``(every seconds, older than seconds)`` for the files the page was sent.
    max_upload_bytes : int
        The largest uploaded file a run takes. Pass the same to ``launch(max_file_size=...)``, so that Gradio
        refuses a larger file before storing it (``streamcache-vggt app --max-upload-size`` does).

    Returns
    -------
    gradio.Blocks
        Not launched. Queue-based streaming is on by default in Gradio.
    """
    gr = _import_gradio()
    if isinstance(dtype, str):
        if dtype not in DTYPES:
            raise ValueError(f"Unsupported dtype {dtype!r}; expected one of {', '.join(DTYPES)}.")
        dtype = DTYPES[dtype]
    if default_max_frames is None:
        default_max_frames = min(60, max_frames_limit)
    if not 1 <= default_max_frames <= max_frames_limit:
        raise ValueError(
            f"Need 1 <= default_max_frames <= max_frames_limit, got {default_max_frames}, {max_frames_limit}."
        )
    config = model.config
    patch = int(config.patch_size)
    demo_selected = is_demo_model(model) if demo_sequence_selected is None else demo_sequence_selected
    guard = RunGuard(max_concurrent_runs)
    if work_dir is None:
        work_root = Path(tempfile.mkdtemp(prefix="streamcache-vggt-app-"))
        atexit.register(shutil.rmtree, work_root, ignore_errors=True)
    else:
        work_root = Path(work_dir)
        work_root.mkdir(parents=True, exist_ok=True)

    with gr.Blocks(title=title, analytics_enabled=False, delete_cache=delete_cache) as blocks:
        gr.Markdown(
            f"## {title}\n"
            "Upload a video or a set of images, or stream your camera (*Live camera*): frames stream one at a time "
            "through the model, the point cloud "
            "and the cameras grow in the 3D view, and the cache panel shows what the bounded KV cache keeps: "
            "stored tokens per global layer against the budget, and the current frame's triage map "
            "(green retained, orange merged, red evicted, blue protected)."
        )
        with gr.Row():
            with gr.Column(scale=1, min_width=300):
                with gr.Tab("Upload"):
                    # No `file_types` filter: every upload is checked by `open_uploads`, with the CLI's messages.
                    uploads = gr.File(label="Video or images", file_count="multiple")
                    use_demo = gr.Checkbox(
                        label=f"Use the demo sequence instead ({DEMO_SEQUENCE_FRAMES} rendered frames of a synthetic "
                        "room)",
                        value=demo_sequence and demo_selected,
                        visible=demo_sequence,
                    )
                    with gr.Row():
                        run_button = gr.Button("Reconstruct", variant="primary")
                        stop_button = gr.Button("Stop", variant="stop")
                with gr.Tab("Live camera", elem_id="live-tab"):
                    live = add_live_inputs(gr)
                with gr.Group():
                    compressor = gr.Dropdown(
                        [MODEL_DEFAULT, *policy_names()],
                        value=config.cache_config.compressor,
                        label="Compressor",
                        info="none keeps every token; evict, merge, hybrid and window (frame 0 + the latest frames) "
                        "keep the cache within the budget; infinitevggt, ovggt and streamvggt are the published "
                        "codes' policies (upstream presets, the budget as their total_budget)",
                    )
                    budget = gr.Number(
                        value=config.cache_config.budget,
                        precision=0,
                        minimum=0,
                        label="Budget (tokens, summed over the global layers; 0: the model's)",
                        info=f"the model's default is {config.cache_config.budget:,} tokens, "
                        f"{config.cache_config.budget // max(int(config.depth), 1):,} per global layer; the stream "
                        "is compressed once a layer holds more (the demo model's is a few frames, the big "
                        "checkpoints keep the paper's 200,000, about 8 frames of 518x392 per layer)",
                    )
                    stride = gr.Slider(1, 30, value=1, step=1, label="Stride (use every N-th frame)")
                    max_frames = gr.Slider(1, max_frames_limit, value=default_max_frames, step=1, label="Max frames")
                    input_size = gr.Slider(
                        2 * patch,
                        int(config.img_size),
                        value=int(config.img_size),
                        step=patch,
                        label="Input size (frame width in pixels)",
                    )
                    conf_threshold = gr.Textbox(
                        value="50%",
                        label="Confidence threshold",
                        info="a percentile like 50% or an absolute value like 3.0 (none keeps every point)",
                    )
                status = gr.Markdown("Ready.", elem_id="status")
                with gr.Row():
                    downloads = {
                        name: gr.DownloadButton(DOWNLOAD_LABELS[name], visible=False, size="sm")
                        for name in OFFERED_FORMATS
                    }
            with gr.Column(scale=2, min_width=480):
                scene = gr.Model3D(
                    label="Point cloud and cameras (refreshed while streaming)",
                    clear_color=(0.97, 0.97, 0.97, 1.0),
                    height=420,
                )
                with gr.Row():
                    depth = gr.Image(
                        label="Depth of the current frame", type="pil", format="png", interactive=False, height=220
                    )
                    triage = gr.Image(
                        label="Triage map of the current frame", type="pil", format="png", interactive=False, height=220
                    )
                cache_summary = gr.Markdown("")
                chart = gr.Image(
                    label="Cache: stored tokens per layer vs budget",
                    show_label=False,  # the chart carries its own title
                    type="pil",
                    format="png",
                    interactive=False,
                )
                # Open: Gradio 6 does not render updates of a Dataframe inside a closed accordion when it is opened.
                with gr.Accordion("Per-layer numbers", open=True):
                    table = gr.Dataframe(headers=LAYER_TABLE_HEADERS, datatype="number", interactive=False)

        outputs = [status, scene, depth, triage, chart, table, cache_summary, *downloads.values()]

        def parse_controls(compressor_name, budget_value, stride_value, max_frames_value, input_size_value, conf_value):
            """The run options of the controls' values (upload and live runs alike)."""
            return _parse_options(
                config,
                compressor_name,
                budget_value,
                stride_value,
                max_frames_value,
                input_size_value,
                conf_value,
                dtype,
                refresh_every,
                preview_max_points,
            )

        hidden = [gr.update(value=None, visible=False) for _ in downloads]

        def run(
            files: list[str] | None,
            demo: bool,
            compressor_name: str,
            budget_value: float | None,
            stride_value: float,
            max_frames_value: float,
            input_size_value: float,
            conf_value: str,
            request: gr.Request,  # type: ignore[name-defined]  # gradio is imported lazily in build_app
            progress=gr.Progress(),
        ) -> Iterator[tuple]:
            session = getattr(request, "session_hash", None) or "no-session"
            if not guard.claim(session):
                raise gr.Error(BUSY_MESSAGE, print_exception=False)
            run_dir = Path(tempfile.mkdtemp(prefix="run-", dir=work_root))
            unchanged = [gr.skip() for _ in outputs[1:]]
            try:
                try:
                    options = parse_controls(
                        compressor_name, budget_value, stride_value, max_frames_value, input_size_value, conf_value
                    )
                    yield ("Starting...", None, None, None, None, None, "", *hidden)
                    while not guard.slots.acquire(timeout=0.5):
                        yield (WAITING_MESSAGE, *unchanged)
                    try:
                        yield from _stream(files, demo, options, run_dir, progress)
                    finally:
                        guard.slots.release()
                except USER_ERRORS as error:
                    message = user_message(error, run_dir)
                    yield (f"**Error:** {message}", *unchanged)
                    raise gr.Error(message, print_exception=False) from None
                except gr.Error:
                    raise
                except Exception as error:
                    logger.exception("The web demo's reconstruction failed")
                    message = f"The reconstruction failed unexpectedly ({type(error).__name__}: {error})."
                    yield (f"**Error:** {message}", *unchanged)
                    raise gr.Error(message, print_exception=False) from None
            finally:
                guard.release(session)
                shutil.rmtree(run_dir, ignore_errors=True)

        def _stream(files, demo, options: RunOptions, run_dir: Path, progress) -> Iterator[tuple]:
            notes: list[str] = []
            if demo and not demo_sequence:
                raise InputError("This page does not offer the demo sequence; upload a video or images.")
            if demo:
                yield (
                    "Preparing the demo sequence (rendered once per input size)...",
                    *[gr.skip() for _ in outputs[1:]],
                )
                source = open_demo_sequence(
                    run_dir, int(options.input_size or config.img_size), patch, options.stride, options.max_frames
                )
            else:
                source, notes = open_uploads(
                    files, run_dir, options.stride, options.max_frames, max_upload_bytes=max_upload_bytes
                )
            total = source.num_frames
            for update in stream_reconstruction(model, source, options, run_dir, total_frames=total):
                if update.done:
                    progress(1.0, desc="exports written")
                    status_text = update.status + "".join(f"\n\n- {note}" for note in [*notes, *update.notes])
                    buttons = download_updates(gr, update.exports)
                    scene_value = str(update.scene) if update.scene is not None else gr.skip()
                    yield (status_text, scene_value, *[gr.skip() for _ in range(5)], *buttons)
                    continue
                progress((update.frames_done, total), desc="frames", unit="frames")
                yield (
                    update.status,
                    str(update.scene) if update.scene is not None else gr.skip(),
                    update.depth,
                    update.triage if update.triage is not None else gr.skip(),
                    update.cache_chart,
                    {"headers": LAYER_TABLE_HEADERS, "data": update.layer_table},
                    update.cache_summary,
                    *[gr.skip() for _ in downloads],
                )

        run_event = run_button.click(
            run,
            inputs=[uploads, use_demo, compressor, budget, stride, max_frames, input_size, conf_threshold],
            outputs=outputs,
            api_name="reconstruct",
            show_progress="full",
            show_progress_on=[status],
            concurrency_limit=None,  # the guard limits runs per session and on the model
        )
        stop_button.click(None, cancels=[run_event], api_visibility="private")

        wire_live(
            gr,
            live,
            model=model,
            controls=[compressor, budget, stride, max_frames, input_size, conf_threshold],
            parse_options=parse_controls,
            guard=guard,
            work_root=work_root,
            outputs=outputs,
            downloads=downloads,
            busy_message=BUSY_MESSAGE,
        )
    return blocks


__all__ = ["BUSY_MESSAGE", "RunGuard", "WAITING_MESSAGE", "build_app"]
