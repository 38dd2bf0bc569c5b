"""`StreamVGGTCache`: the streaming KV cache of StreamVGGT (a transformers `Cache`).

One `StreamCacheLayer` per global block of the aggregator, plus the camera-head caches: in the default ``"exact"``
mode one cache per (refinement iteration, trunk block) so that iteration ``j`` of frame ``t`` sees iteration ``j``
of frames ``0..t`` — exactly the batch frame-causal camera head; in ``"reference"`` mode one cache per trunk block
shared by all iterations, as upstream StreamVGGT's streaming code does. Frame blocks, the backbone and the DPT
heads are per-frame and keep nothing.

Shape symbols: ``B`` streams, ``H`` heads, ``T`` stored tokens of a layer, ``D`` head dim, ``P`` tokens per frame.
"""

from __future__ import annotations

import torch
from transformers.cache_utils import Cache

from dataclasses import dataclass

from .cache_budget import BudgetAllocator
from .cache_layers import StreamCacheLayer, export_layer, import_layer
from .compress_base import COMPRESSORS, PROTECTED, RETAINED, Compressor
from .compress_evict import EvictCompressor
from .compress_hybrid import HybridCompressor
from .compress_merge import MergeCompressor
from .configuration_streamvggt import DEFAULT_CAMERA_FRAMES, StreamCacheConfig, StreamVGGTConfig
from .score_base import MIN_MASS, SCORERS, ScoringContext, hybrid_ranking, key_diversity, smooth_patch_scores
from .score_clces import CLCESScorer
from .score_ffn_norm import FFNNormScorer  # noqa: F401  (registers scorer "ffn"; also ships the file to the Hub)
from .cache_token_meta import TokenMeta


@dataclass
class LayerStats:
    """What compression did to one global layer in the last step (counts summed over the streams).

    Recorded at compression time, i.e. before the streaming loop's anchor decision for the frame: ``retained`` is
    the number of stored unprotected tokens after the step (``retained + protected = stored``); ``merged`` and
    ``evicted`` count the tokens that left the layer in this step.
    """

    layer: int
    retained: int
    merged: int
    evicted: int
    stored: int
    budget: int | None
    mean_score: float
    bytes: int


def build_compressor(cache_config: StreamCacheConfig) -> Compressor:
    """The compressor strategy named by ``cache_config.compressor``, with its parameters."""
    name = cache_config.compressor
    if name == "merge":
        return MergeCompressor(merge_into_protected=cache_config.merge_into_protected)
    if name == "hybrid":
        return HybridCompressor(
            merge_ratio=cache_config.merge_ratio,
            merge=MergeCompressor(merge_into_protected=cache_config.merge_into_protected),
            evict=EvictCompressor(),
        )
    return COMPRESSORS.build(name)


def build_scorer(cache_config: StreamCacheConfig):
    if cache_config.scorer == "clces":
        return CLCESScorer(window=cache_config.clces_window, strength=cache_config.clces_lambda)
    return SCORERS.build(cache_config.scorer)


class StreamCameraCache:
    """KV caches of the camera-head trunk (one token per frame and iteration).

    ``"exact"`` mode keeps ``iterations x trunk_depth`` caches, ``"reference"`` mode ``trunk_depth`` caches shared by
    the iterations. All caches always hold the same number of tokens, so they live in one `StreamCacheLayer` whose
    batch dim is ``num_caches x B`` (cache ``c`` of stream ``b`` is row ``c * B + b``): a step compresses every
    camera cache with one call instead of one per cache. During a step each cache appends its new entries after the
    committed length; `end_step` commits them.
    """

    def __init__(self, trunk_depth: int, iterations: int, mode: str):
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

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int):
        """Append to cache ``layer_idx``; returns its committed + pending entries for this attention call."""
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
        protected = storage.meta.protected[:, :stored]
        diversity = key_diversity(storage.keys[:, :, :stored], ~protected)
        ranking = torch.where(protected, torch.full_like(diversity, float("inf")), diversity)
        compressor.compress(storage, ranking, budget)

    def stored_tokens(self) -> list[int]:
        return [self.storage.length] * self.num_caches

    def memory_bytes(self) -> int:
        return self.storage.memory_bytes()

    def reset(self) -> None:
        self.storage.reset()
        self._pending = [0] * self.num_caches
        self._step_meta = None


class StreamVGGTCache(Cache):
    """Streaming cache of ``B`` independent streams.

    Args:
        config: the model config (number of global blocks, camera head shape).
        cache_config: how the cache is bounded; defaults to ``config.cache_config``.

    Introspection: `frames_seen`, `stored_tokens()` (one count per global layer), `memory_bytes()`, `reset()`.
    ``get_seq_length()`` returns the tokens ever seen (``frames_seen * P``), never the stored count: positions in
    this model never derive from cache lengths (2D RoPE is per frame).
    """

    is_compileable = False

    def __init__(self, config: StreamVGGTConfig, cache_config: StreamCacheConfig | None = None):
        self.config = config
        self.cache_config = cache_config if cache_config is not None else config.cache_config
        super().__init__(layers=[StreamCacheLayer() for _ in range(config.depth)])
        self.camera = StreamCameraCache(
            config.camera_trunk_depth, config.camera_iterations, self.cache_config.camera_cache_mode
        )
        self.compressor = build_compressor(self.cache_config)
        self.scorer = build_scorer(self.cache_config)
        self.budgets = BudgetAllocator(self.cache_config, config.depth)
        self._camera_compressor = EvictCompressor()
        self.frames_seen = 0
        self.num_streams: int | None = None
        self.frame_size: tuple[int, int] | None = None
        self.tokens_per_frame: int | None = None
        self._step_meta: TokenMeta | None = None
        self._scoring_context: ScoringContext | None = None
        #: Streaming point tracker (`track_streaming.StreamingTracker`) once queries were given.
        self.tracker = None
        #: Per-layer `LayerStats` of the last step.
        self.last_stats: list[LayerStats] = []
        #: Set to a global layer index to record that layer's triage map of the current frame's patches.
        self.triage_layer: int | None = None
        #: ``[B, S, h, w]`` int8 labels (0 retained, 1 merged, 2 evicted, 3 protected) of the last step.
        self.last_triage_map: torch.Tensor | None = None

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
            self._check_camera_budget(grid)
            self.budgets.configure(tokens_per_frame, grid)  # raises a configuration error with the numbers
        self._pending_batch, self._pending_image_size = batch, (height, width)

    @property
    def camera_layer_budget(self) -> int:
        if self.cache_config.camera_budget is None:  # scales with the model: a fixed number of frames per cache
            return DEFAULT_CAMERA_FRAMES * self.camera.entries_per_frame
        return self.cache_config.camera_budget // self.camera.num_caches

    def _check_camera_budget(self, grid: tuple[int, int]) -> None:
        entries = self.camera.entries_per_frame
        needed = entries * (1 + self.cache_config.anchor_max + 1)  # frame 0 + anchors + one new frame
        if self.camera_layer_budget < needed:
            raise ValueError(
                f"camera_budget {self.cache_config.camera_budget} over {self.camera.num_caches} camera caches gives "
                f"{self.camera_layer_budget} tokens per cache; at least {needed} are needed (frame 0 + "
                f"{self.cache_config.anchor_max} anchors + one frame, {entries} token(s) each), i.e. camera_budget >= "
                f"{needed * self.camera.num_caches}"
            )

    def begin_step(self, frame_indices: torch.Tensor, grid_height: int, grid_width: int, patch_start_idx: int) -> None:
        """Called by the aggregator once per forward, before the first global block."""
        if self.compressor.bounded:
            self.budgets.reallocate()
        self._scoring_context = ScoringContext(layer_idx=0, tokens_per_frame=patch_start_idx + grid_height * grid_width)
        self.last_stats = []
        self.last_triage_map = None
        self.grid_size = (grid_height, grid_width)
        self.patch_start_idx = patch_start_idx
        tokens_per_frame = patch_start_idx + grid_height * grid_width
        batch = self._pending_batch
        self._step_meta = TokenMeta.for_new_tokens(batch, frame_indices, tokens_per_frame, frame_indices.device)
        self.camera.begin_step(batch, frame_indices, frame_indices.device)
        self.tokens_per_frame = tokens_per_frame

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int, *args, **kwargs):
        """Append this step's keys/values to global layer ``layer_idx``; returns stored + new for attention."""
        # With a device_map each layer lives with its block, so the metadata follows the keys' device.
        return self.layers[layer_idx].update(key_states, value_states, token_meta=self._step_meta.to(key_states.device))

    def stored_length(self, layer_idx: int) -> int:
        return self.layers[layer_idx].length

    def compress(self, layer_idx: int, raw_scores: torch.Tensor) -> None:
        """Bring layer ``layer_idx`` back within its budget after its block finished (attend, then compress).

        ``raw_scores [B, S*P]`` are the FFN-residual norms of this step's tokens. With compressor ``"none"`` the
        cache grows without bound (the scores still become the tokens' masses).
        """
        config = self.cache_config
        layer = self.layers[layer_idx]
        batch, num_new = raw_scores.shape
        tokens_per_frame = self.tokens_per_frame
        context = self._scoring_context
        context.layer_idx = layer_idx
        raw = raw_scores.float().view(batch, num_new // tokens_per_frame, tokens_per_frame)
        enhanced = self.scorer.enhance(raw, context)
        smoothed = smooth_patch_scores(enhanced, self.grid_size, self.patch_start_idx, config.spatial_alpha)
        smoothed = smoothed.reshape(batch, num_new)
        stored = layer.length
        first_new = stored - num_new
        layer.meta.mass[:, first_new:stored] = smoothed.clamp_min(MIN_MASS)

        budget = self.budgets.layer_budget(layer_idx) if self.compressor.bounded else None
        result = None
        mean_score = float("nan")
        if budget is not None and stored > budget:
            protected = layer.meta.protected[:, :stored]
            is_new = torch.arange(stored, device=protected.device) >= first_new
            is_new = is_new.unsqueeze(0).expand(batch, -1)
            diversity = key_diversity(layer.keys[:, :, :stored], ~is_new & ~protected)
            new_scores = torch.zeros(batch, stored, dtype=smoothed.dtype, device=smoothed.device)
            new_scores[:, first_new:] = smoothed
            ranking = hybrid_ranking(new_scores, diversity, is_new, protected, config.hybrid_beta)
            candidate_scores = ranking[~protected]
            mean_score = float(candidate_scores.mean()) if candidate_scores.numel() else 0.0
            self.budgets.observe(layer_idx, mean_score)
            result = self.compressor.compress(layer, ranking, budget)
        self._record(layer_idx, layer, result, budget, mean_score, first_new, stored)

    def _record(self, layer_idx, layer, result, budget, mean_score, first_new, stored) -> None:
        # `retained` counts every stored unprotected token after the step (so retained + protected = stored);
        # `merged` / `evicted` count what left the layer in this step.
        retained = int((~layer.meta.protected[:, : layer.length]).sum())
        if result is None:
            labels = torch.where(layer.meta.protected[:, first_new:stored], PROTECTED, RETAINED).to(torch.int8)
            counts = (retained, 0, 0)
        else:
            labels = result.labels[:, first_new:stored]
            counts = (retained, int(result.merged.sum()), int(result.evicted.sum()))
        self.last_stats.append(
            LayerStats(layer_idx, *counts, stored=layer.length, budget=budget, mean_score=mean_score,
                       bytes=layer.memory_bytes())
        )
        if self.triage_layer == layer_idx:
            batch = labels.shape[0]
            patches = labels.view(batch, -1, self.tokens_per_frame)[..., self.patch_start_idx :]
            self.last_triage_map = patches.reshape(batch, -1, *self.grid_size)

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
        self._scoring_context = None
        self.frames_seen += frames
        self.num_streams, self.frame_size = self._pending_batch, self._pending_image_size
        self._step_meta = None

    # -- introspection --------------------------------------------------------------------------------------------

    def get_seq_length(self, layer_idx: int = 0) -> int:
        return self.layers[layer_idx].cumulative_length

    def stored_tokens(self) -> list[int]:
        """Stored tokens per global layer (what compression bounds)."""
        return [layer.length for layer in self.layers]

    def memory_bytes(self) -> int:
        """Bytes held by all buffers: global layers and camera caches, keys, values and metadata."""
        return sum(layer.memory_bytes() for layer in self.layers) + self.camera.memory_bytes()

    def reset(self) -> None:
        for layer in self.layers:
            layer.reset()
        self.camera.reset()
        self.tracker = None
        self.budgets.reset()
        self.frames_seen = 0
        self.num_streams = None
        self.frame_size = None
        self.tokens_per_frame = None
        self._step_meta = None
        self.last_stats = []
        self.last_triage_map = None

    # -- persistence (used by StreamVGGTSession) ----------------------------------------------------------------

    _SCALARS = ("frames_seen", "num_streams", "frame_size", "tokens_per_frame")

    def export_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        tensors, metadata = {}, {name: getattr(self, name) for name in self._SCALARS}
        metadata["budgets"] = self.budgets.state()
        metadata["layers"] = []
        for index, layer in enumerate(self.layers):
            layer_tensors, layer_meta = export_layer(layer, f"global.{index}")
            tensors.update(layer_tensors)
            metadata["layers"].append(layer_meta)
        camera_tensors, metadata["camera"] = export_layer(self.camera.storage, "camera")
        tensors.update(camera_tensors)
        return tensors, metadata

    @classmethod
    def from_state(
        cls, config: StreamVGGTConfig, cache_config: StreamCacheConfig, tensors: dict, metadata: dict, device
    ) -> "StreamVGGTCache":
        cache = cls(config, cache_config)
        if len(metadata["layers"]) != len(cache.layers):
            raise ValueError("the saved session does not match this model (different number of cache layers)")
        for name in cls._SCALARS:
            value = metadata[name]
            setattr(cache, name, tuple(value) if isinstance(value, list) else value)
        cache.budgets.load_state(metadata["budgets"])
        for index, (layer, layer_meta) in enumerate(zip(cache.layers, metadata["layers"])):
            import_layer(layer, f"global.{index}", tensors, layer_meta, device)
        import_layer(cache.camera.storage, "camera", tensors, metadata["camera"], device)
        return cache

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(frames_seen={self.frames_seen}, compressor={self.cache_config.compressor!r}, "
            f"stored_tokens={self.stored_tokens()}, memory_bytes={self.memory_bytes()})"
        )


def _set_protection(layer: StreamCacheLayer, frames: torch.Tensor, token_mask: torch.Tensor, value: bool) -> None:
    if not layer.is_initialized or layer.length == 0:
        return
    stored = layer.length
    meta = layer.meta
    frames = frames.to(meta.frame.device)
    token_mask = token_mask.to(meta.frame.device)
    in_frame = meta.frame[:, :stored] == frames.unsqueeze(1)
    selected = in_frame & token_mask.gather(1, meta.token[:, :stored].clamp_max(token_mask.shape[1] - 1))
    selected &= meta.frame[:, :stored] != 0  # frame 0 is protected forever
    meta.protected[:, :stored] = torch.where(selected, value, meta.protected[:, :stored])


__all__ = ["LayerStats", "StreamCameraCache", "StreamVGGTCache", "build_compressor", "build_scorer"]
