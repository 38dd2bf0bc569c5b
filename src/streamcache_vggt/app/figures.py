"""Pictures of the web demo: the depth map, the cache chart and the live 3D preview (no Gradio needed here).

Shape symbols: ``H, W`` the model's input size, ``L`` global layers, ``S`` frames so far.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ..exports.visualization import TRIAGE_COLOURS

# Google's polynomial approximation of the Turbo colormap (degree 5 per channel, input in [0, 1]).
_TURBO = np.array(
    [
        [0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943],
        [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604],
        [0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973],
    ]
)
CHART_SIZE = (560, 260)  # width, height in pixels
_MARGIN_LEFT, _MARGIN_RIGHT, _MARGIN_TOP, _MARGIN_BOTTOM = 58, 12, 50, 34
DISPLAY_WIDTH = 336  # small frames are enlarged (nearest neighbour) to about this width for the page
_RETAINED = tuple(int(c) for c in TRIAGE_COLOURS[0])
_PROTECTED = tuple(int(c) for c in TRIAGE_COLOURS[3])
_BUDGET = (20, 20, 20)
_AXIS = (90, 90, 90)


def turbo(values: np.ndarray) -> np.ndarray:
    """``[...]`` values in [0, 1] (clipped) -> ``[..., 3]`` ``uint8`` Turbo colours (0 blue, 1 red)."""
    x = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)[..., None]
    powers = x ** np.arange(6)  # [..., 6]
    return (np.clip(powers @ _TURBO.T, 0.0, 1.0) * 255).round().astype(np.uint8)


def depth_image(depth: np.ndarray, confidence: np.ndarray | None = None) -> Image.Image:
    """Colour a ``[H, W]`` depth map: inverse depth between its 2nd and 98th percentile, near = red, far = blue.

    Invalid pixels (non-finite or non-positive depth) are black. The confidence, when given, dims the least
    confident tenth of the pixels so that unreliable regions read as such.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"expected a [H, W] depth map, got shape {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    colours = np.zeros((*depth.shape, 3), dtype=np.uint8)
    if valid.any():
        inverse = np.zeros_like(depth)
        inverse[valid] = 1.0 / depth[valid]
        low, high = np.percentile(inverse[valid], [2.0, 98.0])
        scaled = (inverse - low) / (high - low) if high > low else np.full_like(inverse, 0.5)
        colours = np.where(valid[..., None], turbo(scaled), 0).astype(np.uint8)
        if confidence is not None:
            confidence = np.asarray(confidence, dtype=np.float64)
            finite = np.isfinite(confidence) & valid
            if finite.any():
                unsure = confidence < np.percentile(confidence[finite], 10.0)
                colours[unsure] = (colours[unsure] * 0.35).astype(np.uint8)
    return Image.fromarray(colours)


def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def cache_chart(
    stored: Sequence[int],
    protected: Sequence[int],
    budgets: Sequence[int | None],
    title: str,
    size: tuple[int, int] = CHART_SIZE,
) -> Image.Image:
    """Bar chart of the tokens stored per global layer against each layer's budget.

    Parameters
    ----------
    stored : sequence of int
        ``[L]`` tokens stored per global layer after the current frame.
    protected : sequence of int
        ``[L]`` of them that are protected (frame 0 and anchors): the blue lower part of each bar; the rest (the
        retained unprotected tokens) is green, the colours of the triage map.
    budgets : sequence of int or None
        ``[L]`` per-layer budgets, drawn as a black tick over each bar; ``None`` for an unbounded cache.
    title : str
        Text above the plot.
    size : (int, int)
        Width and height of the picture in pixels.
    """
    if not (len(stored) == len(protected) == len(budgets)) or not stored:
        raise ValueError(
            f"stored, protected and budgets need one entry per layer, got {len(stored)}, {len(protected)}, "
            f"{len(budgets)}"
        )
    width, height = size
    image = Image.new("RGB", size, (255, 255, 255))
    draw = ImageDraw.Draw(image)
    small, regular = _font(11), _font(13)
    left, right = _MARGIN_LEFT, width - _MARGIN_RIGHT
    top, bottom = _MARGIN_TOP, height - _MARGIN_BOTTOM
    known_budgets = [budget for budget in budgets if budget is not None]
    top_value = max([*stored, *known_budgets, 1]) * 1.08

    def y_of(value: float) -> float:
        return bottom - (bottom - top) * value / top_value

    draw.text((left, 6), title, fill=(0, 0, 0), font=regular)
    legend = "green: stored (unprotected)   blue: protected   black: budget"
    if not known_budgets:
        legend = "green: stored (unprotected)   blue: protected   (unbounded cache: compressor none)"
    draw.text((left, 26), legend, fill=_AXIS, font=small)
    draw.line([(left, top), (left, bottom), (right, bottom)], fill=_AXIS, width=1)
    for tick in np.linspace(0, top_value / 1.08, 3):
        y = y_of(tick)
        draw.line([(left - 4, y), (left, y)], fill=_AXIS)
        draw.text((left - 6, y), f"{int(round(tick))}", fill=_AXIS, font=small, anchor="rm")
    slot = (right - left) / len(stored)
    bar = max(1.0, slot * 0.7)
    label_every = max(1, int(np.ceil(len(stored) * 22 / (right - left))))  # keep labels >= 22 px apart
    for layer, (count, kept, budget) in enumerate(zip(stored, protected, budgets)):
        x0 = left + slot * layer + (slot - bar) / 2
        x1 = x0 + bar
        draw.rectangle([x0, y_of(count), x1, bottom], fill=_RETAINED)
        if kept:
            draw.rectangle([x0, y_of(min(kept, count)), x1, bottom], fill=_PROTECTED)
        if budget is not None:
            y = y_of(budget)
            draw.line([(x0 - 1, y), (x1 + 1, y)], fill=_BUDGET, width=2)
        if layer % label_every == 0:
            draw.text(((x0 + x1) / 2, bottom + 3), str(layer), fill=_AXIS, font=small, anchor="ma")
    draw.text(((left + right) / 2, height - 4), "global layer", fill=_AXIS, font=small, anchor="md")
    return image


def enlarge(image: Image.Image, width: int = DISPLAY_WIDTH) -> Image.Image:
    """Enlarge a small picture by a whole factor (nearest neighbour, so patches stay crisp) to about ``width``."""
    factor = max(1, round(width / image.width))
    if factor == 1:
        return image
    return image.resize((image.width * factor, image.height * factor), Image.Resampling.NEAREST)


def write_preview_glb(
    images: Sequence[np.ndarray],
    world_points: Sequence[np.ndarray],
    confidences: Sequence[np.ndarray],
    extrinsics: Sequence[np.ndarray],
    intrinsics: Sequence[np.ndarray],
    path: str | os.PathLike[str],
    conf_threshold: float | str | None,
    max_points: int,
    pixel_step: int,
) -> Path:
    """Write the growing scene (confident points, at most ``max_points``, and one frustum per frame) as a GLB.

    The per-frame arrays are the full-resolution predictions of the frames so far; every ``pixel_step``-th pixel in
    each direction is used (the intrinsics are rescaled to match), then `exports.glb.write_glb` draws the scene, so
    the preview looks exactly like the exported ``scene.glb``, only sparser.
    """
    from ..exports import Reconstruction, write_glb

    step = max(1, int(pixel_step))
    scale = np.diag([1.0 / step, 1.0 / step, 1.0])
    recon = Reconstruction(
        images=np.stack([image[::step, ::step] for image in images]),
        depth=np.stack([points[::step, ::step, 2] for points in world_points]),  # unused by the preview
        depth_conf=np.stack([conf[::step, ::step] for conf in confidences]),
        world_points=np.stack([points[::step, ::step] for points in world_points]),
        world_points_conf=np.stack([conf[::step, ::step] for conf in confidences]),
        extrinsics=np.stack(extrinsics),
        intrinsics=np.einsum("ij,sjk->sik", scale, np.stack(intrinsics)),
    )
    path = Path(path)
    return write_glb(recon, path.parent, conf_threshold=conf_threshold, max_points=max_points, filename=path.name)[0]


__all__ = ["CHART_SIZE", "DISPLAY_WIDTH", "cache_chart", "depth_image", "enlarge", "turbo", "write_preview_glb"]
