"""Per-frame writers: the part of an export format that a streamed export writes as each frame arrives.

A format declares its writer in its `Exporter` entry (``frame_writer=``); `StreamingExport` then creates it, hands it
every frame and asks it which files are its own. The whole-scene part of the format is its ``write`` function, run at
the end with the writer's `FrameWriter.finish_options` (so that it does not write the per-frame files again).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from .colmap import COLMAP_DIRNAME, COLMAP_IMAGES_DIRNAME, COLMAP_SPARSE_DIR, write_colmap_image
from .depth import DEPTH_DIRNAME, DEPTH_METADATA_FILENAME, FLOAT_FORMATS, depth_float_files, write_depth_floats
from .poses import TUM_FILENAME, TumTrajectoryWriter


def pose_time(record: Mapping[str, Any]) -> float:
    """A frame record's time: its timestamp (seconds), else its stream index."""
    return float(record["index"] if record["timestamp"] is None else record["timestamp"])


class FrameWriter:
    """Files a format writes per frame while streaming (override what the format needs).

    Parameters
    ----------
    out_dir : Path
        The export folder.
    options : mapping
        The format's options (the keyword arguments of its ``write`` function).

    ``record`` (in `keep` and `add_frame`) is the frame's record in the frame store: ``index``, ``source_index``,
    ``name``, ``stem`` (its file name stem), ``timestamp``, ``extrinsics`` ``[3, 4]``, ``intrinsics`` ``[3, 3]``,
    ``height``, ``width``. ``arrays`` holds ``images [H, W, 3]`` uint8, ``depth [H, W]``, ``depth_conf [H, W]`` and,
    when a point format is exported, ``world_points [H, W, 3]`` and ``world_points_conf [H, W]``.
    """

    #: Keyword arguments of the format's whole-scene ``write`` in a streamed export (per-frame files already written).
    finish_options: ClassVar[dict[str, Any]] = {}
    #: Folders the writer creates (relative to the export folder), removed by a clean when they are left empty.
    folders: ClassVar[tuple[str, ...]] = ()

    def __init__(self, out_dir: Path, options: Mapping[str, Any]) -> None:
        self.out_dir = Path(out_dir)
        self.options = dict(options)

    @property
    def float_depth_format(self) -> str | None:
        """The layout of the float depth maps this writer keeps on disk (the frame store then reads them from
        there instead of storing them twice), or ``None``."""
        return None

    def start(self) -> None:
        """Create the folders and open the files of a (new or resumed) streamed export."""
        for folder in self.folders:
            (self.out_dir / folder).mkdir(parents=True, exist_ok=True)

    def keep(self, record: Mapping[str, Any]) -> None:
        """A frame kept from the interrupted run being resumed (its files are on disk already)."""

    def add_frame(self, record: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
        """Write one new frame's files."""

    def frame_files(self, stem: str) -> list[Path]:
        """The files of one frame (deleted when a resume drops frames recorded after the saved session)."""
        return []

    def close(self) -> None:
        """Close what `start` opened."""

    @classmethod
    def existing_files(cls, out_dir: Path, stems: set[str]) -> set[Path]:
        """Per-frame files of this format that a previous run left in ``out_dir`` (``stems``: the frames named by
        the frame store's records); only files known to be outputs, never someone else's file."""
        return set()


class DepthFrameWriter(FrameWriter):
    """``depth/<stem>.npy`` + ``_conf.npy`` (or ``.npz``) per frame; the PNGs and ``depth.json`` come at the end."""

    finish_options: ClassVar[dict[str, Any]] = {"write_floats": False}
    folders = (DEPTH_DIRNAME,)

    def __init__(self, out_dir: Path, options: Mapping[str, Any]) -> None:
        super().__init__(out_dir, options)
        self.float_format = str(self.options.get("float_format", "npy"))
        if self.float_format not in FLOAT_FORMATS:
            raise ValueError(f"`float_format` must be one of {FLOAT_FORMATS}, got {self.float_format!r}.")

    @property
    def float_depth_format(self) -> str | None:
        return self.float_format

    def add_frame(self, record: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
        stem = str(record["stem"])
        write_depth_floats(self.out_dir / DEPTH_DIRNAME, stem, arrays["depth"], arrays["depth_conf"], self.float_format)

    def frame_files(self, stem: str) -> list[Path]:
        depth_dir = self.out_dir / DEPTH_DIRNAME
        return [*(depth_dir / name for name in depth_float_files(stem, self.float_format)), depth_dir / f"{stem}.png"]

    @classmethod
    def existing_files(cls, out_dir: Path, stems: set[str]) -> set[Path]:
        depth_dir = out_dir / DEPTH_DIRNAME
        names = {f"{stem}.png" for stem in stems}
        for layout in FLOAT_FORMATS:
            names.update(name for stem in stems for name in depth_float_files(stem, layout))
        metadata = depth_dir / DEPTH_METADATA_FILENAME
        if metadata.is_file():
            try:
                for entry in json.loads(metadata.read_text()).get("frames", []):
                    names.update(str(entry[key]) for key in ("depth", "confidence", "png") if key in entry)
            except (json.JSONDecodeError, AttributeError, TypeError):
                pass
        return {depth_dir / Path(name).name for name in names}


class ColmapImageWriter(FrameWriter):
    """``colmap/images/<stem>.png`` per frame (unless ``write_images=False``); the model comes at the end."""

    finish_options: ClassVar[dict[str, Any]] = {"write_images": False}
    folders = (COLMAP_DIRNAME, f"{COLMAP_DIRNAME}/{COLMAP_IMAGES_DIRNAME}")

    def start(self) -> None:
        (self.out_dir / COLMAP_DIRNAME).mkdir(parents=True, exist_ok=True)  # images/ is made by the first image

    def add_frame(self, record: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
        if self.options.get("write_images", True):
            write_colmap_image(self.out_dir, str(record["stem"]), arrays["images"])

    def frame_files(self, stem: str) -> list[Path]:
        return [self.out_dir / COLMAP_DIRNAME / COLMAP_IMAGES_DIRNAME / f"{stem}.png"]

    @classmethod
    def existing_files(cls, out_dir: Path, stems: set[str]) -> set[Path]:
        colmap_dir = out_dir / COLMAP_DIRNAME
        names = {f"{stem}.png" for stem in stems}
        images_txt = colmap_dir / COLMAP_SPARSE_DIR / "images.txt"
        if images_txt.is_file():
            lines = [line.split() for line in images_txt.read_text().splitlines() if line[:1] != "#"]
            names.update(fields[-1] for fields in lines[::2] if len(fields) >= 10)
        return {colmap_dir / COLMAP_IMAGES_DIRNAME / Path(name).name for name in names}


class TumFrameWriter(FrameWriter):
    """One line of ``trajectory_tum.txt`` per frame, flushed; the file is rewritten from the records at the end."""

    def start(self) -> None:
        self._tum = TumTrajectoryWriter(self.out_dir / TUM_FILENAME)

    def keep(self, record: Mapping[str, Any]) -> None:
        self._tum.append(pose_time(record), np.asarray(record["extrinsics"]))

    def add_frame(self, record: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
        self._tum.append(pose_time(record), np.asarray(record["extrinsics"], dtype=np.float64))

    def close(self) -> None:
        self._tum.close()


__all__ = ["ColmapImageWriter", "DepthFrameWriter", "FrameWriter", "TumFrameWriter", "pose_time"]
