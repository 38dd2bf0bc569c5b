"""Saving and restoring a `StreamVGGTCache` (for `StreamVGGTSession.save` / `load`): tensors plus JSON metadata.

Every global layer and the camera caches are exported with `cache_layers.export_layer` under a name prefix
(``global.<index>``, ``camera``); the metadata holds the stream's scalars and the budget allocator's state.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from .cache_layers import export_layer, import_layer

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
    for index, (layer, layer_meta) in enumerate(zip(cache.layers, metadata["layers"])):
        import_layer(layer, f"global.{index}", tensors, layer_meta, device)
    import_layer(cache.camera.storage, "camera", tensors, metadata["camera"], device)
    return cache


__all__ = ["CACHE_SCALARS", "export_cache_state", "restore_cache_state"]
