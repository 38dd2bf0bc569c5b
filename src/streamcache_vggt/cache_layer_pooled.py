"""`PooledLayer`: a global layer of an eager bounded cache whose tokens are a segment of the `SharedKVPool`.

The layer keeps no buffer of its own: `update` asks the pool for its working buffers ``[stored | new]`` (a view of
the pool right after its segment, or a one-layer detour; `cache_pool`), writes the new tokens there and returns them
to attend over. The compressor keeps the survivors at the *end* of the working buffers (suffix compaction: a
survivor before the last ``new_count`` slots moves into a freed slot among them), and `finish_step` tells the pool
where they now lie — the freed slots at the front are the room the next layer writes its frame into.

Between steps ``keys`` / ``values`` / ``meta`` read the layer's segment (views, or copies when it wraps around the
end of the pool: write between steps through `meta_pieces`).
"""

from __future__ import annotations

import torch

from .cache_layers import StreamCacheLayer, compute_dtype, move_into_holes
from .cache_pool import SharedKVPool
from .cache_token_meta import TokenMeta


class PooledLayer(StreamCacheLayer):
    """Segment ``index`` of ``pool``; its share of the pool is its `capacity`."""

    def __init__(self, pool: SharedKVPool, index: int, reserve_tokens: int, min_budget: int = 0):
        super().__init__(reserve_tokens, min_budget)
        self.pool: SharedKVPool = pool
        self.index = index
        #: Stored tokens as the step sees them (between steps equal to the pool's length of the segment).
        self._length = 0

    @property
    def _open(self) -> bool:
        working = self.pool.working
        return working is not None and working.layer == self.index

    def _tensors(self) -> tuple[torch.Tensor, torch.Tensor, TokenMeta] | None:
        if not self.is_initialized or not self.pool.is_allocated:
            return None
        return self.pool.tensors(self.index)

    @property
    def keys(self) -> torch.Tensor:
        held = self._tensors()
        return held[0] if held is not None else self._keys

    @keys.setter
    def keys(self, value: torch.Tensor | None) -> None:
        self._keys = value if value is not None else torch.empty(0)  # only transformers' constructor sets it

    @property
    def values(self) -> torch.Tensor:
        held = self._tensors()
        return held[1] if held is not None else self._values

    @values.setter
    def values(self, value: torch.Tensor | None) -> None:
        self._values = value if value is not None else torch.empty(0)

    @property
    def meta(self) -> TokenMeta:
        held = self._tensors()
        return held[2] if held is not None else self._meta

    @meta.setter
    def meta(self, value: TokenMeta) -> None:
        self._meta = value

    @property
    def capacity(self) -> int:
        """The layer's share of the pool: its segment plus the free room after it."""
        return self.pool.slots(self.index) if self.is_initialized else 0

    @property
    def length(self) -> int:
        if self.is_initialized and not self._open:
            return self.pool.lengths[self.index]
        return self._length

    @property
    def filled(self) -> int:
        return self._length

    @property
    def extent(self) -> int:
        return self._length

    def memory_bytes(self) -> int:
        """The slots of its stored tokens: the pool's free room moves between the layers within a step, and the
        cache counts the pool once (`StreamVGGTCache.memory_bytes`)."""
        if not self.is_initialized or self.pool.keys is None:
            return 0
        return self.length * self.pool.keys.shape[0] * self.bytes_per_slot()

    def bytes_per_slot(self) -> int:
        keys = self.pool.keys  # not `self.keys`: a wrapped segment would be gathered to read its shape
        if not self.is_initialized or keys is None:
            return 0
        return 2 * keys.shape[1] * keys.shape[3] * keys.element_size() + TokenMeta.bytes_per_slot()

    def meta_pieces(self) -> list[TokenMeta]:
        """One view, or two for a segment that wraps around the end of the pool."""
        if self.is_initialized and not self._open:
            return self.pool.meta_pieces(self.index)
        return super().meta_pieces()

    def load_tokens(self, keys: torch.Tensor, values: torch.Tensor, meta: TokenMeta, capacity: int) -> None:
        """Hold exactly these stored tokens (a restored session): written into the segment the pool's
        `SharedKVPool.prepare_restore` placed (``capacity``, the saved share, follows from the pool's layout)."""
        self.pool.fill(self.index, keys, values, meta)
        self.device, self.dtype = keys.device, keys.dtype
        self.is_initialized = True
        self._length = keys.shape[2]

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
            raise ValueError("PooledLayer.update needs the new tokens' metadata (use StreamVGGTCache.update)")
        new_tokens = key_states.shape[2]
        if not self.is_initialized:
            self.device, self.dtype = key_states.device, compute_dtype(key_states)
        working = self.pool.open(self.index, new_tokens, key_states, self.dtype)
        self.is_initialized = True
        start, end = working.stored, working.stored + new_tokens
        working.keys[:, :, start:end] = key_states
        working.values[:, :, start:end] = value_states
        working.meta.write(start, token_meta)
        self._length = end
        self.cumulative_length += new_tokens
        self._record_step(start, new_tokens, num_frames)
        return working.keys, working.values

    def keep_slots(
        self, keep: torch.Tensor, new_count: int | torch.Tensor | None = None, max_movers: int | None = None
    ) -> None:
        """The kept slots end up in the *last* ``new_count`` slots of the working buffers (the i-th kept slot before
        them moves into the i-th freed slot among them); the pool learns where they are."""
        count = int(keep[0].sum()) if new_count is None else int(new_count)
        batch, extent = keep.shape
        first = extent - count
        if first > 0:
            window = torch.arange(first, device=keep.device).expand(batch, -1)
            move_into_holes(self, window, keep[:, :first], ~keep[:, first:], first, extent)
        self._length = count
        self.pool.close(self.index, count)

    def finish_step(self) -> None:
        """Nothing had to leave (or the compression closed it already): the survivors are the whole region."""
        if self._open:
            self.pool.close(self.index, self._length)

    def batch_select_indices(self, indices: torch.Tensor) -> None:
        raise NotImplementedError(
            "a pooled layer's streams are rows of the shared pool: select them with "
            "StreamVGGTCache.batch_select_indices"
        )


__all__ = ["PooledLayer"]
