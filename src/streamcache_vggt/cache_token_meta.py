"""Per-token metadata stored beside the keys/values of a streaming cache layer.

Every stored token remembers where it came from and what it stands for, so that compressors can protect frame 0,
merge tokens with mass-weighted means and report triage maps without re-deriving anything. All fields are
``[B, capacity]`` buffers; only the first ``length`` slots of a layer are meaningful.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch


@dataclass
class TokenMeta:
    """Metadata of the tokens of one cache layer, ``[B, T]`` each.

    Attributes
    ----------
    frame
        stream frame index the token came from (a merged token keeps its target's).
    token
        index within its frame (0 camera, 1..R registers, then patches row-major).
    mass
        information weight used when merging (> 0).
    merged
        how many original tokens the slot now represents (1 for an untouched token).
    protected
        frame-0 and anchor tokens, never evicted or merged away.
    """

    frame: torch.Tensor
    token: torch.Tensor
    mass: torch.Tensor
    merged: torch.Tensor
    protected: torch.Tensor

    @classmethod
    def empty(cls, batch: int, capacity: int, device: torch.device) -> "TokenMeta":
        return cls(
            frame=torch.zeros(batch, capacity, dtype=torch.long, device=device),
            token=torch.zeros(batch, capacity, dtype=torch.long, device=device),
            mass=torch.zeros(batch, capacity, dtype=torch.float32, device=device),
            merged=torch.zeros(batch, capacity, dtype=torch.long, device=device),
            protected=torch.zeros(batch, capacity, dtype=torch.bool, device=device),
        )

    @classmethod
    def for_new_tokens(
        cls, batch: int, frame_indices: torch.Tensor, tokens_per_frame: int, device: torch.device
    ) -> "TokenMeta":
        """Metadata of ``S`` new frames of ``P`` tokens each, ``[B, S*P]``; frame 0 is protected from the start."""
        frames = frame_indices.to(device).repeat_interleave(tokens_per_frame)
        tokens = torch.arange(tokens_per_frame, device=device).repeat(frame_indices.numel())
        count = frames.numel()
        return cls(
            frame=frames.expand(batch, count),
            token=tokens.expand(batch, count),
            mass=torch.ones(batch, count, dtype=torch.float32, device=device),
            merged=torch.ones(batch, count, dtype=torch.long, device=device),
            protected=(frames == 0).expand(batch, count),
        )

    def to(self, device: torch.device) -> "TokenMeta":
        if self.frame.device == device:
            return self
        return TokenMeta(**{name: tensor.to(device) for name, tensor in self.items()})

    def items(self):
        return [(f.name, getattr(self, f.name)) for f in fields(self)]

    @property
    def capacity(self) -> int:
        return self.frame.shape[1]

    def write(self, start: int, new: "TokenMeta", rows: slice = slice(None)) -> None:
        """Copy ``new`` into slots ``start : start + T_new`` (of batch ``rows``) in place."""
        for name, tensor in self.items():
            source = getattr(new, name)
            tensor[rows, start : start + source.shape[1]] = source

    def grown(self, capacity: int, length: int) -> "TokenMeta":
        """A copy with a larger capacity holding the first ``length`` slots (amortised growth, never per frame)."""
        batch, device = self.frame.shape[0], self.frame.device
        bigger = TokenMeta.empty(batch, capacity, device)
        for name, tensor in self.items():
            getattr(bigger, name)[:, :length] = tensor[:, :length]
        return bigger

    def move(self, batch_index: torch.Tensor, destination: torch.Tensor, source: torch.Tensor) -> None:
        """In place: slot ``destination[b, i]`` takes the metadata of slot ``source[b, i]``."""
        for _, tensor in self.items():
            tensor[batch_index, destination] = tensor[batch_index, source]

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for _, t in self.items())


__all__ = ["TokenMeta"]
