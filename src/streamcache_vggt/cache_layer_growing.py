"""`GrowingLayer`: a layer's keys, values and metadata in buffers of its own that grow as needed (eager).

Used by unbounded layers (``compressor="none"``), the camera caches, and a global layer whose block runs on another
device than the shared pool. A step writes its new tokens after the stored ones (the buffers grow to
`cache_sizing.grown_capacity` when full: a copy every few frames, never one per frame) and attends over exactly the
filled prefix; the compressor then keeps the survivors at the *front* (prefix compaction: a survivor beyond the new
count moves into a freed slot before it, so at most the tokens that left move).

A bounded layer's buffers are capped: at its reservation (`reserve_tokens`), and, when the cache gives it a budget
each step, at `cache_sizing.own_buffer_limit` — after a compression a buffer above that limit is reallocated to it
(its budget fell while the others need the room).
"""

from __future__ import annotations

import torch

from .cache_layers import StreamCacheLayer, compute_dtype, move_into_holes
from .cache_sizing import capped_growth, own_buffer_limit
from .cache_token_meta import TokenMeta
from .model_masks import frame_causal_mask


class GrowingLayer(StreamCacheLayer):
    """Own buffers, grown by amortised growth; the filled slots are ``[0, length)``."""

    def __init__(self, reserve_tokens: int = 0, min_budget: int = 0):
        super().__init__(reserve_tokens, min_budget)
        self._length = 0
        #: This step's cap from the budget (`begin_step`), `None` until the cache gives one.
        self._step_limit: int | None = None
        #: How many times the buffers were reallocated (grown or trimmed).
        self.reallocations = 0

    @property
    def capacity(self) -> int:
        return self._keys.shape[2] if self.is_initialized else 0

    @property
    def length(self) -> int:
        return self._length

    @property
    def filled(self) -> int:
        return self._length

    @property
    def extent(self) -> int:
        return self._length

    @property
    def capacity_limit(self) -> int | None:
        """The most slots the buffers may grow to now (`None`: no cap, an unbounded layer)."""
        if not self.bounded:
            return None
        return self._step_limit if self._step_limit is not None else self.reserve_tokens

    # -- allocation (the buffers are made by `StreamCacheLayer.allocate`) -----------------------------------------

    def ensure_capacity(self, needed: int, step: int | None = None) -> None:
        """Grow the buffers so that they hold ``needed`` slots: to `grown_capacity`, capped at the limit."""
        if needed <= self.capacity:
            return
        capacity = capped_growth(needed, needed - self._length if step is None else step, self.capacity_limit)
        if self.bounded and needed > self.reserve_tokens:
            self.reserve_tokens = needed  # only a step with more frames than the first one outgrows the reservation
        self._reallocate(capacity)

    def _reallocate(self, capacity: int) -> None:
        """New buffers of ``capacity`` slots keeping the old contents (all of them when growing: a camera step may
        have written entries of some caches beyond the stored count; the stored prefix when trimming)."""
        kept = min(self.capacity, capacity) if capacity > self.capacity else self._length
        for name in ("keys", "values"):
            old = getattr(self, name)
            new = old.new_zeros(old.shape[0], old.shape[1], capacity, old.shape[3])
            new[:, :, :kept] = old[:, :, :kept]
            setattr(self, name, new)
        self.meta = self.meta.grown(capacity, kept)
        self.reallocations += 1

    def load_tokens(self, keys: torch.Tensor, values: torch.Tensor, meta: TokenMeta, capacity: int) -> None:
        """Hold exactly these stored tokens in buffers of ``capacity`` slots (a restored session, a strategy
        switch)."""
        batch, heads, length, head_dim = keys.shape
        self.allocate(batch, heads, head_dim, max(capacity, length), keys)
        self._length = length
        self.keys[:, :, :length] = keys
        self.values[:, :, :length] = values
        self.meta.write(0, meta)

    # -- a step -----------------------------------------------------------------------------------------------------

    def begin_step(self, budget: int, step_tokens: int) -> None:
        if self.bounded:
            self._step_limit = own_buffer_limit(budget, step_tokens, self.reserve_tokens)

    def update(
        self,
        key_states: torch.Tensor,
        value_states: torch.Tensor,
        token_meta: TokenMeta | None = None,
        num_frames: int = 1,
        **kwargs: object,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if token_meta is None:
            raise ValueError("GrowingLayer.update needs the new tokens' metadata (use StreamVGGTCache.update)")
        batch, heads, new_tokens, head_dim = key_states.shape
        if not self.is_initialized:
            capacity = capped_growth(new_tokens, new_tokens, self.capacity_limit)
            self.allocate(batch, heads, head_dim, capacity, key_states, dtype=compute_dtype(key_states))
        start = self._length
        end = start + new_tokens
        self.ensure_capacity(end, new_tokens)
        self.keys[:, :, start:end] = key_states
        self.values[:, :, start:end] = value_states
        self.meta.write(start, token_meta)
        self._length = end
        self.cumulative_length += new_tokens
        self._record_step(start, new_tokens, num_frames)
        return self.keys[:, :, :end], self.values[:, :, :end]

    def append_rows(
        self, rows: slice, total_rows: int, offset: int, key_states: torch.Tensor, value_states: torch.Tensor,
        meta: TokenMeta,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The camera caches' update: write ``key_states`` into batch rows ``rows`` (of ``total_rows``) after the
        stored tokens and the ``offset`` entries this step already wrote there; returns the rows' keys, values and
        the causal mask of the new entries (each sees the stored ones and this step's up to itself)."""
        _, heads, new_tokens, head_dim = key_states.shape
        if not self.is_initialized:
            # The camera head runs in float32 with autocast off, so the storage keeps the keys' dtype.
            capacity = capped_growth(new_tokens, new_tokens, self.capacity_limit)
            self.allocate(total_rows, heads, head_dim, capacity, key_states)
        start = self._length + offset
        self.ensure_capacity(start + new_tokens)
        self.keys[rows, :, start : start + new_tokens] = key_states
        self.values[rows, :, start : start + new_tokens] = value_states
        self.meta.write(start, meta, rows=rows)
        mask = frame_causal_mask(new_tokens, 1, start, key_states.device)
        return self.keys[rows, :, : start + new_tokens], self.values[rows, :, : start + new_tokens], mask

    def commit(self, entries: int) -> None:
        """The camera caches' step end: the ``entries`` written per row are now stored."""
        self._length += entries
        self.cumulative_length += entries

    def keep_slots(
        self, keep: torch.Tensor, new_count: int | torch.Tensor | None = None, max_movers: int | None = None
    ) -> None:
        count = int(keep[0].sum()) if new_count is None else int(new_count)  # the compressors pass the count
        if max_movers is None:
            max_movers = self.extent - count
        if max_movers > 0:
            batch, extent = keep.shape
            window = torch.arange(count, count + max_movers, device=keep.device).expand(batch, -1)
            move_into_holes(self, window, keep[:, count : count + max_movers], ~keep[:, :count], 0, extent)
        self._length = count

    def finish_step(self) -> None:
        """Trim: buffers holding more than this step's limit are reallocated to it (a copy of the stored tokens,
        not one per frame)."""
        limit = self._step_limit
        if limit is None or self.capacity <= limit:
            return
        self._reallocate(max(self._length, limit))

    # -- beam-search hooks of the `Cache` API (unused by streaming) -------------------------------------------------

    def batch_select_indices(self, indices: torch.Tensor) -> None:
        if self.is_initialized:
            self.keys, self.values = self.keys[indices], self.values[indices]
            for name, tensor in self.meta.items():
                setattr(self.meta, name, tensor[indices])

    def reorder_cache(self, beam_idx: torch.LongTensor) -> None:
        self.batch_select_indices(beam_idx)


__all__ = ["GrowingLayer"]
