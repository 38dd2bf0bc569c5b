"""`StreamVGGTCache`: the streaming KV cache of StreamVGGT (a transformers `Cache`).

One storage layer per global block of the aggregator, plus the camera-head caches (`cache_camera`): in the
default ``"exact"`` mode one cache per (refinement iteration, trunk block) so that iteration ``j`` of frame ``t``
sees iteration ``j`` of frames ``0..t`` — exactly the batch frame-causal camera head; in ``"reference"`` mode one
cache per trunk block shared by all iterations, as upstream StreamVGGT's streaming code does. Frame blocks, the
backbone and the DPT heads are per-frame and keep nothing.

The cache chooses each layer's storage strategy once (`cache_layers`; `docs/cache.md`, "Storage"): growing buffers
until a bounded stream's first frame, then segments of one `SharedKVPool` (eager) or static windows (static shapes,
for `torch.compile`: counts and statistics stay on the device until someone reads them); a layer whose block runs
on another device than the pool keeps growing buffers of its own. A step is: this step's budgets
(`cache_budget`), then the storage's own begin; the blocks' updates and compressions; `end_step`.

Shape symbols: ``B`` streams, ``H`` heads, ``T`` stored tokens of a layer, ``D`` head dim, ``P`` tokens per frame.
"""

from __future__ import annotations

from typing import Any

import torch
from transformers.cache_utils import Cache

from .cache_budget import BUDGET_ALLOCATORS, BudgetAllocator
from .cache_camera_per_layer import camera_cache_for
from .cache_layer_growing import GrowingLayer
from .cache_layer_pooled import PooledLayer
from .cache_layer_static import StaticWindowLayer
from .cache_layers import StreamCacheLayer, set_frame_protection
from .cache_policies import COMPRESSORS, check_policy_names
from .cache_pool import SharedKVPool
from .cache_prefix_anchors import prefix_anchors_for
from .cache_selection import (
    check_frames_per_step,
    check_selection_options,
    compress_without_ffn_scores,
    keep_top_new_tokens,
    own_buffer_layers,
    prefix_length,
    token_identities,
)
from .cache_sizing import reservation
from .cache_statistics import LayerStats, StepStatistics
from .cache_token_meta import TokenMeta
from .compress_base import Compressor, TriageResult
from .compress_evict import EvictCompressor
from .configuration_streamvggt import DEFAULT_CAMERA_FRAMES, StreamCacheConfig, StreamVGGTConfig
from .score_base import MIN_MASS
from .score_ranking import TokenRanker


class StreamVGGTCache(Cache):
    """Streaming cache of ``B`` independent streams.

    Args:
        config (`StreamVGGTConfig`): the model config (number of global blocks, camera head shape).
        cache_config (`StreamCacheConfig`, *optional*): how the cache is bounded; defaults to ``config.cache_config``.
            Its policies (compressor, scorer, budget allocation) are built by name from their registries.
        static_shapes (`bool`, defaults to `False`): fixed-capacity buffers with a validity mask for attention and
            the stored counts on the device, so that `torch.compile` of the streaming step sees the same shapes at
            every frame (a bounded cache only; an unbounded one grows).

    Introspection: `frames_seen`, `stored_tokens()` (one count per global layer), `memory_bytes()`, `last_stats`,
    `reset()`. ``get_seq_length()`` returns the tokens ever seen (``frames_seen * P``), never the stored count:
    positions in this model never derive from cache lengths (2D RoPE is per frame). Per-stream state that is not KV
    storage (anchors, streaming tracks) lives on the `StreamVGGTSession`.
    """

    is_compileable = False
    layers: list[StreamCacheLayer]  # type: ignore[assignment]  # transformers types them as its layer mixins

    def __init__(
        self, config: StreamVGGTConfig, cache_config: StreamCacheConfig | None = None, static_shapes: bool = False
    ):
        self.config = config
        resolved = cache_config if cache_config is not None else config.cache_config
        if resolved is None or isinstance(resolved, dict):
            resolved = StreamCacheConfig.from_options(resolved or {})
        check_policy_names(resolved)  # before anything is built: a rejected config leaves nothing behind
        self.cache_config: StreamCacheConfig = resolved
        super().__init__(layers=[GrowingLayer() for _ in range(config.depth)])
        c = self.cache_config
        self.prefix_anchors = prefix_anchors_for(c.prefix_anchor_coverage, c.protection, c.prefix_max_anchors)
        self.camera = camera_cache_for(config.camera_trunk_depth, config.camera_iterations, c, self.prefix_anchors)
        self.compressor: Compressor = COMPRESSORS.from_cache_config(self.cache_config.compressor, self.cache_config)
        self.ranker = TokenRanker.from_cache_config(self.cache_config)
        self.budgets: BudgetAllocator = BUDGET_ALLOCATORS.from_cache_config(
            self.cache_config.budget_allocation, self.cache_config, config.depth
        )
        check_selection_options(self.cache_config, self.compressor, self.ranker, static_shapes)
        self.compresses_before_attention = self.cache_config.compression_order == "before_attention"
        self.static_shapes = static_shapes
        #: The global layers' shared storage (eager bounded caches, from the first frame on).
        self.pool: SharedKVPool | None = None
        self._camera_compressor = EvictCompressor()
        self.frames_seen = 0
        self.num_streams: int | None = None
        self.frame_size: tuple[int, int] | None = None
        self.tokens_per_frame: int | None = None
        self.grid_size: tuple[int, int] = (0, 0)
        self.patch_start_idx = 0
        #: ``[S]`` stream frame indices of the current step (on the model's device).
        self.step_frame_indices: torch.Tensor | None = None
        self._step_frames = 1
        self._pending_batch: int | None = None
        self._pending_image_size: tuple[int, int] | None = None
        self._step_meta: TokenMeta | None = None
        self._step_budgets: list[int] | torch.Tensor | None = None
        self._step_tokens = 0
        self._previous_layer_scores: torch.Tensor | None = None
        self._prefix_length: int | None = None
        #: What the last step did (`last_stats`, the triage map of `triage_layer`): `cache_statistics.py`.
        self.statistics = StepStatistics()

    def enable_static_shapes(self) -> None:
        """Switch to static shapes (`torch.compile`); a cache that already holds frames keeps its tokens and
        capacities (its stored counts move to the device)."""
        check_selection_options(self.cache_config, self.compressor, self.ranker, static_shapes=True)
        self.static_shapes = True
        for index, layer in enumerate(self.layers):
            if layer.bounded and not isinstance(layer, StaticWindowLayer):
                window = StaticWindowLayer(layer.reserve_tokens, layer.min_budget)
                window.cumulative_length = layer.cumulative_length
                held = layer.export_tokens()
                if held is not None:
                    window.load_tokens(*held, capacity=layer.reserve_tokens)
                self.layers[index] = window
        self.camera.enable_static_shapes()
        self.pool = None  # every layer now holds its tokens in a window of its own

    @property
    def needs_scores(self) -> bool:
        """Whether the global blocks must hand their FFN scores to `compress` (``none`` computes no scores)."""
        if not self.compressor.bounded:
            return False
        if self.ranker.reads_previous_layer_scores or self.cache_config.new_frame_keep_ratio < 1:
            return True  # the next layer (or the two-stage pruning, this one) ranks new tokens by these scores
        return not self.compresses_before_attention and not self.ranker.ranks_by_keys

    # -- the step protocol used by the model ----------------------------------------------------------------------

    def check_step(self, pixel_values: torch.Tensor) -> None:
        """Reject frames that do not continue this stream, before any state changes."""
        batch, frames, _, height, width = pixel_values.shape
        if self.num_streams is not None and batch != self.num_streams:
            raise ValueError(
                f"this cache holds {self.num_streams} stream(s) but the frames have batch size {batch}; expected "
                f"batch size {self.num_streams}: the number of streams cannot change mid-stream (start a new cache)"
            )
        if self.frame_size is not None and (height, width) != self.frame_size:
            raise ValueError(
                f"frame size {height}x{width} differs from the stream's first frame; expected "
                f"{self.frame_size[0]}x{self.frame_size[1]} (H x W): every frame of a stream must have the same size"
            )
        if self.cache_config.camera_cache_mode == "reference" and frames != 1:
            raise ValueError(
                f'camera_cache_mode="reference" streams one frame per call (as upstream StreamVGGT), got {frames}'
            )
        check_frames_per_step(self.cache_config, frames)
        if self.prefix_anchors is not None:
            self.prefix_anchors.check_batch(batch)
        if self.frames_seen == 0 and self.compressor.bounded:
            patch = self.config.patch_size
            grid = (height // patch, width // patch)
            tokens_per_frame = self.config.patch_start_idx + grid[0] * grid[1]
            self._check_camera_budget()
            self.budgets.configure(tokens_per_frame, grid)  # raises a configuration error with the numbers
        self._pending_batch, self._pending_image_size = batch, (height, width)

    @property
    def camera_layer_budget(self) -> int:
        if self.cache_config.camera_budget is None:  # scales with the model: a fixed number of frames per cache
            return DEFAULT_CAMERA_FRAMES * self.camera.entries_per_frame
        return self.cache_config.camera_budget // self.camera.num_caches

    def _check_camera_budget(self) -> None:
        entries = self.camera.entries_per_frame
        needed = entries * (1 + self.cache_config.anchor_max + 1)  # frame 0 + anchors + one new frame
        if self.camera_layer_budget < needed:
            raise ValueError(
                f"camera_budget {self.cache_config.camera_budget} over {self.camera.num_caches} camera caches gives "
                f"{self.camera_layer_budget} tokens per cache; at least {needed} are needed (frame 0 + "
                f"{self.cache_config.anchor_max} anchors + one frame, {entries} token(s) each), i.e. camera_budget >= "
                f"{needed * self.camera.num_caches}"
            )

    def begin_step(
        self, num_frames: int, grid_height: int, grid_width: int, patch_start_idx: int, device: torch.device
    ) -> None:
        """Called by the model once per forward, after `check_step` and before the network runs."""
        if self._pending_batch is None:
            raise RuntimeError("StreamVGGTCache.begin_step called before check_step (the model calls both)")
        tokens_per_frame = patch_start_idx + grid_height * grid_width
        self._step_tokens = num_frames * tokens_per_frame
        self.tokens_per_frame = tokens_per_frame  # before the storage is built: per-head layers write identities
        self._previous_layer_scores = None
        self._prefix_length = prefix_length(self.cache_config, self.frames_seen, tokens_per_frame, self.prefix_anchors)
        if self.compressor.bounded:
            if self.frames_seen == 0:
                self._build_bounded_storage(self._step_tokens, num_frames)
            self._step_budgets = self._this_steps_budgets(device)
            self._begin_storage_step(self._step_budgets)
        self.ranker.begin_step(tokens_per_frame, (grid_height, grid_width), patch_start_idx)
        self.statistics.begin_step()
        self.grid_size = (grid_height, grid_width)
        self.patch_start_idx = patch_start_idx
        self._step_frames = num_frames
        frame_indices = torch.arange(self.frames_seen, self.frames_seen + num_frames, device=device)
        self.step_frame_indices = frame_indices
        batch = self._pending_batch
        self._step_meta = TokenMeta.for_new_tokens(batch, frame_indices, tokens_per_frame, device)
        self.camera.begin_step(batch, frame_indices, device)
        self.tokens_per_frame = tokens_per_frame

    def _this_steps_budgets(self, device: torch.device) -> list[int] | torch.Tensor:
        """The allocator's budgets for this step: Python ints, or a device tensor (static shapes, dynamic split).

        Without static shapes the layers need Python budgets; the dynamic split then reads its budgets from the
        device once per step (the only host synchronisation of a step; uniform budgets are Python ints).
        """
        if self.static_shapes:
            self.budgets.prepare(device)  # the same allocator state at every compiled step, resumed or not
        self.budgets.reallocate()
        budget_tensor = self.budgets.budget_tensor
        if self.static_shapes and budget_tensor is not None:
            return budget_tensor
        return self.budgets.budgets

    def _begin_storage_step(self, budgets: list[int] | torch.Tensor) -> None:
        """The storage's own begin: the pool and the layers that size by this step's budgets learn them (static
        windows, whose budgets may live on the device, never size by them)."""
        if isinstance(budgets, torch.Tensor):
            return
        if self.pool is not None:
            self.pool.begin_step(budgets, self._step_tokens, self.budgets.budget, self.budgets.moving)
        for layer, budget in zip(self.layers, budgets):
            layer.begin_step(budget, self._step_tokens)

    def _build_bounded_storage(self, step_tokens: int, frames_per_step: int) -> None:
        """On a bounded stream's first frame: every layer's largest size (the largest budget plus one step) and its
        storage strategy."""
        capacity = reservation(self.budgets.max_layer_budget(), step_tokens)
        self.use_bounded_storage([capacity] * len(self.layers), self.budgets.min_layer_budget())
        self.camera.reserve(self.camera_layer_budget, frames_per_step, self.static_shapes)

    def use_bounded_storage(
        self, reservations: list[int], min_budget: int, pool_members: list[int] | None = None
    ) -> None:
        """Choose the global layers' storage (a new stream's first frame, or a restored session): static windows of
        ``reservations[l]`` slots with static shapes, else segments of one shared pool for the ``pool_members``
        (default all) and growing buffers capped at their reservation for the others."""
        if self.static_shapes:
            self.pool = None
            self.layers[:] = [StaticWindowLayer(capacity, min_budget) for capacity in reservations]
            return
        own = own_buffer_layers(self.cache_config, reservations, min_budget, self.tokens_per_frame or 1)
        if own is not None:  # a per-head or compress-before-attention policy: no pool
            self.pool = None
            self.layers[:] = own
            return
        pool = self.pool = SharedKVPool(len(self.layers))
        members = range(len(self.layers)) if pool_members is None else pool_members
        self.layers[:] = [
            PooledLayer(pool, index, capacity, min_budget) if index in members else GrowingLayer(capacity, min_budget)
            for index, capacity in enumerate(reservations)
        ]
        for index in range(len(self.layers)):
            if index not in members:
                pool.exclude(index)

    def _leave_pool(self, layer_idx: int) -> StreamCacheLayer:
        """The layer's block runs on another device than the pool (a device_map): from its first update on it keeps
        growing buffers of its own, capped at its reservation (the free room it had flows to its neighbours)."""
        layer, pool = self.layers[layer_idx], self.pool
        assert pool is not None
        pool.exclude(layer_idx)
        own = self.layers[layer_idx] = GrowingLayer(layer.reserve_tokens, layer.min_budget)
        return own

    def update(
        self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int, *args: Any, **kwargs: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Append this step's keys/values to global layer ``layer_idx``; returns the keys/values to attend to."""
        if self._step_meta is None:
            raise RuntimeError("StreamVGGTCache.update called outside a step (the model calls begin_step first)")
        # With a device_map each layer lives with its block, so the metadata follows the keys' device.
        meta = self._step_meta.to(key_states.device)
        layer = self.layers[layer_idx]
        if layer.pool is not None and not layer.is_initialized and not layer.pool.accepts(key_states):
            layer = self._leave_pool(layer_idx)
        keys, values = layer.update(key_states, value_states, token_meta=meta, num_frames=self._step_frames)
        if self.compresses_before_attention and self._step_budgets is not None:
            # As the OVGGT and InfiniteVGGT codes: compress with the new frame's keys in, then attend to what is left.
            self._compress_without_ffn_scores(layer_idx, layer, self._step_budgets[layer_idx])
            length = layer.length
            return layer.keys[:, :, :length], layer.values[:, :, :length]
        return keys, values

    def _compress_without_ffn_scores(self, layer_idx: int, layer: StreamCacheLayer, budget: int | torch.Tensor) -> None:
        new_scores = self._previous_layer_scores
        result, budget_score = compress_without_ffn_scores(
            layer, self.compressor, self.ranker, budget, self._prefix_length,
            None if new_scores is None else layer.place_new(new_scores),
        )
        if budget_score is not None:
            self.budgets.observe(layer_idx, budget_score)
        self._record_step(layer_idx, layer, result, budget, float("nan") if budget_score is None else budget_score)

    def token_identities(self, layer_idx: int) -> torch.Tensor:
        """``[B, heads, N]`` int64 ``frame * tokens_per_frame + token`` of every token global layer ``layer_idx``
        stores, in cache order (`docs/cache.md`, "Token identities"); all heads alike with shared selection."""
        return token_identities(self.layers[layer_idx], self.tokens_per_frame, self.num_streams, self.config.num_heads)

    def attention_mask(self, layer_idx: int) -> torch.Tensor | None:
        """The mask (True = attend) of the last `update` of layer ``layer_idx`` over what it returned, or `None`."""
        return self.layers[layer_idx].attention_mask()

    def layer_budget(self, layer_idx: int) -> int | torch.Tensor | None:
        """This step's budget of layer ``layer_idx`` (a device tensor with static shapes and dynamic budgets)."""
        if self._step_budgets is None:
            return None
        return self._step_budgets[layer_idx]

    def compress(self, layer_idx: int, raw_scores: torch.Tensor | None) -> None:
        """Bring layer ``layer_idx`` back within its budget after its block finished (attend, then compress).

        ``raw_scores [B, S*P]`` are the FFN-residual norms of this step's tokens; the `TokenRanker` turns them into
        the new tokens' masses and one ranking of the layer's tokens. Compressor ``"none"`` computes no scores
        (the blocks pass `None`) and the cache grows without bound.
        """
        layer = self.layers[layer_idx]
        budget = self.layer_budget(layer_idx) if self.compressor.bounded else None
        if budget is not None and raw_scores is not None and self.cache_config.new_frame_keep_ratio < 1:
            importance = self.ranker.new_token_scores(layer_idx, raw_scores)  # two stages, by the layer's own scores
            if self.frames_seen > 0:  # as OVGGT: the first frame is stored whole
                importance = keep_top_new_tokens(layer, importance, self.cache_config.new_frame_keep_ratio)
            self._previous_layer_scores = importance  # read by `_compress_without_ffn_scores` at its slots
            self._compress_without_ffn_scores(layer_idx, layer, budget)
            layer.finish_step()
            return
        if budget is not None and self.compresses_before_attention:
            layer.finish_step()  # compressed in `update`, before the block attended
            if raw_scores is not None and self.ranker.reads_previous_layer_scores:
                self._previous_layer_scores = self.ranker.new_token_scores(layer_idx, raw_scores)  # the next layer's
            return
        if budget is not None and (self.ranker.ranks_by_keys or self.compressor.ranks_itself):
            self._compress_without_ffn_scores(layer_idx, layer, budget)
            layer.finish_step()
            return
        if raw_scores is None or budget is None:
            layer.finish_step()
            self._record_step(layer_idx, layer, None, None, float("nan"))
            return
        smoothed = self.ranker.new_token_scores(layer_idx, raw_scores)
        layer.write_new_mass(smoothed.clamp_min(MIN_MASS))
        stored = layer.filled
        over = stored > budget  # a Python bool, or a device bool with static shapes
        if isinstance(over, bool) and not over:
            layer.finish_step()
            self._record_step(layer_idx, layer, None, budget, float("nan"))
            return
        extent = layer.extent
        protected = layer.meta.protected[:, :extent]
        valid = layer.valid_slots()
        new_scores = layer.place_new(smoothed)
        ranking = self.ranker.rank(layer.keys[:, :, :extent], protected, new_scores, layer.new_slots(), valid)
        candidates = ~protected if valid is None else valid & ~protected
        count = candidates.sum()
        total = torch.where(candidates, ranking, 0.0).double().sum()
        mean_score = torch.where(count > 0, total / count.clamp_min(1), 0.0)
        self.budgets.observe(layer_idx, mean_score, over)
        result = self.compressor.compress(layer, ranking, budget)
        layer.finish_step()  # eager: the pool learns where the survivors are, or an own buffer is trimmed
        recorded = mean_score if isinstance(over, bool) else torch.where(over, mean_score, float("nan"))
        self._record_step(layer_idx, layer, result, budget, recorded)

    def _record_step(self, layer_idx: int, layer: StreamCacheLayer, result: TriageResult | None, budget: Any,
                     mean_score: torch.Tensor | float) -> None:
        self.statistics.record(
            layer_idx, layer, result, budget, mean_score, self.tokens_per_frame, self.patch_start_idx, self.grid_size
        )

    @property
    def last_stats(self) -> list[LayerStats]:
        """Per-layer `LayerStats` of the last step (reading them synchronises with the device)."""
        return self.statistics.last_stats

    @property
    def triage_layer(self) -> int | None:
        """Set to a global layer index to record that layer's triage map of the current frame's patches."""
        return self.statistics.triage_layer

    @triage_layer.setter
    def triage_layer(self, layer_idx: int | None) -> None:
        self.statistics.triage_layer = layer_idx

    @property
    def last_triage_map(self) -> torch.Tensor | None:
        """``[B, S, h, w]`` int8 labels (0 retained, 1 merged, 2 evicted, 3 protected) of the last step."""
        return self.statistics.last_triage_map

    # -- protection (dynamic anchors, decided by the streaming loop) ----------------------------------------------

    def protect(self, frames: torch.Tensor, token_mask: torch.Tensor) -> None:
        """Protect, in every layer, the stored tokens of frame ``frames[b]`` whose token index is set in
        ``token_mask [B, P]`` (``frames[b] = -1``: nothing for that stream); camera caches protect the frame's entries.
        """
        for layer in self.layers:
            set_frame_protection(layer, frames, token_mask, True)
        self.camera.set_protection(frames, True)

    def release(self, frames: torch.Tensor) -> None:
        """Make the tokens of frame ``frames[b]`` ordinary candidates again (frame 0 stays protected)."""
        if self.tokens_per_frame is None:
            return  # nothing was stored yet
        full = torch.ones(frames.shape[0], self.tokens_per_frame, dtype=torch.bool, device=frames.device)
        for layer in self.layers:
            set_frame_protection(layer, frames, full, False)
        self.camera.set_protection(frames, False)

    def end_step(self, frames: int) -> None:
        """Called by the model after a successful forward: the stream advances by ``frames`` frames."""
        self.camera.commit()
        if self.compressor.bounded:
            self.camera.compress(self.camera_layer_budget, self._camera_compressor)
        for layer in self.layers:
            layer.end_step()
        if self.pool is not None:
            self.pool.shrink_if_oversized()
        self.ranker.end_step()
        self.frames_seen += frames
        self.num_streams, self.frame_size = self._pending_batch, self._pending_image_size
        self._pending_batch = self._pending_image_size = None
        self._step_meta = None

    # -- introspection --------------------------------------------------------------------------------------------

    def get_seq_length(self, layer_idx: int = 0) -> int:
        return self.layers[layer_idx].cumulative_length

    def stored_tokens(self) -> list[int]:
        """Stored tokens per global layer (what compression bounds)."""
        return [layer.length for layer in self.layers]

    def capacity_tokens(self) -> list[int]:
        """Allocated slots per global layer: its buffer's, or (shared pool) its share — its segment plus the free room
        after it; the shares add up to the pool's capacity."""
        return [layer.capacity for layer in self.layers]

    def memory_bytes(self) -> int:
        """Bytes held by all buffers: global layers (their own buffers, or the shared pool) and camera caches, keys,
        values and metadata."""
        own = sum(layer.memory_bytes() for layer in self.layers if layer.pool is None)
        pooled = self.pool.nbytes() if self.pool is not None else 0
        return own + pooled + self.camera.memory_bytes()

    def reset(self) -> None:
        self.layers[:] = [GrowingLayer() for _ in self.layers]  # the next stream sizes its storage for its own frames
        self.camera.reset()
        if self.prefix_anchors is not None:
            self.prefix_anchors.reset()
        self.pool = None
        self.budgets.reset()
        self.frames_seen = 0
        self.num_streams = None
        self.frame_size = None
        self.tokens_per_frame = None
        self.step_frame_indices = None
        self._step_meta = None
        self._step_budgets = None
        self.statistics.reset()

    # -- beam-search hooks of the `Cache` API (unused by streaming) -------------------------------------------------

    def batch_select_indices(self, indices: torch.Tensor) -> None:
        """Keep the streams ``indices`` of every global layer (the pool's rows once, for all its members)."""
        if self.pool is not None:
            self.pool.select_streams(indices)
        for layer in self.layers:
            if layer.pool is None:
                layer.batch_select_indices(indices)

    def reorder_cache(self, beam_idx: torch.LongTensor) -> None:
        self.batch_select_indices(beam_idx)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(frames_seen={self.frames_seen}, compressor={self.cache_config.compressor!r}, "
            f"stored_tokens={self.stored_tokens()}, memory_bytes={self.memory_bytes()})"
        )


__all__ = ["LayerStats", "StreamVGGTCache"]
