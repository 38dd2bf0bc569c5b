"""The export formats, declared once: `Exporter`, the registry `EXPORTERS` (`register_exporter` adds a plug-in) and
the whole-scene export of a `Reconstruction` to several of them (`export_reconstruction`).

The streamed export (`streaming.StreamingExport`) reads the same registry for what to write per frame and at the
end; everything here is re-exported by the package (``from streamcache_vggt.exports import EXPORTERS``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .colmap import COLMAP_DIRNAME, COLMAP_MODEL_FILES, COLMAP_SPARSE_DIR, write_colmap
from .depth import DEPTH_DIRNAME, DEPTH_METADATA_FILENAME, write_depth
from .frame_writers import ColmapImageWriter, DepthFrameWriter, FrameWriter, TumFrameWriter
from .glb import GLB_FILENAME, _import_trimesh, write_glb
from .ply import PLY_FILENAME, write_ply
from .poses import POSES_FILENAME, TUM_FILENAME, write_poses
from .reconstruction import BaseReconstruction

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Exporter:
    """One export format, declared once with everything its users need: `export_reconstruction`, the streamed export
    (`StreamingExport`), ``reconstruct --export`` (its help lists `EXPORTERS`) and the web demo (its labels).

    Attributes
    ----------
    name : str
        Format name, as given to `export_reconstruction` / ``--export``.
    write : callable
        ``write(recon, out_dir, **options) -> list[Path]``: the whole-scene product (also of a streamed run, from
        the frames on disk, with ``frame_writer.finish_options``).
    description : str
        One line for help texts.
    uses_conf_threshold : bool
        Whether `write` takes ``conf_threshold`` (point-based formats, and the depth PNG mask).
    label : str
        What the web demo's download button says.
    files : tuple of str
        The whole-scene files it writes, relative to the output folder (a ``filename`` option adds its own); a
        previous run's files are recognised (and cleaned) by these names.
    points : bool
        Whether the whole-scene product is a point selection (a streamed export then keeps the frames' points).
    frame_writer : type of FrameWriter, optional
        What it writes per frame while streaming (`frame_writers.py`); ``None``: whole scene only.
    check : callable, optional
        Called when an export is set up, to fail before streaming (e.g. an optional dependency is missing).
    """

    name: str
    write: Callable[..., list[Path]]
    description: str
    uses_conf_threshold: bool
    label: str = ""
    files: tuple[str, ...] = ()
    points: bool = False
    frame_writer: type[FrameWriter] | None = None
    check: Callable[[], Any] | None = None


_COLMAP_MODEL = tuple(f"{COLMAP_DIRNAME}/{COLMAP_SPARSE_DIR.as_posix()}/{name}" for name in COLMAP_MODEL_FILES)

#: Every export format, by name (`register_exporter` adds one).
EXPORTERS: dict[str, Exporter] = {
    exporter.name: exporter
    for exporter in (
        Exporter("ply", write_ply, "coloured binary PLY point cloud (points.ply)", True, label="Point cloud (PLY)",
                 files=(PLY_FILENAME,), points=True),
        Exporter("glb", write_glb, "GLB scene with points and camera frustums (scene.glb)", True,
                 label="Scene with cameras (GLB)", files=(GLB_FILENAME,), points=True, check=_import_trimesh),
        Exporter("colmap", write_colmap, "COLMAP text model with frames (colmap/sparse/0, colmap/images)", True,
                 label="COLMAP model (zip)", files=_COLMAP_MODEL, points=True, frame_writer=ColmapImageWriter),
        Exporter("depth", write_depth, "per-frame float depth (.npy/.npz) and 16-bit PNG (depth/)", True,
                 label="Depth maps (zip)", files=(f"{DEPTH_DIRNAME}/{DEPTH_METADATA_FILENAME}",),
                 frame_writer=DepthFrameWriter),
        Exporter("poses", write_poses, "camera poses JSON and TUM trajectory (poses.json, trajectory_tum.txt)", False,
                 label="Camera poses (JSON + TUM, zip)", files=(POSES_FILENAME, TUM_FILENAME),
                 frame_writer=TumFrameWriter),
    )
}


def register_exporter(exporter: Exporter) -> Exporter:
    """Add a format to `EXPORTERS` (a plug-in format: nothing else to edit); a name already taken is an error."""
    if exporter.name in EXPORTERS and EXPORTERS[exporter.name] != exporter:
        raise ValueError(f"export format {exporter.name!r} is already registered to {EXPORTERS[exporter.name]!r}")
    if not exporter.name or "," in exporter.name or exporter.name != exporter.name.strip().lower():
        raise ValueError(f"export format names are lower-case words without commas, got {exporter.name!r}")
    EXPORTERS[exporter.name] = exporter
    return exporter


def formats_help() -> str:
    """``"ply, glb, colmap, depth, poses"``: the registered format names, for help texts."""
    return ", ".join(EXPORTERS)


def parse_formats(formats: str | Iterable[str]) -> list[str]:
    """``"ply,glb"`` or ``["ply", "glb"]`` -> validated, de-duplicated format names (``"all"`` = every format)."""
    names = formats.split(",") if isinstance(formats, str) else list(formats)
    names = [name.strip().lower() for name in names if name.strip()]
    if "all" in names:
        return list(EXPORTERS)
    unknown = [name for name in names if name not in EXPORTERS]
    if unknown:
        raise ValueError(f"Unknown export format(s) {unknown}; known formats: {', '.join(EXPORTERS)} (or 'all').")
    if not names:
        raise ValueError(f"No export format given; choose among {', '.join(EXPORTERS)}.")
    return list(dict.fromkeys(names))


class ExportError(ValueError):
    """Some formats failed; the others were written.

    Attributes
    ----------
    failures : dict
        Format name -> the exception it raised.
    files : list of Path
        The files of the formats that succeeded.
    """

    def __init__(self, failures: Mapping[str, BaseException], files: list[Path]) -> None:
        self.failures = dict(failures)
        self.files = files
        details = "; ".join(f"{name}: {error}" for name, error in self.failures.items())
        super().__init__(f"export of {sorted(self.failures)} failed ({details}); the other formats were written")


def export_reconstruction(
    recon: BaseReconstruction,
    out_dir: str | os.PathLike[str],
    formats: str | Iterable[str] = "all",
    conf_threshold: float | str | None = None,
    options: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[Path]:
    """Write a reconstruction in several formats.

    Parameters
    ----------
    recon : Reconstruction
        The reconstruction.
    out_dir : str or Path
        Output folder (created); every format writes its own files or subfolder there.
    formats : str or iterable of str, default "all"
        Names from `EXPORTERS`, as a list or a comma-separated string.
    conf_threshold : float, str or None
        Shared confidence threshold (absolute value or ``"P%"`` percentile, see `confidence_mask`), passed to
        every format that uses one.
    options : mapping, optional
        Per-format keyword arguments, e.g. ``{"ply": {"voxel_size": 0.01}, "depth": {"float_format": "npz"}}``.

    Returns
    -------
    list of Path
        Every file written, in format order.

    Raises
    ------
    ExportError
        When some formats failed: after every other format was written (`ExportError.failures` holds the errors).
    """
    names = parse_formats(formats)
    options = dict(options or {})
    unknown = sorted(set(options) - set(names))
    if unknown:
        raise ValueError(f"Options given for format(s) {unknown} that are not exported (exporting {names}).")
    written: list[Path] = []
    failures: dict[str, BaseException] = {}
    for name in names:
        exporter = EXPORTERS[name]
        kwargs = dict(options.get(name, {}))
        if exporter.uses_conf_threshold:
            kwargs.setdefault("conf_threshold", conf_threshold)
        try:
            files = exporter.write(recon, out_dir, **kwargs)
        except (ValueError, OSError, ImportError, RuntimeError) as error:  # the other formats are still written
            logger.warning(f"The {name} export failed: {error}")
            failures[name] = error
            continue
        logger.info(f"Exported {name}: {len(files)} file(s) under {out_dir}.")
        written.extend(files)
    if failures:
        raise ExportError(failures, written)
    return written


__all__ = [
    "EXPORTERS",
    "ExportError",
    "Exporter",
    "export_reconstruction",
    "formats_help",
    "parse_formats",
    "register_exporter",
]
