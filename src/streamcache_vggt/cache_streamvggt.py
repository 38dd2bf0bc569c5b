"""`StreamVGGTCache`: the streaming KV cache of StreamVGGT (a transformers `Cache`).

One `StreamCacheLayer` per global block of the aggregator, plus the camera-head caches: in the default ``"exact"``
mode one cache per (refinement iteration, trunk block) so that iteration ``j`` of frame ``t`` sees iteration ``j``
of frames ``0..t`` — exactly the batch frame-causal camera head; in ``"reference"`` mode one cache per trunk block
shared by all iterations, as upstream StreamVGGT's streaming code does. Frame blocks, the backbone and the DPT
heads are per-frame and keep nothing.

Shape symbols: ``B`` streams, ``H`` heads, ``T`` stored tokens of a layer, ``D`` head dim, ``P`` tokens per frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from transformers.cache_utils import Cache

from .cache_budget import BUDGET_ALLOCATORS, BudgetAllocator
from .cache_camera import StreamCameraCache
from .cache_layers import StreamCacheLayer, export_layer, import_layer
from .cache_policies import COMPRESSORS
from .cache_token_meta import TokenMeta
from .compress_base import PROTECTED, RETAINED, Compressor, TriageResult
from .compress_evict import EvictCompressor
from .configuration_streamvggt import DEFAULT_CAMERA_FRAMES, StreamCacheConfig, StreamVGGTConfig
from .score_base import MIN_MASS
from .score_ranking import TokenRanker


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


class StreamVGGTCache(Cache):
    """Streaming cache of ``B`` independent streams.

    Args:
        config (`StreamVGGTConfig`): the model config (number of global blocks, camera head shape).
        cache_config (`StreamCacheConfig`, *optional*): how the cache is bounded; defaults to ``config.cache_config``.
            Its policies (compressor, scorer, budget allocation) are built by name from their registries.

    Introspection: `frames_seen`, `stored_tokens()` (one count per global layer), `memory_bytes()`, `reset()`.
    ``get_seq_length()`` returns the tokens ever seen (``frames_seen * P``), never the stored count: positions in
    this model never derive from cache lengths (2D RoPE is per frame). Per-stream state that is not KV storage
    (anchors, streaming tracks) lives on the `StreamVGGTSession`.
    """

    is_compileable = False
    layers: list[StreamCacheLayer]  # type: ignore[assignment]  # transformers types them as its layer mixins

    def __init__(self, config: StreamVGGTConfig, cache_config: StreamCacheConfig | None = None):
        self.config = config
        resolved = cache_config if cache_config is not None else config.cache_config
        if resolved is None or isinstance(resolved, dict):
            resolved = StreamCacheConfig.from_options(resolved or {})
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
        self._camera_compressor = EvictCompressor()
        self.frames_seen = 0
        self.num_streams: int | None = None
        self.frame_size: tuple[int, int] | None = None
        self.tokens_per_frame: int | None = None
        self.grid_size: tuple[int, int] = (0, 0)
        self.patch_start_idx = 0
        self._pending_batch: int | None = None
        self._pending_image_size: tuple[int, int] | None = None
        self._step_meta: TokenMeta | None = None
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

    def begin_step(self, frame_indices: torch.Tensor, grid_height: int, grid_width: int, patch_start_idx: int) -> None:
        """Called by the aggregator once per forward, before the first global block."""
        if self._pending_batch is None:
            raise RuntimeError("StreamVGGTCache.begin_step called before check_step (the model calls both)")
        if self.compressor.bounded:
            self.budgets.reallocate()
        tokens_per_frame = patch_start_idx + grid_height * grid_width
        self.ranker.begin_step(tokens_per_frame, (grid_height, grid_width), patch_start_idx)
        self.last_stats = []
        self.last_triage_map = None
        self.grid_size = (grid_height, grid_width)
        self.patch_start_idx = patch_start_idx
        batch = self._pending_batch
        self._step_meta = TokenMeta.for_new_tokens(batch, frame_indices, tokens_per_frame, frame_indices.device)
        self.camera.begin_step(batch, frame_indices, frame_indices.device)
        self.tokens_per_frame = tokens_per_frame

    def update(
        self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int, *args: Any, **kwargs: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Append this step's keys/values to global layer ``layer_idx``; returns stored + new for attention."""
        if self._step_meta is None:
            raise RuntimeError("StreamVGGTCache.update called outside a step (the aggregator calls begin_step first)")
        # With a device_map each layer lives with its block, so the metadata follows the keys' device.
        return self.layers[layer_idx].update(key_states, value_states, token_meta=self._step_meta.to(key_states.device))

    def stored_length(self, layer_idx: int) -> int:
        return self.layers[layer_idx].length

    def compress(self, layer_idx: int, raw_scores: torch.Tensor) -> None:
        """Bring layer ``layer_idx`` back within its budget after its block finished (attend, then compress).

        ``raw_scores [B, S*P]`` are the FFN-residual norms of this step's tokens; the `TokenRanker` turns them into
        the new tokens' masses and one ranking of the layer's tokens. With compressor ``"none"`` the cache grows
        without bound (the scores still become the tokens' masses).
        """
        layer = self.layers[layer_idx]
        num_new = raw_scores.shape[1]
        smoothed = self.ranker.new_token_scores(layer_idx, raw_scores)
        stored = layer.length
        first_new = stored - num_new
        layer.meta.mass[:, first_new:stored] = smoothed.clamp_min(MIN_MASS)

        budget = self.budgets.layer_budget(layer_idx) if self.compressor.bounded else None
        result = None
        mean_score = float("nan")
        if budget is not None and stored > budget:
            protected = layer.meta.protected[:, :stored]
            ranking = self.ranker.rank(layer.keys[:, :, :stored], protected, smoothed, first_new)
            candidate_scores = ranking[~protected]
            mean_score = float(candidate_scores.mean()) if candidate_scores.numel() else 0.0
            self.budgets.observe(layer_idx, mean_score)
            result = self.compressor.compress(layer, ranking, budget)
        self._record(layer_idx, layer, result, budget, mean_score, first_new, stored)

    def _record(
        self,
        layer_idx: int,
        layer: StreamCacheLayer,
        result: TriageResult | None,
        budget: int | None,
        mean_score: float,
        first_new: int,
        stored: int,
    ) -> None:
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
        if self.triage_layer == layer_idx and self.tokens_per_frame is not None:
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

    def memory_bytes(self) -> int:
        """Bytes held by all buffers: global layers and camera caches, keys, values and metadata."""
        return sum(layer.memory_bytes() for layer in self.layers) + self.camera.memory_bytes()

    def reset(self) -> None:
        for layer in self.layers:
            layer.reset()
        self.camera.reset()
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


__all__ = ["LayerStats", "StreamVGGTCache"]
