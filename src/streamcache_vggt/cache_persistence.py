"""Saving and restoring a `StreamVGGTCache` (for `StreamVGGTSession.save` / `load`): tensors plus JSON metadata.

Everything goes through the storage's public surface. Each global layer and the camera storage save their *stored
tokens* (`StreamCacheLayer.export_tokens`: keys, values, metadata) under a name prefix (``global.<index>``,
``camera``) with their counter and sizes; the metadata also holds the stream's scalars and the budget allocator's
state; a per-head layer (`PerHeadLayer`) saves its heads' token identities too (``global.<index>.head_identity``,
session format 3), as do OVGGT's per-block camera caches (``camera.<block>``). An eager bounded cache's shared pool
saves its layout (`SharedKVPool.layout`: capacity, where each segment starts, its members) and is restored slot for
slot, so a resumed stream places, detours and repacks exactly as the uninterrupted one (`docs/cache.md`, "Sessions",
gives the measurement behind keeping the layout). A restored cache chooses its layers' storage as a new one does
(`StreamVGGTCache.use_bounded_storage`). `session_checks` has checked every number of the metadata against the model,
the budget and the tensors before this module allocates anything.
"""

from __future__ import annotations

from typing import Any

import torch

from .cache_camera_per_layer import PerLayerCameraCache
from .cache_layer_per_head import PerHeadLayer
from .cache_layers import StreamCacheLayer
from .cache_streamvggt import StreamVGGTCache
from .cache_token_meta import META_FIELDS, TokenMeta
from .configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig
from .session_checks import HEAD_IDENTITY

#: The stream's scalar state, saved in the metadata.
CACHE_SCALARS = ("frames_seen", "num_streams", "frame_size", "tokens_per_frame")

Tokens = tuple[torch.Tensor, torch.Tensor, TokenMeta]


def export_cache_state(cache: StreamVGGTCache) -> tuple[dict[str, torch.Tensor], dict]:
    """``(tensors, metadata)`` of ``cache``: every layer's stored tokens, the stream's scalars and the budgets."""
    tensors: dict[str, torch.Tensor] = {}
    metadata: dict[str, Any] = {name: getattr(cache, name) for name in CACHE_SCALARS}
    metadata["budgets"] = cache.budgets.state()
    metadata["layers"] = []
    for index, layer in enumerate(cache.layers):
        layer_tensors, layer_meta = _export_layer(layer, f"global.{index}")
        tensors.update(layer_tensors)
        metadata["layers"].append(layer_meta)
    if cache.pool is not None and cache.pool.is_allocated:
        metadata["pool"] = cache.pool.layout()
    camera_tensors, metadata["camera"] = _export_camera(cache.camera)
    tensors.update(camera_tensors)
    return tensors, metadata


def _export_camera(camera: Any) -> tuple[dict[str, torch.Tensor], dict]:
    """The camera caches: one storage (``camera``), or OVGGT's per-block caches (`PerLayerCameraCache`), each a
    per-head layer of its own length under ``camera.<block>``, with their budget allocator's state."""
    if not isinstance(camera, PerLayerCameraCache):
        return _export_layer(camera.storage, "camera")
    tensors: dict[str, torch.Tensor] = {}
    blocks = []
    for index, layer in enumerate(camera.layers):
        block_tensors, block_meta = _export_layer(layer, f"camera.{index}")
        tensors.update(block_tensors)
        blocks.append(block_meta)
    return tensors, {"blocks": blocks, "budgets": camera.budgets.state()}


def restore_cache_state(
    config: StreamVGGTConfig,
    cache_config: StreamCacheConfig,
    tensors: dict[str, torch.Tensor],
    metadata: dict,
    device: torch.device,
) -> StreamVGGTCache:
    """A new eager cache on ``device`` holding the saved state (checked by `session_checks` before)."""
    cache = StreamVGGTCache(config, cache_config)
    layers = metadata["layers"]
    if len(layers) != len(cache.layers):
        raise ValueError("the saved session does not match this model (different number of cache layers)")
    for name in CACHE_SCALARS:
        value = metadata[name]
        setattr(cache, name, tuple(value) if isinstance(value, list) else value)
    cache.budgets.load_state(metadata["budgets"])
    held = [_saved_tokens(tensors, f"global.{index}", device) for index in range(len(layers))]
    if cache.compressor.bounded and any(layer["reserve_tokens"] for layer in layers):
        layout = metadata.get("pool")
        members = None if layout is None else list(layout["members"])
        cache.use_bounded_storage([layer["reserve_tokens"] for layer in layers], layers[0]["min_budget"], members)
    pool = cache.pool
    pooled = [tokens for layer, tokens in zip(cache.layers, held) if layer.pool is not None and tokens is not None]
    if pool is not None and pooled:
        lengths = [tokens[0].shape[2] if tokens is not None else 0 for tokens in held]
        pool.prepare_restore(metadata.get("pool"), lengths, pooled[0][0])
    for index, (layer, layer_meta, tokens) in enumerate(zip(cache.layers, layers, held)):
        _import_layer(layer, layer_meta, tokens, tensors.get(f"global.{index}.{HEAD_IDENTITY}"))
    camera = metadata["camera"]
    if isinstance(cache.camera, PerLayerCameraCache):
        _restore_camera_blocks(cache.camera, camera, tensors, device, cache.frames_seen)
        return cache
    if cache.compressor.bounded and camera["reserve_tokens"]:
        cache.camera.use_storage(camera["reserve_tokens"], camera["min_budget"], static_shapes=False)
    _import_layer(cache.camera.storage, camera, _saved_tokens(tensors, "camera", device))
    return cache


def _restore_camera_blocks(
    camera: PerLayerCameraCache, saved: dict, tensors: dict[str, torch.Tensor], device: torch.device, frames: int
) -> None:
    """OVGGT's per-block camera caches: the reservation the first frame made, the budgets' state, every block's
    entries and their heads' identities."""
    camera.frames_seen = frames
    if any(block["reserve_tokens"] for block in saved["blocks"]):
        camera.reserve(0, 1, static_shapes=False)  # what the stream's first frame reserved (checked equal)
        camera.budgets.load_state(saved["budgets"])
    for index, (layer, block) in enumerate(zip(camera.layers, saved["blocks"])):
        prefix = f"camera.{index}"
        _import_layer(layer, block, _saved_tokens(tensors, prefix, device), tensors.get(f"{prefix}.{HEAD_IDENTITY}"))


def _export_layer(layer: StreamCacheLayer, prefix: str) -> tuple[dict[str, torch.Tensor], dict]:
    """Tensors (the stored tokens only) and metadata of a layer."""
    meta = {
        "length": layer.length,
        "cumulative_length": layer.cumulative_length,
        "capacity": layer.capacity,
        "reserve_tokens": layer.reserve_tokens,
        "min_budget": layer.min_budget,
    }
    held = layer.export_tokens()
    if held is None:
        return {}, meta
    keys, values, token_meta = held
    tensors = {f"{prefix}.keys": keys.contiguous().cpu(), f"{prefix}.values": values.contiguous().cpu()}
    for name, tensor in token_meta.items():
        tensors[f"{prefix}.meta.{name}"] = tensor.contiguous().cpu()
    if isinstance(layer, PerHeadLayer):  # each head holds its own tokens: the rows (head 0's) do not say which
        tensors[f"{prefix}.{HEAD_IDENTITY}"] = layer.token_identities().contiguous().cpu()
    return tensors, meta


def _saved_tokens(tensors: dict[str, torch.Tensor], prefix: str, device: torch.device) -> Tokens | None:
    if f"{prefix}.keys" not in tensors:
        return None
    meta = TokenMeta(**{name: tensors[f"{prefix}.meta.{name}"].to(device) for name in META_FIELDS})
    return tensors[f"{prefix}.keys"].to(device), tensors[f"{prefix}.values"].to(device), meta


def _import_layer(
    layer: StreamCacheLayer, meta: dict, tokens: Tokens | None, head_identity: torch.Tensor | None = None
) -> None:
    """A layer's counter and stored tokens, with its saved capacity (so resumed growth is the uninterrupted one's);
    a per-head layer's heads' identities with them (`session_checks` checked they are there exactly for those)."""
    layer.cumulative_length = meta["cumulative_length"]
    if tokens is None:
        return
    if isinstance(layer, PerHeadLayer):
        layer.load_tokens(*tokens, capacity=meta["capacity"], head_identity=head_identity)
    else:
        layer.load_tokens(*tokens, capacity=meta["capacity"])


__all__ = ["CACHE_SCALARS", "export_cache_state", "restore_cache_state"]
