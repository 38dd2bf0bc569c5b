"""The web demo's live-camera mode: the browser's webcam streams into a `LiveRun`, shown in the upload mode's panels.

`add_live_inputs` builds the camera panel (Gradio's streaming image input), its Start / Finish buttons and the
frame-rate / dropped-frames readout; `wire_live` connects them to the page's 3D view, depth and triage maps, cache
panel and download buttons. A run holds the same per-session and model slots as an upload run (`RunGuard`).
"""

# No `from __future__ import annotations`: Gradio finds the `gr.Request` parameters by their annotations.
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .inputs import InputError, user_message
from .live import LiveRun
from .runner import LAYER_TABLE_HEADERS, OFFERED_FORMATS, RunOptions

#: Seconds between two camera frames sent by the browser (10 frames per second at most).
STREAM_EVERY = 0.1
#: Seconds between two refreshes of the panels while a live run streams.
REFRESH_SECONDS = 1.0
IDLE_READOUT = "**Live:** press *Start live run*, then the camera panel's record button."


@dataclass
class LiveInputs:
    webcam: Any
    start: Any
    finish: Any
    readout: Any
    state: Any
    timer: Any


def add_live_inputs(gr) -> LiveInputs:
    """The camera panel, its buttons and its readout (call inside the page's layout)."""
    webcam = gr.Image(
        sources=["webcam"],
        streaming=True,
        type="numpy",
        label="Camera (frames stream to the model while recording)",
        elem_id="live-camera",
        webcam_options=gr.WebcamOptions(mirror=False),
    )
    with gr.Row():
        start = gr.Button("Start live run", variant="primary", elem_id="live-start")
        finish = gr.Button("Finish and export", variant="stop", elem_id="live-finish")
    readout = gr.Markdown(IDLE_READOUT, elem_id="live-readout")
    # The run of this browser session; a closed session's run is stopped and its folder removed.
    state = gr.State(None, delete_callback=_discard)
    # The panels follow the run on a timer, not on every camera frame: a frame's round trip stays small (the camera
    # keeps its rate) and each panel is sent once per refresh.
    timer = gr.Timer(REFRESH_SECONDS, active=False)
    return LiveInputs(webcam, start, finish, readout, state, timer)


def download_updates(gr, exports: dict) -> list:
    """The download buttons' updates for a finished run's exports (upload and live runs alike)."""
    return [
        gr.update(value=str(exports[name]), visible=True) if name in exports else gr.update(value=None, visible=False)
        for name in OFFERED_FORMATS
    ]


def _discard(run: Any) -> None:
    if isinstance(run, _PageRun):
        run.close()


class _PageRun:
    """A `LiveRun` with the page's bookkeeping: its folder, its guard slots (released once) and what was shown."""

    def __init__(self, model, options: RunOptions, work_root: Path, guard, session: str) -> None:
        self.run_dir = Path(tempfile.mkdtemp(prefix="live-", dir=work_root))
        self.guard, self.session = guard, session
        self.shown_frames = 0
        self.shown_scene: Path | None = None
        #: The final update (status, scene, downloads) went to the page: the timer must not overwrite it.
        self.final_shown = False
        self._released = False
        self.live = LiveRun(model, options, self.run_dir)

    def release(self) -> None:
        if not self._released:
            self._released = True
            self.guard.slots.release()
            self.guard.release(self.session)

    def close(self) -> None:
        self.live.source.close("closed")
        self.release()
        shutil.rmtree(self.run_dir, ignore_errors=True)


def wire_live(
    gr,
    live: LiveInputs,
    *,
    model,
    controls: list,
    parse_options: Callable[..., RunOptions],
    guard,
    work_root: Path,
    outputs: list,
    downloads: dict,
    busy_message: str,
) -> None:
    """Connect the camera panel to the page's panels.

    ``controls``: the compressor, budget, stride, max frames, input size and confidence threshold inputs, passed to
    ``parse_options`` in that order; ``outputs``: status, 3D view, depth, triage, chart, table, cache summary, then
    the download buttons.
    """
    panel_outputs = [live.readout, live.state, live.timer, *outputs]
    skip_panels = [gr.skip() for _ in outputs]
    hidden = [gr.update(value=None, visible=False) for _ in downloads]

    def start(  # one parameter per control: Gradio passes the request only to a positional parameter
        run: Any,
        compressor: Any,
        budget: Any,
        stride: Any,
        max_frames: Any,
        input_size: Any,
        conf_threshold: Any,
        request: gr.Request,
    ):
        if isinstance(run, _PageRun) and not run.live.finished:
            raise gr.Error("A live run is already running: finish it first.", print_exception=False)
        session = getattr(request, "session_hash", None) or "no-session"
        try:
            options = parse_options(compressor, budget, stride, max_frames, input_size, conf_threshold)
        except (InputError, ValueError) as error:
            raise gr.Error(str(error), print_exception=False) from None
        if not guard.claim(session):
            raise gr.Error(busy_message, print_exception=False)
        if not guard.slots.acquire(timeout=0.5):
            guard.release(session)
            raise gr.Error("The model is busy with another session's run; try again when it is done.")
        if isinstance(run, _PageRun):
            run.close()
        page_run = _PageRun(model, options, work_root, guard, session)
        status = "Live run started: waiting for camera frames."
        panels = (status, None, None, None, None, None, "", *hidden)
        return ("**Live:** waiting for camera frames...", page_run, gr.Timer(active=True), *panels)

    def on_frame(frame: Any, run: Any):
        if not isinstance(run, _PageRun):
            return IDLE_READOUT
        run.live.push(frame)
        if run.live.finished:
            run.release()  # max frames reached, or an error: the model is free again
        return run.live.readout()

    def refresh(run: Any):
        if not isinstance(run, _PageRun):
            return (IDLE_READOUT, run, gr.Timer(active=False), *skip_panels)
        if run.final_shown:  # a tick queued before the finish: showing the last frame would hide the downloads
            return (run.live.readout(), run, gr.Timer(active=False), *skip_panels)
        readout = run.live.readout()
        if run.live.finished and run.live.error is None:
            readout += " — press *Finish and export* for the downloads"
        update = run.live.latest
        if update is None or update.frames_done == run.shown_frames:
            return (readout, run, gr.skip(), *skip_panels)
        run.shown_frames = update.frames_done
        scene = run.live.latest_scene
        scene_value = str(scene) if scene is not None and scene != run.shown_scene and scene.exists() else gr.skip()
        run.shown_scene = scene
        return (
            readout,
            run,
            gr.skip(),
            update.status,
            scene_value,
            update.depth,
            update.triage if update.triage is not None else gr.skip(),
            update.cache_chart,
            {"headers": LAYER_TABLE_HEADERS, "data": update.layer_table},
            update.cache_summary,
            *[gr.skip() for _ in downloads],
        )

    def finish(run: Any):
        if not isinstance(run, _PageRun):
            raise gr.Error("No live run to finish: press Start live run first.", print_exception=False)
        try:
            final = run.live.finish()
        except (InputError, ValueError, OSError) as error:
            message = user_message(error, run.run_dir)
            run.close()
            yield (run.live.readout(), None, gr.Timer(active=False), f"**Error:** {message}", *skip_panels[1:])
            return
        finally:
            run.release()
        buttons = download_updates(gr, final.exports)
        scene = str(final.scene) if final.scene is not None else gr.skip()
        status = final.status + "".join(f"\n\n- {note}" for note in final.notes)
        panels = (status, scene, *[gr.skip() for _ in range(5)], *buttons)
        run.final_shown = True
        # The run's folder stays until the run is discarded (the next Start, the end of the session, the app's exit):
        # pressing Finish again offers the same files.
        yield (run.live.readout(), run, gr.Timer(active=False), *panels)

    live.start.click(
        start, inputs=[live.state, *controls], outputs=panel_outputs, api_visibility="private", concurrency_limit=None
    )
    live.timer.tick(
        refresh, inputs=[live.state], outputs=panel_outputs, api_visibility="private", show_progress="hidden"
    )
    live.webcam.stream(
        on_frame,
        inputs=[live.webcam, live.state],
        outputs=[live.readout],
        stream_every=STREAM_EVERY,
        concurrency_limit=None,
        show_progress="hidden",
        api_visibility="private",
    )
    live.finish.click(
        finish, inputs=[live.state], outputs=panel_outputs, api_visibility="private", concurrency_limit=None
    )


__all__ = ["IDLE_READOUT", "LiveInputs", "STREAM_EVERY", "add_live_inputs", "download_updates", "wire_live"]
