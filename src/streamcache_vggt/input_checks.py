"""Validation of user inputs: clear errors that say what was wrong and what is expected."""

from __future__ import annotations

import torch


def check_pixel_values(pixel_values: torch.Tensor, patch_size: int) -> torch.Tensor:
    """Validate images and return them as ``[B, S, 3, H, W]`` (a ``[S, 3, H, W]`` input gets B = 1)."""
    if not isinstance(pixel_values, torch.Tensor):
        raise ValueError(f"pixel_values: expected a torch.Tensor, got {type(pixel_values).__name__}")
    if pixel_values.dim() == 4:
        pixel_values = pixel_values.unsqueeze(0)
    if pixel_values.dim() != 5:
        raise ValueError(
            f"pixel_values: expected shape [B, S, 3, H, W] or [S, 3, H, W], got {tuple(pixel_values.shape)}"
        )
    if pixel_values.shape[2] != 3:
        raise ValueError(
            f"pixel_values: expected 3 (RGB) channels in dim 2, got shape {tuple(pixel_values.shape)}"
        )
    if not pixel_values.is_floating_point():
        raise ValueError(f"pixel_values: expected floating point values in [0, 1], got dtype {pixel_values.dtype}")
    height, width = pixel_values.shape[-2:]
    if height % patch_size or width % patch_size or height == 0 or width == 0:
        raise ValueError(
            f"image size {height}x{width} (H x W): expected positive multiples of the patch size {patch_size} "
            "(resize with StreamVGGTImageProcessor)"
        )
    if pixel_values.numel() and not bool(torch.isfinite(pixel_values).all()):
        raise ValueError("pixel_values contain non-finite values (NaN or Inf); expected finite values in [0, 1]")
    return pixel_values


__all__ = ["check_pixel_values"]
