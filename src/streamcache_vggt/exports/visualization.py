"""Pictures of what the cache kept: triage maps over a frame (not part of the Hub code)."""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

# retained, merged, evicted, protected (the labels of `compress_base`)
TRIAGE_COLOURS = np.array([[0, 200, 0], [255, 150, 0], [220, 0, 0], [40, 90, 255]], dtype=np.float32)


def render_triage_map(image, labels: torch.Tensor, alpha: float = 0.45) -> Image.Image:
    """Overlay a ``[h, w]`` triage map on a frame: green retained, orange merged, red evicted, blue protected.

    Parameters
    ----------
    image
        the frame as a ``[3, H, W]`` tensor in [0, 1], an ``[H, W, 3]`` uint8 array or a PIL image.
    labels
        ``[h, w]`` labels from ``cache.last_triage_map[b, s]`` (one per patch).
    alpha
        opacity of the colours.
    """
    if isinstance(image, torch.Tensor):
        if image.dim() != 3 or image.shape[0] != 3:
            raise ValueError(f"expected a [3, H, W] image tensor, got shape {tuple(image.shape)}")
        pixels = (image.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).astype(np.float32)
    else:
        pixels = np.asarray(image.convert("RGB") if isinstance(image, Image.Image) else image, dtype=np.float32)
    if labels.dim() != 2:
        raise ValueError(f"expected a [h, w] label map, got shape {tuple(labels.shape)}")
    height, width = pixels.shape[:2]
    grid_h, grid_w = labels.shape
    if height % grid_h or width % grid_w:
        raise ValueError(f"image {height}x{width} is not a whole number of {grid_h}x{grid_w} patches")
    colours = TRIAGE_COLOURS[labels.cpu().numpy().astype(np.int64)]
    colours = colours.repeat(height // grid_h, axis=0).repeat(width // grid_w, axis=1)
    blended = (1 - alpha) * pixels + alpha * colours
    return Image.fromarray(blended.clip(0, 255).astype(np.uint8))


__all__ = ["TRIAGE_COLOURS", "render_triage_map"]
