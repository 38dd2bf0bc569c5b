"""Validation of image inputs, shared by `forward`, `stream`, the pipeline and the image processor.

One rule everywhere, so that no entry point feeds raw integer or out-of-range data to the model:

- integer images are scaled to ``[0, 1]`` by their type's full range: ``uint8`` / 255, ``uint16`` / 65535; any other
  integer (or boolean) type is rejected, because its range is ambiguous (an ``int64`` array may hold 8-bit or
  16-bit data);
- floating-point images must be finite and lie in ``[0, 1]`` up to `UNIT_RANGE_TOLERANCE` (interpolation may
  overshoot a little); values in 0..255 or mean/std-normalised values are rejected with the observed range.

Every failure is a `ValueError` saying what was wrong and what is expected.
"""

from __future__ import annotations

import math

import torch

#: Floats may leave [0, 1] by this much (e.g. bicubic overshoot) before they are rejected.
UNIT_RANGE_TOLERANCE = 1e-2

#: Integer dtype name -> the value that maps to 1.0.
INTEGER_FULL_SCALE = {"uint8": 255.0, "uint16": 65535.0}


def integer_full_scale(dtype_name: str, what: str = "pixel_values") -> float:
    """The divisor that maps an integer image of dtype ``dtype_name`` (NumPy or torch name) to ``[0, 1]``.

    Raises a `ValueError` for integer types other than ``uint8`` and ``uint16`` (and for booleans).
    """
    name = str(dtype_name).removeprefix("torch.")
    if name not in INTEGER_FULL_SCALE:
        raise ValueError(
            f"{what}: integer images must be uint8 (0..255) or uint16 (0..65535), got dtype {name}; convert them to "
            "one of those, or to floats in [0, 1]"
        )
    return INTEGER_FULL_SCALE[name]


def check_unit_range(low: float, high: float, what: str = "pixel_values") -> None:
    """Reject floating-point images whose values ``[low, high]`` are not finite or not within ``[0, 1]``.

    ``low`` / ``high`` are the observed minimum and maximum (NaN when the data holds NaN).
    """
    if not (math.isfinite(low) and math.isfinite(high)):
        raise ValueError(
            f"{what} contain non-finite values (NaN or Inf; observed range [{low}, {high}]); expected finite values "
            "in [0, 1]"
        )
    if low >= -UNIT_RANGE_TOLERANCE and high <= 1.0 + UNIT_RANGE_TOLERANCE:
        return
    hint = ""
    if low >= 0.0 and high <= 65535.0:
        hint = " (0..255 or 0..65535 data? pass it as uint8 / uint16, or divide by its full scale)"
    elif low < 0.0:
        hint = " (mean/std-normalised? pass raw values in [0, 1]: the model normalises internally)"
    raise ValueError(
        f"{what}: floating point values must lie in [0, 1] (tolerance {UNIT_RANGE_TOLERANCE:g}), got values in "
        f"[{low:.6g}, {high:.6g}]{hint}"
    )


def scale_integer_pixels(pixels: torch.Tensor, what: str = "pixel_values") -> torch.Tensor:
    """Return floating-point ``pixels`` unchanged and ``uint8`` / ``uint16`` ones as float32 in ``[0, 1]``.

    Other integer and boolean tensors raise a `ValueError`. No range check here: `check_pixel_values` (run by
    ``forward``) checks the range of floating-point values once, whatever the entry point.
    """
    if pixels.is_floating_point():
        return pixels
    if pixels.is_complex():
        raise ValueError(f"{what}: expected real images, got dtype {pixels.dtype}")
    scale = integer_full_scale(str(pixels.dtype), what)
    # float32 division is correctly rounded: uint8 / 255 here equals the image processor's output bit for bit.
    return pixels.to(torch.float32) / scale


def check_pixel_values(pixel_values: torch.Tensor, patch_size: int) -> torch.Tensor:
    """Validate images and return them as ``[B, S, 3, H, W]`` floats (a ``[S, 3, H, W]`` input gets B = 1).

    ``uint8`` / ``uint16`` images are scaled to ``[0, 1]``; floating-point images must lie in ``[0, 1]``.
    """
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
    height, width = pixel_values.shape[-2:]
    if height % patch_size or width % patch_size or height == 0 or width == 0:
        raise ValueError(
            f"image size {height}x{width} (H x W): expected positive multiples of the patch size {patch_size} "
            "(resize with StreamVGGTImageProcessor)"
        )
    pixel_values = scale_integer_pixels(pixel_values)
    if pixel_values.numel():
        # One device sync for both checks: aminmax propagates NaN, and Inf shows as an infinite bound.
        low, high = (float(value) for value in torch.stack(torch.aminmax(pixel_values.detach())).float().tolist())
        check_unit_range(low, high)
    return pixel_values


__all__ = [
    "INTEGER_FULL_SCALE",
    "UNIT_RANGE_TOLERANCE",
    "check_pixel_values",
    "check_unit_range",
    "integer_full_scale",
    "scale_integer_pixels",
]
