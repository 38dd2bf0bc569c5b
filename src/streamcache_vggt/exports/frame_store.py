"""The per-frame store of a streamed run: what whole-scene exports are built from, and what ``--resume`` continues.

Layout, under ``out_dir/frame_store``:

- ``<index:06d>.npz``: one uncompressed chunk per frame holding the maps the whole-scene exports need (the frame's
  colours ``images``, and ``world_points`` / ``world_points_conf`` or ``depth`` / ``depth_conf``, depending on the
  formats); written to a temporary file and renamed, so a chunk is never half-written;
- ``frames.jsonl``: one JSON record per frame, appended and flushed once all of the frame's files are written (a
  frame is *done* once its record is complete): stream ``index``, ``source_index`` (position in the frame source),
  ``name``, file ``stem``, ``timestamp``, camera-from-world ``extrinsics`` ``[3, 4]``, ``intrinsics`` ``[3, 3]``
  (float64, exact) and the frame ``height`` / ``width``.

`StoredReconstruction` reads the store back frame by frame (a `BaseReconstruction`), so exporting it needs memory
for one frame plus the selected points, however many frames there are.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .depth import DEPTH_DIRNAME, read_depth_floats
from .reconstruction import FRAME_FIELDS, POINT_SOURCES, BaseReconstruction
from .selection import resolve_conf_threshold

FRAMES_DIRNAME = "frame_store"
RECORDS_FILENAME = "frames.jsonl"


def chunk_name(index: int) -> str:
    return f"{index:06d}.npz"


class FrameStore:
    """Writes (and reads back) the per-frame store of a streamed run under ``out_dir/frame_store``.

    Parameters
    ----------
    out_dir : str or Path
        The run's output folder.
    chunk_fields : sequence of str
        The `FRAME_FIELDS` saved in each frame's chunk (none: no chunk files, records only).
    depth_format : {"npy", "npz"} or None
        Where ``depth`` / ``depth_conf`` are read from when they are not in the chunks: the depth export's float
        files under ``out_dir/depth`` in this layout (``None``: not available).
    """

    def __init__(
        self, out_dir: str | os.PathLike[str], chunk_fields: Sequence[str] = (), depth_format: str | None = None
    ) -> None:
        unknown = sorted(set(chunk_fields) - set(FRAME_FIELDS))
        if unknown:
            raise ValueError(f"Unknown frame field(s) {unknown}; known: {FRAME_FIELDS}.")
        self.out_dir = Path(out_dir)
        self.directory = self.out_dir / FRAMES_DIRNAME
        self.chunk_fields = tuple(chunk_fields)
        self.depth_format = depth_format
        self._records_handle: Any = None

    @property
    def records_path(self) -> Path:
        return self.directory / RECORDS_FILENAME

    # ------------------------------------------------------------------ writing

    def start(self, keep: int | None = None) -> tuple[dict | None, list[dict]]:
        """Open the store for appending: a new, empty one (``keep=None``), or an existing one cut to its first
        ``keep`` records (a resumed run).

        Returns ``(last kept record or None, dropped records)``; the chunks of the dropped records are deleted (the
        caller deletes their other per-frame files). Records are copied one at a time (bounded memory).
        """
        self.directory.mkdir(parents=True, exist_ok=True)
        last: dict | None = None
        dropped: list[dict] = []
        temporary = self.records_path.with_suffix(".jsonl.tmp")
        kept, limit = 0, keep or 0
        with open(temporary, "w") as handle:
            for record in self.iter_records() if keep is not None else iter(()):
                if kept < limit:
                    handle.write(json.dumps(record) + "\n")
                    last, kept = record, kept + 1
                else:
                    dropped.append(record)
        if kept < limit:
            temporary.unlink()
            raise ValueError(
                f"{self.records_path} holds {kept} complete frame records but the saved session has seen {keep} "
                "frames; the run folder is inconsistent (start a new run with --overwrite)"
            )
        for record in dropped:
            (self.directory / chunk_name(record["index"])).unlink(missing_ok=True)
        # The kept records replace the file (this also drops a last line cut short by a crash).
        os.replace(temporary, self.records_path)
        self._records_handle = open(self.records_path, "a")
        return last, dropped

    def write_chunk(self, index: int, arrays: Mapping[str, np.ndarray]) -> Path | None:
        """Save the chunk of frame ``index`` (the `chunk_fields` of ``arrays``) atomically; ``None`` if no fields."""
        if not self.chunk_fields:
            return None
        path = self.directory / chunk_name(index)
        temporary = path.with_suffix(".npz.tmp")
        chunk: dict[str, Any] = {name: np.asarray(arrays[name]) for name in self.chunk_fields}
        with open(temporary, "wb") as handle:
            np.savez(handle, **chunk)
        os.replace(temporary, path)
        return path

    def commit(self, record: Mapping[str, Any]) -> None:
        """Append a frame's record (after its chunk and other files are written): the frame is now done."""
        if self._records_handle is None:
            raise ValueError("FrameStore.start() must be called before frames are added.")
        self._records_handle.write(json.dumps(dict(record)) + "\n")
        self._records_handle.flush()

    def close(self) -> None:
        if self._records_handle is not None:
            self._records_handle.close()
            self._records_handle = None

    # ------------------------------------------------------------------ reading

    def iter_records(self) -> Iterator[dict]:
        """The complete records of the store, in order, one at a time (a last line cut short by a crash is not a
        record: that frame is not done)."""
        if not self.records_path.is_file():
            return
        with open(self.records_path) as handle:
            for position, line in enumerate(handle):
                if not line.endswith("\n"):
                    return
                try:
                    record = json.loads(line)
                except json.JSONDecodeError as error:
                    message = f"{self.records_path}, line {position + 1}: not a frame record ({error})"
                    raise ValueError(message) from error
                if not isinstance(record, dict) or record.get("index") != position:
                    raise ValueError(
                        f"{self.records_path}, line {position + 1}: expected the record of frame {position}, got "
                        f"{str(record)[:80]!r}"
                    )
                yield record

    def count_records(self) -> int:
        return sum(1 for _ in self.iter_records())

    def reconstruction(self) -> StoredReconstruction:
        """The frames of the store (its complete records) as a `StoredReconstruction`."""
        return StoredReconstruction(self)

    def read_frame(self, index: int, stem: str, fields: Sequence[str]) -> dict[str, np.ndarray]:
        """The requested maps of frame ``index``, from its chunk or from the depth export's float files."""
        frame: dict[str, np.ndarray] = {}
        in_chunk = [name for name in fields if name in self.chunk_fields]
        if in_chunk:
            with np.load(self.directory / chunk_name(index)) as archive:
                for name in in_chunk:
                    frame[name] = archive[name]
        elsewhere = [name for name in fields if name not in self.chunk_fields]
        if elsewhere:
            if set(elsewhere) - {"depth", "depth_conf"} or self.depth_format is None:
                raise ValueError(
                    f"The frames of {self.out_dir} do not store {elsewhere} (stored: {list(self.chunk_fields)}); the "
                    "run did not export a format that needs them"
                )
            depth = read_depth_floats(self.out_dir / DEPTH_DIRNAME, stem, self.depth_format)
            frame.update({name: depth[name] for name in elsewhere})
        return {name: frame[name] for name in fields}


class StoredReconstruction(BaseReconstruction):
    """The frames of a streamed run, read from its `FrameStore` one at a time (see the module docstring).

    Cameras, names and times of all frames are held in memory as arrays and strings (a few hundred bytes per
    frame); the maps are not. Percentile thresholds are computed once per source and threshold.
    """

    def __init__(self, store: FrameStore) -> None:
        self.store = store
        self.frame_names: list[str] = []
        self._stems: list[str] = []
        times: list[float | None] = []
        extrinsics: list[np.ndarray] = []
        intrinsics: list[np.ndarray] = []
        sizes = set()
        for record in store.iter_records():
            self.frame_names.append(str(record["name"]))
            self._stems.append(str(record["stem"]))
            times.append(record["timestamp"])
            extrinsics.append(np.asarray(record["extrinsics"], dtype=np.float64))
            intrinsics.append(np.asarray(record["intrinsics"], dtype=np.float64))
            sizes.add((int(record["height"]), int(record["width"])))
        if not self.frame_names:
            raise ValueError(f"{store.records_path} holds no frame: nothing to export.")
        if len(sizes) != 1:
            raise ValueError(f"{store.records_path}: frames of different sizes {sorted(sizes)}; expected one size")
        self.timestamps = None if any(time is None for time in times) else np.asarray(times, dtype=np.float64)
        self.extrinsics = np.stack(extrinsics)
        self.intrinsics = np.stack(intrinsics)
        (self._size,) = sizes
        self._thresholds: dict[tuple[str, str], float | None] = {}

    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    @property
    def height(self) -> int:
        return self._size[0]

    @property
    def width(self) -> int:
        return self._size[1]

    def file_stems(self) -> list[str]:
        if len(set(self._stems)) != len(self._stems):  # the streamed export makes them unique: a damaged record
            raise ValueError(f"{self.store.records_path}: two frames have the same file name; the records are damaged")
        return list(self._stems)

    def iter_frames(self, fields: Sequence[str]) -> Iterator[dict[str, np.ndarray]]:
        unknown = sorted(set(fields) - set(FRAME_FIELDS))
        if unknown:
            raise ValueError(f"Unknown frame field(s) {unknown}; known: {FRAME_FIELDS}.")
        for index, stem in enumerate(self._stems):
            yield self.store.read_frame(index, stem, fields)

    def conf_threshold_value(self, conf_threshold: float | str | None, source: str = "world_points") -> float | None:
        if source not in POINT_SOURCES:
            raise ValueError(f"`source` must be one of {POINT_SOURCES}, got {source!r}.")
        key = (source, repr(conf_threshold))
        if key not in self._thresholds:
            field = "world_points_conf" if source == "world_points" else "depth_conf"
            self._thresholds[key] = resolve_conf_threshold(
                conf_threshold, lambda: (frame[field] for frame in self.iter_frames((field,)))
            )
        return self._thresholds[key]


__all__ = ["FRAMES_DIRNAME", "RECORDS_FILENAME", "FrameStore", "StoredReconstruction", "chunk_name"]
