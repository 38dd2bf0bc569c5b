"""``demo.png``: RGB | predicted depth | GT depth for a few frames, and the camera paths seen from above."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["colorize_depth", "write_demo_sheet"]

# A compact perceptual colour ramp (dark blue -> cyan -> yellow -> red), near = warm.
_RAMP = np.array([[48, 18, 59], [40, 120, 230], [30, 200, 200], [160, 230, 60], [250, 180, 40], [200, 30, 20]],
                 dtype=np.float64)


def colorize_depth(depth: np.ndarray, low: float, high: float) -> np.ndarray:
    """``[H, W]`` depth -> ``[H, W, 3]`` uint8 (near = red, far = blue); invalid (<= 0) pixels black."""
    scaled = np.clip((high - depth) / max(high - low, 1e-9), 0.0, 1.0) * (len(_RAMP) - 1)
    index = np.minimum(np.floor(scaled).astype(int), len(_RAMP) - 2)
    fraction = (scaled - index)[..., None]
    colours = _RAMP[index] * (1 - fraction) + _RAMP[index + 1] * fraction
    colours[depth <= 0] = 0
    return colours.astype(np.uint8)


def write_demo_sheet(sequence, prediction: dict, path: str | Path, num_frames: int = 4, scale: int = 2) -> Path:
    """Write the sheet for ``sequence`` (a `SyntheticSequence`) and ``prediction`` (``depth [N, H, W]``,
    ``cam2world [N, 4, 4]``). Predicted depth is scale-aligned to GT (one median ratio per sequence) and both depth
    maps share a colour range; the trajectory panel shows x-z positions after Sim(3) alignment."""
    from PIL import Image, ImageDraw

    from ..eval.metrics.pose import align_trajectory

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    gt_depth = sequence.depths
    valid = gt_depth > 0
    pred_depth = np.asarray(prediction["depth"], dtype=np.float64)
    ratio = np.median(gt_depth[valid]) / max(np.median(pred_depth[valid]), 1e-9)
    pred_depth = pred_depth * ratio
    low, high = np.percentile(gt_depth[valid], [2, 98])
    picks = np.linspace(0, len(sequence) - 1, num_frames).round().astype(int)
    height, width = gt_depth.shape[1:]
    tile_h, tile_w = height * scale, width * scale
    label_h = 16
    panel = 3 * tile_w
    sheet = Image.new("RGB", (panel + panel // 2 + 20, label_h + num_frames * tile_h + 4), "white")
    draw = ImageDraw.Draw(sheet)
    for column, title in enumerate(("RGB", "predicted depth", "GT depth")):
        draw.text((column * tile_w + 4, 2), title, fill="black")
    for row, index in enumerate(picks):
        tiles = (sequence.images[index], colorize_depth(pred_depth[index], low, high),
                 colorize_depth(gt_depth[index], low, high))
        for column, tile in enumerate(tiles):
            image = Image.fromarray(tile).resize((tile_w, tile_h), Image.Resampling.NEAREST)
            sheet.paste(image, (column * tile_w, label_h + row * tile_h))
        draw.text((4, label_h + row * tile_h + 2), f"#{index}", fill="white")

    # Trajectory from above (x right, z up in the panel), prediction Sim(3)-aligned to GT.
    aligned, _ = align_trajectory(np.asarray(prediction["cam2world"]), sequence.cam2world)
    gt_xz, pred_xz = sequence.cam2world[:, [0, 2], 3], aligned[:, [0, 2], 3]
    # Frame the GT path (a degenerate prediction must not shrink it to a dot); the prediction is clipped to the box.
    centre, extent = gt_xz.mean(0), max(np.ptp(gt_xz, axis=0).max(), 1e-6) * 1.4
    box_x, box_y, box_size = panel + 10, label_h + 10, panel // 2
    draw.rectangle([box_x, box_y, box_x + box_size, box_y + box_size], outline="black")
    draw.text((box_x, 2), "camera path from above", fill="black")

    def to_pixel(xz: np.ndarray) -> list[tuple[float, float]]:
        normalised = np.clip((xz - centre) / extent + 0.5, 0.0, 1.0)  # a runaway prediction stays in the box
        return [(box_x + u * box_size, box_y + (1 - v) * box_size) for u, v in normalised]

    for trajectory, colour in ((gt_xz, (30, 30, 30)), (pred_xz, (220, 40, 40))):
        pixels = to_pixel(trajectory)
        draw.line(pixels, fill=colour, width=2)
        x, y = pixels[0]
        draw.ellipse([x - 3, y - 3, x + 3, y + 3], outline=colour)
    draw.text((box_x, box_y + box_size + 4), "GT", fill=(30, 30, 30))
    draw.text((box_x + 30, box_y + box_size + 4), "predicted", fill=(220, 40, 40))
    sheet.save(path)
    return path
