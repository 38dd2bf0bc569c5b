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
from .score_ranking import TokenRanker

#: ``camera_cache_mode`` values (`StreamCacheConfig`).
CAMERA_CACHE_MODES = ("exact", "reference")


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
        self._step_meta: TokenMeta | None = None

    def layer_index(self, iteration: int, block: int) -> int:
        return iteration * self.trunk_depth + block if self.mode == "exact" else block

    @property
    def entries_per_frame(self) -> int:
        """Tokens a frame adds to one camera cache (every iteration appends to a shared cache)."""
        return 1 if self.mode == "exact" else self.iterations

    def stored_length(self, layer_idx: int) -> int:
        return self.storage.length + self._pending[layer_idx]

    def begin_step(self, batch: int, frame_indices: torch.Tensor, device: torch.device) -> None:
        self._step_meta = TokenMeta.for_new_tokens(batch, frame_indices, 1, device)
        self._pending = [0] * self.num_caches

    def update(
        self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Append to cache ``layer_idx``; returns its committed + pending entries for this attention call."""
        if self._step_meta is None:
            raise RuntimeError("StreamCameraCache.update called outside a step (the model calls begin_step first)")
        storage = self.storage
        batch, heads, new_tokens, head_dim = key_states.shape
        if not storage.is_initialized:
            storage.allocate(self.num_caches * batch, heads, head_dim, 4 * new_tokens, key_states)
        start = storage.length + self._pending[layer_idx]
        storage.ensure_capacity(start + new_tokens)
        rows = slice(layer_idx * batch, (layer_idx + 1) * batch)
        storage.keys[rows, :, start : start + new_tokens] = key_states
        storage.values[rows, :, start : start + new_tokens] = value_states
        storage.meta.write(start, self._step_meta.to(key_states.device), rows=rows)
        self._pending[layer_idx] += new_tokens
        return storage.keys[rows, :, : start + new_tokens], storage.values[rows, :, : start + new_tokens]

    def commit(self) -> None:
        if len(set(self._pending)) > 1:
            raise RuntimeError(f"camera caches received unequal numbers of entries this step: {self._pending}")
        self.storage.length += self._pending[0]
        self.storage.cumulative_length += self._pending[0]
        self._pending = [0] * self.num_caches
        self._step_meta = None

    def compress(self, budget: int, compressor: Compressor) -> None:
        """Evict by key diversity down to ``budget`` tokens per cache (frame 0 and anchors protected)."""
        storage = self.storage
        if storage.length <= budget:
            return
        stored = storage.length
        ranking = TokenRanker.rank_by_diversity(storage.keys[:, :, :stored], storage.meta.protected[:, :stored])
        compressor.compress(storage, ranking, budget)

    def stored_tokens(self) -> list[int]:
        return [self.storage.length] * self.num_caches

    def memory_bytes(self) -> int:
        return self.storage.memory_bytes()

    def reset(self) -> None:
        self.storage.reset()
        self._pending = [0] * self.num_caches
        self._step_meta = None


__all__ = ["CAMERA_CACHE_MODES", "StreamCameraCache"]
