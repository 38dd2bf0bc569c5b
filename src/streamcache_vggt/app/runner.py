"""One reconstruction run of the web demo, as a generator of page updates (no Gradio needed here).

`stream_reconstruction` streams frames through a `ReconstructionRun` (`exports/run.py`), the run of
``streamcache-vggt reconstruct``, and yields a `RunUpdate` after every frame: progress, the frame's depth map, the
cache's state (stored tokens per layer against the budget, the triage map of the current frame) and, every
``refresh_every`` frames, a GLB of the growing point cloud with the camera frustums. The run writes the exports
(PLY, GLB, COLMAP, poses) as the CLI does; the final update offers them for download.

Shape symbols: ``H, W`` the model's input size, ``L`` global layers.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import time
import zipfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from PIL import Image

from ..exports import StreamingExport
from ..exports.run import ReconstructionRun, RunOutcome, format_bytes
from ..exports.visualization import render_triage_map
from ..hub.policy_choices import check_policy, is_preset, policy_options
from .figures import cache_chart, depth_image, enlarge, write_preview_glb
from .inputs import InputError

logger = logging.getLogger(__name__)

# The formats offered for download (labels and files come from their `EXPORTERS` entries).
OFFERED_FORMATS = ("ply", "glb", "colmap", "poses")
LAYER_TABLE_HEADERS = ["layer", "stored", "protected", "budget", "merged", "evicted"]


@dataclass(frozen=True)
class RunOptions:
    """The page's controls.

    Attributes
    ----------
    compressor : str, optional
        The memory policy: a registered compressor (``none``, ``evict``, ``merge``, ``hybrid``, ``window``) or an
        upstream preset (``infinitevggt``, ``ovggt``, ``streamvggt``; `policy_choices`); ``None`` keeps the model's.
    budget : int, optional
        Cache budget in tokens, summed over the global layers (a preset's ``total_budget``); ``None`` keeps the
        model's.
    stride : int
        Use every ``stride``-th frame.
    max_frames : int, optional
        Stop after this many frames (applied when the input is opened, with ``stride``).
    input_size : int, optional
        The processor's ``target_size`` (frame width in crop mode), a multiple of the patch size; default the
        model's ``img_size``.
    conf_threshold : float, str or None
        Confidence threshold of the shown and exported points (``"50%"`` percentile or an absolute value).
    mode : {"crop", "pad"}
        Preprocessing mode.
    refresh_every : int
        Rewrite the 3D preview every this many frames (and after the last one).
    preview_max_points : int
        Cap of the points in the 3D preview (the exported PLY / GLB keep every confident point).
    triage_layer : int, optional
        Global layer whose triage map is shown; default the middle one.
    dtype : torch.dtype
        ``torch.float32``, or ``bfloat16`` / ``float16`` to run the aggregator under autocast.
    """

    compressor: str | None = None
    budget: int | None = None
    stride: int = 1
    max_frames: int | None = None
    input_size: int | None = None
    conf_threshold: float | str | None = "50%"
    mode: str = "crop"
    refresh_every: int = 5
    preview_max_points: int = 100_000
    triage_layer: int | None = None
    dtype: torch.dtype = torch.float32

    def __post_init__(self) -> None:
        if self.compressor is not None:
            try:
                check_policy(self.compressor, "compressor")
            except ValueError as error:
                raise InputError(f"{error}.") from None
        if self.budget is not None and self.budget < 1:
            raise InputError(f"The cache budget must be a positive number of tokens, got {self.budget}.")
        if self.refresh_every < 1:
            raise InputError(f"`refresh_every` must be >= 1, got {self.refresh_every}.")
        if self.preview_max_points < 1:
            raise InputError(f"`preview_max_points` must be >= 1, got {self.preview_max_points}.")

    def cache_options(self, model_budget: int | None = None) -> dict[str, Any]:
        """The session's cache options: the compressor and budget over the model's settings, or a preset's every
        option with the budget (default ``model_budget``, the model's) as its total."""
        if self.compressor is None:
            return {} if self.budget is None else {"budget": self.budget}
        return policy_options(self.compressor, self.budget, model_budget)


@dataclass
class RunUpdate:
    """What the page shows after one step of a run.

    Attributes
    ----------
    frames_done : int
        Frames reconstructed so far.
    total_frames : int or None
        Frames the run will reconstruct, when known in advance.
    frames_per_second : float
        Mean throughput so far (decoding, preprocessing and the model; not the exports).
    status : str
        One Markdown line about the run.
    depth : PIL.Image.Image, optional
        The current frame's depth map (`figures.depth_image`, enlarged with `figures.enlarge`).
    triage : PIL.Image.Image, optional
        The current frame over its triage map (retained green, merged orange, evicted red, protected blue), enlarged.
    cache_chart : PIL.Image.Image, optional
        Stored tokens per global layer against the budget (`figures.cache_chart`).
    layer_table : list of list
        One row per global layer: `LAYER_TABLE_HEADERS`.
    cache_summary : str
        One Markdown line about the cache after the current frame.
    scene : Path, optional
        A fresh 3D preview (GLB), only in the updates where it was rewritten.
    exports : dict of str to Path
        Files to download (by `OFFERED_FORMATS` name), only in the final update.
    notes : list of str
        Warnings for the page (exports that failed, uploads left out).
    done : bool
        Whether this is the final update.
    """

    frames_done: int
    total_frames: int | None
    frames_per_second: float
    status: str
    depth: Image.Image | None = None
    triage: Image.Image | None = None
    cache_chart: Image.Image | None = None
    layer_table: list[list] = field(default_factory=list)
    cache_summary: str = ""
    scene: Path | None = None
    exports: dict[str, Path] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    done: bool = False


def check_input_size(model_config, input_size: int | None) -> int:
    """The processor's target size: ``input_size`` checked against the model's patch size (default ``img_size``)."""
    if input_size is None:
        return int(model_config.img_size)
    patch = int(model_config.patch_size)
    if input_size < 2 * patch or input_size % patch:
        raise InputError(
            f"The input size must be a multiple of the patch size {patch} and at least {2 * patch}, got {input_size}."
        )
    return int(input_size)


def _cache_state(cache, frames_done: int) -> tuple[Image.Image, list[list], str]:
    stats = cache.last_stats
    stored = [entry.stored for entry in stats]
    protected = [entry.stored - entry.retained for entry in stats]
    budgets = [entry.budget for entry in stats]
    rows = [
        [entry.layer, entry.stored, entry.stored - entry.retained, entry.budget, entry.merged, entry.evicted]
        for entry in stats
    ]
    bounded = all(budget is not None for budget in budgets)
    budget_text = f" of {sum(b for b in budgets if b is not None)} budgeted" if bounded else " (unbounded)"
    summary = (
        f"Cache after frame {frames_done}: **{sum(stored)}** tokens stored over {len(stats)} global layers"
        f"{budget_text}, {format_bytes(cache.memory_bytes())}; this frame merged "
        f"{sum(entry.merged for entry in stats)} and evicted {sum(entry.evicted for entry in stats)} tokens."
    )
    chart = cache_chart(stored, protected, budgets, title=f"Stored tokens per global layer after frame {frames_done}")
    return chart, rows, summary


def _zip(files: Iterable[Path], root: Path, target: Path) -> Path:
    with zipfile.ZipFile(target, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for file in sorted(files):
            archive.write(file, Path(file).relative_to(root).as_posix())
    return target


def offered_exports(run: ReconstructionRun, outcome: RunOutcome) -> tuple[dict[str, Path], list[str]]:
    """The downloadable file of each offered format of a finished run: its one file, or a zip of its files (named
    after the format); a format that failed (e.g. COLMAP on degenerate cameras) becomes a note."""
    files: dict[str, Path] = {}
    notes = [f"{name} export failed: {message}" for name, message in outcome.failures.items()]
    for name in OFFERED_FORMATS:
        if name in outcome.failures:
            continue
        written = run.export.files_of(name)
        if len(written) == 1:
            files[name] = written[0]
        elif written:
            files[name] = _zip(written, run.out_dir, run.out_dir.parent / f"{name}.zip")
    return files, notes


def stream_reconstruction(
    model,
    frames: Iterable[Any],
    options: RunOptions,
    run_dir: str | os.PathLike[str],
    total_frames: int | None = None,
) -> Iterator[RunUpdate]:
    """Reconstruct ``frames`` with ``model`` and yield one `RunUpdate` per frame, then a final one with the exports.

    Parameters
    ----------
    model : StreamVGGTModel
        The model (its device and weights dtype are used as they are).
    frames : iterable
        A `FrameSource` or frames the pipeline accepts (PIL images, arrays, `Frame` objects).
    options : RunOptions
        The page's controls.
    run_dir : str or Path
        A folder owned by this run (previews and exports are written there; the caller removes it).
    total_frames : int, optional
        Number of frames, for the progress bar.
    """
    from ..image_processing_streamvggt import StreamVGGTImageProcessor

    run_dir = Path(run_dir)
    preview_dir = run_dir / "preview"
    preview_dir.mkdir(parents=True, exist_ok=True)
    target_size = check_input_size(model.config, options.input_size)
    processor = StreamVGGTImageProcessor.from_model_config(model.config, mode=options.mode, target_size=target_size)
    exports_dir = run_dir / "exports"
    run = ReconstructionRun(StreamingExport(exports_dir, OFFERED_FORMATS, options.conf_threshold))
    run.open()
    session = run.begin(model, frames, **options.cache_options(model.config.cache_config.budget))
    cache = session.cache
    num_layers = len(cache.layers)
    triage_layer = num_layers // 2 if options.triage_layer is None else options.triage_layer
    if not 0 <= triage_layer < num_layers:
        raise InputError(f"The triage layer must be in [0, {num_layers - 1}], got {triage_layer}.")
    cache.triage_layer = triage_layer
    compressor = options.compressor if options.compressor and is_preset(options.compressor) else (
        session.cache_config.compressor
    )
    budget_text = f", budget {session.cache_config.budget} tokens" if cache.compressor.bounded else ""

    # The 3D preview's points and cameras (the exports are written by the run, frame by frame).
    collected: dict[str, list] = {name: [] for name in ("image", "world_points", "world_points_conf", "extrinsics",
                                                        "intrinsics")}
    # The preview keeps every `step`-th pixel so that a refresh reads about 4x the cap of points at most.
    pixel_step = 1

    def write_scene(frames_done: int) -> Path:
        """The point cloud and cameras so far, as a GLB preview named after the frame count."""
        scene = preview_dir / f"scene_{frames_done:06d}.glb"
        write_preview_glb(
            collected["image"],
            collected["world_points"],
            collected["world_points_conf"],
            collected["extrinsics"],
            collected["intrinsics"],
            scene,
            options.conf_threshold,
            options.preview_max_points,
            pixel_step,
        )
        return scene

    last_scene: Path | None = None
    started = time.perf_counter()
    done = 0
    for result in run.stream(processor, dtype=options.dtype):
        for name in collected:
            collected[name].append(result[name])
        done += 1
        elapsed = time.perf_counter() - started
        if done == 1:
            height, width = result["depth"].shape
            expected = total_frames or 50
            pixel_step = max(1, math.ceil(math.sqrt(expected * height * width / (4 * options.preview_max_points))))
        chart, rows, summary = _cache_state(cache, done)
        labels = cache.last_triage_map
        triage = None if labels is None else enlarge(render_triage_map(result["image"], labels[0, -1]))
        scene = None
        if done % options.refresh_every == 0:
            scene = write_scene(done)
            if last_scene is not None:
                last_scene.unlink(missing_ok=True)  # the page has its own copy of every file it was sent
            last_scene = scene
        of_total = f"/{total_frames}" if total_frames else ""
        yield RunUpdate(
            frames_done=done,
            total_frames=total_frames,
            frames_per_second=done / max(elapsed, 1e-9),
            status=f"Frame {done}{of_total} · {done / max(elapsed, 1e-9):.2f} frames/s · compressor {compressor}"
            + budget_text,
            depth=enlarge(depth_image(result["depth"], result["depth_conf"])),
            triage=triage,
            cache_chart=chart,
            layer_table=rows,
            cache_summary=summary,
            scene=scene,
        )
    if run.error is not None:
        # A bad frame, or a model without the camera, depth and point heads: the page shows the CLI's message.
        raise run.error
    if done == 0:
        raise InputError("No frame was reconstructed: the input holds no frame for this selection.")
    elapsed = time.perf_counter() - started

    scene = write_scene(done) if done % options.refresh_every else None
    outcome = run.finish()
    exports, notes = offered_exports(run, outcome)
    fps = done / max(elapsed, 1e-9)
    yield RunUpdate(
        frames_done=done,
        total_frames=done,
        frames_per_second=fps,
        status=f"Done: {done} frames in {elapsed:.1f} s ({fps:.2f} frames/s) · compressor {compressor}"
        + budget_text
        + f" · peak cache memory {format_bytes(outcome.peak_cache_bytes)}",
        scene=scene,
        exports=exports,
        notes=notes,
        done=True,
    )


def remove_run_dir(run_dir: str | os.PathLike[str]) -> None:
    shutil.rmtree(run_dir, ignore_errors=True)


__all__ = [
    "OFFERED_FORMATS",
    "LAYER_TABLE_HEADERS",
    "RunOptions",
    "RunUpdate",
    "check_input_size",
    "remove_run_dir",
    "offered_exports",
    "stream_reconstruction",
]
