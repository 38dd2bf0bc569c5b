"""Alternating-attention aggregator of VGGT / StreamVGGT.

Shape symbols: ``B`` streams, ``S`` frames in this call, ``P = 1 + R + h*w`` tokens per frame (camera, ``R``
registers, patches), ``C`` width. Each of the ``L`` iterations runs one *frame* block (attention inside each
frame, ``[B*S, P, C]``) and one *global* block (attention across frames, ``[B, S*P, C]``) and records
``cat(frame_out, global_out)`` -> ``[B, S, P, 2C]``.

Global attention has three modes: bidirectional (offline VGGT), frame-causal batch (StreamVGGT ``forward``), and
streaming, where a `StreamVGGTCache` supplies the stored keys/values of earlier frames. Streaming equals the
frame-causal batch mode because a frame's tokens only ever attend to themselves and to earlier frames.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import nn

from .configuration_streamvggt import AggregatorSettings
from .model_backbone_dinov2 import DinoV2Backbone
from .model_blocks import Block
from .model_masks import frame_causal_mask
from .model_rope import RotaryPositionEmbedding2D
from .outputs import StreamVGGTAggregatorOutput

if TYPE_CHECKING:
    from .cache_protocols import AggregatorCache

# ImageNet statistics: the model takes images in [0, 1] and normalises them itself, like the reference.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def imagenet_normalisation(device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(mean, std)`` buffers ``[1, 1, 3, 1, 1]`` the model normalises ``[B, S, 3, H, W]`` images with."""
    shape = (1, 1, 3, 1, 1)
    return torch.tensor(IMAGENET_MEAN, device=device).view(shape), torch.tensor(IMAGENET_STD, device=device).view(shape)


class Aggregator(nn.Module):
    """DINOv2 patch embedding + camera/register tokens + ``L`` x (frame block, global block).

    Parameters
    ----------
    settings : AggregatorSettings
        Depth, register tokens, RoPE frequency, the blocks' and the backbone's settings.
    """

    image_mean: torch.Tensor
    image_std: torch.Tensor

    def __init__(self, settings: AggregatorSettings):
        super().__init__()
        dim = settings.block.dim
        self.depth = settings.depth
        self.patch_size = settings.backbone.patch_size
        self.patch_start_idx = settings.patch_start_idx
        self.head_dim = settings.block.head_dim
        self.patch_embed = DinoV2Backbone(settings.backbone)
        self.rope = RotaryPositionEmbedding2D(settings.rope_freq)
        self.frame_blocks = nn.ModuleList([Block(settings.block, settings.layer_scale_init) for _ in range(self.depth)])
        self.global_blocks = nn.ModuleList(
            [Block(settings.block, settings.layer_scale_init) for _ in range(self.depth)]
        )
        # Set by `PreTrainedModel.gradient_checkpointing_enable` (training only; never with a streaming cache).
        self.gradient_checkpointing = False
        self._gradient_checkpointing_func: Callable | None = None
        # Row 0 is used for the first frame of a stream, row 1 for every later frame.
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, dim))
        self.register_token = nn.Parameter(torch.zeros(1, 2, settings.num_register_tokens, dim))
        mean, std = imagenet_normalisation()
        self.register_buffer("image_mean", mean, persistent=False)
        self.register_buffer("image_std", std, persistent=False)

    def special_tokens(self, frame_indices: torch.Tensor, batch_size: int) -> torch.Tensor:
        """Camera + register tokens for frames with stream indices ``frame_indices [S]``: ``[B*S, 1+R, C]``."""
        row = (frame_indices > 0).long()  # 0 for the stream's first frame, 1 afterwards
        tokens = torch.cat([self.camera_token, self.register_token], dim=2)[0, row]  # [S, 1+R, C]
        return tokens.unsqueeze(0).expand(batch_size, -1, -1, -1).flatten(0, 1)

    def forward(
        self,
        pixel_values: torch.Tensor,
        causal: bool = False,
        cache: AggregatorCache | None = None,
        keep_layers: set[int] | None = None,
        return_ffn_scores: bool = False,
    ) -> StreamVGGTAggregatorOutput:
        """Aggregate ``pixel_values [B, S, 3, H, W]`` (in [0, 1]).

        Parameters
        ----------
        causal : bool, default False
            Frame-causal global attention (ignored with a cache, which is always causal).
        cache : AggregatorCache, optional
            The streaming cache (`StreamVGGTCache`) holding the earlier frames of the ``B`` streams.
        keep_layers : set of int, optional
            Aggregated layers to return (`None` = all); the others are returned as `None`, so a forward never holds
            more ``[B, S, P, 2C]`` tensors than the heads read.
        return_ffn_scores : bool, default False
            Also return the global blocks' FFN-residual token scores ``[L, B, S, P]``.
        """
        batch, frames, _, height, width = pixel_values.shape
        grid_h, grid_w = height // self.patch_size, width // self.patch_size
        # Normalise in the input precision, then run the backbone in its own dtype (e.g. bf16 weights).
        images = ((pixel_values - self.image_mean) / self.image_std).to(self.camera_token.dtype)
        patch_tokens = self.patch_embed(images.flatten(0, 1))  # [B*S, h*w, C]

        frame_indices = cache.step_frame_indices if cache is not None else None
        if frame_indices is None:
            frame_indices = torch.arange(frames, device=pixel_values.device)
        tokens = torch.cat([self.special_tokens(frame_indices, batch).to(patch_tokens.dtype), patch_tokens], dim=1)
        tokens_per_frame = tokens.shape[1]

        # [P, head_dim], shared by all blocks and cached across frames
        cos, sin = self.rope.frame_tables(
            grid_h, grid_w, self.patch_start_idx, self.head_dim, tokens.dtype, tokens.device
        )
        global_rope = (cos.repeat(frames, 1), sin.repeat(frames, 1))
        # The batch causal mask is built once; in streaming the cache gives each layer's mask (its layout differs).
        batch_mask = None
        if causal and cache is None:
            batch_mask = frame_causal_mask(frames, tokens_per_frame, device=tokens.device)
        # FFN scores only where something reads them ("none" compresses nothing and scores nothing).
        score_layers = return_ffn_scores or (cache is not None and cache.needs_scores)

        aggregated: list[torch.Tensor | None] = []
        ffn_scores = []
        for layer in range(self.depth):
            # Frame attention: [B*S, P, C]
            tokens, _ = self._run_block(self.frame_blocks[layer], tokens, (cos, sin), None, cache is None)
            frame_out = tokens.view(batch, frames, tokens_per_frame, -1)
            # Global attention: [B, S*P, C]
            global_tokens = tokens.view(batch, frames * tokens_per_frame, -1)
            if cache is None:
                global_tokens, score = self._run_block(
                    self.global_blocks[layer], global_tokens, global_rope, batch_mask, True, return_ffn_scores
                )
            else:
                # The cache gives the layer's mask (filled slots, causal order of a multi-frame step).
                global_tokens, score = self.global_blocks[layer](
                    global_tokens,
                    rope=global_rope,
                    cache=cache,
                    cache_layer_idx=layer,
                    return_ffn_score=score_layers,
                )
            if cache is not None:
                # Attend, then compress: the layer's own FFN score ranks old + new tokens (design/cache.md §3).
                cache.compress(layer, score)
            if return_ffn_scores and score is not None:
                ffn_scores.append(score.view(batch, frames, tokens_per_frame))
            tokens = global_tokens.view(batch * frames, tokens_per_frame, -1)
            global_out = global_tokens.view(batch, frames, tokens_per_frame, -1)
            keep = keep_layers is None or layer in keep_layers
            aggregated.append(torch.cat([frame_out, global_out], dim=-1) if keep else None)

        return StreamVGGTAggregatorOutput(
            aggregated_tokens=tuple(aggregated),
            patch_start_idx=self.patch_start_idx,
            ffn_scores=torch.stack(ffn_scores) if return_ffn_scores else None,
        )


    def _run_block(self, block, tokens, rope, mask, checkpointable: bool, return_ffn_score: bool = False):
        """One block, recomputed in the backward pass when gradient checkpointing is on (training, no cache)."""
        checkpoint = self._gradient_checkpointing_func
        if checkpointable and self.gradient_checkpointing and checkpoint is not None and self.training and \
                torch.is_grad_enabled():
            return checkpoint(block.__call__, tokens, rope, mask, None, None, return_ffn_score)
        return block(tokens, rope=rope, attention_mask=mask, return_ffn_score=return_ffn_score)


__all__ = ["Aggregator", "IMAGENET_MEAN", "IMAGENET_STD", "imagenet_normalisation"]
