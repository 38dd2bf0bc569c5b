"""`StreamCameraCache`: the KV caches of the camera-head trunk (one token per frame and refinement iteration).

In the default ``"exact"`` mode there is one cache per (refinement iteration, trunk block), so that iteration ``j``
of frame ``t`` sees iteration ``j`` of frames ``0..t`` — exactly the batch frame-causal camera head; in
``"reference"`` mode one cache per trunk block is shared by all iterations, as upstream StreamVGGT's streaming code
does. All caches always hold the same number of tokens, so they live in one `StreamCacheLayer` whose batch dim is
``num_caches x B`` (cache ``c`` of stream ``b`` is row ``c * B + b``): a step compresses every camera cache with one
call instead of one per cache.
"""

from __future__ import annotations

import torch

from .cache_layers import StreamCacheLayer
from .cache_token_meta import TokenMeta
from .compress_base import Compressor
from .configuration_streamvggt import CAMERA_CACHE_MODES
from .model_masks import frame_causal_mask
from .score_ranking import TokenRanker

#: ``camera_cache_mode`` values (`StreamCacheConfig`).


class StreamCameraCache:
    """KV caches of the camera-head trunk.

    During a step each cache appends its new entries after the committed length; `commit` makes them part of the
    stored tokens and `compress` brings every cache back to its budget by key diversity (frame 0 and anchors
    protected).

    Parameters
    ----------
    trunk_depth : int
        Blocks of the camera trunk.
    iterations : int
        Refinement iterations of the camera head.
    mode : {"exact", "reference"}
        One cache per (iteration, block), or one per block shared by the iterations.
    """

    def __init__(self, trunk_depth: int, iterations: int, mode: str):
        if mode not in CAMERA_CACHE_MODES:
            raise ValueError(f"camera_cache_mode must be one of {list(CAMERA_CACHE_MODES)}, got {mode!r}")
        self.mode = mode
        self.trunk_depth = trunk_depth
        self.iterations = iterations
        self.num_caches = trunk_depth * iterations if mode == "exact" else trunk_depth
        self.storage = StreamCacheLayer()
        self._pending = [0] * self.num_caches
        self._masks: list[torch.Tensor | None] = [None] * self.num_caches
        self._step_meta: TokenMeta | None = None

    def layer_index(self, iteration: int, block: int) -> int:
        return iteration * self.trunk_depth + block if self.mode == "exact" else block

    @property
    def entries_per_frame(self) -> int:
        """Tokens a frame adds to one camera cache (every iteration appends to a shared cache)."""
        return 1 if self.mode == "exact" else self.iterations

    def stored_length(self, layer_idx: int) -> int:
        """Entries cache ``layer_idx`` holds now (committed + this step's); with static shapes this reads the
        device count."""
        return self.storage.length + self._pending[layer_idx]

    def reserve(self, budget: int, frames_per_step: int, static_shapes: bool) -> None:
        """Bound every camera cache to ``budget`` entries plus one step's (allocated once, on the first update)."""
        self.storage.reserve(budget + self.entries_per_frame * frames_per_step, budget, static_shapes)

    def begin_step(self, batch: int, frame_indices: torch.Tensor, device: torch.device) -> None:
        self._step_meta = TokenMeta.for_new_tokens(batch, frame_indices, 1, device)
        self._pending = [0] * self.num_caches
        self._masks = [None] * self.num_caches

    def update(
        self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Append to cache ``layer_idx``; returns its keys/values for this attention call (`attention_mask` says
        which of them this call's entries see: the committed ones, then causally this step's)."""
        if self._step_meta is None:
            raise RuntimeError("StreamCameraCache.update called outside a step (the model calls begin_step first)")
        storage = self.storage
        batch, heads, new_tokens, head_dim = key_states.shape
        if not storage.is_initialized:
            capacity = storage.reserve_tokens if storage.bounded else 4 * new_tokens
            # The camera head runs in float32 with autocast off, so the storage keeps the keys' dtype.
            storage.allocate(self.num_caches * batch, heads, head_dim, capacity, key_states)
        rows = slice(layer_idx * batch, (layer_idx + 1) * batch)
        pending = self._pending[layer_idx]
        meta = self._step_meta.to(key_states.device)
        self._pending[layer_idx] = pending + new_tokens
        if storage.count is not None:  # static shapes: device positions, the whole capacity with a mask
            first = storage.count + pending
            positions = first + torch.arange(new_tokens, device=key_states.device)
            storage.keys[rows].index_copy_(2, positions, key_states.to(storage.dtype))
            storage.values[rows].index_copy_(2, positions, value_states.to(storage.dtype))
            storage.meta.write(first, meta, rows=rows)
            slots = torch.arange(storage.capacity, device=key_states.device)
            limits = positions + 1  # entry i sees the committed entries and this step's entries up to itself
            self._masks[layer_idx] = (slots.unsqueeze(0) < limits.unsqueeze(1)).view(1, 1, new_tokens, -1)
            return storage.keys[rows], storage.values[rows]
        start = storage.length + pending
        storage.ensure_capacity(start + new_tokens)
        storage.keys[rows, :, start : start + new_tokens] = key_states
        storage.values[rows, :, start : start + new_tokens] = value_states
        storage.meta.write(start, meta, rows=rows)
        self._masks[layer_idx] = frame_causal_mask(new_tokens, 1, start, key_states.device)
        return storage.keys[rows, :, : start + new_tokens], storage.values[rows, :, : start + new_tokens]

    def attention_mask(self, layer_idx: int) -> torch.Tensor | None:
        """The mask (True = attend) of the last `update` of cache ``layer_idx``, or `None` for all."""
        return self._masks[layer_idx]

    def commit(self) -> None:
        if len(set(self._pending)) > 1:
            raise RuntimeError(f"camera caches received unequal numbers of entries this step: {self._pending}")
        storage, entries = self.storage, self._pending[0]
        if storage.count is not None:
            storage.count.add_(entries)
        else:
            storage.length += entries
        storage.cumulative_length += entries
        self._pending = [0] * self.num_caches
        self._masks = [None] * self.num_caches
        self._step_meta = None

    def compress(self, budget: int, compressor: Compressor) -> None:
        """Evict by key diversity down to ``budget`` tokens per cache (frame 0 and anchors protected)."""
        storage = self.storage
        if storage.count is None and storage.length <= budget:
            return
        extent = storage.extent
        valid = storage.valid_slots()
        ranking = TokenRanker.rank_by_diversity(
            storage.keys[:, :, :extent], storage.meta.protected[:, :extent], valid
        )
        compressor.compress(storage, ranking, budget)

    def stored_tokens(self) -> list[int]:
        return [self.storage.length] * self.num_caches

    def memory_bytes(self) -> int:
        return self.storage.memory_bytes()

    def reset(self) -> None:
        self.storage.reset()
        self.storage.reserve_tokens = 0
        self._pending = [0] * self.num_caches
        self._masks = [None] * self.num_caches
        self._step_meta = None


__all__ = ["CAMERA_CACHE_MODES", "StreamCameraCache"]
