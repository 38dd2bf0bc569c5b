"""Per-token metadata stored beside the keys/values of a streaming cache layer.

Every stored token remembers where it came from and what it stands for, so that compressors can protect frame 0,
merge tokens with mass-weighted means and report triage maps without re-deriving anything. All fields are
``[B, capacity]`` buffers; only the filled slots of a layer are meaningful.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

#: The fields, in storage order (a tuple rather than `dataclasses.fields`, so that compiled code can loop over it).
META_FIELDS = ("frame", "token", "mass", "merged", "protected")


@dataclass
class TokenMeta:
    """Metadata of the tokens of one cache layer, ``[B, T]`` each (int32 indices and counts, float32 mass).

    Attributes
    ----------
    frame
        Stream frame index the token came from (a merged token keeps its target's).
    token
        Index within its frame (0 camera, 1..R registers, then patches row-major).
    mass
        Information weight used when merging (> 0).
    merged
        How many original tokens the slot now represents (1 for an untouched token).
    protected
        Frame-0 and anchor tokens, never evicted or merged away.
    """

    frame: torch.Tensor
    token: torch.Tensor
    mass: torch.Tensor
    merged: torch.Tensor
    protected: torch.Tensor

    @classmethod
    def empty(cls, batch: int, capacity: int, device: torch.device | str) -> "TokenMeta":
        """Zero-filled buffers (so never-written slots hold finite values: masked arithmetic stays finite)."""
        return cls(
            frame=torch.zeros(batch, capacity, dtype=torch.int32, device=device),
            token=torch.zeros(batch, capacity, dtype=torch.int32, device=device),
            mass=torch.zeros(batch, capacity, dtype=torch.float32, device=device),
            merged=torch.zeros(batch, capacity, dtype=torch.int32, device=device),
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

    def items(self) -> list[tuple[str, torch.Tensor]]:
        return [(name, getattr(self, name)) for name in META_FIELDS]

    @property
    def capacity(self) -> int:
        return self.frame.shape[1]

    def write(self, start: int | torch.Tensor, new: "TokenMeta", rows: slice = slice(None)) -> None:
        """Copy ``new`` into slots ``start : start + T_new`` (of batch ``rows``) in place.

        ``start`` may be a device tensor (static-shape streaming): the slots are then written with ``index_copy_``,
        so no shape depends on its value.
        """
        for name in META_FIELDS:
            tensor, source = getattr(self, name), getattr(new, name)
            if isinstance(start, int):
                tensor[rows, start : start + source.shape[1]] = source
            else:
                positions = start + torch.arange(source.shape[1], device=tensor.device)
                tensor[rows].index_copy_(1, positions, source.to(tensor.dtype))

    def grown(self, capacity: int, length: int) -> "TokenMeta":
        """A copy with ``capacity`` slots holding the first ``length`` (amortised growth or a trim, never per frame)."""
        batch, device = self.frame.shape[0], self.frame.device
        bigger = TokenMeta.empty(batch, capacity, device)
        for name, tensor in self.items():
            getattr(bigger, name)[:, :length] = tensor[:, :length]
        return bigger

    def move(self, batch_index: torch.Tensor, destination: torch.Tensor, source: torch.Tensor) -> None:
        """In place: slot ``destination[b, i]`` takes the metadata of slot ``source[b, i]``."""
        for name in META_FIELDS:
            tensor = getattr(self, name)
            tensor[batch_index, destination] = tensor[batch_index, source]

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for _, t in self.items())

    @staticmethod
    def bytes_per_slot() -> int:
        """Bytes of metadata per stored token and stream (frame, token, merged: int32; mass: float32; protected)."""
        return 3 * 4 + 4 + 1


__all__ = ["META_FIELDS", "TokenMeta"]
