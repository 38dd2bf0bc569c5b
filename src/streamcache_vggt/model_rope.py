"""2D rotary position embedding of the aggregator (VGGT's ``RotaryPositionEmbedding2D``).

The head dimension is split in two halves: the first half is rotated by the token's row (y) position, the second
by its column (x) position. Each half uses the non-interleaved "rotate-half" form with
``inv_freq_k = base^(-2k / half)``. Patch (r, c) sits at position (r + 1, c + 1); the camera and register tokens
sit at (0, 0), the identity rotation. There is no temporal position: every frame reuses its own 2D grid, which is
why cached keys can be stored already rotated and never need re-rotation (see `docs/cache.md`).
"""

from __future__ import annotations

import torch
from torch import nn

from .model_table_cache import ConstantTableCache


def patch_positions(
    grid_height: int, grid_width: int, num_special_tokens: int, device: torch.device | None = None
) -> torch.Tensor:
    """Positions of one frame's tokens: ``[P, 2]`` (row, col), specials at (0, 0), patches row-major from (1, 1)."""
    rows = torch.arange(1, grid_height + 1, device=device)
    cols = torch.arange(1, grid_width + 1, device=device)
    grid = torch.cartesian_prod(rows, cols)  # row-major: row outer, column inner
    specials = torch.zeros(num_special_tokens, 2, dtype=grid.dtype, device=device)
    return torch.cat([specials, grid], dim=0)


class RotaryPositionEmbedding2D(nn.Module):
    """Computes the cos/sin tables for token positions and rotates queries/keys with them.

    The tables of one frame's positions are shared by every block, so the blocks do no trigonometry and no host
    synchronisation (unlike the reference's ``int(positions.max())``); `frame_tables` also keeps them across
    forwards, so a stream computes them once per image size.
    """

    def __init__(self, base: float = 100.0):
        super().__init__()
        self.base = float(base)
        self.tables = ConstantTableCache()

    def frame_tables(
        self, grid_height: int, grid_width: int, num_special_tokens: int, head_dim: int, dtype: torch.dtype, device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``cos, sin [P, head_dim]`` of one frame's `patch_positions`, cached per size, dtype and device."""

        def build() -> tuple[torch.Tensor, torch.Tensor]:
            positions = patch_positions(grid_height, grid_width, num_special_tokens, device=device)
            return self.cos_sin(positions, head_dim, dtype)

        return self.tables.get((grid_height, grid_width, num_special_tokens, head_dim, dtype, device), build)

    def cos_sin(
        self, positions: torch.Tensor, head_dim: int, dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Tables for ``positions [..., N, 2]``: ``cos, sin`` of shape ``[..., N, head_dim]``.

        Layout along the last dim: ``[row half (cat(theta, theta)) | column half (cat(theta, theta))]``. The angles
        are computed in float32 and cast to ``dtype`` before cos/sin, as the reference does.
        """
        half = head_dim // 2
        inv_freq = 1.0 / (
            self.base ** (torch.arange(0, half, 2, device=positions.device, dtype=torch.float32) / half)
        )
        angles = positions.to(torch.float32).unsqueeze(-1) * inv_freq  # [..., N, 2, half/2]
        angles = torch.cat([angles, angles], dim=-1).to(dtype)  # [..., N, 2, half]
        angles = angles.flatten(-2)  # [..., N, head_dim]: row half then column half
        return angles.cos(), angles.sin()

    @staticmethod
    def rotate(tokens: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        """Rotate ``tokens [B, heads, N, D]`` with tables ``[N, D]`` (or broadcastable to the tokens)."""
        head_dim = tokens.shape[-1]
        quarter = head_dim // 4
        # rotate_half inside each half: (a, b) -> (-b, a) where a, b are the quarters of that half.
        parts = tokens.unflatten(-1, (2, 2, quarter))  # [..., half, pair, quarter]
        rotated = torch.stack([-parts[..., 1, :], parts[..., 0, :]], dim=-2).flatten(-3)
        return tokens * cos + rotated * sin


__all__ = ["RotaryPositionEmbedding2D", "patch_positions"]
