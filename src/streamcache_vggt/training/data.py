"""Clip datasets for training: synthetic rooms rendered on the fly (optionally cached on disk) and RGB-D loaders.

Every item is one clip of ``S`` frames as float tensors: ``pixel_values [S, 3, H, W]`` in [0, 1], ``depth
[S, H, W]`` (0 = invalid), ``extrinsics [S, 3, 4]`` (camera-from-world, OpenCV), ``intrinsics [S, 3, 3]`` and
``valid_mask [S, H, W]``. `collate_clips` stacks items into ``{"pixel_values": [B, S, 3, H, W], "labels": {...}}``
— the keyword arguments of `StreamVGGTModel.forward(pixel_values, labels=...)`.

Augmentations (all per clip, so frames stay consistent): a random frame stride, a random aspect ratio (symmetric
crop, so the principal point stays centred, then resize back), colour jitter (brightness, contrast, saturation),
and optional temporal reversal.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

logger = logging.getLogger(__name__)

__all__ = [
    "AugmentSettings",
    "RGBDClipDataset",
    "SyntheticClipDataset",
    "augment_clip",
    "clip_from_arrays",
    "collate_clips",
]


@dataclass(frozen=True)
class AugmentSettings:
    """Per-clip augmentations.

    Attributes
    ----------
    aspect_range : tuple[float, float] or None
        Random target aspect ``W / H`` range; the clip is cropped symmetrically to it and resized back (the focal
        lengths change accordingly). ``None`` = off.
    brightness, contrast, saturation : float
        Colour jitter strengths (factors drawn from ``[1 - x, 1 + x]``); 0 = off.
    reverse_probability : float
        Probability to play the clip backwards.
    """

    aspect_range: tuple[float, float] | None = None
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0
    reverse_probability: float = 0.0


def clip_from_arrays(
    images: np.ndarray, depths: np.ndarray, intrinsics: np.ndarray, cam2world: np.ndarray
) -> dict[str, torch.Tensor]:
    """One clip as tensors from ``images [S, H, W, 3]`` uint8, ``depths [S, H, W]``, ``intrinsics [S, 3, 3]``
    and ``cam2world [S, 4, 4]``."""
    world2cam = np.linalg.inv(cam2world)[:, :3, :]
    depth = torch.from_numpy(np.ascontiguousarray(depths, dtype=np.float32))
    depth = torch.where(torch.isfinite(depth), depth, torch.zeros_like(depth))
    return {
        "pixel_values": torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0,
        "depth": depth,
        "extrinsics": torch.from_numpy(world2cam.astype(np.float32)),
        "intrinsics": torch.from_numpy(np.asarray(intrinsics, dtype=np.float32)),
        "valid_mask": depth > 0,
    }


def augment_clip(clip: dict[str, torch.Tensor], settings: AugmentSettings, rng: np.random.Generator):
    """Apply `AugmentSettings` to a clip from `clip_from_arrays` (returns a new dict)."""
    clip = dict(clip)
    height, width = clip["pixel_values"].shape[-2:]
    if settings.aspect_range is not None:
        aspect = rng.uniform(*settings.aspect_range)
        crop_h, crop_w = height, width
        if aspect < width / height:
            crop_w = max(2, int(round(height * aspect)))
        else:
            crop_h = max(2, int(round(width / aspect)))
        top, left = (height - crop_h) // 2, (width - crop_w) // 2
        images = clip["pixel_values"][:, :, top : top + crop_h, left : left + crop_w]
        depth = clip["depth"][:, top : top + crop_h, left : left + crop_w]
        clip["pixel_values"] = F.interpolate(images, size=(height, width), mode="bilinear", align_corners=False)
        clip["depth"] = F.interpolate(depth[:, None], size=(height, width), mode="nearest")[:, 0]
        clip["valid_mask"] = clip["depth"] > 0
        if "intrinsics" in clip:
            intrinsics = clip["intrinsics"].clone()
            intrinsics[:, 0, 0] *= width / crop_w
            intrinsics[:, 1, 1] *= height / crop_h
            clip["intrinsics"] = intrinsics
    if settings.brightness or settings.contrast or settings.saturation:
        images = clip["pixel_values"]
        factor = rng.uniform(1 - settings.brightness, 1 + settings.brightness)
        images = images * factor
        mean = images.mean(dim=(1, 2, 3), keepdim=True)
        images = (images - mean) * rng.uniform(1 - settings.contrast, 1 + settings.contrast) + mean
        grey = images.mean(dim=1, keepdim=True)
        images = (images - grey) * rng.uniform(1 - settings.saturation, 1 + settings.saturation) + grey
        clip["pixel_values"] = images.clamp(0.0, 1.0)
    if settings.reverse_probability > 0 and rng.random() < settings.reverse_probability:
        clip = {key: value.flip(0) for key, value in clip.items()}
    return clip


def collate_clips(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, Any]:
    """Stack clips into ``{"pixel_values": [B, S, 3, H, W], "labels": {key: [B, S, ...]}}``."""
    if not items:
        raise ValueError("collate_clips needs at least one clip")
    shapes = {tuple(item["pixel_values"].shape) for item in items}
    if len(shapes) != 1:
        raise ValueError(f"Clips of one batch must share [S, 3, H, W]; got {sorted(shapes)}")
    labels = {key: torch.stack([item[key] for item in items]) for key in items[0] if key != "pixel_values"}
    return {"pixel_values": torch.stack([item["pixel_values"] for item in items]), "labels": labels}


class SyntheticClipDataset(Dataset):
    """Clips of procedurally rendered rooms (`eval.scene_renderer`), one scene per item, rendered on demand.

    Item ``i`` renders scene ``seed + i`` (``scene_style`` rooms) at a random start on its camera path with a
    random integer stride in ``[stride_min, stride_max]``; the per-frame motion is set by ``path_frames`` (the
    camera moves ``stride / path_frames`` of its reference path per frame, whatever ``clip_frames`` is).
    Everything is a pure function of ``(seed, i)``, so items are identical in every worker and every epoch;
    with ``cache_dir`` rendered items are stored as ``.npz`` and read back in later epochs.

    Parameters
    ----------
    num_clips : int
        Number of items (= scenes).
    clip_frames : int
        Frames ``S`` per clip.
    image_size : tuple[int, int]
        Rendered ``(H, W)``.
    seed : int
        Seed of item 0 (keep training and held-out ranges disjoint).
    path_frames : int
        Frames per reference camera path (smaller = faster motion).
    stride_min, stride_max : int
        Range of the random frame stride.
    max_start : float
        Largest random start on the path, in frames.
    fov_range : tuple[float, float]
        Range of the random horizontal field of view (degrees).
    scene_style : {"classic", "varied"}
        The renderer's room distribution.
    hole_fraction : float
        Share of random invalid depth pixels.
    augment : AugmentSettings
        Per-clip augmentations.
    cache_dir : str or Path, optional
        Folder for rendered items (created); its key covers every rendering option.
    """

    def __init__(
        self,
        num_clips: int,
        clip_frames: int = 8,
        image_size: tuple[int, int] = (70, 98),
        seed: int = 0,
        path_frames: int = 32,
        stride_min: int = 1,
        stride_max: int = 3,
        max_start: float = 32.0,
        fov_range: tuple[float, float] = (55.0, 75.0),
        scene_style: str = "varied",
        hole_fraction: float = 0.0,
        augment: AugmentSettings | None = None,
        cache_dir: str | Path | None = None,
    ) -> None:
        if num_clips < 1 or clip_frames < 1:
            raise ValueError(f"num_clips and clip_frames must be >= 1, got {num_clips} and {clip_frames}")
        if not 1 <= stride_min <= stride_max:
            raise ValueError(f"Expected 1 <= stride_min <= stride_max, got {stride_min} and {stride_max}")
        if len(image_size) != 2 or min(image_size) < 2:
            raise ValueError(f"image_size must be (H, W) with sides >= 2, got {image_size}")
        self.num_clips = int(num_clips)
        self.clip_frames = int(clip_frames)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.seed = int(seed)
        self.path_frames = int(path_frames)
        self.stride_min, self.stride_max = int(stride_min), int(stride_max)
        self.max_start = float(max_start)
        self.fov_range = (float(fov_range[0]), float(fov_range[1]))
        self.scene_style = scene_style
        self.hole_fraction = float(hole_fraction)
        self.augment = augment or AugmentSettings()
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        if self.cache_dir is not None:
            self.cache_dir.mkdir(parents=True, exist_ok=True)

    def __len__(self) -> int:
        return self.num_clips

    def options(self) -> dict[str, Any]:
        """Every option that changes the data (for logs and the cache key)."""
        return {
            "clip_frames": self.clip_frames,
            "image_size": list(self.image_size),
            "seed": self.seed,
            "path_frames": self.path_frames,
            "stride": [self.stride_min, self.stride_max],
            "max_start": self.max_start,
            "fov_range": list(self.fov_range),
            "scene_style": self.scene_style,
            "hole_fraction": self.hole_fraction,
            "augment": asdict(self.augment),
        }

    def _cache_path(self, index: int) -> Path | None:
        if self.cache_dir is None:
            return None
        options = {key: value for key, value in self.options().items() if key not in ("augment", "seed")}
        key = hashlib.sha1(json.dumps(options, sort_keys=True).encode()).hexdigest()[:12]
        return self.cache_dir / f"{key}_{self.seed + index}.npz"

    def render(self, index: int):
        """The un-augmented clip of item ``index`` as arrays (from the cache when present)."""
        from ..eval.scene_renderer import make_sequence

        if not 0 <= index < self.num_clips:
            raise IndexError(f"item {index} out of range for {self.num_clips} clips")
        path = self._cache_path(index)
        if path is not None and path.exists():
            with np.load(path) as data:
                return data["images"], data["depths"], data["intrinsics"], data["cam2world"]
        rng = np.random.default_rng([self.seed + index, 7])
        stride = int(rng.integers(self.stride_min, self.stride_max + 1))
        sequence = make_sequence(
            num_frames=self.clip_frames,
            height=self.image_size[0],
            width=self.image_size[1],
            seed=self.seed + index,
            fov_deg=float(rng.uniform(*self.fov_range)),
            hole_fraction=self.hole_fraction,
            path_frames=self.path_frames,
            first_frame=float(rng.uniform(0.0, self.max_start)),
            frame_stride=float(stride),
            scene_style=self.scene_style,
        )
        arrays = (sequence.images, sequence.depths, sequence.intrinsics, sequence.cam2world)
        if path is not None:
            temporary = path.with_suffix(".tmp.npz")
            np.savez(temporary, images=arrays[0], depths=arrays[1], intrinsics=arrays[2], cam2world=arrays[3])
            temporary.replace(path)
        return arrays

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        clip = clip_from_arrays(*self.render(index))
        return augment_clip(clip, self.augment, np.random.default_rng([self.seed + index, 11]))


class RGBDClipDataset(Dataset):
    """Clips of ``S`` frames cut from the sequences of an RGB-D loader (`eval.datasets`: 7-Scenes, NRGBD, TUM,
    Bonn, ETH3D, KITTI layouts, or any `SequenceDataset` with intrinsics and poses).

    Each sequence is loaded once (lazily) and kept in memory; item ``i`` is clip ``i`` of the list of all windows
    ``(sequence, start, stride)`` with strides in ``[stride_min, stride_max]`` and starts every ``window_step``
    frames. Frames are resized to ``image_size`` (intrinsics scaled alike). With ``require_poses=False``,
    sequences without intrinsics or poses (KITTI depth) give clips of ``pixel_values``, ``depth`` and
    ``valid_mask`` only: enough for distillation, which needs no ground truth.
    """

    def __init__(
        self,
        source,
        clip_frames: int = 8,
        image_size: tuple[int, int] | None = None,
        stride_min: int = 1,
        stride_max: int = 1,
        window_step: int | None = None,
        augment: AugmentSettings | None = None,
        seed: int = 0,
        require_poses: bool = True,
    ) -> None:
        if clip_frames < 1 or not 1 <= stride_min <= stride_max:
            raise ValueError("clip_frames must be >= 1 and 1 <= stride_min <= stride_max")
        self.source = source
        self.clip_frames = int(clip_frames)
        self.image_size = image_size
        self.augment = augment or AugmentSettings()
        self.seed = int(seed)
        self.require_poses = require_poses
        self._sequences: dict[str, Any] = {}
        step = window_step or clip_frames
        self.windows: list[tuple[str, int, int]] = []
        for name in source.sequence_names():
            length = len(self._sequence(name))
            for stride in range(stride_min, stride_max + 1):
                span = (self.clip_frames - 1) * stride + 1
                self.windows.extend((name, start, stride) for start in range(0, length - span + 1, step))
        if not self.windows:
            raise ValueError(f"{source!r} has no sequence long enough for clips of {clip_frames} frames")

    def _sequence(self, name: str):
        if name not in self._sequences:
            data = self.source.load_sequence(name)
            if self.require_poses and (data.intrinsics is None or data.cam2world is None):
                raise ValueError(
                    f"Sequence {name!r} has no intrinsics or poses; training on ground truth needs both "
                    "(distillation does not: require_poses=False)"
                )
            self._sequences[name] = data
        return self._sequences[name]

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        name, start, stride = self.windows[index]
        data = self._sequence(name)
        frames = slice(start, start + (self.clip_frames - 1) * stride + 1, stride)
        has_geometry = data.intrinsics is not None and data.cam2world is not None
        if has_geometry:
            clip = clip_from_arrays(data.images[frames], data.depths[frames], data.intrinsics[frames],
                                    data.cam2world[frames])
        else:
            count = len(data.images[frames])
            clip = clip_from_arrays(data.images[frames], data.depths[frames], np.tile(np.eye(3), (count, 1, 1)),
                                    np.tile(np.eye(4), (count, 1, 1)))
            del clip["extrinsics"], clip["intrinsics"]
        if self.image_size is not None:
            height, width = clip["depth"].shape[-2:]
            target_h, target_w = self.image_size
            clip["pixel_values"] = F.interpolate(
                clip["pixel_values"], size=(target_h, target_w), mode="bilinear", align_corners=False
            )
            clip["depth"] = F.interpolate(clip["depth"][:, None], size=(target_h, target_w), mode="nearest")[:, 0]
            clip["valid_mask"] = clip["depth"] > 0
            if "intrinsics" in clip:
                scale = torch.tensor([target_w / width, target_h / height, 1.0])
                clip["intrinsics"] = clip["intrinsics"] * scale[None, :, None]
        return augment_clip(clip, self.augment, np.random.default_rng([self.seed + index, 13]))
