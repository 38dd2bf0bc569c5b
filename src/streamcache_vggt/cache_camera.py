"""`StreamCameraCache`: the KV caches of the camera-head trunk (one token per frame and refinement iteration).

In the default ``"exact"`` mode there is one cache per (refinement iteration, trunk block), so that iteration ``j``
of frame ``t`` sees iteration ``j`` of frames ``0..t`` — exactly the batch frame-causal camera head; in
``"reference"`` mode one cache per trunk block is shared by all iterations, as upstream StreamVGGT's streaming code
does. All caches always hold the same number of tokens, so they live in one storage layer whose batch dim is
``num_caches x B`` (cache ``c`` of stream ``b`` is row ``c * B + b``): a step compresses every camera cache with one
call instead of one per cache. The storage is a `GrowingLayer` (eager) or, with static shapes, a `StaticWindowLayer`
(`reserve` chooses it once).
"""

from __future__ import annotations

import torch

from .cache_layer_growing import GrowingLayer
from .cache_layer_static import StaticWindowLayer
from .cache_layers import set_frame_protection
from .cache_token_meta import TokenMeta
from .compress_base import Compressor
from .configuration_streamvggt import CAMERA_CACHE_MODES
from .score_ranking import TokenRanker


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
        self.storage: GrowingLayer | StaticWindowLayer = GrowingLayer()
        self._pending = [0] * self.num_caches
        self._masks: list[torch.Tensor | None] = [None] * self.num_caches
        self._step_meta: TokenMeta | None = None

    def layer_index(self, iteration: int, block: int) -> int:
        return iteration * self.trunk_depth + block if self.mode == "exact" else block

    @property
    def entries_per_frame(self) -> int:
        """Tokens a frame adds to one camera cache (every iteration appends to a shared cache)."""
        return 1 if self.mode == "exact" else self.iterations

    def reserve(self, budget: int, frames_per_step: int, static_shapes: bool) -> None:
        """Bound every camera cache to ``budget`` entries plus one step's (allocated at once with static shapes,
        grown toward it otherwise)."""
        self.use_storage(budget + self.entries_per_frame * frames_per_step, budget, static_shapes)

    def use_storage(self, reserve_tokens: int, min_budget: int, static_shapes: bool) -> None:
        """The bounded storage (before its first entry): a static window, or a buffer growing toward the reservation."""
        kind = StaticWindowLayer if static_shapes else GrowingLayer
        self.storage = kind(reserve_tokens, min_budget)

    def enable_static_shapes(self) -> None:
        """Hold the stored entries in a static window from now on (a bounded storage only)."""
        storage = self.storage
        if isinstance(storage, StaticWindowLayer) or not storage.bounded:
            return
        window = StaticWindowLayer(storage.reserve_tokens, storage.min_budget)
        window.cumulative_length = storage.cumulative_length
        held = storage.export_tokens()
        if held is not None:
            window.load_tokens(*held, capacity=storage.reserve_tokens)
        self.storage = window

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
        batch, new_tokens = key_states.shape[0], key_states.shape[2]
        rows = slice(layer_idx * batch, (layer_idx + 1) * batch)
        pending = self._pending[layer_idx]
        meta = self._step_meta.to(key_states.device)
        keys, values, self._masks[layer_idx] = self.storage.append_rows(
            rows, self.num_caches * batch, pending, key_states, value_states, meta
        )
        self._pending[layer_idx] = pending + new_tokens
        return keys, values

    def attention_mask(self, layer_idx: int) -> torch.Tensor | None:
        """The mask (True = attend) of the last `update` of cache ``layer_idx``, or `None` for all."""
        return self._masks[layer_idx]

    def commit(self) -> None:
        if len(set(self._pending)) > 1:
            raise RuntimeError(f"camera caches received unequal numbers of entries this step: {self._pending}")
        self.storage.commit(self._pending[0])
        self._pending = [0] * self.num_caches
        self._masks = [None] * self.num_caches
        self._step_meta = None

    def compress(self, budget: int, compressor: Compressor) -> None:
        """Evict by key diversity down to ``budget`` tokens per cache (frame 0 and anchors protected)."""
        storage = self.storage
        stored = storage.filled
        if isinstance(stored, int) and stored <= budget:  # a device count (static shapes) always compresses
            return
        extent = storage.extent
        valid = storage.valid_slots()
        ranking = TokenRanker.rank_by_diversity(
            storage.keys[:, :, :extent], storage.meta.protected[:, :extent], valid
        )
        compressor.compress(storage, ranking, budget)

    def set_protection(self, frames: torch.Tensor, value: bool) -> None:
        """Protect (or release) the entries of frame ``frames[b]`` in every camera cache of stream ``b``."""
        repeats = self.num_caches
        every_entry = torch.ones(frames.shape[0] * repeats, 1, dtype=torch.bool, device=frames.device)
        set_frame_protection(self.storage, frames.repeat(repeats), every_entry, value)

    def stored_tokens(self) -> list[int]:
        return [self.storage.length] * self.num_caches

    def memory_bytes(self) -> int:
        return self.storage.memory_bytes()

    def reset(self) -> None:
        self.storage = GrowingLayer()  # the next stream sizes its storage for its own frames
        self._pending = [0] * self.num_caches
        self._masks = [None] * self.num_caches
        self._step_meta = None


__all__ = ["CAMERA_CACHE_MODES", "StreamCameraCache"]
