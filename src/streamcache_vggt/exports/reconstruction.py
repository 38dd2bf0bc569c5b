"""`Reconstruction`: a stream's per-frame predictions as NumPy arrays, plus the geometry the exporters share.

Exporters read a reconstruction through `BaseReconstruction`: the cameras and frame names as ``[S, ...]`` arrays
(a few hundred bytes per frame) and the per-frame maps one frame at a time (`BaseReconstruction.iter_frames`).
`Reconstruction` holds everything in memory; `frame_store.StoredReconstruction` reads the frames of a streamed run
from disk, so that whole-scene exports of a long stream need host memory independent of its length.

Conventions (those of VGGT): ``extrinsics`` are camera-from-world ``[R | t]`` with OpenCV camera axes (x right,
y down, z forward); the world frame is the camera frame of the stream's first frame; lengths are in the model's
arbitrary (up-to-scale) unit. Pixel ``(u, v)`` = (column, row) index, the ray of pixel ``(u, v)`` being
``K^-1 [u, v, 1]`` (as VGGT's ``unproject_depth_map_to_point_map``).

The camera conversions (quaternions, inverse extrinsics, depth unprojection) are in `camera_geometry`, re-exported
here. Shape symbols: ``S`` frames, ``H, W`` the model's input size, ``N`` points.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .camera_geometry import (
    invert_extrinsics,
    quaternion_to_rotation_matrix,
    rotation_matrix_to_quaternion,
    unproject_depth,
)
from .selection import (
    PointReservoir,
    interpolate_percentile,
    parse_conf_threshold,
    percentile_position,
    resolve_conf_threshold,
)

logger = logging.getLogger(__name__)

POINT_SOURCES = ("world_points", "depth")
#: Per-frame maps a reconstruction provides through `BaseReconstruction.iter_frames`.
FRAME_FIELDS = ("images", "depth", "depth_conf", "world_points", "world_points_conf")


def _to_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # torch.Tensor (bf16 included), without importing torch here
        value = value.detach().float().cpu().numpy()
    return np.asarray(value)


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
    parsed = parse_conf_threshold(threshold)
    if parsed is None:
        return finite
    if isinstance(parsed, tuple):
        values = confidence[finite]
        if values.size == 0:
            return finite
        # The same percentile as `selection.resolve_conf_threshold` over frames: linear interpolation between the
        # two nearest order statistics (exact; they are found here with a partition, there with a radix select).
        rank, fraction = percentile_position(values.size, parsed[1])
        ranks = [rank] if fraction == 0.0 else [rank, rank + 1]
        partitioned = np.partition(values, ranks)
        value = interpolate_percentile(partitioned[ranks[0]], partitioned[ranks[-1]], fraction)
    else:
        value = parsed
    return finite & (confidence >= np.float64(value))


class BaseReconstruction:
    """What the exporters read, whether the frames are in memory (`Reconstruction`) or on disk.

    Subclasses provide ``num_frames``, ``height``, ``width``, ``frame_names`` (``S`` strings), ``timestamps``
    (``[S]`` or ``None``), ``extrinsics [S, 3, 4]`` and ``intrinsics [S, 3, 3]`` (float64), and `iter_frames`.
    Everything else (camera poses, file names, confident points, depth range) is computed here frame by frame,
    so that memory stays bounded by one frame plus the selected points.
    """

    frame_names: list[str]
    timestamps: np.ndarray | None
    extrinsics: np.ndarray
    intrinsics: np.ndarray

    @property
    def num_frames(self) -> int:
        raise NotImplementedError

    @property
    def height(self) -> int:
        raise NotImplementedError

    @property
    def width(self) -> int:
        raise NotImplementedError

    def iter_frames(self, fields: Sequence[str]) -> Iterator[dict[str, np.ndarray]]:
        """Yield, for each frame in order, a dict of the requested `FRAME_FIELDS` (``images [H, W, 3]`` uint8,
        ``depth`` / ``depth_conf`` / ``world_points_conf [H, W]`` and ``world_points [H, W, 3]`` float32)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ geometry

    @property
    def camera_to_world(self) -> np.ndarray:
        """``[S, 4, 4]`` world-from-camera matrices (the camera poses)."""
        return invert_extrinsics(self.extrinsics)

    def iter_point_maps(self, source: str = "world_points", with_images: bool = False) -> Iterator[dict[str, Any]]:
        """Per frame ``{"points": [H, W, 3], "confidence": [H, W]}`` of a point source (see `confident_points`),
        plus ``"images"`` (``[H, W, 3]`` uint8) when ``with_images``; one read of each frame."""
        if source not in POINT_SOURCES:
            raise ValueError(f"`source` must be one of {POINT_SOURCES}, got {source!r}.")
        extra = ("images",) if with_images else ()
        if source == "world_points":
            for frame in self.iter_frames(("world_points", "world_points_conf", *extra)):
                frame["points"], frame["confidence"] = frame.pop("world_points"), frame.pop("world_points_conf")
                yield frame
        else:
            camera_to_world = self.camera_to_world
            for index, frame in enumerate(self.iter_frames(("depth", "depth_conf", *extra))):
                frame["points"] = unproject_depth(frame.pop("depth"), self.intrinsics[index], camera_to_world[index])
                frame["confidence"] = frame.pop("depth_conf")
                yield frame

    def conf_threshold_value(self, conf_threshold: float | str | None, source: str = "world_points") -> float | None:
        """The absolute confidence a threshold stands for over the whole sequence (see `confidence_mask`)."""
        if source not in POINT_SOURCES:
            raise ValueError(f"`source` must be one of {POINT_SOURCES}, got {source!r}.")
        field = "world_points_conf" if source == "world_points" else "depth_conf"
        return resolve_conf_threshold(
            conf_threshold, lambda: (frame[field] for frame in self.iter_frames((field,)))
        )

    def points_from_depth(self) -> np.ndarray:
        """Unproject the depth maps with the predicted cameras: ``[S, H, W, 3]`` world points (float32).

        VGGT's "depth + camera" branch, often more accurate than the point head.
        """
        return np.stack([frame["points"] for frame in self.iter_point_maps("depth")])

    def confident_points(
        self,
        conf_threshold: float | str | None = None,
        source: str = "world_points",
        max_points: int | None = None,
        seed: int = 0,
        with_origin: bool = True,
    ) -> dict[str, np.ndarray]:
        """Confident, finite points with their colours and where they come from.

        Memory: one frame plus the selected points (at most ``max_points``), whatever the number of frames.

        Parameters
        ----------
        conf_threshold : float, str or None
            See `confidence_mask` (absolute value, or ``"P%"`` percentile over the whole sequence).
        source : {"world_points", "depth"}
            The point head's map (with ``world_points_conf``) or unprojected depth (with ``depth_conf``).
        max_points : int, optional
            Keep a uniform random subset of at most this many points (`selection.PointReservoir`, seeded, so
            exports are reproducible); below the cap every point is kept.
        seed : int, default 0
            Seed of the subset.
        with_origin : bool, default True
            Also return ``frame`` and ``pixel`` (24 bytes per point more at the end; the PLY and GLB exports do not
            need them).

        Returns
        -------
        dict
            ``points [N, 3] float32``, ``colors [N, 3] uint8``, ``frame [N] int64``, ``pixel [N, 2] int64``
            (``u, v``; only ``with_origin``) and ``confidence [N] float32``, ordered by frame, then row, then
            column.
        """
        value = self.conf_threshold_value(conf_threshold, source)
        # 27 bytes per kept point (issue 21: at most 32): float32 xyz, uint8 rgb, float32 confidence, and one int64
        # key, frame * pixels + pixel, that is both the point's origin and its place in the stream order.
        reservoir = PointReservoir(max_points, seed)
        pixels = self.height * self.width
        for index, frame in enumerate(self.iter_point_maps(source, with_images=True)):
            points, confidence = frame["points"], frame["confidence"]
            mask = np.isfinite(confidence) & np.isfinite(points).all(axis=-1)
            if value is not None:
                mask &= confidence >= np.float64(value)
            flat = np.flatnonzero(mask)
            reservoir.add(
                order=flat.astype(np.int64) + index * pixels,
                points=points.reshape(-1, 3)[flat].astype(np.float32),
                colors=frame["images"].reshape(-1, 3)[flat],
                confidence=confidence.reshape(-1)[flat].astype(np.float32),
            )
        kept = reservoir.result(
            empty={
                "points": ((3,), np.dtype(np.float32)),
                "colors": ((3,), np.dtype(np.uint8)),
                "confidence": ((), np.dtype(np.float32)),
            },
            with_order=with_origin,
        )
        if len(kept["points"]) == 0:
            logger.warning(f"No point passes the confidence threshold {conf_threshold!r} ({source}).")
        if not with_origin:
            return {"points": kept["points"], "colors": kept["colors"], "confidence": kept["confidence"]}
        order = kept.pop("order")
        frames, pixel = np.divmod(order, pixels)
        del order
        rows, columns = np.divmod(pixel, self.width)
        return {
            "points": kept["points"],
            "colors": kept["colors"],
            "frame": frames,
            "pixel": np.stack([columns, rows], axis=-1),
            "confidence": kept["confidence"],
        }

    def max_valid_depth(self) -> float | None:
        """Largest finite positive depth of the sequence (``None`` when there is none)."""
        largest = None
        for frame in self.iter_frames(("depth",)):
            depth = frame["depth"]
            valid = depth[np.isfinite(depth) & (depth > 0)]
            if valid.size:
                largest = float(valid.max()) if largest is None else max(largest, float(valid.max()))
        return largest

    def file_stems(self) -> list[str]:
        """Frame names without a directory or image extension, safe to use as file names and one per frame
        (`file_names.unique_file_stems`: unsafe characters replaced, later collisions numbered)."""
        from .file_names import unique_file_stems

        return unique_file_stems(frame_file_stem(name) for name in self.frame_names)


@dataclass
class Reconstruction(BaseReconstruction):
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
    frame_names: list[str] = None  # type: ignore[assignment]  # None: filled with frame_000000, ... below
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

        names: Any = None if frame_names is None else list(frame_names)  # None: default names
        return cls(
            images=images_to_uint8(images, batch_index=batch_index),
            frame_names=names,
            timestamps=None if timestamps is None else np.asarray(timestamps, dtype=np.float64),
            **stacked,
        )

    # ------------------------------------------------------------------ frames

    @property
    def num_frames(self) -> int:
        return self.images.shape[0]

    @property
    def height(self) -> int:
        return self.images.shape[1]

    @property
    def width(self) -> int:
        return self.images.shape[2]

    def iter_frames(self, fields: Sequence[str]) -> Iterator[dict[str, np.ndarray]]:
        unknown = sorted(set(fields) - set(FRAME_FIELDS))
        if unknown:
            raise ValueError(f"Unknown frame field(s) {unknown}; known: {FRAME_FIELDS}.")
        for index in range(self.num_frames):
            yield {name: getattr(self, name)[index] for name in fields}


_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


def frame_file_stem(name: str) -> str:
    """A frame name without its directory or image extension (``"dir/img_0.jpg"`` -> ``"img_0"``)."""
    return Path(name).stem if Path(name).suffix.lower() in _IMAGE_SUFFIXES else Path(name).name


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
    "FRAME_FIELDS",
    "POINT_SOURCES",
    "BaseReconstruction",
    "Reconstruction",
    "confidence_mask",
    "frame_file_stem",
    "images_to_uint8",
    "invert_extrinsics",
    "quaternion_to_rotation_matrix",
    "rotation_matrix_to_quaternion",
    "unproject_depth",
]
