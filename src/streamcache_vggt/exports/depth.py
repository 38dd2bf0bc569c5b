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

import json
import logging
import math
import os
from pathlib import Path

import numpy as np
from PIL import Image

from .reconstruction import Reconstruction, confidence_mask

logger = logging.getLogger(__name__)

DEPTH_DIRNAME = "depth"
DEPTH_METADATA_FILENAME = "depth.json"
FLOAT_FORMATS = ("npy", "npz")
_UINT16_MAX = 65535


def automatic_png_scale(depth: np.ndarray) -> float:
    """Largest power of ten with ``max(depth) * scale <= 65535`` (a round number, so the files are easy to read)."""
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size == 0:
        return 1.0
    return float(10.0 ** math.floor(math.log10(_UINT16_MAX / float(valid.max()))))


def write_depth(
    recon: Reconstruction,
    out_dir: str | os.PathLike[str],
    png_scale: float | None = None,
    float_format: str = "npy",
    conf_threshold: float | str | None = None,
    write_png: bool = True,
) -> list[Path]:
    """Export the depth maps of every frame under ``out_dir/depth`` (see the module docstring).

    Parameters
    ----------
    recon : Reconstruction
        The reconstruction.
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
    scale = automatic_png_scale(recon.depth) if png_scale is None else float(png_scale)
    if not scale > 0:
        raise ValueError(f"`png_scale` must be > 0, got {png_scale}.")

    valid = np.isfinite(recon.depth) & (recon.depth > 0) & confidence_mask(recon.depth_conf, conf_threshold)
    scaled = np.round(np.where(valid, recon.depth, 0.0).astype(np.float64) * scale)
    clipped = int((scaled > _UINT16_MAX).sum())
    if clipped:
        logger.warning(f"{clipped} depth values exceed 65535 / {scale:g} and are clipped in the 16-bit PNGs.")
    png_values = np.clip(scaled, 0, _UINT16_MAX).astype(np.uint16)

    written: list[Path] = []
    frames = []
    for index, stem in enumerate(stems):  # one file per frame; the per-pixel work above is vectorised
        entry = {"name": recon.names[index], "index": index}
        if float_format == "npy":
            np.save(depth_dir / f"{stem}.npy", recon.depth[index])
            np.save(depth_dir / f"{stem}_conf.npy", recon.depth_conf[index])
            written += [depth_dir / f"{stem}.npy", depth_dir / f"{stem}_conf.npy"]
            entry.update(depth=f"{stem}.npy", confidence=f"{stem}_conf.npy")
        else:
            np.savez(depth_dir / f"{stem}.npz", depth=recon.depth[index], confidence=recon.depth_conf[index])
            written.append(depth_dir / f"{stem}.npz")
            entry.update(depth=f"{stem}.npz", confidence=f"{stem}.npz")
        if write_png:
            Image.fromarray(png_values[index]).save(depth_dir / f"{stem}.png")
            written.append(depth_dir / f"{stem}.png")
            entry["png"] = f"{stem}.png"
        frames.append(entry)

    metadata = {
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
        "frames": frames,
    }
    metadata_path = depth_dir / DEPTH_METADATA_FILENAME
    metadata_path.write_text(json.dumps(metadata, indent=2))
    written.append(metadata_path)
    return written


__all__ = ["DEPTH_DIRNAME", "DEPTH_METADATA_FILENAME", "FLOAT_FORMATS", "automatic_png_scale", "write_depth"]
