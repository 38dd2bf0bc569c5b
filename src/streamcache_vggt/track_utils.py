"""Sampling, embedding and correlation helpers of the track head's tracker.

Pure functions, no parameters. They reproduce the numerics of the official VGGT tracker
(`vggt/heads/track_modules/`), which the public parity fixture pins down:

* every bilinear lookup uses ``align_corners=True`` on pixel coordinates (0 = centre of the first pixel);
* point features are read with ``"border"`` padding, correlation windows with ``"zeros"`` padding;
* correlations are dot products divided by ``sqrt(C)``;
* the correlation pyramid halves the resolution with 2x2 average pooling, and a level-``i`` lookup divides the
  coordinates by ``2**i``;
* the correlation window is flattened with the **x offset outer and the y offset inner** (the reference
  builds its offset grid as ``meshgrid(dy, dx, indexing="ij")`` and adds it to ``(x, y)``); ``corr_mlp``
  weights are laid out for that order.

Shape symbols: ``B`` batch, ``S`` frames, ``N`` query points, ``C`` feature channels, ``h, w`` feature-map size.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def bilinear_sample(
    inputs: torch.Tensor, coords: torch.Tensor, padding_mode: str = "border", align_corners: bool = True
) -> torch.Tensor:
    """Bilinearly sample ``inputs`` at pixel coordinates.

    Parameters
    ----------
    inputs
        ``[M, C, h, w]`` maps.
    coords
        ``[M, H_out, W_out, 2]`` pixel coordinates ``(x, y)`` into the maps.
    padding_mode
        ``"border"`` or ``"zeros"`` (see `torch.nn.functional.grid_sample`).
    align_corners
        pixel-centre convention; ``True`` maps coordinate 0 / ``size - 1`` to the first / last
        pixel centre.

    Returns
    -------
    ``[M, C, H_out, W_out]`` samples.
    """
    height, width = inputs.shape[-2:]
    if align_corners:
        scale = coords.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    else:
        scale = coords.new_tensor([2.0 / width, 2.0 / height])
    # Same operation order as the reference (scale, then shift) so the normalised grid is bit-identical.
    grid = coords.to(inputs.dtype) * scale - 1
    return F.grid_sample(inputs, grid, mode="bilinear", padding_mode=padding_mode, align_corners=align_corners)


def sample_point_features(feature_map: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Read the features of ``points`` from one map per batch element (bilinear, border padding).

    Parameters
    ----------
    feature_map
        ``[B, C, h, w]``.
    points
        ``[B, N, 2]`` pixel coordinates ``(x, y)`` of the map.

    Returns
    -------
    ``[B, N, C]``.
    """
    samples = bilinear_sample(feature_map, points.unsqueeze(2), padding_mode="border")  # [B, C, N, 1]
    return samples.squeeze(-1).transpose(1, 2)


def sincos_pos_embed_2d(embed_dim: int, height: int, width: int) -> torch.Tensor:
    """Fixed 2-D sin/cos positional embedding of a ``height x width`` grid (MAE style).

    The first half of the channels encodes the column (x), the second half the row (y); each half is
    ``[sin(pos * omega), cos(pos * omega)]`` with ``omega_k = 10000 ** (-k / (D / 4))``. Computed in float64
    on the CPU, then cast to float32, like the reference (so the result does not depend on the device).

    Returns
    -------
    ``[1, embed_dim, height, width]`` float32.
    """
    if embed_dim % 4 != 0:
        raise ValueError(f"2-D sin/cos positional embedding needs embed_dim divisible by 4, got {embed_dim}")
    quarter = embed_dim // 4
    omega = 1.0 / 10000.0 ** (torch.arange(quarter, dtype=torch.float64) / quarter)
    rows, cols = torch.meshgrid(
        torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
    )

    def embed_1d(positions: torch.Tensor) -> torch.Tensor:
        angles = positions.reshape(-1, 1) * omega  # [h*w, D/4]
        return torch.cat([angles.sin(), angles.cos()], dim=1)

    embedding = torch.cat([embed_1d(cols), embed_1d(rows)], dim=1).float()  # [h*w, D]
    return embedding.reshape(1, height, width, embed_dim).permute(0, 3, 1, 2)


def flow_embedding_2d(flows: torch.Tensor, channels: int, freq_scale: float = 1000.0) -> torch.Tensor:
    """Sin/cos embedding of 2-D displacements, ``channels`` per axis, sin and cos interleaved.

    Frequencies are ``arange(0, channels, 2) * (freq_scale / channels)`` (they grow linearly, as in the
    reference; with random weights this makes the tracker sensitive to fp rounding, see the fixture README).

    Parameters
    ----------
    flows
        ``[..., 2]`` displacements ``(dx, dy)`` in feature-map pixels.
    channels
        channels per axis (even).

    Returns
    -------
    ``[..., 2 * channels]``: ``[emb(dx), emb(dy)]``, each ``[sin f0, cos f0, sin f1, cos f1, ...]``.
    """
    if channels % 2 != 0:
        raise ValueError(f"flow embedding needs an even number of channels per axis, got {channels}")
    frequencies = torch.arange(0, channels, 2, device=flows.device, dtype=flows.dtype) * (freq_scale / channels)
    angles = flows.unsqueeze(-1) * frequencies  # [..., 2, channels/2]
    embedding = torch.stack([angles.sin(), angles.cos()], dim=-1)  # [..., 2, channels/2, 2]
    return embedding.flatten(-3)


def build_correlation_pyramid(feature_maps: torch.Tensor, num_levels: int) -> list[torch.Tensor]:
    """Average-pool pyramid of (already normalised) feature maps.

    Parameters
    ----------
    feature_maps
        ``[B, S, C, h, w]``.
    num_levels
        number of levels; level ``i`` has size ``floor(h / 2**i) x floor(w / 2**i)``.

    Returns
    -------
    ``num_levels`` tensors ``[B, S, C, h_i, w_i]`` (level 0 is ``feature_maps`` itself).
    """
    batch, frames, channels = feature_maps.shape[:3]
    pyramid = [feature_maps]
    for _ in range(num_levels - 1):
        pooled = F.avg_pool2d(pyramid[-1].flatten(0, 1), kernel_size=2, stride=2)
        pyramid.append(pooled.reshape(batch, frames, channels, *pooled.shape[-2:]))
    return pyramid


def correlation_window_offsets(radius: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``[2r+1, 2r+1, 2]`` offsets ``(dx, dy)``; dx follows the first index, dy the second (reference order)."""
    steps = torch.linspace(-radius, radius, 2 * radius + 1, device=device, dtype=dtype)
    return torch.stack(torch.meshgrid(steps, steps, indexing="ij"), dim=-1)


def sample_correlation(
    pyramid: list[torch.Tensor], track_features: torch.Tensor, coords: torch.Tensor, radius: int
) -> torch.Tensor:
    """Correlate track features with every pyramid level and read a ``(2r+1)^2`` window around each estimate.

    Parameters
    ----------
    pyramid
        levels ``[B, S, C, h_i, w_i]`` from `build_correlation_pyramid`.
    track_features
        ``[B, S, N, C]`` current features of every track in every frame.
    coords
        ``[B, S, N, 2]`` current position estimates, level-0 pixels ``(x, y)``.
    radius
        window radius ``r``.

    Returns
    -------
    ``[B, S, N, L * (2r+1)^2]``, levels concatenated in order (zeros outside the maps).
    """
    batch, frames, points, channels = track_features.shape
    window = 2 * radius + 1
    offsets = correlation_window_offsets(radius, coords.device, coords.dtype).reshape(1, window, window, 2)
    centres = coords.reshape(batch * frames * points, 1, 1, 2)
    samples = []
    for level, level_maps in enumerate(pyramid):
        height, width = level_maps.shape[-2:]
        # [B, S, N, C] @ [B, S, C, h*w]: each track's feature against every pixel of its own frame.
        correlation = torch.matmul(track_features, level_maps.reshape(batch, frames, channels, height * width))
        correlation = correlation / math.sqrt(channels)
        grid = centres / (2**level) + offsets
        sampled = bilinear_sample(
            correlation.reshape(batch * frames * points, 1, height, width), grid, padding_mode="zeros"
        )
        samples.append(sampled.reshape(batch, frames, points, window * window))
    return torch.cat(samples, dim=-1)


__all__ = [
    "bilinear_sample",
    "build_correlation_pyramid",
    "correlation_window_offsets",
    "flow_embedding_2d",
    "sample_correlation",
    "sample_point_features",
    "sincos_pos_embed_2d",
]
