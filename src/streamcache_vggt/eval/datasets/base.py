"""The ``SequenceDataset`` protocol, the in-memory ``SequenceData`` record and shared loader helpers.

A loader enumerates a benchmark's evaluation sequences (protocol split and frame sampling applied) and loads one
sequence at a time into :class:`SequenceData`: RGB, metric depth (0 = invalid), intrinsics and camera-to-world
poses in OpenCV axes. Protocol options that differ between papers (depth file, stride, frame cap, resolution)
are explicit constructor arguments and are echoed by :meth:`BaseSequenceDataset.protocol` so the runner can
write them into every result file (evaluation_protocol.md §8). Every loader names its frame sampling ``stride``
(the protocols' ``kf_every``) and ``max_frames``, and states the runner's per-dataset defaults (metric groups,
crop, alignment, default resolution) as class attributes.

Shape symbols: ``N`` frames, ``H, W`` image size.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
from PIL import Image

__all__ = [
    "BaseSequenceDataset",
    "SequenceData",
    "SequenceDataset",
    "crop_resize",
    "read_depth_png",
    "read_rgb",
    "sample_indices",
]

logger = logging.getLogger(__name__)


@dataclass
class SequenceData:
    """One evaluation sequence in memory.

    Attributes
    ----------
    name : str
        Sequence identifier, e.g. ``"chess/seq-03"``.
    images : np.ndarray
        ``[N, H, W, 3]`` uint8 RGB.
    depths : np.ndarray
        ``[N, H, W]`` float32 metric depth; 0 marks invalid pixels.
    intrinsics : np.ndarray or None
        ``[N, 3, 3]`` float64 pinhole matrices at this resolution (``None`` where the dataset has none).
    cam2world : np.ndarray or None
        ``[N, 4, 4]`` float64 camera-to-world poses, OpenCV axes (``None`` where the dataset has none).
    timestamps : np.ndarray or None
        ``[N]`` float64 seconds (or frame indices).
    frame_ids : list[str]
        Source file stem of every frame.
    """

    name: str
    images: np.ndarray
    depths: np.ndarray
    intrinsics: np.ndarray | None = None
    cam2world: np.ndarray | None = None
    timestamps: np.ndarray | None = None
    frame_ids: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.images.ndim != 4 or self.images.shape[-1] != 3:
            raise ValueError(f"`images` must have shape [N, H, W, 3], got {tuple(self.images.shape)}.")
        if self.depths.shape != self.images.shape[:3]:
            raise ValueError(f"`depths` {tuple(self.depths.shape)} must match images {tuple(self.images.shape[:3])}.")
        num_frames = self.images.shape[0]
        if self.intrinsics is not None and self.intrinsics.shape != (num_frames, 3, 3):
            raise ValueError(f"`intrinsics` must have shape [{num_frames}, 3, 3], got {self.intrinsics.shape}.")
        if self.cam2world is not None and self.cam2world.shape != (num_frames, 4, 4):
            raise ValueError(f"`cam2world` must have shape [{num_frames}, 4, 4], got {self.cam2world.shape}.")

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def valid_mask(self) -> np.ndarray:
        """``[N, H, W]`` bool, ``depth > 0``."""
        return self.depths > 0


@runtime_checkable
class SequenceDataset(Protocol):
    """What the runner needs from a benchmark loader."""

    name: str
    task: str  # "mv_recon", "video_depth" or "pose"

    def sequence_names(self) -> list[str]: ...

    def load_sequence(self, name: str) -> SequenceData: ...

    def protocol(self) -> dict[str, Any]: ...

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[SequenceData]: ...


class BaseSequenceDataset(ABC):
    """Common loader behaviour: root checks, iteration, optional crop-resize, protocol echo.

    Parameters
    ----------
    root : str or Path
        Dataset root folder (layout documented by each subclass).
    resolution : tuple[int, int], optional
        ``(W, H)`` target of the crop-resize of evaluation_protocol.md §2.3 (e.g. ``(518, 392)``); ``None`` keeps
        native size.

    Attributes
    ----------
    name, task : str
        Registry name and task (``"mv_recon"``, ``"video_depth"`` or ``"pose"``).
    frame_options : tuple[str, ...]
        The frame-sampling arguments the constructor takes, among ``"stride"`` and ``"max_frames"``; the runner's
        ``stride`` / ``frames`` options map onto them by these shared names.
    default_metrics : tuple[str, ...]
        Metric groups the runner computes by default (evaluation_protocol.md §1-§4).
    default_crop_size : int or None
        Central crop of the reconstruction metrics (224 in the CUT3R family; ``None`` = full image).
    default_recon_alignment : {"median", "umeyama"}
        Coarse reconstruction alignment.
    default_aspect : float or None
        ``H / W`` of the runner's default crop-resize: width = the model's ``img_size``, height rounded to the patch
        size as VGGT's preprocessing does (518 -> 518x392 for 3:4). ``None`` keeps the native size (video depth and
        pose evaluate at GT size after the model-input resize of evaluation_protocol.md §3.1).
    max_depth, post_clip_max : float or None
        Video-depth validity range of the protocol.
    training_options : dict or None
        Constructor options for training on the dataset (``train --data NAME:ROOT``): every frame of every sequence,
        not the protocol's sparse evaluation sampling; ``None``: not a training source.
    """

    name: ClassVar[str] = ""
    task: ClassVar[str] = ""
    frame_options: ClassVar[tuple[str, ...]] = ("stride", "max_frames")
    default_metrics: ClassVar[tuple[str, ...]] = ()
    default_crop_size: ClassVar[int | None] = 224
    default_recon_alignment: ClassVar[str] = "median"
    default_aspect: ClassVar[float | None] = None
    max_depth: ClassVar[float | None] = None
    post_clip_max: ClassVar[float | None] = None
    training_options: ClassVar[dict[str, Any] | None] = None

    def __init__(self, root: str | Path | None, resolution: tuple[int, int] | None = None) -> None:
        if root is None:
            raise ValueError(f"{type(self).__name__} needs `root`, the folder holding the dataset.")
        self.root = Path(root)
        if not self.root.is_dir():
            raise ValueError(f"{type(self).__name__}: dataset root {str(self.root)!r} is not a folder.")
        if resolution is not None and (len(resolution) != 2 or min(resolution) < 1):
            raise ValueError(f"`resolution` must be (W, H) with positive sides, got {resolution!r}.")
        self.resolution = None if resolution is None else (int(resolution[0]), int(resolution[1]))

    @abstractmethod
    def sequence_names(self) -> list[str]:
        """Evaluation sequences present under ``root``, in protocol order."""

    @abstractmethod
    def _load(self, name: str) -> SequenceData:
        """Load a sequence at native resolution."""

    def protocol(self) -> dict[str, Any]:
        """Every option that affects the numbers, for the result files."""
        return {"dataset": self.name, "task": self.task, "resolution": self.resolution}

    def load_sequence(self, name: str) -> SequenceData:
        """Load sequence ``name`` (one of :meth:`sequence_names`), crop-resized when ``resolution`` is set."""
        names = self.sequence_names()
        if name not in names:
            raise ValueError(f"Unknown {self.name} sequence {name!r}; available: {', '.join(names) or 'none'}.")
        data = self._load(name)
        if self.resolution is None:
            return data
        resized = [
            crop_resize(image, depth, None if data.intrinsics is None else data.intrinsics[index], self.resolution)
            for index, (image, depth) in enumerate(zip(data.images, data.depths))
        ]
        data.images = np.stack([item[0] for item in resized])
        data.depths = np.stack([item[1] for item in resized])
        if data.intrinsics is not None:
            data.intrinsics = np.stack([item[2] for item in resized if item[2] is not None])
        return data

    def __len__(self) -> int:
        return len(self.sequence_names())

    def __iter__(self) -> Iterator[SequenceData]:
        for name in self.sequence_names():
            yield self.load_sequence(name)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self.root)!r}, sequences={len(self)})"


def sample_indices(
    num_frames: int, stride: int = 1, max_frames: int | None = None, start: int = 0
) -> np.ndarray:
    """Frame indices ``start, start + stride, ...`` below ``num_frames``, at most ``max_frames`` of them.

    ``stride`` is ``kf_every`` of the protocols (every k-th frame from frame 0); ``max_frames`` caps the result.
    """
    if stride < 1:
        raise ValueError(f"`stride` must be >= 1, got {stride}.")
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"`max_frames` must be >= 1 or None, got {max_frames}.")
    if start < 0:
        raise ValueError(f"`start` must be >= 0, got {start}.")
    indices = np.arange(start, num_frames, stride)
    return indices if max_frames is None else indices[:max_frames]


def read_rgb(path: str | Path) -> np.ndarray:
    """``[H, W, 3]`` uint8 RGB of an image file."""
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"), dtype=np.uint8).copy()


def read_depth_png(
    path: str | Path,
    scale: float,
    invalid_values: tuple[int, ...] = (0,),
    min_depth: float = 0.0,
    max_depth: float | None = None,
) -> np.ndarray:
    """Decode a uint16 depth PNG to float32 metres: ``png / scale``; invalid pixels become 0.

    Parameters
    ----------
    path : str or Path
        16-bit PNG.
    scale : float
        Stored units per metre (1000 for millimetres, 5000 for TUM / Bonn, 256 for KITTI).
    invalid_values : tuple[int, ...]
        Raw values meaning "no depth" (0; 65535 for raw 7-Scenes).
    min_depth, max_depth : float
        Depths ``< min_depth`` or ``> max_depth`` are set to 0 (7-Scenes / NRGBD loaders: 1e-3 and 10 m).

    Returns
    -------
    np.ndarray
        ``[H, W]`` float32.
    """
    with Image.open(path) as image:
        raw = np.asarray(image).astype(np.int64)
    if raw.ndim != 2:
        raise ValueError(f"Depth PNG {str(path)!r} must be single-channel, got shape {raw.shape}.")
    depth = (raw / scale).astype(np.float32)
    invalid = np.isin(raw, invalid_values) | (depth < min_depth)
    if max_depth is not None:
        invalid |= depth > max_depth
    depth[invalid] = 0.0
    return depth


def _resize_nearest(array: np.ndarray, width: int, height: int) -> np.ndarray:
    # OpenCV INTER_NEAREST semantics: source index floor(dst * src / dst_size), no half-pixel offset.
    rows = np.minimum((np.arange(height) * (array.shape[0] / height)).astype(np.int64), array.shape[0] - 1)
    cols = np.minimum((np.arange(width) * (array.shape[1] / width)).astype(np.int64), array.shape[1] - 1)
    return array[rows[:, None], cols[None, :]]


def crop_resize(
    image: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray | None, resolution: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Crop-resize of evaluation_protocol.md §2.3 (DUSt3R-style loaders of the 7-Scenes / NRGBD protocols).

    1. crop symmetrically around the (rounded) principal point;
    2. rescale so both sides are >= the target (image: Lanczos when shrinking, bicubic when growing; depth:
       nearest neighbour with OpenCV ``INTER_NEAREST`` semantics);
    3. centre-crop to ``resolution``;
    intrinsics follow every step (scaling uses the pixel-centre convention ``c' = (c + 0.5) s - 0.5``).

    Parameters
    ----------
    image : np.ndarray
        ``[H, W, 3]`` uint8.
    depth : np.ndarray
        ``[H, W]`` float32.
    intrinsics : np.ndarray, optional
        ``[3, 3]``; without it the principal point is taken at the image centre.
    resolution : tuple[int, int]
        Target ``(W, H)``.

    Returns
    -------
    tuple
        ``(image [H', W', 3], depth [H', W'], intrinsics [3, 3] or None)``.
    """
    height, width = depth.shape
    target_width, target_height = resolution
    matrix = None if intrinsics is None else np.asarray(intrinsics, dtype=np.float64).copy()
    cx, cy = (width / 2, height / 2) if matrix is None else (matrix[0, 2], matrix[1, 2])
    cx, cy = int(round(cx)), int(round(cy))
    margin_x, margin_y = min(cx, width - cx), min(cy, height - cy)
    if margin_x <= 0 or margin_y <= 0:
        raise ValueError(f"Principal point ({cx}, {cy}) lies outside the {width}x{height} image.")
    left, top = cx - margin_x, cy - margin_y
    image = image[top : top + 2 * margin_y, left : left + 2 * margin_x]
    depth = depth[top : top + 2 * margin_y, left : left + 2 * margin_x]
    if matrix is not None:
        matrix[0, 2] -= left
        matrix[1, 2] -= top

    height, width = depth.shape
    scale = max(target_width / width, target_height / height) + 1e-8
    new_width, new_height = int(np.floor(width * scale)), int(np.floor(height * scale))
    resample = Image.Resampling.LANCZOS if scale < 1 else Image.Resampling.BICUBIC
    image = np.asarray(Image.fromarray(image).resize((new_width, new_height), resample=resample))
    depth = _resize_nearest(depth, new_width, new_height)
    if matrix is not None:
        matrix[:2, :] *= scale
        matrix[:2, 2] += 0.5 * scale - 0.5  # scale about pixel corners, not centres

    left = int(round((new_width - target_width) / 2))
    top = int(round((new_height - target_height) / 2))
    image = image[top : top + target_height, left : left + target_width]
    depth = depth[top : top + target_height, left : left + target_width]
    if matrix is not None:
        matrix[0, 2] -= left
        matrix[1, 2] -= top
    return np.ascontiguousarray(image), np.ascontiguousarray(depth), matrix
