"""One live (webcam) run of the web demo: frames pushed by the page, reconstructed by a worker thread (no Gradio).

The browser streams camera frames at its own pace; the model may be slower. `LiveRun` therefore decouples them: each
frame the page sends is pushed into a `PushedFrameSource` (the newest kept, older waiting frames dropped and
counted), and a worker thread runs `runner.stream_reconstruction` on it, the very loop of an upload run, keeping
its latest `RunUpdate` for the page to show. `finish` ends the stream, waits for the exports and returns the final
update (downloads included).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ..live import PushedFrameSource
from .inputs import InputError
from .runner import RunOptions, RunUpdate, stream_reconstruction

#: A live run whose page stopped sending frames (tab closed, camera stopped) ends after this many seconds.
LIVE_STALL_SECONDS = 60.0


class LiveRun:
    """A webcam run: `push` frames from the page, read `latest` / `readout`, then `finish`.

    Parameters
    ----------
    model : StreamVGGTModel
        The model, on its device.
    options : RunOptions
        The page's controls (``max_frames`` ends the run by itself after that many reconstructed frames).
    run_dir : Path
        A folder owned by this run (previews, exports).
    """

    def __init__(self, model, options: RunOptions, run_dir: Path) -> None:
        self.source = PushedFrameSource(name="webcam", max_frames=options.max_frames, stall_timeout=LIVE_STALL_SECONDS)
        self.latest: RunUpdate | None = None
        self.latest_scene: Path | None = None
        self.final: RunUpdate | None = None
        self.error: BaseException | None = None
        self.started = time.perf_counter()
        self._done = threading.Event()
        self._worker = threading.Thread(target=self._work, args=(model, options, run_dir), name="live-run", daemon=True)
        self._worker.start()

    def _work(self, model, options: RunOptions, run_dir: Path) -> None:
        try:
            for update in stream_reconstruction(model, self.source, options, run_dir):
                if update.done:
                    self.final = update
                else:
                    self.latest = update
                if update.scene is not None:
                    self.latest_scene = update.scene
        except BaseException as error:  # shown on the page by `finish` / `readout`
            self.error = error
        finally:
            self.source.close()
            self._done.set()

    @property
    def finished(self) -> bool:
        """Whether the worker is done (finished, ``max_frames`` reached, stalled, or failed)."""
        return self._done.is_set()

    def push(self, frame: Any) -> None:
        """One camera frame from the page (``[H, W, 3]`` uint8 array or PIL image); ignored once finished."""
        if frame is None or self.source.closed:
            return
        image = Image.fromarray(np.asarray(frame, dtype=np.uint8)) if not isinstance(frame, Image.Image) else frame
        self.source.push(image.convert("RGB"))

    def readout(self) -> str:
        """One Markdown line: camera frames received and their rate, frames reconstructed, frames dropped."""
        stats = self.source.stats
        camera_rate = stats.source_fps
        # From the first camera frame on (the run's own mean would count the wait for the camera).
        model_rate = stats.processed_fps or 0.0
        done = self.latest.frames_done if self.latest is not None else 0
        camera = f"{stats.received} camera frames" + (f" ({camera_rate:.1f}/s)" if camera_rate is not None else "")
        text = f"**Live:** {camera} · {done} reconstructed ({model_rate:.2f}/s) · {stats.dropped} dropped"
        if self.error is not None:
            text += f" · stopped by an error: {self.error}"
        elif self.finished:
            text += f" · ended ({stats.ended_by})"
        return text

    def finish(self, timeout: float = 600.0) -> RunUpdate:
        """End the stream, wait for the exports and return the final update (raises the run's error, if any)."""
        self.source.close("finished")
        self._done.wait(timeout)
        if self.error is not None:
            raise self.error
        if self.final is None:
            if not self.finished:
                raise InputError(f"The live run did not finish its exports within {timeout:g} s.")
            raise InputError("The live run ended before any frame was reconstructed: no camera frame arrived.")
        return self.final


__all__ = ["LIVE_STALL_SECONDS", "LiveRun"]
