"""Per-frame depth maps: float arrays (``.npy`` or ``.npz``) and 16-bit PNGs with a stated scale.

Files, under ``out_dir/depth``:

- ``<frame>.npy`` (float32 ``[H, W]`` depth) and ``<frame>_conf.npy`` (its confidence), or with
  ``float_format="npz"`` one ``<frame>.npz`` holding ``depth`` and ``confidence``;
- ``<frame>.png``: 16-bit grayscale, ``depth = value / scale``; ``value == 0`` marks an invalid pixel (non-finite
  or non-positive depth, or below ``conf_threshold`` when one is given);
- ``depth.json``: the scale, the invalid value, the units, the frame size and the files of every frame.

Depth is camera z-depth in the reconstruction's unit (VGGT is up to scale: no metric unit).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from .atomic import atomic_write, save_image_atomic
from .json_lists import write_json_with_frames
from .reconstruction import BaseReconstruction

logger = logging.getLogger(__name__)

DEPTH_DIRNAME = "depth"
DEPTH_METADATA_FILENAME = "depth.json"
FLOAT_FORMATS = ("npy", "npz")
_UINT16_MAX = 65535


def png_scale_for(max_depth: float | None) -> float:
    """Largest power of ten with ``max_depth * scale <= 65535`` (1 when there is no valid depth)."""
    if max_depth is None or not max_depth > 0:
        return 1.0
    return float(10.0 ** math.floor(math.log10(_UINT16_MAX / float(max_depth))))


def automatic_png_scale(depth: np.ndarray) -> float:
    """Largest power of ten with ``max(depth) * scale <= 65535`` (a round number, so the files are easy to read)."""
    valid = depth[np.isfinite(depth) & (depth > 0)]
    return png_scale_for(float(valid.max()) if valid.size else None)


def depth_float_files(stem: str, float_format: str) -> list[str]:
    """File names of one frame's float depth: ``<stem>.npy`` + ``<stem>_conf.npy``, or ``<stem>.npz``."""
    return [f"{stem}.npy", f"{stem}_conf.npy"] if float_format == "npy" else [f"{stem}.npz"]


def write_depth_floats(
    depth_dir: str | os.PathLike[str], stem: str, depth: np.ndarray, confidence: np.ndarray, float_format: str = "npy"
) -> list[Path]:
    """Write one frame's float depth and confidence under ``depth_dir`` (what a streamed run writes per frame)."""
    if float_format not in FLOAT_FORMATS:
        raise ValueError(f"`float_format` must be one of {FLOAT_FORMATS}, got {float_format!r}.")
    depth_dir = Path(depth_dir)
    names = depth_float_files(stem, float_format)
    depth, confidence = np.asarray(depth, dtype=np.float32), np.asarray(confidence, dtype=np.float32)
    if float_format == "npy":
        for name, array in zip(names, (depth, confidence)):
            with atomic_write(depth_dir / name) as handle:
                np.save(handle, array)
    else:
        with atomic_write(depth_dir / names[0]) as handle:
            np.savez(handle, depth=depth, confidence=confidence)
    return [depth_dir / name for name in names]


def read_depth_floats(depth_dir: str | os.PathLike[str], stem: str, float_format: str = "npy") -> dict[str, np.ndarray]:
    """Read back `write_depth_floats`: ``{"depth": [H, W], "depth_conf": [H, W]}``."""
    depth_dir = Path(depth_dir)
    names = depth_float_files(stem, float_format)
    if float_format == "npy":
        return {"depth": np.load(depth_dir / names[0]), "depth_conf": np.load(depth_dir / names[1])}
    with np.load(depth_dir / names[0]) as archive:
        return {"depth": archive["depth"], "depth_conf": archive["confidence"]}


def write_depth(
    recon: BaseReconstruction,
    out_dir: str | os.PathLike[str],
    png_scale: float | None = None,
    float_format: str = "npy",
    conf_threshold: float | str | None = None,
    write_png: bool = True,
    write_floats: bool = True,
) -> list[Path]:
    """Export the depth maps of every frame under ``out_dir/depth`` (see the module docstring).

    Frames are read one at a time, so memory does not grow with the number of frames.

    Parameters
    ----------
    recon : BaseReconstruction
        The reconstruction (in memory, or the frames of a streamed run on disk).
    out_dir : str or Path
        Output folder (``depth/`` is created inside).
    png_scale : float, optional
        PNG value per depth unit; default `automatic_png_scale` over the whole sequence. Values that would exceed
        65535 are clipped (with a warning).
    float_format : {"npy", "npz"}, default "npy"
        Layout of the float files.
    conf_threshold : float, str or None
        Only for the PNGs: pixels below it (see `confidence_mask`, on ``depth_conf``) are written as 0. The float
        files always hold every pixel, with the confidence beside it.
    write_png : bool, default True
        Whether to write the 16-bit PNGs.
    write_floats : bool, default True
        Whether to write the float files (a streamed run has written them frame by frame already).

    Returns
    -------
    list of Path
        The written files (the JSON sidecar last).
    """
    if float_format not in FLOAT_FORMATS:
        raise ValueError(f"`float_format` must be one of {FLOAT_FORMATS}, got {float_format!r}.")
    depth_dir = Path(out_dir) / DEPTH_DIRNAME
    depth_dir.mkdir(parents=True, exist_ok=True)
    stems = recon.file_stems()
    scale = png_scale_for(recon.max_valid_depth()) if png_scale is None else float(png_scale)
    if not scale > 0:
        raise ValueError(f"`png_scale` must be > 0, got {png_scale}.")
    conf_value = recon.conf_threshold_value(conf_threshold, source="depth") if write_png else None

    written: list[Path] = []
    clipped = 0

    def frames() -> Iterator[dict]:
        """Write each frame's files and yield its entry of depth.json (one frame in memory at a time)."""
        nonlocal clipped
        for index, (stem, maps) in enumerate(zip(stems, recon.iter_frames(("depth", "depth_conf")))):
            entry = {"name": recon.frame_names[index], "index": index}
            float_names = depth_float_files(stem, float_format)
            if write_floats:
                written.extend(write_depth_floats(depth_dir, stem, maps["depth"], maps["depth_conf"], float_format))
            entry.update(depth=float_names[0], confidence=float_names[-1])
            if write_png:
                depth, confidence = maps["depth"], maps["depth_conf"]
                valid = np.isfinite(depth) & (depth > 0) & np.isfinite(confidence)
                if conf_value is not None:
                    valid &= confidence >= np.float64(conf_value)
                scaled = np.round(np.where(valid, depth, 0.0).astype(np.float64) * scale)
                clipped += int((scaled > _UINT16_MAX).sum())
                png = Image.fromarray(np.clip(scaled, 0, _UINT16_MAX).astype(np.uint16))
                save_image_atomic(depth_dir / f"{stem}.png", png)
                written.append(depth_dir / f"{stem}.png")
                entry["png"] = f"{stem}.png"
            yield entry

    head = {
        "description": "Camera z-depth per frame from streamcache-vggt.",
        "units": "reconstruction units (up to scale; the world frame is the first camera)",
        "png_encoding": "uint16 grayscale, depth = value / scale",
        "scale": scale,
        "invalid_value": 0,
        "conf_threshold": conf_threshold,
        "float_format": float_format,
        "dtype": "float32",
        "height": recon.height,
        "width": recon.width,
    }
    metadata_path = write_json_with_frames(depth_dir / DEPTH_METADATA_FILENAME, head, frames())
    if clipped:
        logger.warning(f"{clipped} depth values exceed 65535 / {scale:g} and are clipped in the 16-bit PNGs.")
    written.append(metadata_path)
    return written


__all__ = [
    "DEPTH_DIRNAME",
    "DEPTH_METADATA_FILENAME",
    "FLOAT_FORMATS",
    "automatic_png_scale",
    "depth_float_files",
    "png_scale_for",
    "read_depth_floats",
    "write_depth",
    "write_depth_floats",
]
