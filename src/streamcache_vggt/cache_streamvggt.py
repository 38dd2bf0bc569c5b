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

from .cache_layers import StreamCacheLayer, export_layer, import_layer
from .configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig
from .token_meta import TokenMeta


class StreamCameraCache:
    """KV caches of the camera-head trunk (one token per frame per cache)."""

    def __init__(self, trunk_depth: int, iterations: int, mode: str):
        self.mode = mode
        self.trunk_depth = trunk_depth
        self.iterations = iterations
        num_layers = trunk_depth * iterations if mode == "exact" else trunk_depth
        self.layers = [StreamCacheLayer() for _ in range(num_layers)]
        self._step_meta: TokenMeta | None = None

    def layer_index(self, iteration: int, block: int) -> int:
        return iteration * self.trunk_depth + block if self.mode == "exact" else block

    def stored_length(self, layer_idx: int) -> int:
        return self.layers[layer_idx].length

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int):
        meta = self._step_meta.to(key_states.device)
        return self.layers[layer_idx].update(key_states, value_states, token_meta=meta)

    def begin_step(self, batch: int, frame_indices: torch.Tensor, device: torch.device) -> None:
        self._step_meta = TokenMeta.for_new_tokens(batch, frame_indices, 1, device)

    def stored_tokens(self) -> list[int]:
        return [layer.length for layer in self.layers]

    def memory_bytes(self) -> int:
        return sum(layer.memory_bytes() for layer in self.layers)

    def reset(self) -> None:
        for layer in self.layers:
            layer.reset()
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
        self.frames_seen = 0
        self.num_streams: int | None = None
        self.frame_size: tuple[int, int] | None = None
        self.tokens_per_frame: int | None = None
        self._step_meta: TokenMeta | None = None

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
        self._pending_batch, self._pending_image_size = batch, (height, width)

    def begin_step(self, frame_indices: torch.Tensor, grid_height: int, grid_width: int, patch_start_idx: int) -> None:
        """Called by the aggregator once per forward, before the first global block."""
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

    def compress(self, layer_idx: int, scores: torch.Tensor | None) -> None:
        """Bring layer ``layer_idx`` back within its budget after its block finished (attend, then compress).

        With compressor ``"none"`` the cache grows without bound.
        """
        if self.cache_config.compressor == "none":
            return
        raise NotImplementedError(f"compressor {self.cache_config.compressor!r} is not available in this build")

    def end_step(self, frames: int) -> None:
        """Called by the model after a successful forward: the stream advances by ``frames`` frames."""
        self.frames_seen += frames
        self.num_streams, self.frame_size = self._pending_batch, self._pending_image_size
        self._step_meta = None
        self.camera._step_meta = None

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
        self.frames_seen = 0
        self.num_streams = None
        self.frame_size = None
        self.tokens_per_frame = None
        self._step_meta = None

    # -- persistence (used by StreamVGGTSession) ----------------------------------------------------------------

    _SCALARS = ("frames_seen", "num_streams", "frame_size", "tokens_per_frame")

    def export_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        tensors, metadata = {}, {name: getattr(self, name) for name in self._SCALARS}
        metadata["layers"], metadata["camera_layers"] = [], []
        for index, layer in enumerate(self.layers):
            layer_tensors, layer_meta = export_layer(layer, f"global.{index}")
            tensors.update(layer_tensors)
            metadata["layers"].append(layer_meta)
        for index, layer in enumerate(self.camera.layers):
            layer_tensors, layer_meta = export_layer(layer, f"camera.{index}")
            tensors.update(layer_tensors)
            metadata["camera_layers"].append(layer_meta)
        return tensors, metadata

    @classmethod
    def from_state(
        cls, config: StreamVGGTConfig, cache_config: StreamCacheConfig, tensors: dict, metadata: dict, device
    ) -> "StreamVGGTCache":
        cache = cls(config, cache_config)
        if len(metadata["layers"]) != len(cache.layers) or len(metadata["camera_layers"]) != len(cache.camera.layers):
            raise ValueError("the saved session does not match this model (different number of cache layers)")
        for name in cls._SCALARS:
            value = metadata[name]
            setattr(cache, name, tuple(value) if isinstance(value, list) else value)
        for index, (layer, layer_meta) in enumerate(zip(cache.layers, metadata["layers"])):
            import_layer(layer, f"global.{index}", tensors, layer_meta, device)
        for index, (layer, layer_meta) in enumerate(zip(cache.camera.layers, metadata["camera_layers"])):
            import_layer(layer, f"camera.{index}", tensors, layer_meta, device)
        return cache

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(frames_seen={self.frames_seen}, compressor={self.cache_config.compressor!r}, "
            f"stored_tokens={self.stored_tokens()}, memory_bytes={self.memory_bytes()})"
        )


__all__ = ["StreamCameraCache", "StreamVGGTCache"]
