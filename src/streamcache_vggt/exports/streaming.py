"""`StreamingExport`: export a stream while it runs, with host memory independent of its length.

>>> export = StreamingExport("out", formats="ply,poses,depth", conf_threshold="50%")
>>> export.start()
>>> for result in pipe("video.mp4"):
...     export.add_frame(result)          # per-frame products, written now
>>> outcome = export.finish()             # whole-scene products, built from what is on disk

Per frame, as it arrives: the frame's chunk and record in the `frame_store.FrameStore` (``frame_store/``) and what
each format's `FrameWriter` writes per frame (the depth export's float maps ``depth/<frame>.npy``, the COLMAP
export's image ``colmap/images/<frame>.png``, one line appended to ``trajectory_tum.txt``). At the end, from the
files: each format's whole-scene product (``points.ply``, ``scene.glb``, the COLMAP model, the depth PNGs and
``depth.json`` (their scale and percentile need the whole sequence), ``poses.json`` and the TUM file, rewritten
from the records). Only the selected points (a capped `selection.PointReservoir`) and the cameras are held in memory
at the end. Nothing here names a format: what a format needs is declared once, in its `Exporter` entry.

A failing format does not stop the others: its error is recorded in the `ExportResult`, the other formats are
written. Output folders are checked (creatable, writable, not a file) by `check_output_dir` before any frame.
"""

from __future__ import annotations

import inspect
import logging
import os
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .file_names import safe_file_stem, unique_file_stem
from .formats import EXPORTERS, parse_formats
from .frame_store import FrameStore
from .frame_writers import FrameWriter
from .reconstruction import frame_file_stem

logger = logging.getLogger(__name__)

#: Files of the frame store folder (all the run's own: chunks, records, run state, session, unfinished writes).
_STORE_SUFFIXES = (".npz", ".jsonl", ".json", ".safetensors", ".tmp")


def point_formats() -> list[str]:
    """Formats whose whole-scene product is a point selection, and so read point chunks (`Exporter.points`)."""
    return [name for name, exporter in EXPORTERS.items() if exporter.points]


def check_output_dir(path: str | os.PathLike[str]) -> Path:
    """Check that ``path`` is (or can become) a writable folder, without leaving anything behind.

    Raises a `ValueError` naming the folder when it is an existing file, cannot be created, or is not writable.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"output folder {str(path)!r} is an existing file; expected a folder (existing, or to create)")
    missing = [parent for parent in (path, *path.parents) if not parent.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ValueError(
            f"cannot create output folder {str(path)!r}: {error.strerror or error}; expected a folder that can be "
            "created"
        ) from error
    try:
        handle, probe = tempfile.mkstemp(prefix=".write-check-", dir=path)
        os.close(handle)
        os.remove(probe)
    except OSError as error:
        raise ValueError(
            f"output folder {str(path)!r} is not writable: {error.strerror or error}; expected a folder this user can "
            "write to"
        ) from error
    finally:
        for created in missing:  # validation only: the folders are made when the run starts
            try:
                created.rmdir()
            except OSError:
                break
    return path


@dataclass
class ExportResult:
    """What a streamed export wrote.

    Attributes
    ----------
    frames : int
        Frames in the exports.
    files : list of Path
        Every output file of the run (per-frame and whole-scene), sorted.
    failures : dict
        Format name -> error message, for each format that failed (its other files may be incomplete).
    """

    frames: int
    files: list[Path] = field(default_factory=list)
    failures: dict[str, str] = field(default_factory=dict)


class StreamingExport:
    """Export a stream frame by frame (see the module docstring).

    Parameters
    ----------
    out_dir : str or Path
        Output folder (checked with `check_output_dir`).
    formats : str or iterable of str
        Names from `EXPORTERS` (``"ply,glb,colmap,depth,poses"`` or ``"all"``).
    conf_threshold : float, str or None
        Shared confidence threshold (see `confidence_mask`; percentiles are over the whole stream).
    options : mapping, optional
        Per-format keyword arguments of the ``write_*`` functions, e.g. ``{"ply": {"max_points": 10**6}}``;
        checked now, so a typo fails before the first frame.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        formats: str | Iterable[str] = "ply,poses",
        conf_threshold: float | str | None = None,
        options: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.formats = parse_formats(formats)
        self.conf_threshold = conf_threshold
        self.options = {name: dict((options or {}).get(name, {})) for name in self.formats}
        unknown = sorted(set(options or {}) - set(self.formats))
        if unknown:
            raise ValueError(f"Options given for format(s) {unknown} that are not exported (exporting {self.formats}).")
        for name, kwargs in self.options.items():
            accepted = set(inspect.signature(EXPORTERS[name].write).parameters) - {"recon", "out_dir"}
            bad = sorted(set(kwargs) - accepted)
            if bad:
                raise ValueError(f"Unknown option(s) {bad} for the {name} export; accepted: {sorted(accepted)}.")
        for name in self.formats:
            check = EXPORTERS[name].check
            if check is not None:
                check()  # fail before streaming, not after
        self._writers: dict[str, FrameWriter] = {
            name: writer(self.out_dir, self.options[name])
            for name in self.formats
            if (writer := EXPORTERS[name].frame_writer) is not None
        }
        self.depth_format = next(
            (writer.float_depth_format for writer in self._writers.values() if writer.float_depth_format), None
        )
        sources = {
            self.options[name].get("source", "world_points") for name in self.formats if EXPORTERS[name].points
        }
        chunk_fields: list[str] = ["images"] if sources else []
        if "world_points" in sources:
            chunk_fields += ["world_points", "world_points_conf"]
        if "depth" in sources:
            chunk_fields += ["depth", "depth_conf"]
        self.store = FrameStore(self.out_dir, chunk_fields, self.depth_format)
        self.failures: dict[str, str] = {}
        self.frames = 0
        self._stems: set[str] = set()

    # ------------------------------------------------------------------ the output folder

    def _our_files(self, formats: Iterable[str] | None = None) -> list[Path]:
        """Existing files of the output folder written by a streamed export or `export_reconstruction` (of any
        format, or of ``formats`` only, without the frame store).

        Only files known to be outputs: each format's declared files (`Exporter.files`), the frame store, and the
        per-frame files named by a run's manifests (the frame store's records, and each `FrameWriter`'s own, such as
        ``depth/depth.json`` or the COLMAP ``images.txt``); a file of someone else is never listed, whatever its name.
        """
        out = self.out_dir
        exporters = list(EXPORTERS.values()) if formats is None else [EXPORTERS[name] for name in formats]
        files = {out / name for exporter in exporters for name in exporter.files}
        files.update(
            out / str(self.options[exporter.name]["filename"])
            for exporter in exporters
            if self.options.get(exporter.name, {}).get("filename")
        )
        stems: set[str] = set()
        if self.store.directory.is_dir():
            if formats is None:
                files.update(path for path in self.store.directory.iterdir() if path.suffix in _STORE_SUFFIXES)
            try:
                stems.update(str(record["stem"]) for record in self.store.iter_records())
            except (ValueError, KeyError):
                pass  # garbled records: the other manifests still name the files
        if formats is None:
            files.update(path.with_name(path.name + ".tmp") for path in list(files))  # an unfinished write
        for exporter in exporters:
            if exporter.frame_writer is not None:
                files.update(exporter.frame_writer.existing_files(out, stems))
        return sorted(path for path in files if path.is_file())

    def files_of(self, name: str) -> list[Path]:
        """The existing output files of the format ``name`` (e.g. to offer them for download), sorted."""
        return self._our_files([name])

    def _folders(self) -> list[Path]:
        """The folders outputs live in (the frame store, each format's), deepest first."""
        out = self.out_dir
        folders = {self.store.directory}
        for exporter in EXPORTERS.values():
            for name in exporter.files:
                folders.update(parent for parent in (out / name).parents if out in parent.parents)
            if exporter.frame_writer is not None:
                folders.update(out / folder for folder in exporter.frame_writer.folders)
        return sorted(folders, key=lambda folder: (-len(folder.parts), str(folder)))

    def existing_outputs(self) -> list[str]:
        """Names (top-level, relative) of the outputs of a previous run found in the output folder."""
        return sorted({path.relative_to(self.out_dir).parts[0] for path in self._our_files()})

    def clean(self) -> list[Path]:
        """Delete the outputs of a previous run (`_our_files`: of any format; other files stay) and the folders this
        leaves empty. Returns the deleted files."""
        files = self._our_files()
        for path in files:
            path.unlink()
        for folder in self._folders():
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
        return files

    # ------------------------------------------------------------------ streaming

    def start(self, resume_frames: int | None = None) -> dict | None:
        """Create the output folders and open the per-frame files.

        ``resume_frames=None`` starts a new export; ``resume_frames=n`` continues the export already in the folder
        after its first ``n`` frames (those of the session being resumed): later frames' files are deleted and the
        trajectory is rewritten from the kept records. Returns the last kept record (``None``: no frame kept).
        """
        check_output_dir(self.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        last, dropped = self.store.start(resume_frames)
        for record in dropped:
            for writer in self._writers.values():
                for path in writer.frame_files(record["stem"]):
                    path.unlink(missing_ok=True)
        for writer in self._writers.values():
            writer.start()
        self.frames = 0
        self._stems = set()
        for record in self.store.iter_records():  # the kept frames: appended files (trajectory) and file names
            for writer in self._writers.values():
                writer.keep(record)
            self._stems.add(record["stem"])
            self.frames += 1
        return last

    def add_frame(self, result: Mapping[str, Any]) -> None:
        """Write one frame's per-frame products, then commit its record.

        ``result`` is a pipeline result: ``frame_index``, ``name``, ``timestamp``, ``source_index``, ``image``,
        ``depth``, ``depth_conf``, ``world_points``, ``world_points_conf``, ``extrinsics``, ``intrinsics``.
        """
        index = self.frames
        if result.get("frame_index", index) != index:
            raise ValueError(f"expected stream frame {index} next, got frame {result.get('frame_index')}")
        needed = ["image", "depth", "depth_conf", "extrinsics", "intrinsics"]
        if "world_points" in self.store.chunk_fields:
            needed += ["world_points", "world_points_conf"]
        missing = [name for name in needed if result.get(name) is None]
        if missing:
            raise ValueError(
                f"the model gives no {missing} output; streamed exports need the camera, depth and point heads"
            )
        name = result.get("name") or f"frame_{index:06d}"
        # A safe file name, distinct from every earlier frame's (names that only differ in unsafe characters or in
        # their image extension would otherwise share one, and the later frame's files replace the earlier's).
        stem = unique_file_stem(safe_file_stem(frame_file_stem(str(name))), self._stems)
        image = np.asarray(result["image"])
        arrays = {
            "images": image,
            "depth": np.asarray(result["depth"], dtype=np.float32),
            "depth_conf": np.asarray(result["depth_conf"], dtype=np.float32),
        }
        if result.get("world_points") is not None:
            arrays["world_points"] = np.asarray(result["world_points"], dtype=np.float32)
            arrays["world_points_conf"] = np.asarray(result["world_points_conf"], dtype=np.float32)
        self.store.write_chunk(index, arrays)

        extrinsics = np.asarray(result["extrinsics"], dtype=np.float64)
        record = {
            "index": index,
            "source_index": result.get("source_index"),
            "name": str(name),
            "stem": stem,
            "timestamp": None if result.get("timestamp") is None else float(result["timestamp"]),
            "extrinsics": extrinsics.tolist(),
            "intrinsics": np.asarray(result["intrinsics"], dtype=np.float64).tolist(),
            "height": int(image.shape[0]),
            "width": int(image.shape[1]),
        }
        for format_name, writer in self._writers.items():
            if format_name in self.failures:
                continue
            try:
                writer.add_frame(record, arrays)
            except Exception as error:  # one format failing must not stop the others
                self._fail(format_name, error, f"at frame {index}")
        self.store.commit(record)
        self._stems.add(stem)
        self.frames += 1

    def _fail(self, name: str, error: BaseException, where: str) -> None:
        message = f"{type(error).__name__}: {error}" if not isinstance(error, (ValueError, OSError)) else str(error)
        self.failures[name] = message
        logger.warning(f"The {name} export failed {where}: {message}; the other formats continue.")

    def finish(self) -> ExportResult:
        """Close the per-frame files and build the whole-scene products from the frames on disk."""
        self.store.close()
        for writer in self._writers.values():
            writer.close()
        frames = self.store.count_records()
        if frames:
            recon = self.store.reconstruction()
            for name in self.formats:
                if name in self.failures:
                    continue
                exporter = EXPORTERS[name]
                kwargs = dict(self.options[name])
                if exporter.uses_conf_threshold:
                    kwargs.setdefault("conf_threshold", self.conf_threshold)
                if exporter.frame_writer is not None:
                    kwargs.update(exporter.frame_writer.finish_options)  # its per-frame files are written
                try:
                    exporter.write(recon, self.out_dir, **kwargs)
                except Exception as error:  # report it and build the other formats
                    self._fail(name, error, f"building it from {frames} frames")
        return ExportResult(frames=frames, files=self._our_files(), failures=dict(self.failures))


__all__ = ["ExportResult", "StreamingExport", "check_output_dir", "point_formats"]
