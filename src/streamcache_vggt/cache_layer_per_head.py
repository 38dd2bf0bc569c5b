"""`PerHeadLayer`: own growing buffers where every head keeps its own set of tokens (``head_selection="per_head"``).

With shared selection (the default) all heads of a layer keep the same tokens, so one `TokenMeta` per slot says
what a slot holds. A per-head policy (InfiniteVGGT, OVGGT's layer 0) lets each head keep its own tokens: slot ``i``
of head 0 and slot ``i`` of head 1 may hold different tokens. This layer therefore also stores ``head_identity
[B, H, capacity]`` (``frame * tokens_per_frame + token`` of what each head's slot holds) and compacts each head on
its own (`keep_heads`). Every head keeps the same *number* of tokens (the budget is per layer), so the keys stay one
``[B, H, T, D]`` tensor and attention is unchanged.

Only a policy that selects per head builds this layer (`StreamVGGTCache.use_bounded_storage`): shared selection
keeps the pooled storage and its byte and latency numbers. The `TokenMeta` rows follow head 0's selection (masses,
merged counts and protection are per slot; protected slots — a prefix kept by every head — sit at the same slots in
all heads, so protection means the same in every head). A saved session stores the identities beside the keys
(`cache_persistence`, session format 3), so a resumed per-head stream is the uninterrupted one.
"""

from __future__ import annotations

import torch

from .cache_layer_growing import GrowingLayer
from .cache_token_meta import TokenMeta


class PerHeadLayer(GrowingLayer):
    """A `GrowingLayer` whose heads compact independently; `head_identity` says what each head's slots hold.

    Args:
        reserve_tokens (`int`): the most slots the layer can need in a step (largest budget plus one step).
        min_budget (`int`, defaults to 0): the smallest budget the layer can be given.
        tokens_per_frame (`int`): ``P``, to write the identities ``frame * P + token``.
    """

    def __init__(self, reserve_tokens: int, min_budget: int = 0, tokens_per_frame: int = 1):
        super().__init__(reserve_tokens, min_budget)
        self.tokens_per_frame = tokens_per_frame
        self.head_identity = torch.empty(0, dtype=torch.long)

    def memory_bytes(self) -> int:
        return super().memory_bytes() + self.head_identity.numel() * self.head_identity.element_size()

    def bytes_per_slot(self) -> int:
        heads = self.keys.shape[1] if self.is_initialized else 0
        return super().bytes_per_slot() + heads * self.head_identity.element_size()

    def allocate(
        self, batch: int, heads: int, head_dim: int, capacity: int, like: torch.Tensor, dtype: torch.dtype | None = None
    ) -> None:
        super().allocate(batch, heads, head_dim, capacity, like, dtype)
        self.head_identity = torch.zeros(batch, heads, capacity, dtype=torch.long, device=like.device)

    def _reallocate(self, capacity: int) -> None:
        kept = min(self.capacity, capacity) if capacity > self.capacity else self._length
        super()._reallocate(capacity)
        identity = self.head_identity.new_zeros(*self.head_identity.shape[:2], capacity)
        identity[:, :, :kept] = self.head_identity[:, :, :kept]
        self.head_identity = identity

    def update(
        self,
        key_states: torch.Tensor,
        value_states: torch.Tensor,
        token_meta: TokenMeta | None = None,
        num_frames: int = 1,
        **kwargs: object,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        start = self._length
        keys, values = super().update(key_states, value_states, token_meta, num_frames, **kwargs)
        assert token_meta is not None  # the parent refused a missing one
        end = self._length
        identity = token_meta.frame.long() * self.tokens_per_frame + token_meta.token.long()  # [B, n]
        self.head_identity[:, :, start:end] = identity.to(self.head_identity.device).unsqueeze(1)
        return keys, values

    def token_identities(self) -> torch.Tensor:
        """``[B, H, length]`` identities of every head's stored tokens, in cache order."""
        return self.head_identity[:, :, : self._length]

    def keep_slots(
        self, keep: torch.Tensor, new_count: int | torch.Tensor | None = None, max_movers: int | None = None
    ) -> None:
        """A shared ``keep [B, extent]`` (every head keeps the same slots) is a per-head one with equal heads."""
        heads = self.keys.shape[1]
        self.keep_heads(keep.unsqueeze(1).expand(-1, heads, -1), new_count)

    def keep_heads(self, keep: torch.Tensor, new_count: int | torch.Tensor | None = None) -> None:
        """Keep, in every head, the slots where ``keep [B, H, extent]`` is True, in their order; every head keeps
        ``new_count`` slots (default: the count of head 0 of stream 0)."""
        count = int(keep[0, 0].sum()) if new_count is None else int(new_count)
        # The kept slots of each head in ascending slot order: a stable sort puts the True entries first, in order.
        kept = keep.to(torch.int8).argsort(dim=-1, descending=True, stable=True)[..., :count]  # [B, H, count]
        gather = kept.unsqueeze(-1).expand(-1, -1, -1, self.keys.shape[-1])
        self.keys[:, :, :count] = self.keys.gather(2, gather)
        self.values[:, :, :count] = self.values.gather(2, gather)
        self.head_identity[:, :, :count] = self.head_identity.gather(2, kept)
        streams = torch.arange(kept.shape[0], device=kept.device).unsqueeze(1)
        head_zero = kept[:, 0]
        for name, tensor in self.meta.items():
            tensor[:, :count] = tensor[streams, head_zero]
        self._length = count

    def reorder_slots(self, order: torch.Tensor) -> None:
        """Hold, in every head, the slots ``order [n]`` (slot positions, all heads alike) in that order: one gather
        per buffer (OVGGT's camera cache moves entries into its protected prefix this way at an anchor)."""
        count = order.numel()
        self.ensure_capacity(count)
        batch, heads, _, head_dim = self.keys.shape
        slots = order.to(self.keys.device).view(1, 1, count)
        gather = slots.unsqueeze(-1).expand(batch, heads, count, head_dim)
        self.keys[:, :, :count] = self.keys.gather(2, gather)
        self.values[:, :, :count] = self.values.gather(2, gather)
        self.head_identity[:, :, :count] = self.head_identity.gather(2, slots.expand(batch, heads, count))
        for _, tensor in self.meta.items():
            tensor[:, :count] = tensor[:, slots[0, 0]]
        self._length = count

    def load_tokens(
        self,
        keys: torch.Tensor,
        values: torch.Tensor,
        meta: TokenMeta,
        capacity: int,
        head_identity: torch.Tensor | None = None,
    ) -> None:
        """Hold these stored tokens (a restored session): the keys and values of every head, the `TokenMeta` rows of
        head 0 and ``head_identity [B, H, n]``, what each head's slots hold (the heads hold different tokens, so the
        identities cannot be derived from the rows)."""
        if head_identity is None:
            raise ValueError(
                "a per-head cache layer is restored with its heads' token identities (head_identity [B, H, n]); "
                "got none"
            )
        super().load_tokens(keys, values, meta, capacity)
        self.head_identity[:, :, : keys.shape[2]] = head_identity.to(self.head_identity.device)

    def stored_keys(self) -> torch.Tensor | None:
        return self.keys[:, :, : self._length] if self.is_initialized else None

    def stored_values(self) -> torch.Tensor | None:
        return self.values[:, :, : self._length] if self.is_initialized else None

    def batch_select_indices(self, indices: torch.Tensor) -> None:
        super().batch_select_indices(indices)
        if self.is_initialized:
            self.head_identity = self.head_identity[indices]


__all__ = ["PerHeadLayer"]
