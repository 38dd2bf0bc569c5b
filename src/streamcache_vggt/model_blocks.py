"""Transformer building blocks shared by the DINOv2 backbone, the aggregator and the camera trunk.

Pre-norm residual blocks ``x = x + ls1(attn(norm1(x)))``, ``x = x + ls2(mlp(norm2(x)))`` with LayerScale, an exact
GELU MLP and attention through `torch.nn.functional.scaled_dot_product_attention`. Parameter names follow the
official VGGT checkpoints (``attn.qkv``, ``attn.q_norm``, ``ls1.gamma``, ``mlp.fc1``, ...), so official state dicts
load without renaming.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from .configuration_streamvggt import TransformerBlockSettings
from .model_rope import RotaryPositionEmbedding2D

if TYPE_CHECKING:
    from .cache_protocols import BlockCache


class LayerScale(nn.Module):
    """Per-channel residual scaling ``x * gamma``."""

    def __init__(self, dim: int, init_value: float = 1.0):
        super().__init__()
        self.init_value = float(init_value)
        self.gamma = nn.Parameter(torch.full((dim,), self.init_value))

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        return hidden_states * self.gamma


class Mlp(nn.Module):
    """``fc1 -> GELU (exact, erf) -> fc2``."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int | None = None, bias: bool = True):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features, bias=bias)

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(hidden_states)))


class Attention(nn.Module):
    """Multi-head self-attention with optional qk-norm and 2D RoPE, and an optional streaming KV cache.

    With a cache, the current tokens' keys are written to the cache *after* k-norm and RoPE and the queries attend
    to everything the cache returns (stored tokens plus the current ones); streaming passes no mask.
    """

    def __init__(self, settings: TransformerBlockSettings):
        super().__init__()
        self.num_heads = settings.num_heads
        self.head_dim = settings.head_dim
        # Never let an attention backend infer causality from the shapes (design/hf_conventions.md, trap #3).
        self.is_causal = False
        self.qkv = nn.Linear(settings.dim, 3 * settings.dim, bias=settings.qkv_bias)
        self.q_norm: nn.Module
        self.k_norm: nn.Module
        if settings.qk_norm:
            self.q_norm = nn.LayerNorm(self.head_dim, eps=settings.qk_norm_eps)
            self.k_norm = nn.LayerNorm(self.head_dim, eps=settings.qk_norm_eps)
        else:
            self.q_norm = nn.Identity()
            self.k_norm = nn.Identity()
        self.proj = nn.Linear(settings.dim, settings.dim, bias=settings.proj_bias)

    def forward(
        self,
        hidden_states: torch.Tensor,
        rope: tuple[torch.Tensor, torch.Tensor] | None = None,
        attention_mask: torch.Tensor | None = None,
        cache: BlockCache | None = None,
        cache_layer_idx: int | None = None,
    ) -> torch.Tensor:
        """``hidden_states [B, N, C]`` -> ``[B, N, C]``.

        Parameters
        ----------
        rope : tuple of torch.Tensor, optional
            ``(cos, sin)`` tables broadcastable to ``[B, heads, N, head_dim]``; `None` for no RoPE.
        attention_mask : torch.Tensor, optional
            Boolean ``[N, N_kv]`` (True = attend), only for the batch frame-causal mode.
        cache : BlockCache, optional
            Streaming: ``update(keys, values, layer_idx) -> (all_keys, all_values)`` and the matching
            ``attention_mask(layer_idx)``.
        cache_layer_idx : int, optional
            Index of this block's layer in ``cache`` (required with a cache).
        """
        batch, num_tokens, channels = hidden_states.shape
        qkv = self.qkv(hidden_states).reshape(batch, num_tokens, 3, self.num_heads, self.head_dim)
        query, key, value = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each [B, heads, N, head_dim]
        query, key = self.q_norm(query), self.k_norm(key)
        if rope is not None:
            cos, sin = rope
            query = RotaryPositionEmbedding2D.rotate(query, cos, sin)
            key = RotaryPositionEmbedding2D.rotate(key, cos, sin)
        if cache is not None:
            if cache_layer_idx is None:
                raise ValueError("an attention block with a cache needs its cache_layer_idx")
            key, value = cache.update(key, value, cache_layer_idx)
            # The cache knows which of the returned slots are filled and the causal order of a multi-frame step.
            cache_mask = cache.attention_mask(cache_layer_idx)
            if cache_mask is not None:
                attention_mask = cache_mask if attention_mask is None else attention_mask & cache_mask
        attended = F.scaled_dot_product_attention(query, key, value, attn_mask=attention_mask, is_causal=False)
        attended = attended.transpose(1, 2).reshape(batch, num_tokens, channels)
        return self.proj(attended)


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale on both residuals."""

    def __init__(self, settings: TransformerBlockSettings, layer_scale_init: float = 1.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(settings.dim, eps=settings.layer_norm_eps)
        self.attn = Attention(settings)
        self.ls1 = LayerScale(settings.dim, layer_scale_init)
        self.norm2 = nn.LayerNorm(settings.dim, eps=settings.layer_norm_eps)
        self.mlp = Mlp(settings.dim, settings.mlp_hidden_dim, bias=settings.ffn_bias)
        self.ls2 = LayerScale(settings.dim, layer_scale_init)

    def forward(
        self,
        hidden_states: torch.Tensor,
        rope: tuple[torch.Tensor, torch.Tensor] | None = None,
        attention_mask: torch.Tensor | None = None,
        cache: BlockCache | None = None,
        cache_layer_idx: int | None = None,
        return_ffn_score: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns ``(hidden_states, ffn_score)``; ``ffn_score [B, N]`` is the L2 norm of the FFN residual.

        The FFN-residual magnitude is the compressors' raw token score (OVGGT): it comes free with the forward,
        so no attention map is needed and SDPA stays usable.
        """
        # Self Attention
        hidden_states = hidden_states + self.ls1(
            self.attn(self.norm1(hidden_states), rope, attention_mask, cache, cache_layer_idx)
        )
        # Fully Connected
        ffn_residual = self.ls2(self.mlp(self.norm2(hidden_states)))
        ffn_score = torch.linalg.vector_norm(ffn_residual.float(), dim=-1) if return_ffn_score else None
        return hidden_states + ffn_residual, ffn_score


__all__ = ["Attention", "Block", "LayerScale", "Mlp"]
