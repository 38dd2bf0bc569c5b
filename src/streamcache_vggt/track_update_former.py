"""Update transformer of the tracker: time attention per track, space attention through virtual tracks.

Port of the official VGGT `EfficientUpdateFormer` (from CoTracker2). Module and parameter names follow the
official checkpoint keys (``track_head.tracker.updateformer.*``), including the misspelt ``virual_tracks`` and
the `nn.MultiheadAttention` parameter layout (``in_proj_weight``, ``out_proj``).

Shape symbols: ``B`` batch, ``N`` tracks, ``S`` frames, ``K`` virtual tracks, ``D`` hidden size.
"""

from __future__ import annotations

import torch
from torch import nn


class TrackMlp(nn.Module):
    """``fc1 -> GELU (exact) -> fc2``, the timm-style MLP of the reference (also the tracker's ``corr_mlp``)."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features)

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(hidden_states)))


class TrackAttentionBlock(nn.Module):
    """Self-attention block of the update former.

    Parity quirk of the reference: the attention residual is added to the **normalised** input
    (``x = norm1(x); x = x + attn(x)``), not to the raw input as in a standard pre-norm block.
    """

    def __init__(self, hidden_size: int, num_heads: int, mlp_ratio: float, eps: float = 1e-5) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden_size, eps=eps)
        self.norm2 = nn.LayerNorm(hidden_size, eps=eps)
        self.attn = nn.MultiheadAttention(embed_dim=hidden_size, num_heads=num_heads, batch_first=True)
        self.mlp = TrackMlp(hidden_size, int(hidden_size * mlp_ratio))

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        """``[M, L, D] -> [M, L, D]`` (attention over L)."""
        # Self Attention (residual from the normalised tokens, see the class docstring)
        hidden_states = self.norm1(hidden_states)
        attention_output, _ = self.attn(hidden_states, hidden_states, hidden_states, need_weights=False)
        hidden_states = hidden_states + attention_output
        # Fully Connected
        return hidden_states + self.mlp(self.norm2(hidden_states))


class TrackCrossAttentionBlock(nn.Module):
    """Cross-attention block (queries attend to a normalised context); same residual quirk as the self block."""

    def __init__(self, hidden_size: int, num_heads: int, mlp_ratio: float, eps: float = 1e-5) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden_size, eps=eps)
        self.norm_context = nn.LayerNorm(hidden_size, eps=eps)
        self.norm2 = nn.LayerNorm(hidden_size, eps=eps)
        self.cross_attn = nn.MultiheadAttention(embed_dim=hidden_size, num_heads=num_heads, batch_first=True)
        self.mlp = TrackMlp(hidden_size, int(hidden_size * mlp_ratio))

    def forward(self, hidden_states: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``[M, L, D]`` queries, ``[M, L_ctx, D]`` context ``-> [M, L, D]``."""
        # Cross Attention
        hidden_states = self.norm1(hidden_states)
        context = self.norm_context(context)
        attention_output, _ = self.cross_attn(hidden_states, context, context, need_weights=False)
        hidden_states = hidden_states + attention_output
        # Fully Connected
        return hidden_states + self.mlp(self.norm2(hidden_states))


class EfficientUpdateFormer(nn.Module):
    """Predicts per-frame coordinate and feature updates of every track.

    Input LayerNorm + projection, then ``time_depth`` time blocks (attention over the frames of each track).
    After time block ``i`` with ``i % (time_depth // space_depth) == 0`` a space step runs on every frame:
    virtual tracks attend to the real tracks (``space_virtual2point_blocks``), self-attend
    (``space_virtual_blocks``), then the real tracks attend to them (``space_point2virtual_blocks``). The real
    tracks never attend to each other directly, so the cost is linear in N. Output: residual from the projected
    input, LayerNorm, ``flow_head``.

    Parameters
    ----------
    input_dim
        width of the tracker's transformer input.
    hidden_size
        width D of the blocks.
    output_dim
        ``2 + latent_dim`` (coordinate delta, feature delta).
    time_depth, space_depth
        number of time blocks / space steps (``space_depth`` divides ``time_depth``;
        0 disables space attention and the virtual tracks).
    num_heads, mlp_ratio
        attention heads and MLP expansion of every block.
    num_virtual_tracks
        K.
    eps
        LayerNorm epsilon.
    """

    def __init__(
        self,
        input_dim: int,
        hidden_size: int,
        output_dim: int,
        time_depth: int = 6,
        space_depth: int = 6,
        num_heads: int = 8,
        mlp_ratio: float = 4.0,
        num_virtual_tracks: int = 64,
        eps: float = 1e-5,
    ) -> None:
        super().__init__()
        if space_depth > 0 and (time_depth < space_depth or time_depth % space_depth != 0):
            raise ValueError(
                f"space_depth ({space_depth}) must divide time_depth ({time_depth}): a space step follows every "
                f"(time_depth // space_depth)-th time block"
            )
        self.num_virtual_tracks = num_virtual_tracks
        self.input_norm = nn.LayerNorm(input_dim, eps=eps)
        self.input_transform = nn.Linear(input_dim, hidden_size)
        self.output_norm = nn.LayerNorm(hidden_size, eps=eps)
        self.flow_head = nn.Linear(hidden_size, output_dim)
        # Misspelt on purpose: this is the official checkpoint key.
        self.virual_tracks = (
            nn.Parameter(torch.randn(1, num_virtual_tracks, 1, hidden_size)) if space_depth > 0 else None
        )
        self.time_blocks = nn.ModuleList(
            [TrackAttentionBlock(hidden_size, num_heads, mlp_ratio, eps) for _ in range(time_depth)]
        )
        self.space_virtual_blocks = nn.ModuleList(
            [TrackAttentionBlock(hidden_size, num_heads, mlp_ratio, eps) for _ in range(space_depth)]
        )
        self.space_point2virtual_blocks = nn.ModuleList(
            [TrackCrossAttentionBlock(hidden_size, num_heads, mlp_ratio, eps) for _ in range(space_depth)]
        )
        self.space_virtual2point_blocks = nn.ModuleList(
            [TrackCrossAttentionBlock(hidden_size, num_heads, mlp_ratio, eps) for _ in range(space_depth)]
        )
        self.space_interval = time_depth // space_depth if space_depth > 0 else 0

    def _space_step(self, tokens: torch.Tensor, step: int) -> torch.Tensor:
        """One space step on ``[B, N + K, S, D]`` tokens (real tracks first, virtual tracks last)."""
        batch, num_tokens, frames, dim = tokens.shape
        space_tokens = tokens.permute(0, 2, 1, 3).reshape(batch * frames, num_tokens, dim)
        point_tokens = space_tokens[:, : num_tokens - self.num_virtual_tracks]
        virtual_tokens = space_tokens[:, num_tokens - self.num_virtual_tracks :]
        virtual_tokens = self.space_virtual2point_blocks[step](virtual_tokens, point_tokens)
        virtual_tokens = self.space_virtual_blocks[step](virtual_tokens)
        point_tokens = self.space_point2virtual_blocks[step](point_tokens, virtual_tokens)
        space_tokens = torch.cat([point_tokens, virtual_tokens], dim=1)
        return space_tokens.reshape(batch, frames, num_tokens, dim).permute(0, 2, 1, 3)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """``[B, N, S, input_dim] -> [B, N, S, output_dim]``."""
        tokens = self.input_transform(self.input_norm(inputs))
        init_tokens = tokens
        batch, points, frames, dim = tokens.shape
        if self.virual_tracks is not None:
            tokens = torch.cat([tokens, self.virual_tracks.expand(batch, -1, frames, -1)], dim=1)
        num_tokens = tokens.shape[1]

        space_step = 0
        for index, time_block in enumerate(self.time_blocks):
            tokens = time_block(tokens.reshape(batch * num_tokens, frames, dim)).reshape(batch, num_tokens, frames, dim)
            if self.space_interval and index % self.space_interval == 0:
                tokens = self._space_step(tokens, space_step)
                space_step += 1

        tokens = tokens[:, :points] + init_tokens
        return self.flow_head(self.output_norm(tokens))


__all__ = ["EfficientUpdateFormer", "TrackAttentionBlock", "TrackCrossAttentionBlock", "TrackMlp"]
