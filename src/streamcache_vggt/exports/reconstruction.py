"""`Reconstruction`: a stream's per-frame predictions as NumPy arrays, plus the geometry the exporters share.

Conventions (those of VGGT): ``extrinsics`` are camera-from-world ``[R | t]`` with OpenCV camera axes (x right,
y down, z forward); the world frame is the camera frame of the stream's first frame; lengths are in the model's
arbitrary (up-to-scale) unit. Pixel ``(u, v)`` = (column, row) index, the ray of pixel ``(u, v)`` being
``K^-1 [u, v, 1]`` (as VGGT's ``unproject_depth_map_to_point_map``).

Shape symbols: ``S`` frames, ``H, W`` the model's input size, ``N`` points.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

POINT_SOURCES = ("world_points", "depth")


def _to_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # torch.Tensor (bf16 included), without importing torch here
        value = value.detach().float().cpu().numpy()
    return np.asarray(value)


def rotation_matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Convert rotation matrices to unit quaternions, scalar first, with ``w >= 0``.

    Parameters
    ----------
    rotation : np.ndarray
        ``[..., 3, 3]`` rotation matrices.

    Returns
    -------
    np.ndarray
        ``[..., 4]`` quaternions ``(w, x, y, z)``.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    m00, m01, m02 = rotation[..., 0, 0], rotation[..., 0, 1], rotation[..., 0, 2]
    m10, m11, m12 = rotation[..., 1, 0], rotation[..., 1, 1], rotation[..., 1, 2]
    m20, m21, m22 = rotation[..., 2, 0], rotation[..., 2, 1], rotation[..., 2, 2]
    # Four candidate solutions (Shepperd); each is computed from the largest of 4w^2, 4x^2, 4y^2, 4z^2, which keeps
    # the division well conditioned for every rotation (also near 180 degrees).
    squares = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1
    )
    candidates = np.stack(
        [
            np.stack([squares[..., 0], m21 - m12, m02 - m20, m10 - m01], axis=-1),
            np.stack([m21 - m12, squares[..., 1], m10 + m01, m02 + m20], axis=-1),
            np.stack([m02 - m20, m10 + m01, squares[..., 2], m21 + m12], axis=-1),
            np.stack([m10 - m01, m02 + m20, m21 + m12, squares[..., 3]], axis=-1),
        ],
        axis=-2,
    )
    best = np.argmax(squares, axis=-1)[..., None, None]
    quaternion = np.take_along_axis(candidates, np.broadcast_to(best, (*best.shape[:-2], 1, 4)), axis=-2)[..., 0, :]
    quaternion = quaternion / np.linalg.norm(quaternion, axis=-1, keepdims=True)
    return np.where(quaternion[..., :1] < 0, -quaternion, quaternion)


def quaternion_to_rotation_matrix(quaternion: np.ndarray) -> np.ndarray:
    """Inverse of `rotation_matrix_to_quaternion`: ``[..., 4]`` ``(w, x, y, z)`` -> ``[..., 3, 3]``."""
    quaternion = np.asarray(quaternion, dtype=np.float64)
    w, x, y, z = np.moveaxis(quaternion / np.linalg.norm(quaternion, axis=-1, keepdims=True), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def invert_extrinsics(extrinsics: np.ndarray) -> np.ndarray:
    """``[..., 3, 4]`` camera-from-world ``[R | t]`` -> ``[..., 4, 4]`` world-from-camera (camera-to-world)."""
    rotation, translation = extrinsics[..., :3, :3], extrinsics[..., :3, 3:]
    rotation_t = np.swapaxes(rotation, -1, -2)
    camera_to_world = np.zeros((*extrinsics.shape[:-2], 4, 4), dtype=np.float64)
    camera_to_world[..., :3, :3] = rotation_t
    camera_to_world[..., :3, 3:] = -rotation_t @ translation
    camera_to_world[..., 3, 3] = 1.0
    return camera_to_world


def confidence_mask(confidence: np.ndarray, threshold: float | str | None = None) -> np.ndarray:
    """Boolean mask of the confident entries of a confidence map.

    Parameters
    ----------
    confidence : np.ndarray
        Confidence values of any shape (VGGT confidences are ``1 + exp(x) >= 1``; larger is more confident).
    threshold : float, str or None
        - ``None``: keep every finite value;
        - a number: an **absolute** threshold, keep ``confidence >= threshold`` (e.g. ``3.0``; ``1.0`` keeps all);
        - a string ``"P%"`` (``0 <= P <= 100``): a **percentile** over all the given values, keep
          ``confidence >= percentile(confidence, P)``, so ``"50%"`` drops the least confident half. This is the
          ``conf_thres`` convention of the VGGT demo (a percentile over the whole sequence).

    Returns
    -------
    np.ndarray
        ``bool`` mask of ``confidence``'s shape. Non-finite confidences are always excluded.
    """
    confidence = np.asarray(confidence)
    finite = np.isfinite(confidence)
    if threshold is None:
        return finite
    if isinstance(threshold, str):
        text = threshold.strip()
        if not text.endswith("%"):
            raise ValueError(
                f"A string confidence threshold must be a percentile such as '50%', got {threshold!r}; pass a "
                "number for an absolute threshold."
            )
        try:
            percentile = float(text[:-1])
        except ValueError as error:
            raise ValueError(f"Cannot parse the percentile in confidence threshold {threshold!r}.") from error
        if not 0.0 <= percentile <= 100.0:
            raise ValueError(f"The confidence percentile must lie in [0, 100], got {percentile}.")
        if not finite.any():
            return finite
        value = np.percentile(confidence[finite], percentile)
    elif isinstance(threshold, (int, float, np.number)) and not isinstance(threshold, bool):
        value = float(threshold)
    else:
        raise ValueError(f"`threshold` must be None, a number or a percentile string like '50%', got {threshold!r}.")
    return finite & (confidence >= value)


@dataclass
class Reconstruction:
    """Per-frame predictions of one stream, as NumPy arrays (see the module docstring for conventions).

    Attributes
    ----------
    images : np.ndarray
        ``[S, H, W, 3]`` ``uint8`` RGB frames as the model saw them (after preprocessing).
    depth : np.ndarray
        ``[S, H, W]`` ``float32`` camera z-depth.
    depth_conf : np.ndarray
        ``[S, H, W]`` ``float32`` depth confidence.
    world_points : np.ndarray
        ``[S, H, W, 3]`` ``float32`` point map in the world frame.
    world_points_conf : np.ndarray
        ``[S, H, W]`` ``float32`` point-map confidence.
    extrinsics : np.ndarray
        ``[S, 3, 4]`` ``float64`` camera-from-world ``[R | t]`` (OpenCV axes).
    intrinsics : np.ndarray
        ``[S, 3, 3]`` ``float64`` pixel intrinsics for the ``H x W`` frames.
    frame_names : list of str, optional
        One name per frame (source file names, or video frame labels); defaults to ``frame_000000``, ...
    timestamps : np.ndarray, optional
        ``[S]`` seconds (e.g. video presentation times); the TUM trajectory falls back to frame indices.
    """

    images: np.ndarray
    depth: np.ndarray
    depth_conf: np.ndarray
    world_points: np.ndarray
    world_points_conf: np.ndarray
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    frame_names: list[str] | None = None
    timestamps: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.images = np.asarray(self.images)
        if self.images.ndim != 4 or self.images.shape[-1] != 3:
            raise ValueError(f"`images` must have shape [S, H, W, 3], got {self.images.shape}.")
        if self.images.dtype != np.uint8:
            raise ValueError(f"`images` must be uint8, got {self.images.dtype}; see `images_to_uint8`.")
        num_frames, height, width = self.images.shape[:3]
        expected = {
            "depth": (num_frames, height, width),
            "depth_conf": (num_frames, height, width),
            "world_points": (num_frames, height, width, 3),
            "world_points_conf": (num_frames, height, width),
            "extrinsics": (num_frames, 3, 4),
            "intrinsics": (num_frames, 3, 3),
        }
        for name, shape in expected.items():
            array = np.asarray(getattr(self, name))
            if array.shape != shape:
                raise ValueError(
                    f"`{name}` must have shape {list(shape)} to match images {list(self.images.shape)}, "
                    f"got {list(array.shape)}."
                )
            # Cameras in float64: they are inverted and turned into quaternions.
            setattr(self, name, array.astype(np.float64 if name in ("extrinsics", "intrinsics") else np.float32))
        if self.frame_names is None:
            self.frame_names = [f"frame_{index:06d}" for index in range(num_frames)]
        self.frame_names = [str(name) for name in self.frame_names]
        if len(self.frame_names) != num_frames:
            raise ValueError(f"`frame_names` has {len(self.frame_names)} entries for {num_frames} frames.")
        if len(set(self.frame_names)) != num_frames:
            raise ValueError("`frame_names` must be unique: exporters write one file per frame name.")
        if self.timestamps is not None:
            self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
            if self.timestamps.shape != (num_frames,):
                raise ValueError(f"`timestamps` must have shape [{num_frames}], got {list(self.timestamps.shape)}.")

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_outputs(
        cls,
        outputs: Any | Iterable[Any],
        images: Any,
        batch_index: int = 0,
        frame_names: Sequence[str] | None = None,
        timestamps: Sequence[float] | np.ndarray | None = None,
    ) -> Reconstruction:
        """Stack model outputs (one per streamed frame, or one for many frames) into a `Reconstruction`.

        Parameters
        ----------
        outputs : StreamVGGTOutput or iterable of them
            Objects with tensor attributes ``depth [B, S, H, W, 1]``, ``depth_conf [B, S, H, W]``,
            ``world_points [B, S, H, W, 3]``, ``world_points_conf [B, S, H, W]``, ``extrinsics [B, S, 3, 4]`` and
            ``intrinsics [B, S, 3, 3]``; they are concatenated along ``S`` in the given order.
        images : tensor, array or sequence of them
            The frames the model saw: ``pixel_values`` ``[S, 3, H, W]`` / ``[B, S, 3, H, W]`` floats in
            ``[0, 1]``, a sequence of per-call ``pixel_values``, or ``uint8`` ``[S, H, W, 3]``.
        batch_index : int, default 0
            Which stream of the batch to take.
        frame_names, timestamps : optional
            Per-frame names and times (e.g. from `Frame.name` / `Frame.timestamp`).
        """
        if hasattr(outputs, "depth") or isinstance(outputs, dict):
            outputs = [outputs]
        outputs = list(outputs)
        if not outputs:
            raise ValueError("`outputs` is empty: nothing to build a reconstruction from.")

        fields = ("depth", "depth_conf", "world_points", "world_points_conf", "extrinsics", "intrinsics")
        stacked: dict[str, np.ndarray] = {}
        for name in fields:
            parts = []
            for step, output in enumerate(outputs):
                value = output.get(name) if isinstance(output, dict) else getattr(output, name, None)
                if value is None:
                    raise ValueError(
                        f"Output {step} has no `{name}`; a reconstruction needs the camera, depth and point heads."
                    )
                value = _to_numpy(value)
                if not -value.shape[0] <= batch_index < value.shape[0]:
                    raise ValueError(f"`batch_index` {batch_index} is out of range for a batch of {value.shape[0]}.")
                parts.append(value[batch_index])
            stacked[name] = np.concatenate(parts, axis=0)
        if stacked["depth"].ndim == 4 and stacked["depth"].shape[-1] == 1:
            stacked["depth"] = stacked["depth"][..., 0]

        return cls(
            images=images_to_uint8(images, batch_index=batch_index),
            frame_names=None if frame_names is None else list(frame_names),
            timestamps=None if timestamps is None else np.asarray(timestamps, dtype=np.float64),
            **stacked,
        )

    # ------------------------------------------------------------------ geometry

    @property
    def num_frames(self) -> int:
        return self.images.shape[0]

    @property
    def height(self) -> int:
        return self.images.shape[1]

    @property
    def width(self) -> int:
        return self.images.shape[2]

    @property
    def camera_to_world(self) -> np.ndarray:
        """``[S, 4, 4]`` world-from-camera matrices (the camera poses)."""
        return invert_extrinsics(self.extrinsics)

    def points_from_depth(self) -> np.ndarray:
        """Unproject the depth maps with the predicted cameras: ``[S, H, W, 3]`` world points (float32).

        VGGT's "depth + camera" branch, often more accurate than the point head.
        """
        rows, columns = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        pixels = np.stack([columns, rows, np.ones_like(rows)], axis=-1).astype(np.float64)  # [H, W, 3]
        rays = np.einsum("sij,hwj->shwi", np.linalg.inv(self.intrinsics), pixels)  # [S, H, W, 3], z = 1
        camera_points = rays * self.depth[..., None]
        camera_to_world = self.camera_to_world
        world = np.einsum("sij,shwj->shwi", camera_to_world[:, :3, :3], camera_points)
        return (world + camera_to_world[:, None, None, :3, 3]).astype(np.float32)

    def confident_points(
        self,
        conf_threshold: float | str | None = None,
        source: str = "world_points",
        max_points: int | None = None,
        seed: int = 0,
    ) -> dict[str, np.ndarray]:
        """Confident, finite points with their colours and where they come from.

        Parameters
        ----------
        conf_threshold : float, str or None
            See `confidence_mask` (absolute value, or ``"P%"`` percentile over the whole sequence).
        source : {"world_points", "depth"}
            The point head's map (with ``world_points_conf``) or unprojected depth (with ``depth_conf``).
        max_points : int, optional
            Keep a uniform random subset of at most this many points (seeded, so exports are reproducible).
        seed : int, default 0
            Seed of the subset.

        Returns
        -------
        dict
            ``points [N, 3] float32``, ``colors [N, 3] uint8``, ``frame [N] int64``, ``pixel [N, 2] int64``
            (``u, v``) and ``confidence [N] float32``, ordered by frame, then row, then column.
        """
        if source == "world_points":
            points, confidence = self.world_points, self.world_points_conf
        elif source == "depth":
            points, confidence = self.points_from_depth(), self.depth_conf
        else:
            raise ValueError(f"`source` must be one of {POINT_SOURCES}, got {source!r}.")
        mask = confidence_mask(confidence, conf_threshold) & np.isfinite(points).all(axis=-1)
        frame, row, column = np.nonzero(mask)
        if max_points is not None:
            if max_points < 1:
                raise ValueError(f"`max_points` must be >= 1, got {max_points}.")
            if frame.size > max_points:
                keep = np.sort(np.random.default_rng(seed).choice(frame.size, size=max_points, replace=False))
                frame, row, column = frame[keep], row[keep], column[keep]
        if frame.size == 0:
            logger.warning(f"No point passes the confidence threshold {conf_threshold!r} ({source}).")
        return {
            "points": points[frame, row, column].astype(np.float32),
            "colors": self.images[frame, row, column],
            "frame": frame.astype(np.int64),
            "pixel": np.stack([column, row], axis=-1).astype(np.int64),
            "confidence": confidence[frame, row, column].astype(np.float32),
        }

    @property
    def names(self) -> list[str]:
        """The frame names (`frame_names` as validated by ``__post_init__``)."""
        return list(self.frame_names or [])

    def file_stems(self) -> list[str]:
        """Frame names without a directory or image extension, safe to use as file names."""
        stems = [
            Path(name).stem if Path(name).suffix.lower() in _IMAGE_SUFFIXES else Path(name).name
            for name in self.names
        ]
        if len(set(stems)) != len(stems):
            raise ValueError("Frame names collide once their extensions are removed; pass unique `frame_names`.")
        return stems


_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


def images_to_uint8(images: Any, batch_index: int = 0) -> np.ndarray:
    """Convert model-input frames to ``[S, H, W, 3]`` ``uint8``.

    Parameters
    ----------
    images : tensor, array or sequence of them
        Channels-first floats in ``[0, 1]`` (``[3, H, W]``, ``[S, 3, H, W]`` or ``[B, S, 3, H, W]``, from which
        ``batch_index`` is taken), or channels-last ``[S, H, W, 3]`` / ``[H, W, 3]`` (``uint8`` or floats in
        ``[0, 1]``). A sequence is concatenated along frames.
    batch_index : int, default 0
        Stream to take from 5-D inputs.
    """
    if isinstance(images, (list, tuple)):
        if not images:
            raise ValueError("`images` is empty.")
        return np.concatenate([images_to_uint8(item, batch_index) for item in images], axis=0)
    is_tensor = hasattr(images, "detach")
    array = _to_numpy(images)
    if array.ndim == 5:
        array = array[batch_index]
    if array.ndim == 3:
        array = array[None]
    if array.ndim != 4:
        raise ValueError(f"`images` must be [S, 3, H, W], [B, S, 3, H, W] or [S, H, W, 3], got {array.shape}.")
    channels_first = array.shape[1] == 3 and (array.shape[-1] != 3 or is_tensor)
    if channels_first:
        array = array.transpose(0, 2, 3, 1)
    elif array.shape[-1] != 3:
        raise ValueError(f"`images` must have 3 colour channels, got shape {array.shape}.")
    if array.dtype == np.uint8:
        return np.ascontiguousarray(array)
    return np.round(np.clip(array.astype(np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)


__all__ = [
    "POINT_SOURCES",
    "Reconstruction",
    "confidence_mask",
    "images_to_uint8",
    "invert_extrinsics",
    "quaternion_to_rotation_matrix",
    "rotation_matrix_to_quaternion",
]
