"""The frame-causal attention mask of StreamVGGT (batch frame-causal mode and streaming chunks of several frames)."""

from __future__ import annotations

import torch


def frame_causal_mask(
    num_frames: int, tokens_per_frame: int, num_past_tokens: int = 0, device: torch.device | None = None
) -> torch.Tensor | None:
    """Boolean frame-causal attention mask (True = attend) for ``num_frames`` new frames.

    A token of new frame ``s`` attends to every past (cached) token, to all tokens of new frames ``0..s`` and not
    to later frames; within its own frame attention is bidirectional. Shape
    ``[num_frames * tokens_per_frame, num_past_tokens + num_frames * tokens_per_frame]``. Returns `None` when a
    single frame is processed (nothing to mask), so streaming frame by frame never materialises a mask.
    A boolean mask (rather than the reference's additive ``finfo.min``) gives identical softmax weights and is the
    form NPU SDPA kernels keep intact (design/hf_conventions.md, trap #12).
    """
    if num_frames == 1:
        return None
    frame_of_token = torch.arange(num_frames, device=device).repeat_interleave(tokens_per_frame)
    new_tokens = frame_of_token.unsqueeze(1) >= frame_of_token.unsqueeze(0)
    if num_past_tokens == 0:
        return new_tokens
    past = torch.ones(new_tokens.shape[0], num_past_tokens, dtype=torch.bool, device=device)
    return torch.cat([past, new_tokens], dim=1)


__all__ = ["frame_causal_mask"]
