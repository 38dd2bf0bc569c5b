"""`StaticWindowLayer`: a bounded layer with static shapes, for `torch.compile` (no shape depends on the frame).

The window is allocated once, on the first update, at the layer's reservation (`cache_sizing.reservation`: its
largest budget plus one step), since no shape may change later. The stored count lives on the device (`count`): new
tokens are written with ``index_copy_`` at device positions, and attention and compression always span the whole
window with a validity mask (`valid_slots`), so a step never reads a count back to the host. The compaction looks
for movers in a window of ``extent - min_budget`` slots after the new count, whatever actually moves.
"""

from __future__ import annotations

import torch

from .cache_layers import StreamCacheLayer, compute_dtype, move_into_holes
from .cache_token_meta import TokenMeta


class StaticWindowLayer(StreamCacheLayer):
    """One window of `reserve_tokens` slots; ``count`` (a 0-dim int64 device tensor) of them filled."""

    def __init__(self, reserve_tokens: int, min_budget: int = 0):
        super().__init__(reserve_tokens, min_budget)
        #: The number of filled slots, on the layer's device (`None` before the first update).
        self.count: torch.Tensor | None = None

    @property
    def capacity(self) -> int:
        return self._keys.shape[2] if self.is_initialized else 0

    @property
    def length(self) -> int:
        return int(self.count) if self.count is not None else 0  # a host synchronisation

    @property
    def filled(self) -> int | torch.Tensor:
        return self.count if self.count is not None else 0

    @property
    def extent(self) -> int:
        return self.capacity

    def allocate(
        self, batch: int, heads: int, head_dim: int, capacity: int, like: torch.Tensor, dtype: torch.dtype | None = None
    ) -> None:
        """The zero-filled window of ``capacity`` slots on the device of ``like`` (nothing stored yet)."""
        super().allocate(batch, heads, head_dim, capacity, like, dtype)
        self.count = torch.zeros((), dtype=torch.long, device=like.device)

    def load_tokens(self, keys: torch.Tensor, values: torch.Tensor, meta: TokenMeta, capacity: int) -> None:
        """Hold exactly these stored tokens in a window of ``capacity`` slots (at least the reservation): a restored
        session, or a cache switched to static shapes mid-stream."""
        batch, heads, length, head_dim = keys.shape
        capacity = max(capacity, self.reserve_tokens, length)
        self.reserve_tokens = capacity
        self.allocate(batch, heads, head_dim, capacity, keys)
        self.keys[:, :, :length] = keys
        self.values[:, :, :length] = values
        self.meta.write(0, meta)
        assert self.count is not None
        self.count.fill_(length)

    # -- a step -----------------------------------------------------------------------------------------------------

    def update(
        self,
        key_states: torch.Tensor,
        value_states: torch.Tensor,
        token_meta: TokenMeta | None = None,
        num_frames: int = 1,
        **kwargs: object,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if token_meta is None:
            raise ValueError("StaticWindowLayer.update needs the new tokens' metadata (use StreamVGGTCache.update)")
        batch, heads, new_tokens, head_dim = key_states.shape
        if self.count is None:
            self.allocate(batch, heads, head_dim, self.reserve_tokens, key_states, dtype=compute_dtype(key_states))
        assert self.count is not None
        first = self.count.clone()
        positions = first + torch.arange(new_tokens, device=self.keys.device)
        self.keys.index_copy_(2, positions, key_states.to(self.dtype))
        self.values.index_copy_(2, positions, value_states.to(self.dtype))
        self.meta.write(first, token_meta)
        self.count.add_(new_tokens)
        self._record_step(first, new_tokens, num_frames)
        return self.keys, self.values

    def append_rows(
        self, rows: slice, total_rows: int, offset: int, key_states: torch.Tensor, value_states: torch.Tensor,
        meta: TokenMeta,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The camera caches' update (see `GrowingLayer.append_rows`), at device positions over the whole window."""
        _, heads, new_tokens, head_dim = key_states.shape
        if self.count is None:
            # The camera head runs in float32 with autocast off, so the storage keeps the keys' dtype.
            self.allocate(total_rows, heads, head_dim, self.reserve_tokens, key_states)
        assert self.count is not None
        first = self.count + offset
        positions = first + torch.arange(new_tokens, device=key_states.device)
        self.keys[rows].index_copy_(2, positions, key_states.to(self.dtype))
        self.values[rows].index_copy_(2, positions, value_states.to(self.dtype))
        self.meta.write(first, meta, rows=rows)
        slots = torch.arange(self.capacity, device=key_states.device)
        limits = positions + 1  # entry i sees the committed entries and this step's entries up to itself
        mask = (slots.unsqueeze(0) < limits.unsqueeze(1)).view(1, 1, new_tokens, -1)
        return self.keys[rows], self.values[rows], mask

    def commit(self, entries: int) -> None:
        """The camera caches' step end: the ``entries`` written per row are now stored."""
        if self.count is not None:
            self.count.add_(entries)
        self.cumulative_length += entries

    def end_step(self) -> None:
        """The host token counter, kept here outside the compiled step."""
        self.cumulative_length += self._step_tokens

    # -- the step's new tokens at device positions --------------------------------------------------------------------

    def _new_positions(self, count: int, device: torch.device) -> torch.Tensor:
        return self._step_start + torch.arange(count, device=device)

    def attention_mask(self) -> torch.Tensor | None:
        """``[1, 1, n, C]`` (``[1, 1, 1, C]`` for one frame): frame-causal among the step's frames, and the unfilled
        slots hidden, whatever the frame index."""
        frames, new_tokens, start = self._step_frames, self._step_tokens, self._step_start
        per_frame = new_tokens // max(frames, 1)
        slots = torch.arange(self.capacity, device=self.keys.device)
        if frames == 1:
            return (slots < start + new_tokens).view(1, 1, 1, -1)
        limits = start + per_frame * torch.arange(1, frames + 1, device=slots.device).repeat_interleave(per_frame)
        return (slots.unsqueeze(0) < limits.unsqueeze(1)).view(1, 1, new_tokens, -1)

    def valid_slots(self) -> torch.Tensor | None:
        assert self.count is not None
        return (torch.arange(self.capacity, device=self.count.device) < self.count).unsqueeze(0)

    def place_new(self, values: torch.Tensor) -> torch.Tensor:
        placed = values.new_zeros(values.shape[0], self.extent)
        return placed.index_copy(1, self._new_positions(values.shape[1], values.device), values)

    def write_new_mass(self, mass: torch.Tensor) -> None:
        self.meta.mass.index_copy_(1, self._new_positions(mass.shape[1], mass.device), mass)

    def new_token_labels(self, labels: torch.Tensor) -> torch.Tensor:
        return labels.index_select(1, self._new_positions(self._step_tokens, labels.device))

    def max_out(self, budget: int | torch.Tensor) -> int:
        """``extent - min_budget``: a bound that does not read the count."""
        return max(0, self.extent - self.min_budget)

    def keep_slots(
        self, keep: torch.Tensor, new_count: int | torch.Tensor | None = None, max_movers: int | None = None
    ) -> None:
        if new_count is None:
            new_count = int(keep[0].sum())  # a host synchronisation; the compressors pass the count they know
        batch, extent = keep.shape
        if max_movers is None:
            max_movers = extent
        if max_movers > 0:
            device = keep.device
            window = new_count + torch.arange(max_movers, device=device)  # [W] slots from the new count
            in_range = window < extent
            window = window.clamp_max(extent - 1).unsqueeze(0).expand(batch, -1)
            movers = keep.gather(1, window) & in_range  # [B, W]
            holes = ~keep & (torch.arange(extent, device=device) < new_count)  # [B, extent]
            move_into_holes(self, window, movers, holes, 0, extent)
        assert self.count is not None
        if isinstance(new_count, torch.Tensor):
            self.count.copy_(new_count)
        else:
            self.count.fill_(new_count)

    # -- beam-search hooks of the `Cache` API (unused by streaming) -------------------------------------------------

    def batch_select_indices(self, indices: torch.Tensor) -> None:
        if self.is_initialized:
            self.keys, self.values = self.keys[indices], self.values[indices]
            for name, tensor in self.meta.items():
                setattr(self.meta, name, tensor[indices])

    def reorder_cache(self, beam_idx: torch.LongTensor) -> None:
        self.batch_select_indices(beam_idx)


__all__ = ["StaticWindowLayer"]
