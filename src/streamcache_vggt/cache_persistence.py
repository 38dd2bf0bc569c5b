"""Saving and restoring a `StreamVGGTCache` (for `StreamVGGTSession.save` / `load`): tensors plus JSON metadata.

Every global layer and the camera caches are exported with `cache_layers.export_layer` under a name prefix
(``global.<index>``, ``camera``); the metadata holds the stream's scalars and the budget allocator's state. An eager
bounded cache's shared pool (`cache_pool`) is saved as its layout — capacity and where each layer's segment
starts — and restored slot for slot, so a resumed stream places, detours and repacks exactly as the uninterrupted one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from .cache_layers import StreamCacheLayer
from .cache_pool import SharedKVPool
from .cache_token_meta import META_FIELDS, TokenMeta

if TYPE_CHECKING:
    from .cache_streamvggt import StreamVGGTCache

#: The stream's scalar state, saved in the metadata.
CACHE_SCALARS = ("frames_seen", "num_streams", "frame_size", "tokens_per_frame")


def export_cache_state(cache: StreamVGGTCache) -> tuple[dict[str, torch.Tensor], dict]:
    """``(tensors, metadata)`` of ``cache``: every layer's buffers, the stream's scalars and the budgets' state."""
    tensors: dict[str, torch.Tensor] = {}
    metadata: dict[str, Any] = {name: getattr(cache, name) for name in CACHE_SCALARS}
    metadata["budgets"] = cache.budgets.state()
    metadata["layers"] = []
    for index, layer in enumerate(cache.layers):
        layer_tensors, layer_meta = export_layer(layer, f"global.{index}")
        tensors.update(layer_tensors)
        metadata["layers"].append(layer_meta)
    if cache.pool is not None and cache.pool.is_allocated:
        pool = cache.pool
        metadata["pool"] = {"capacity": pool.capacity, "starts": list(pool.starts), "members": list(pool.members)}
    camera_tensors, metadata["camera"] = export_layer(cache.camera.storage, "camera")
    tensors.update(camera_tensors)
    return tensors, metadata


def restore_cache_state(
    cache: StreamVGGTCache, tensors: dict[str, torch.Tensor], metadata: dict, device: torch.device
) -> StreamVGGTCache:
    """Fill the new, empty ``cache`` with the saved state on ``device``; returns it."""
    if len(metadata["layers"]) != len(cache.layers):
        raise ValueError("the saved session does not match this model (different number of cache layers)")
    for name in CACHE_SCALARS:
        value = metadata[name]
        setattr(cache, name, tuple(value) if isinstance(value, list) else value)
    cache.budgets.load_state(metadata["budgets"])
    pool_layout = metadata.get("pool")
    members = range(len(cache.layers))
    if pool_layout is not None:
        cache.pool = SharedKVPool(len(cache.layers))
        members = pool_layout.get("members", members)
        for index in range(len(cache.layers)):
            if index not in members:  # it kept buffers of its own (its block ran on another device)
                cache.pool.exclude(index)
    for index, (layer, layer_meta) in enumerate(zip(cache.layers, metadata["layers"])):
        if cache.pool is not None and pool_layout is not None and index in members:
            layer.attach_pool(cache.pool, index)
            import_pooled_layer(layer, f"global.{index}", tensors, layer_meta, device, pool_layout)
        else:
            import_layer(layer, f"global.{index}", tensors, layer_meta, device)
    import_layer(cache.camera.storage, "camera", tensors, metadata["camera"], device)
    return cache


def export_layer(layer: StreamCacheLayer, prefix: str) -> tuple[dict[str, torch.Tensor], dict]:
    """Tensors (filled part only) and metadata of a layer, for saving a session."""
    length = layer.length
    meta = {
        "length": length,
        "cumulative_length": layer.cumulative_length,
        "capacity": layer.capacity,
        "reserve_tokens": layer.reserve_tokens,
        "min_budget": layer.min_budget,
    }
    if not layer.is_initialized:
        return {}, meta
    tensors = {
        f"{prefix}.keys": layer.keys[:, :, :length].contiguous().cpu(),
        f"{prefix}.values": layer.values[:, :, :length].contiguous().cpu(),
    }
    for name, tensor in layer.meta.items():
        tensors[f"{prefix}.meta.{name}"] = tensor[:, :length].contiguous().cpu()
    return tensors, meta


def _restore_scalars(layer: StreamCacheLayer, meta: dict) -> None:
    """The layer's bounds and token counter, as `export_layer` saved them."""
    layer.reserve_tokens = meta.get("reserve_tokens", 0)
    layer.min_budget = meta.get("min_budget", 0)
    layer.cumulative_length = meta["cumulative_length"]


def import_layer(
    layer: StreamCacheLayer, prefix: str, tensors: dict[str, torch.Tensor], meta: dict, device: torch.device
) -> None:
    """Restore a layer saved by `export_layer` with the same capacity (so resumed attention is bit-identical)."""
    _restore_scalars(layer, meta)
    if f"{prefix}.keys" not in tensors:
        layer._length = meta["length"]
        return
    keys, values = tensors[f"{prefix}.keys"].to(device), tensors[f"{prefix}.values"].to(device)
    batch, heads, _, head_dim = keys.shape
    layer.allocate(batch, heads, head_dim, meta["capacity"], keys)
    layer.length = meta["length"]
    layer.keys[:, :, : meta["length"]] = keys
    layer.values[:, :, : meta["length"]] = values
    for name, tensor in layer.meta.items():
        tensor[:, : meta["length"]] = tensors[f"{prefix}.meta.{name}"].to(device)


def import_pooled_layer(
    layer: StreamCacheLayer, prefix: str, tensors: dict[str, torch.Tensor], meta: dict, device: torch.device,
    pool_layout: dict,
) -> None:
    """Restore a pooled layer saved by `export_layer` into its pool (allocated by the first layer restored, with the
    saved capacity) at its saved start slot."""
    pool = layer.pool
    assert pool is not None
    _restore_scalars(layer, meta)
    if f"{prefix}.keys" not in tensors:
        return
    keys, values = tensors[f"{prefix}.keys"].to(device), tensors[f"{prefix}.values"].to(device)
    if not pool.is_allocated:
        batch, heads, _, head_dim = keys.shape
        pool.allocate(batch, heads, head_dim, int(pool_layout["capacity"]), device, keys.dtype)
    stored = TokenMeta(**{name: tensors[f"{prefix}.meta.{name}"].to(device) for name in META_FIELDS})
    pool.write(layer.pool_index, int(pool_layout["starts"][layer.pool_index]), keys, values, stored)
    layer.device, layer.dtype = keys.device, keys.dtype
    layer.is_initialized = True
    layer._length = keys.shape[2]


__all__ = [
    "CACHE_SCALARS",
    "export_cache_state",
    "export_layer",
    "import_layer",
    "import_pooled_layer",
    "restore_cache_state",
]
