"""DINOv2-with-registers patch embedding (the aggregator's ``patch_embed``).

ViT-L/14 with 4 register tokens in the real model; here width, depth and heads come from the config. Only the
final-LayerNorm patch tokens (``x_norm_patchtokens``) are used; DINOv2's cls and register outputs are dropped.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .configuration_streamvggt import BackboneSettings
from .model_blocks import Block


class PatchEmbed(nn.Module):
    """Non-overlapping ``patch_size`` convolution: ``[N, 3, H, W] -> [N, h*w, C]`` (row-major)."""

    def __init__(self, patch_size: int, in_channels: int, embed_dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_channels, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.proj(pixel_values).flatten(2).transpose(1, 2)


class DinoV2Backbone(nn.Module):
    """DINOv2 with registers; ``forward(images [N, 3, H, W]) -> patch tokens [N, h*w, C]``."""

    def __init__(self, settings: BackboneSettings):
        super().__init__()
        dim = settings.block.dim
        self.patch_size = settings.patch_size
        self.num_register_tokens = settings.num_register_tokens
        self.pos_embed_grid = settings.pos_embed_grid
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        # One cls slot plus the square grid of the reference image size.
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + settings.pos_embed_grid**2, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, settings.num_register_tokens, dim))
        # Unused at inference but part of the official checkpoints (masked-image-modelling token).
        self.mask_token = nn.Parameter(torch.zeros(1, dim), requires_grad=False)
        self.patch_embed = PatchEmbed(settings.patch_size, 3, dim)
        self.blocks = nn.ModuleList([Block(settings.block, layer_scale_init=1.0) for _ in range(settings.depth)])
        self.norm = nn.LayerNorm(dim, eps=settings.block.layer_norm_eps)

    def interpolate_pos_encoding(self, num_patches: int, height: int, width: int, dtype: torch.dtype) -> torch.Tensor:
        """Positional embedding for a ``height x width`` image: ``[1, 1 + h*w, C]``.

        The table is used as is only for the reference grid on a square image; otherwise the patch part is
        resized bicubically with antialiasing to ``(h, w)`` with an explicit output size, in float32.
        """
        stored_patches = self.pos_embed.shape[1] - 1
        if num_patches == stored_patches and height == width:
            return self.pos_embed
        pos_embed = self.pos_embed.float()
        cls_pos, patch_pos = pos_embed[:, :1], pos_embed[:, 1:]
        grid, dim = self.pos_embed_grid, pos_embed.shape[-1]
        patch_pos = patch_pos.reshape(1, grid, grid, dim).permute(0, 3, 1, 2)
        patch_pos = F.interpolate(
            patch_pos,
            size=(height // self.patch_size, width // self.patch_size),
            mode="bicubic",
            antialias=True,
            align_corners=False,
        )
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat([cls_pos, patch_pos], dim=1).to(dtype)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        num_images, _, height, width = pixel_values.shape
        patches = self.patch_embed(pixel_values)
        tokens = torch.cat([self.cls_token.expand(num_images, -1, -1), patches], dim=1)
        tokens = tokens + self.interpolate_pos_encoding(patches.shape[1], height, width, tokens.dtype)
        # Registers go between cls and the patches and get no positional embedding.
        registers = self.register_tokens.expand(num_images, -1, -1)
        tokens = torch.cat([tokens[:, :1], registers, tokens[:, 1:]], dim=1)
        for block in self.blocks:
            tokens, _ = block(tokens)
        tokens = self.norm(tokens)
        return tokens[:, 1 + self.num_register_tokens :]


__all__ = ["DinoV2Backbone", "PatchEmbed"]
