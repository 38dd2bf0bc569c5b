"""Output dataclasses of the StreamVGGT model.

Shape symbols: ``B`` batch (independent streams), ``S`` frames in this call, ``H, W`` image size,
``N`` query points, ``P`` tokens per frame, ``C2`` = ``2 * embed_dim`` (aggregated token width).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from transformers.utils import ModelOutput

if TYPE_CHECKING:
    from .cache_streamvggt import StreamVGGTCache


@dataclass
class StreamVGGTAggregatorOutput(ModelOutput):
    """Output of the alternating-attention aggregator.

    Args:
        aggregated_tokens (`tuple[torch.FloatTensor]`): one ``[B, S, P, C2]`` tensor per aggregator layer:
            ``cat(frame_block_i_out, global_block_i_out)`` on channels (`None` for layers no head reads).
        patch_start_idx (`int`): index of the first patch token in a frame (1 camera + registers).
        ffn_scores (`torch.FloatTensor`, *optional*): ``[L, B, S, P]`` L2 norm of each global block's FFN residual
            (only when requested; the compressors' raw token score).
    """

    aggregated_tokens: tuple[torch.Tensor | None, ...] | None = None
    patch_start_idx: int | None = None
    ffn_scores: torch.Tensor | None = None


@dataclass
class StreamVGGTOutput(ModelOutput):
    """Output of [`StreamVGGTModel`].

    Args:
        loss (`torch.FloatTensor`, *optional*): the training objective (only when ``labels`` are given).
        pose_enc (`torch.FloatTensor` of shape ``[B, S, 9]``): camera pose encoding of the last refinement
            iteration, ``[t(3), quaternion XYZW(4), fov_h, fov_w]``.
        pose_enc_list (`tuple[torch.FloatTensor]`): the encodings of every refinement iteration, each ``[B, S, 9]``.
        depth (`torch.FloatTensor` of shape ``[B, S, H, W, 1]``): per-frame camera z-depth.
        depth_conf (`torch.FloatTensor` of shape ``[B, S, H, W]``): depth confidence (>= 1).
        world_points (`torch.FloatTensor` of shape ``[B, S, H, W, 3]``): point map in the world frame (= camera
            frame of the stream's first frame).
        world_points_conf (`torch.FloatTensor` of shape ``[B, S, H, W]``): point confidence (>= 1).
        extrinsics (`torch.FloatTensor` of shape ``[B, S, 3, 4]``): camera-from-world ``[R|t]``, OpenCV axes.
        intrinsics (`torch.FloatTensor` of shape ``[B, S, 3, 3]``): pixel intrinsics for the input size.
        track (`torch.FloatTensor` of shape ``[B, S, N, 2]``, *optional*): tracked pixel coordinates (x, y).
        track_list (`tuple[torch.FloatTensor]`, *optional*): tracks of every tracker iteration.
        vis (`torch.FloatTensor` of shape ``[B, S, N]``, *optional*): track visibility in (0, 1).
        track_conf (`torch.FloatTensor` of shape ``[B, S, N]``, *optional*): track confidence in (0, 1).
        aggregated_tokens (`tuple[torch.FloatTensor]`, *optional*): per-layer ``[B, S, P, C2]`` aggregator outputs
            (only with ``output_aggregated_tokens=True``).
        ffn_scores (`torch.FloatTensor`, *optional*): ``[L, B, S, P]`` FFN-residual token scores of the global blocks
            (only with ``output_ffn_scores=True``).
        cache (`StreamVGGTCache`, *optional*): the updated cache of the step's session (only in a streaming step).
        frame_indices (`torch.LongTensor` of shape ``[S]``, *optional*): stream frame index of every output frame.
        loss_dict (`dict[str, torch.Tensor]`, *optional*): the loss components, detached (with ``labels``).
    """

    loss: torch.Tensor | None = None
    pose_enc: torch.Tensor | None = None
    pose_enc_list: tuple[torch.Tensor, ...] | None = None
    depth: torch.Tensor | None = None
    depth_conf: torch.Tensor | None = None
    world_points: torch.Tensor | None = None
    world_points_conf: torch.Tensor | None = None
    extrinsics: torch.Tensor | None = None
    intrinsics: torch.Tensor | None = None
    track: torch.Tensor | None = None
    track_list: tuple[torch.Tensor, ...] | None = None
    vis: torch.Tensor | None = None
    track_conf: torch.Tensor | None = None
    aggregated_tokens: tuple[torch.Tensor | None, ...] | None = None
    ffn_scores: torch.Tensor | None = None
    cache: StreamVGGTCache | None = None
    frame_indices: torch.Tensor | None = None
    loss_dict: dict | None = None


__all__ = ["StreamVGGTAggregatorOutput", "StreamVGGTOutput"]
