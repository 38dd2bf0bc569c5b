"""`ReconstructionRun`: one resumable streamed reconstruction into an output folder (not part of the hub code).

The run owns everything between "frames in" and "files out" that ``streamcache-vggt reconstruct`` and the web demo
share: the run state (``frame_store/run.json``: the settings that shape the outputs, and whether the run completed),
the streaming session (saved every ``save_every`` frames and when the run stops early; restored by a resumed run),
the streamed exports (`StreamingExport`), the flush of an interrupted run and the peak cache bytes. Its callers only
turn their arguments into a run and display what it yields.

>>> run = ReconstructionRun(StreamingExport("out", "ply,poses", "50%"), settings={"input": "video.mp4"})
>>> run.open(resume=False, overwrite=False)       # before the model loads: the folder and the saved run
>>> session = run.begin(model, open_frame_source("video.mp4"), compressor="evict", budget=50_000)
>>> for result in run.stream(processor):          # one pipeline result per frame, exported as it arrives
...     show(result)                               # run.request_stop() (or break): `finish` flushes what was done
>>> outcome = run.finish()                        # whole-scene exports, the session saved for a resume

A bad frame mid-stream (a `ValueError` or `OSError`) ends the stream: the frames done are still exported and the
error is reported in the `RunOutcome`. Any other exception propagates and leaves the folder as the last saved
session left it (``resume=True`` continues from there).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from PIL import Image

from ..frame_sources import FrameReducer, FrameSource
from .streaming import StreamingExport, check_output_dir

if TYPE_CHECKING:
    import torch

    from ..configuration_streamvggt import StreamCacheConfig
    from ..modeling_streamvggt import StreamVGGTModel
    from ..stream_session import StreamVGGTSession

logger = logging.getLogger(__name__)

RUN_STATE_FILENAME = "run.json"
SESSION_FILENAME = "session.safetensors"
RUN_STATE_VERSION = 1


def format_bytes(count: float) -> str:
    """``1536`` -> ``"1.5 KiB"`` (B, KiB, MiB, GiB)."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if count < 1024 or unit == "GiB":
            return f"{count:.1f} {unit}" if unit != "B" else f"{int(count)} B"
        count /= 1024
    return f"{count:.1f} GiB"


@dataclass
class RunOutcome:
    """What a run did.

    Attributes
    ----------
    frames : int
        Frames in the outputs (kept from an interrupted run plus streamed now).
    streamed : int
        Frames streamed by this run.
    resumed_after : int
        Frames kept from the run it resumed (0 for a new run).
    seconds : float
        Time spent streaming (decoding, preprocessing, the model and the per-frame exports).
    peak_cache_bytes : int
        Largest `StreamVGGTCache.memory_bytes` after a frame.
    compressor : str or None
        The session's compressor (``None`` when no session was opened).
    complete : bool
        Whether every frame of the input is in the outputs.
    files : list of Path
        Every output file, sorted.
    failures : dict
        Format name -> error message of each export that failed (the others were written).
    error : Exception, optional
        The bad frame that ended the stream early (the outputs hold the frames before it).
    """

    frames: int
    streamed: int
    resumed_after: int
    seconds: float
    peak_cache_bytes: int
    compressor: str | None
    complete: bool
    files: list[Path] = field(default_factory=list)
    failures: dict[str, str] = field(default_factory=dict)
    error: BaseException | None = None


class ReconstructionRun:
    """A resumable streamed reconstruction (see the module docstring).

    Parameters
    ----------
    export : StreamingExport
        The exports of the run, into its output folder (checked with `check_output_dir`).
    settings : mapping, optional
        What shapes the outputs (input, model, cache options, frame selection, formats, ...), JSON-serialisable:
        saved in the run state, and a resumed run must be started with the same settings.
    save_every : int, default 0
        Save the session every this many frames (0: only when the run stops early), for a resume after a crash.
    """

    def __init__(
        self, export: StreamingExport, settings: Mapping[str, Any] | None = None, save_every: int = 0
    ) -> None:
        if save_every < 0:
            raise ValueError(f"save_every must be >= 0 (0: only when the run stops early), got {save_every}")
        self.out_dir = check_output_dir(export.out_dir)
        self.export = export
        self.settings = dict(settings or {})
        self.save_every = save_every
        self.state_path = self.export.store.directory / RUN_STATE_FILENAME
        self.session_path = self.export.store.directory / SESSION_FILENAME
        self.session: StreamVGGTSession | None = None
        self.model: StreamVGGTModel | None = None
        self.remaining: Any = None
        self.resumed_after = 0
        self.complete = False
        self.streamed = 0
        self.peak_cache_bytes = 0
        self.error: BaseException | None = None
        self.stop_requested = False
        self._saved_state: dict[str, Any] | None = None
        self._overwrite = False
        self._outputs_started = False
        self._started: float | None = None
        self._seconds = 0.0

    @property
    def formats(self) -> list[str]:
        return self.export.formats

    # ------------------------------------------------------------------ before the model loads

    def open(self, resume: bool = False, overwrite: bool = False) -> None:
        """Check the output folder for this run, touching nothing (cheap: call it before loading the model).

        ``resume=True`` needs a run state in the folder saved with the same settings; otherwise the folder must hold
        no output of a previous run unless ``overwrite=True`` (they are deleted when the run begins).
        """
        if resume:
            self._saved_state = self._read_state()
            self._check_same_settings(self._saved_state["settings"])
            return
        existing = self.export.existing_outputs()
        if existing and not overwrite:
            raise ValueError(
                f"--out {str(self.out_dir)!r} already holds the outputs of a previous run ({', '.join(existing)}); "
                "pass --resume to continue it, --overwrite to replace them (other files stay), or choose another "
                "folder"
            )
        self._overwrite = overwrite

    def _read_state(self) -> dict[str, Any]:
        path, out_dir = self.state_path, self.out_dir
        if not path.is_file():
            raise ValueError(
                f"--resume: {str(out_dir)!r} holds no run to resume (no {path.relative_to(out_dir)}); start the run "
                "without --resume"
            )
        try:
            state = json.loads(path.read_text())
            settings, complete = state["settings"], bool(state["complete"])
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise ValueError(
                f"--resume: {path} is not a readable run state ({error}); start over with --overwrite"
            ) from None
        if state.get("format_version") != RUN_STATE_VERSION:
            raise ValueError(f"--resume: {path} has an unsupported format {state.get('format_version')!r}")
        return {"settings": settings, "complete": complete}

    def _check_same_settings(self, saved: Mapping[str, Any]) -> None:
        names = list(dict.fromkeys([*self.settings, *saved]))
        differing = [
            f"{name} {saved.get(name)!r} (run) vs {self.settings.get(name)!r} (now)"
            for name in names
            if saved.get(name) != self.settings.get(name)
        ]
        if differing:
            raise ValueError(
                f"--resume: the run in {str(self.out_dir)!r} was started with other options: {'; '.join(differing)}; "
                "resume with the same options, or start over with --overwrite"
            )

    def _write_state(self, complete: bool) -> None:
        temporary = self.state_path.with_suffix(".json.tmp")
        state = {"format_version": RUN_STATE_VERSION, "settings": self.settings, "complete": complete}
        temporary.write_text(json.dumps(state, indent=2))
        os.replace(temporary, self.state_path)

    # ------------------------------------------------------------------ the stream

    def begin(
        self, model: StreamVGGTModel, source: Any, compile: bool | dict[str, Any] = False, **cache_options: Any
    ) -> StreamVGGTSession:
        """Start the run with ``model`` on ``source`` (a `FrameSource`, a path or an iterable of frames).

        A resumed run restores its last saved session and skips the frames already in the outputs; a new one opens a
        session with ``cache_options`` (`StreamCacheConfig` fields) and ``compile``. Returns the session (its cache
        can be configured before the first frame, e.g. ``session.cache.triage_layer``).
        """
        from ..stream_loop import resolve_cache_config
        from ..stream_session import StreamVGGTSession

        self.model = model
        state = self._saved_state
        keep: int | None = None
        session = None
        if state is not None:
            if state["complete"]:
                keep = self.export.store.count_records()
            elif self.session_path.is_file():
                # The saved cache settings are compared with the run's before the session is restored (nothing
                # is allocated for a file that claims another budget).
                self._check_session_cache(resolve_cache_config(model.config.cache_config, **cache_options))
                signature = StreamVGGTSession.saved_signature(self.session_path) or {}
                saved_dtype = _torch_dtype(signature.get("dtype"))
                session = model.load_session(
                    self.session_path, device=model.device, dtype=saved_dtype, compile=compile
                )
                keep = session.frames_seen
            else:
                keep = 0
                logger.warning("no saved session in the run folder: starting again from the first frame")
        if session is None:
            session = model.new_session(compile=compile, **cache_options)
        self.session = session
        self.remaining = source
        if state is None:
            # A new run writes nothing (and --overwrite deletes nothing) before its first frame: a source that never
            # gives one (a live stream that is not running, garbage on standard input) leaves the folder as it was.
            return session
        last = self._start_outputs(keep)
        self.resumed_after = self.export.frames
        self.complete = bool(state["complete"])
        self.remaining = None if self.complete else source
        if last is not None and not self.complete:
            self.remaining = _frames_after(source, last["source_index"], self.resumed_after)
            if self.remaining is None:
                self.complete = True
        return session

    def _check_session_cache(self, expected: StreamCacheConfig) -> None:
        """Refuse a saved session whose cache settings are not the run's: an edited file is a different run (a budget
        raised in it would lift the cache's bound), and nothing was changed in the folder yet."""
        from ..configuration_streamvggt import StreamCacheConfig
        from ..stream_session import StreamVGGTSession

        try:  # normalised as the session would restore it (defaults filled, types as the config keeps them)
            saved = StreamCacheConfig.from_options(StreamVGGTSession.saved_cache_config(self.session_path)).to_dict()
        except (TypeError, ValueError) as error:
            raise ValueError(f"--resume: the saved session {str(self.session_path)!r}: {error}") from error
        wanted = expected.to_dict()
        differing = [
            f"{name} {saved.get(name)!r} (session) vs {wanted.get(name)!r} (run)"
            for name in sorted(type(expected).option_names())
            if saved.get(name) != wanted.get(name)
        ]
        if differing:
            raise ValueError(
                f"--resume: the saved session {str(self.session_path)!r} has other cache settings than the run it "
                f"belongs to: {'; '.join(differing)}; a session edited by hand is another run: start over with "
                "--overwrite"
            )

    def _start_outputs(self, keep: int | None = None) -> dict | None:
        """Create the outputs (a new run: at its first frame) and the run state; the last kept record, if any."""
        if self._saved_state is None and self._overwrite:
            self.export.clean()
        last = self.export.start(resume_frames=keep)
        self._write_state(bool(self._saved_state and self._saved_state["complete"]))
        self._outputs_started = True
        return last

    @property
    def total_frames(self) -> int | None:
        """Frames left to stream, when the source tells it (``0`` when nothing is left)."""
        if self.remaining is None:
            return 0
        return getattr(self.remaining, "num_frames", None)

    def stream(
        self, processor: Any = None, dtype: torch.dtype | None = None, on_error: str | None = None
    ) -> Iterator[dict[str, Any]]:
        """Stream the frames still to do; yields each frame's pipeline result once its per-frame exports are written.

        Parameters
        ----------
        processor : StreamVGGTImageProcessor, optional
            Preprocessing (default: built from the model config).
        dtype : torch.dtype, optional
            The compute dtype. A model whose weights are already in it (`load_model(..., dtype=)`, the CLI) runs
            as it is; a float32 model runs its aggregator under autocast to it (``None`` / float32: no autocast),
            entered around each step, so the consumer may resume the generator from another thread.
        on_error : {"raise", "skip"}, optional
            What to do with an odd-sized frame of a path or `FrameSource` input.
        """
        import torch

        from ..hub.loading import autocast_context
        from ..pipeline_streamvggt import StreamingReconstructionPipeline

        if self.model is None or self.session is None:
            raise ValueError("call begin(model, source) before stream()")
        model, session = self.model, self.session
        self._started = time.perf_counter()
        if self.remaining is None:
            return
        frames = self.remaining
        if not isinstance(frames, (str, os.PathLike, FrameSource)):
            frames = iter(frames)  # a list would make the pipeline eager: progress must move frame by frame
        pipe = StreamingReconstructionPipeline(model=model, image_processor=processor, device=model.device)
        if isinstance(frames, FrameSource):  # memory follows the model's input size, not the source's resolution
            frames.reduce_frames(model_input_reducer(pipe.image_processor))
        source_options = {} if on_error is None else {"on_error": on_error}
        # Weights cast once (the model's dtype) need no autocast, which would cast float32 weights every step.
        autocast_dtype = torch.float32 if dtype is None or dtype == model.dtype else dtype
        try:
            results: Iterator[dict[str, Any]] | None = None
            while True:
                try:
                    if results is None:
                        results = iter(pipe(frames, session=session, **source_options))
                    with autocast_context(model.device, autocast_dtype):
                        result = next(results, None)
                    if result is None:
                        # A source ended by a stop stays resumable; one that gave no frame leaves nothing to complete.
                        self.complete = not self.stop_requested and self._outputs_started
                        return
                    if not self._outputs_started:
                        self._start_outputs()
                    self.export.add_frame(result)
                except (ValueError, OSError) as error:  # a bad frame mid-stream: keep and export the frames done
                    self.error = error
                    return
                self.streamed += 1
                self.peak_cache_bytes = max(self.peak_cache_bytes, session.cache.memory_bytes())
                if self.save_every and self.export.frames % self.save_every == 0:
                    self._save_session()
                yield result
                if self.stop_requested:
                    return
        finally:
            self._seconds = time.perf_counter() - self._started

    def request_stop(self) -> None:
        """Stop after the current frame (e.g. on Ctrl-C): the stream ends, `finish` flushes the frames done and the run
        stays resumable, even when the source happened to end at the same time. Safe to call from a signal handler."""
        self.stop_requested = True  # first: the source ending now must not read as a complete run
        if isinstance(self.remaining, FrameSource):
            self.remaining.request_stop()  # a live source waiting for its next frame ends now

    def _save_session(self) -> None:
        if self.session is None:
            return
        temporary = self.session_path.with_suffix(".safetensors.tmp")
        self.session.save(temporary)
        os.replace(temporary, self.session_path)

    # ------------------------------------------------------------------ the end (also of an interrupted run)

    def finish(self) -> RunOutcome:
        """Flush the run: the run state (complete, or the session saved where it stopped) and the whole-scene exports.

        Call it after the stream ended or was left early (an interrupt): the outputs then hold every frame done and
        ``resume=True`` continues exactly after them.
        """
        if self._started is not None and not self._seconds:
            self._seconds = time.perf_counter() - self._started
        session = self.session
        if not self._outputs_started:  # no frame arrived: nothing was written, nothing is
            return RunOutcome(
                frames=0,
                streamed=0,
                resumed_after=0,
                seconds=self._seconds,
                peak_cache_bytes=0,
                compressor=None if session is None else session.cache_config.compressor,
                complete=False,
                error=self.error,
            )
        if self.complete:
            self._write_state(complete=True)
            self.session_path.unlink(missing_ok=True)  # nothing left to resume
        elif session is not None and session.frames_seen == self.export.frames and self.streamed:
            self._save_session()  # a resume continues exactly here
        exported = self.export.finish()
        return RunOutcome(
            frames=exported.frames,
            streamed=self.streamed,
            resumed_after=self.resumed_after,
            seconds=self._seconds,
            peak_cache_bytes=self.peak_cache_bytes,
            compressor=None if session is None else session.cache_config.compressor,
            complete=self.complete,
            files=exported.files,
            failures=exported.failures,
            error=self.error,
        )


def model_input_reducer(processor: Any) -> FrameReducer:
    """A frame reducer (`FrameSource.reduce_frames`) that resizes a frame to the size ``processor`` resizes it to.

    The processor's own resize then finds the frame at its size and copies it, so that its output is bit for bit the
    one of the full frame, while a source of 8K frames queues frames of the model's size. Frames that are not RGB
    are left alone (the processor converts them before it resizes), and so are frames it would enlarge.
    """
    resample = getattr(processor, "resample", None)
    resample = Image.Resampling.BICUBIC if resample is None else resample

    def reduce(image: Image.Image) -> Image.Image:
        if image.mode != "RGB":
            return image
        height, width = processor.get_resized_size(image.height, image.width)
        if width * height >= image.width * image.height:
            return image
        return image.resize((width, height), resample)

    return reduce


def _torch_dtype(name: str | None) -> torch.dtype | None:
    if not name:
        return None
    import torch

    return getattr(torch, name)


def _frames_after(source: Any, index: int, done: int) -> Any:
    """The frames of ``source`` after ``done`` frames, the last at source index ``index`` (``None``: none left)."""
    if not isinstance(source, FrameSource):
        raise ValueError("a resumed run needs a FrameSource input (a video, an image folder or a glob)")
    return source.after(index, done)


__all__ = [
    "RUN_STATE_FILENAME",
    "SESSION_FILENAME",
    "ReconstructionRun",
    "RunOutcome",
    "format_bytes",
    "model_input_reducer",
]
