"""In-memory synthetic dataset: deterministic posed RGB-D sequences from :func:`..scene_renderer.make_sequence`.

Lets the runner (and its tests, examples and smoke benchmarks) exercise every metric without downloading data:
the sequences carry exact z-depth, intrinsics and camera-to-world poses, so 3D reconstruction, video depth and
pose metrics all apply. Sequence ``k`` is rendered with seed ``seed + k``; nothing is read from or written to disk.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from ..scene_renderer import make_sequence
from .base import BaseSequenceDataset, SequenceData, sample_indices

__all__ = ["SyntheticDataset"]

logger = logging.getLogger(__name__)


class SyntheticDataset(BaseSequenceDataset):
    """Rendered textured-room sequences named ``seq-000``, ``seq-001``, ...

    Parameters
    ----------
    root : str or Path, optional
        Unused (the data is generated); accepted so the dataset has the same constructor shape as the others.
        When given it must be an existing folder.
    num_sequences : int
        Number of sequences.
    num_frames : int
        Frames rendered per sequence (before ``stride`` / ``max_frames``).
    image_size : tuple[int, int]
        Rendered ``(W, H)``.
    seed : int
        Seed of sequence 0; sequence ``k`` uses ``seed + k``.
    stride, max_frames : int
        Frame sampling applied to the rendered frames (as in the real loaders).
    fov_deg : float
        Horizontal field of view of the rendering camera.
    hole_fraction : float
        Share of depth pixels set invalid (simulated sensor drop-outs).
    resolution : tuple[int, int], optional
        ``(W, H)`` crop-resize target; ``None`` = rendered size.
    """

    name = "synthetic"
    task = "mv_recon"
    # Tiny generated frames: the 224 crop would not fit, and every metric applies (exact depth and poses).
    default_metrics = ("recon", "depth", "pose")
    default_crop_size = None
    default_aspect = 3 / 4

    def __init__(
        self,
        root: str | Path | None = None,
        num_sequences: int = 3,
        num_frames: int = 6,
        image_size: tuple[int, int] = (64, 48),
        seed: int = 0,
        stride: int = 1,
        max_frames: int | None = None,
        fov_deg: float = 65.0,
        hole_fraction: float = 0.0,
        resolution: tuple[int, int] | None = None,
    ) -> None:
        if root is None:
            # Nothing is read from disk: skip the base class's folder check but keep its resolution validation.
            root = Path.cwd()
        super().__init__(root, resolution)
        if num_sequences < 1 or num_frames < 1:
            raise ValueError(
                f"Need num_sequences >= 1 and num_frames >= 1, got num_sequences={num_sequences}, "
                f"num_frames={num_frames}."
            )
        if len(image_size) != 2 or min(image_size) < 2:
            raise ValueError(f"`image_size` must be (W, H) with sides >= 2, got {image_size!r}.")
        sample_indices(1, stride, max_frames)  # validates the sampling arguments
        self.num_sequences, self.num_frames = int(num_sequences), int(num_frames)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.seed, self.stride, self.max_frames = int(seed), int(stride), max_frames
        self.fov_deg, self.hole_fraction = float(fov_deg), float(hole_fraction)

    def protocol(self) -> dict[str, Any]:
        return super().protocol() | {
            "num_sequences": self.num_sequences,
            "num_frames": self.num_frames,
            "image_size": list(self.image_size),
            "seed": self.seed,
            "stride": self.stride,
            "max_frames": self.max_frames,
            "fov_deg": self.fov_deg,
            "hole_fraction": self.hole_fraction,
        }

    def sequence_names(self) -> list[str]:
        return [f"seq-{index:03d}" for index in range(self.num_sequences)]

    def _load(self, name: str) -> SequenceData:
        index = self.sequence_names().index(name)
        width, height = self.image_size
        sequence = make_sequence(
            num_frames=self.num_frames,
            height=height,
            width=width,
            seed=self.seed + index,
            fov_deg=self.fov_deg,
            hole_fraction=self.hole_fraction,
        )
        keep = sample_indices(len(sequence), self.stride, self.max_frames)
        return SequenceData(
            name=name,
            images=sequence.images[keep],
            depths=sequence.depths[keep],
            intrinsics=sequence.intrinsics[keep],
            cam2world=sequence.cam2world[keep],
            timestamps=sequence.timestamps[keep],
            frame_ids=[f"frame-{frame:06d}" for frame in keep],
        )
