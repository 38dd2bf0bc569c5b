"""`StreamVGGTCache`: the streaming KV cache of StreamVGGT (a transformers `Cache`).

One `StreamCacheLayer` per global block of the aggregator, plus the camera-head caches (`cache_camera`): in the
default ``"exact"`` mode one cache per (refinement iteration, trunk block) so that iteration ``j`` of frame ``t``
sees iteration ``j`` of frames ``0..t`` — exactly the batch frame-causal camera head; in ``"reference"`` mode one
cache per trunk block shared by all iterations, as upstream StreamVGGT's streaming code does. Frame blocks, the
backbone and the DPT heads are per-frame and keep nothing.

A bounded eager cache keeps its global layers in one `SharedKVPool` (budget + one step of room shared by all layers,
grown as the stream fills: `cache_pool`); with ``static_shapes=True`` (`torch.compile`) every layer has its own
buffer, allocated once on the first frame at its largest capacity (largest budget plus one step), its counts and
statistics stay on the device until someone reads them (`last_stats`, `stored_tokens()`) and no shape of a step
depends on the frame index.

Shape symbols: ``B`` streams, ``H`` heads, ``T`` stored tokens of a layer, ``D`` head dim, ``P`` tokens per frame.
"""

from __future__ import annotations

from typing import Any

import torch
from transformers.cache_utils import Cache

from .cache_budget import BUDGET_ALLOCATORS, MOVING_SLACK_DIVISOR, BudgetAllocator, capacity_slacks
from .cache_camera import StreamCameraCache
from .cache_layers import StreamCacheLayer
from .cache_persistence import export_cache_state, restore_cache_state
from .cache_policies import COMPRESSORS, check_policy_names
from .cache_pool import SharedKVPool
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
        super().__init__(layers=[StreamCacheLayer() for _ in range(config.depth)])
        self.camera = StreamCameraCache(
            config.camera_trunk_depth, config.camera_iterations, self.cache_config.camera_cache_mode
        )
        self.compressor: Compressor = COMPRESSORS.from_cache_config(self.cache_config.compressor, self.cache_config)
        self.ranker = TokenRanker.from_cache_config(self.cache_config)
        self.budgets: BudgetAllocator = BUDGET_ALLOCATORS.from_cache_config(
            self.cache_config.budget_allocation, self.cache_config, config.depth
        )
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
        #: What the last step did (`last_stats`, the triage map of `triage_layer`): `cache_statistics.py`.
        self.statistics = StepStatistics()

    def enable_static_shapes(self) -> None:
        """Switch to static shapes (`torch.compile`); a cache that already holds frames keeps its tokens and
        capacities (its stored counts move to the device)."""
        self.static_shapes = True
        for layer in [*self.layers, self.camera.storage]:
            layer.enable_static_shapes()
        self.pool = None  # every layer now holds its tokens in buffers of its own

    @property
    def needs_scores(self) -> bool:
        """Whether the global blocks must hand their FFN scores to `compress` (``none`` computes no scores)."""
        return self.compressor.bounded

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
        if self.compressor.bounded:
            if self.frames_seen == 0:
                self._reserve(num_frames * tokens_per_frame, num_frames)
            if self.static_shapes:
                self.budgets.prepare(device)  # the same allocator state at every compiled step, resumed or not
            self.budgets.reallocate()
            # Without static shapes the layers need Python budgets; the dynamic split then reads its budgets from
            # the device once per step (the only host synchronisation of a step; uniform budgets are Python ints).
            budget_tensor = self.budgets.budget_tensor
            static = self.static_shapes and budget_tensor is not None
            python_budgets = None if static else self.budgets.budgets
            self._step_budgets = budget_tensor if python_budgets is None else python_budgets
            step_tokens = num_frames * tokens_per_frame
            if self.pool is not None and python_budgets is not None:
                self.pool.begin_step(python_budgets, step_tokens, self.budgets.budget, self.budgets.moving)
                for layer, budget in zip(self.layers, python_budgets):
                    if layer.pool is None:  # it left the pool (its block runs on another device): its own buffers
                        target = budget + step_tokens
                        layer.bound_capacity(target, target // MOVING_SLACK_DIVISOR)
            elif python_budgets is not None and not self.static_shapes:
                # Layers with buffers of their own (a session saved before the shared pool): they grow toward
                # their budgets and are trimmed when they fall.
                targets = [budget + step_tokens for budget in python_budgets]
                capacities = [layer.capacity for layer in self.layers]
                slacks = capacity_slacks(self.budgets, targets, capacities, step_tokens)
                for layer, target, slack in zip(self.layers, targets, slacks):
                    layer.bound_capacity(target, slack)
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

    def _reserve(self, step_tokens: int, frames_per_step: int) -> None:
        """Set every bounded buffer's largest size: the largest budget plus one step (allocated by the first update
        with static shapes; approached by growth in eager mode)."""
        capacity = self.budgets.max_layer_budget() + step_tokens
        minimum = self.budgets.min_layer_budget()
        for layer in self.layers:
            layer.reserve(capacity, minimum, self.static_shapes)
        if not self.static_shapes:
            self.pool = SharedKVPool(len(self.layers))
            for index, layer in enumerate(self.layers):
                layer.attach_pool(self.pool, index)
        self.camera.reserve(self.camera_layer_budget, frames_per_step, self.static_shapes)

    def update(
        self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int, *args: Any, **kwargs: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Append this step's keys/values to global layer ``layer_idx``; returns the keys/values to attend to."""
        if self._step_meta is None:
            raise RuntimeError("StreamVGGTCache.update called outside a step (the model calls begin_step first)")
        # With a device_map each layer lives with its block, so the metadata follows the keys' device.
        meta = self._step_meta.to(key_states.device)
        return self.layers[layer_idx].update(key_states, value_states, token_meta=meta, num_frames=self._step_frames)

    def attention_mask(self, layer_idx: int) -> torch.Tensor | None:
        """The mask (True = attend) of the last `update` of layer ``layer_idx`` over what it returned, or `None`."""
        return self.layers[layer_idx].attention_mask()

    def stored_length(self, layer_idx: int) -> int:
        return self.layers[layer_idx].length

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
            _set_protection(layer, frames, token_mask, True)
        repeats = self.camera.num_caches
        camera_mask = torch.ones(token_mask.shape[0] * repeats, 1, dtype=torch.bool, device=token_mask.device)
        _set_protection(self.camera.storage, frames.repeat(repeats), camera_mask, True)

    def release(self, frames: torch.Tensor) -> None:
        """Make the tokens of frame ``frames[b]`` ordinary candidates again (frame 0 stays protected)."""
        if self.tokens_per_frame is None:
            return  # nothing was stored yet
        full = torch.ones(frames.shape[0], self.tokens_per_frame, dtype=torch.bool, device=frames.device)
        for layer in self.layers:
            _set_protection(layer, frames, full, False)
        repeats = self.camera.num_caches
        _set_protection(self.camera.storage, frames.repeat(repeats), full[:, :1].repeat(repeats, 1), False)

    def end_step(self, frames: int) -> None:
        """Called by the model after a successful forward: the stream advances by ``frames`` frames."""
        self.camera.commit()
        if self.compressor.bounded:
            self.camera.compress(self.camera_layer_budget, self._camera_compressor)
        for layer in self.layers:
            if layer.count is not None:  # static shapes: the host counter is kept here, outside the compiled step
                layer.cumulative_length += layer._step_tokens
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
        for layer in self.layers:
            layer.reset()
            layer.reserve_tokens = 0  # the next stream sizes its buffers for its own frames
        self.camera.reset()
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

    # -- persistence (used by StreamVGGTSession): cache_persistence.py ---------------------------------------------

    def export_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        """The cache as tensors and JSON metadata (`cache_persistence.export_cache_state`)."""
        return export_cache_state(self)

    @classmethod
    def from_state(
        cls,
        config: StreamVGGTConfig,
        cache_config: StreamCacheConfig,
        tensors: dict[str, torch.Tensor],
        metadata: dict,
        device: torch.device,
    ) -> "StreamVGGTCache":
        """A cache restored from `export_state`'s output on ``device`` (`cache_persistence.restore_cache_state`)."""
        return restore_cache_state(cls(config, cache_config), tensors, metadata, device)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(frames_seen={self.frames_seen}, compressor={self.cache_config.compressor!r}, "
            f"stored_tokens={self.stored_tokens()}, memory_bytes={self.memory_bytes()})"
        )


def _set_protection(layer: StreamCacheLayer, frames: torch.Tensor, token_mask: torch.Tensor, value: bool) -> None:
    """Set the protected flag of the slots holding frame ``frames[b]``'s tokens selected by ``token_mask [B, P]``.

    Works on the layer's whole extent without reading its count: a flag set on an unfilled slot is overwritten when
    the slot is written again.
    """
    if not layer.is_initialized:
        return
    for meta in layer.meta_pieces():  # one view, or two for a pooled segment wrapping around the pool's end
        frames = frames.to(meta.frame.device)
        token_mask = token_mask.to(meta.frame.device)
        in_frame = meta.frame == frames.unsqueeze(1)
        selected = in_frame & token_mask.gather(1, meta.token.long().clamp_max(token_mask.shape[1] - 1))
        selected &= meta.frame != 0  # frame 0 is protected forever
        meta.protected.copy_(torch.where(selected, value, meta.protected))


__all__ = ["LayerStats", "StreamVGGTCache"]
