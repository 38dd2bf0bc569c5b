"""Bonn RGB-D Dynamic loader (video depth, evaluation_protocol.md §3.5, §5).

Layout (``rgbd_bonn_dataset.zip`` extracted; optionally prepared as the reference does)::

    root/rgbd_bonn_<seq>/rgb/*.png            RGB          (prepared copy: rgb_110/)
    root/rgbd_bonn_<seq>/depth/*.png          uint16, metres * 5000, 0 = invalid   (prepared: depth_110/)
    root/rgbd_bonn_<seq>/groundtruth.txt      TUM format   (prepared: groundtruth_110.txt)

The evaluation keeps the sorted frames ``[30:140]`` (110 consecutive frames, stride 1; the "stride 2" comment in
the reference preparation script is not what it does). Raw folders are sliced here; prepared ``*_110`` folders are
used as they are. Long variants (TTT3R / OVGGT ``bonn_500``): ``start=30, max_frames=500``. RGB and depth are
paired by sorted position, like the reference. Intrinsics are not needed for depth evaluation (``None``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from .base import BaseSequenceDataset, SequenceData, read_depth_png, read_rgb
from .tum import read_tum_trajectory

__all__ = ["BONN_SEQUENCES", "BonnDataset"]

logger = logging.getLogger(__name__)

#: The five evaluation sequences.
BONN_SEQUENCES: tuple[str, ...] = ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous")

_DEPTH_SCALE = 5000.0


class BonnDataset(BaseSequenceDataset):
    """Bonn RGB-D Dynamic video-depth sequences.

    Parameters
    ----------
    root : str or Path
        Folder holding ``rgbd_bonn_<seq>/``.
    start, max_frames : int
        The window ``[start : start + max_frames]`` of the sorted frames (protocol: 30 and 110); the window is
        fixed, so a sequence with fewer frames is an error. There is no stride option (consecutive frames).
    sequences : tuple[str, ...], optional
        Sequence names without the ``rgbd_bonn_`` prefix (default: :data:`BONN_SEQUENCES` present).
    with_poses : bool
        Also read the same slice of ``groundtruth.txt`` as ``cam2world`` (the motion-capture poses as the
        reference slices them: by line index, not by timestamp).
    resolution : tuple[int, int], optional
        ``(W, H)`` crop-resize target; ``None`` = native (the video-depth protocol evaluates at GT size).
    """

    name = "bonn"
    training_options: ClassVar[dict[str, Any] | None] = {"with_poses": True}
    task = "video_depth"
    frame_options = ("max_frames",)
    default_metrics = ("depth",)
    max_depth = 70.0

    def __init__(
        self,
        root: str | Path | None,
        start: int = 30,
        max_frames: int = 110,
        sequences: tuple[str, ...] | None = None,
        with_poses: bool = False,
        resolution: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(root, resolution)
        if start < 0 or max_frames < 1:
            raise ValueError(f"Need start >= 0 and max_frames >= 1, got start={start}, max_frames={max_frames}.")
        self.start, self.max_frames, self.with_poses = start, max_frames, with_poses
        self.sequences = tuple(sequences) if sequences is not None else BONN_SEQUENCES

    def protocol(self) -> dict[str, Any]:
        return super().protocol() | {"start": self.start, "max_frames": self.max_frames, "max_depth": self.max_depth}

    def sequence_names(self) -> list[str]:
        return [name for name in self.sequences if (self.root / f"rgbd_bonn_{name}").is_dir()]

    def _load(self, name: str) -> SequenceData:
        folder = self.root / f"rgbd_bonn_{name}"
        suffix = f"_{self.max_frames}"
        prepared = self.start == 30 and (folder / f"rgb{suffix}").is_dir() and (folder / f"depth{suffix}").is_dir()
        rgb_dir, depth_dir = (f"rgb{suffix}", f"depth{suffix}") if prepared else ("rgb", "depth")
        window = slice(0, self.max_frames) if prepared else slice(self.start, self.start + self.max_frames)
        rgb_files = sorted((folder / rgb_dir).glob("*.png"))[window]
        depth_files = sorted((folder / depth_dir).glob("*.png"))[window]
        if len(rgb_files) != self.max_frames or len(depth_files) != self.max_frames:
            raise ValueError(
                f"Bonn {name}: expected {self.max_frames} frames from index {self.start}, found "
                f"{len(rgb_files)} RGB and {len(depth_files)} depth files in {str(folder)!r}."
            )
        cam2world = timestamps = None
        if self.with_poses:
            trajectory = folder / (f"groundtruth{suffix}.txt" if prepared else "groundtruth.txt")
            times, poses = read_tum_trajectory(trajectory)
            timestamps, cam2world = times[window], poses[window]
            if cam2world.shape[0] != self.max_frames:
                raise ValueError(f"Bonn {name}: {trajectory.name} has too few poses for the frame window.")
        return SequenceData(
            name=name,
            images=np.stack([read_rgb(path) for path in rgb_files]),
            depths=np.stack([read_depth_png(path, _DEPTH_SCALE) for path in depth_files]),
            cam2world=cam2world,
            timestamps=timestamps,
            frame_ids=[path.stem for path in rgb_files],
        )
