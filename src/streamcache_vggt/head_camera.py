"""Camera head: iterative refinement of the ``absT_quaR_FoV`` pose encoding.

Input is LayerNorm(camera token of the last aggregated layer) ``[B, S, 2C]``. Each refinement iteration embeds the
running pre-activation pose (or a learned empty pose at iteration 0), modulates the same normalised camera tokens
with adaLN (shift, scale, gate), runs a transformer trunk across frames (one token per frame) and adds a predicted
delta to the detached running sum (as the reference, so each iteration's loss trains only its own delta). The
trunk is bidirectional in VGGT and frame-causal in StreamVGGT; in streaming it reads a per-(iteration, block) KV
cache so that streaming equals the batch causal forward (see `docs/streaming.md`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

from .configuration_streamvggt import CameraHeadSettings
from .head_activations import activate_pose
from .model_blocks import Block, Mlp
from .model_masks import frame_causal_mask

if TYPE_CHECKING:
    from .cache_protocols import CameraCache


class CameraHead(nn.Module):
    """Camera head of VGGT (official ``CameraHead``): ``iterations`` adaLN-modulated trunk passes, one pose each.

    Parameters
    ----------
    settings : CameraHeadSettings
        Width, trunk depth, iterations and the trunk blocks' settings.
    """

    def __init__(self, settings: CameraHeadSettings):
        super().__init__()
        dim = settings.dim_in
        self.iterations = settings.iterations
        self.trunk_depth = settings.trunk_depth
        self.token_norm = nn.LayerNorm(dim, eps=settings.block.layer_norm_eps)
        self.trunk = nn.ModuleList(
            [Block(settings.block, settings.layer_scale_init) for _ in range(settings.trunk_depth)]
        )
        self.trunk_norm = nn.LayerNorm(dim, eps=settings.block.layer_norm_eps)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, settings.pose_encoding_dim))
        self.embed_pose = nn.Linear(settings.pose_encoding_dim, dim)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim))
        self.adaln_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=settings.adaln_eps)
        self.pose_branch = Mlp(dim, dim // 2, out_features=settings.pose_encoding_dim)

    def forward(
        self, camera_tokens: torch.Tensor, causal: bool = False, camera_cache: CameraCache | None = None
    ) -> tuple[torch.Tensor, ...]:
        """``camera_tokens [B, S, 2C]`` -> the activated encodings of every iteration, each ``[B, S, 9]``.

        Parameters
        ----------
        causal : bool, default False
            Frame-causal trunk attention (batch StreamVGGT).
        camera_cache : CameraCache, optional
            The streaming camera caches (`StreamVGGTCache.camera`); implies causal attention.
        """
        batch, frames, _ = camera_tokens.shape
        pose_tokens = self.token_norm(camera_tokens)
        normalised_tokens = self.adaln_norm(pose_tokens)  # the same for every iteration
        mask = frame_causal_mask(frames, 1, device=camera_tokens.device) if causal and camera_cache is None else None
        pred = None
        outputs = []
        for iteration in range(self.iterations):
            if pred is None:
                pose_input = self.embed_pose(self.empty_pose_tokens.expand(batch, frames, -1))
            else:
                # As the reference: the previous estimate is detached both as the next iteration's input and in
                # the running sum, so iteration k's loss trains only its own delta (no backprop through time).
                pred = pred.detach()
                pose_input = self.embed_pose(pred)
            shift, scale, gate = self.poseLN_modulation(pose_input).chunk(3, dim=-1)
            hidden_states = gate * (normalised_tokens * (1 + scale) + shift) + pose_tokens
            for block_idx, block in enumerate(self.trunk):
                # With a camera cache the cache gives each block's mask (committed entries + this step's, causal).
                layer_idx = None if camera_cache is None else camera_cache.layer_index(iteration, block_idx)
                hidden_states, _ = block(
                    hidden_states, attention_mask=mask, cache=camera_cache, cache_layer_idx=layer_idx
                )
            delta = self.pose_branch(self.trunk_norm(hidden_states))
            # The running sum is kept before activation; only the per-iteration output is activated.
            pred = delta if pred is None else pred + delta
            outputs.append(activate_pose(pred))
        return tuple(outputs)


__all__ = ["CameraHead"]
