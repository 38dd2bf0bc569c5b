"""Storage of one streaming cache layer: preallocated keys/values plus per-token metadata.

A layer holds the compressor strategy it was configured with (policies are not layer subclasses). ``update``
writes the new tokens into the tail of the buffers and returns the filled prefix for this step's attention;
``compress`` then shrinks the stored set back to the layer's budget in place ("attend, then compress",
`docs/cache.md`). Buffers grow geometrically, so no frame ever copies the whole cache; ``reserve_tokens``
preallocates a known capacity on first use instead.
"""

from __future__ import annotations

import torch
from transformers.cache_utils import DynamicLayer

from .cache_token_meta import TokenMeta


class StreamCacheLayer(DynamicLayer):
    """Keys ``[B, H, T, D]`` (after k-norm and RoPE), values, and `TokenMeta` for one attention layer.

    Args:
        reserve_tokens (`int`, defaults to 0): capacity to allocate on the first `update`; the buffers are at least
            twice the first step's tokens and double when they run out.

    Only the first `length` slots are meaningful; `is_initialized` says whether buffers exist at all.
    """

    is_croppable = False  # eviction and merging cannot be undone
    is_compileable = False
    keys: torch.Tensor
    values: torch.Tensor
    meta: TokenMeta

    def __init__(self, reserve_tokens: int = 0):
        super().__init__()
        self.reserve_tokens = reserve_tokens
        self.length = 0
        self.cumulative_length = 0
        self._drop_buffers()

    def _drop_buffers(self) -> None:
        self.keys = self.values = torch.empty(0)
        self.meta = TokenMeta.empty(0, 0, torch.device("cpu"))
        self.is_initialized = False

    # -- storage --------------------------------------------------------------------------------------------------

    def lazy_initialization(self, key_states: torch.Tensor, value_states: torch.Tensor) -> None:
        batch, heads, new_tokens, head_dim = key_states.shape
        self.allocate(batch, heads, head_dim, max(self.reserve_tokens, 2 * new_tokens), key_states)

    def allocate(self, batch: int, heads: int, head_dim: int, capacity: int, like: torch.Tensor) -> None:
        """Allocate empty buffers with the device and dtype of ``like``."""
        self.device, self.dtype = like.device, like.dtype
        self.keys = like.new_empty(batch, heads, capacity, head_dim)
        self.values = like.new_empty(batch, heads, capacity, head_dim)
        self.meta = TokenMeta.empty(batch, capacity, like.device)
        self.is_initialized = True

    @property
    def capacity(self) -> int:
        return self.keys.shape[2] if self.is_initialized else 0

    def ensure_capacity(self, needed: int) -> None:
        if needed <= self.capacity:
            return
        capacity = max(needed, 2 * self.capacity)
        for name in ("keys", "values"):
            old = getattr(self, name)
            new = old.new_empty(old.shape[0], old.shape[1], capacity, old.shape[3])
            new[:, :, : self.length] = old[:, :, : self.length]
            setattr(self, name, new)
        self.meta = self.meta.grown(capacity, self.length)

    def update(
        self, key_states: torch.Tensor, value_states: torch.Tensor, token_meta: TokenMeta | None = None, **kwargs
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Append ``[B, H, n, D]`` new keys/values and return all stored + new ones for this step's attention."""
        if not self.is_initialized:
            self.lazy_initialization(key_states, value_states)
        new_tokens = key_states.shape[2]
        self.ensure_capacity(self.length + new_tokens)
        end = self.length + new_tokens
        self.keys[:, :, self.length : end] = key_states
        self.values[:, :, self.length : end] = value_states
        if token_meta is None:
            raise ValueError("StreamCacheLayer.update needs the new tokens' metadata (use StreamVGGTCache.update)")
        self.meta.write(self.length, token_meta)
        self.length = end
        self.cumulative_length += new_tokens
        return self.keys[:, :, :end], self.values[:, :, :end]

    def keep_slots(self, keep: torch.Tensor) -> None:
        """Keep the slots where ``keep [B, length]`` is True (same count per stream), compacting in place.

        Survivors beyond the new length move into the freed slots before it, so a step moves at most as many
        tokens as it dropped (about one frame), never the whole cache.
        """
        kept = int(keep[0].sum())
        # Per stream, the holes before `kept` and the survivors after it are equally many, so the i-th hole and
        # the i-th mover of the flattened (stream-major) lists belong to the same stream.
        holes = (~keep[:, :kept]).nonzero()
        movers = keep[:, kept:].nonzero()
        if holes.numel():
            streams, destination, source = holes[:, 0], holes[:, 1], movers[:, 1] + kept
            self.keys[streams, :, destination] = self.keys[streams, :, source]
            self.values[streams, :, destination] = self.values[streams, :, source]
            self.meta.move(streams, destination, source)
        self.length = kept

    # -- introspection ----------------------------------------------------------------------------------------------

    def get_seq_length(self) -> int:
        """Tokens ever seen by this layer (not the stored count; see `stored_tokens`)."""
        return self.cumulative_length

    def get_mask_sizes(self, query_length: int) -> tuple[int, int]:
        return self.length + query_length, 0

    def get_max_length(self) -> int:
        return -1

    @property
    def stored_tokens(self) -> int:
        return self.length

    def stored_keys(self) -> torch.Tensor | None:
        return self.keys[:, :, : self.length] if self.is_initialized else None

    def stored_values(self) -> torch.Tensor | None:
        return self.values[:, :, : self.length] if self.is_initialized else None

    def memory_bytes(self) -> int:
        """Bytes held by this layer's buffers (allocated capacity, not only the filled part)."""
        if not self.is_initialized:
            return 0
        return (
            self.keys.numel() * self.keys.element_size()
            + self.values.numel() * self.values.element_size()
            + self.meta.nbytes()
        )

    def reset(self) -> None:
        self._drop_buffers()
        self.length = 0
        self.cumulative_length = 0

    def batch_select_indices(self, indices: torch.Tensor) -> None:
        if self.is_initialized:
            self.keys, self.values = self.keys[indices], self.values[indices]
            for name, tensor in self.meta.items():
                setattr(self.meta, name, tensor[indices])

    def reorder_cache(self, beam_idx: torch.LongTensor) -> None:
        self.batch_select_indices(beam_idx)

    def crop(self, max_length: int) -> None:
        raise NotImplementedError("StreamCacheLayer cannot be cropped: compressed tokens cannot be restored")


def export_layer(layer: StreamCacheLayer, prefix: str) -> tuple[dict[str, torch.Tensor], dict]:
    """Tensors (filled part only) and metadata of a layer, for saving a session."""
    meta = {"length": layer.length, "cumulative_length": layer.cumulative_length, "capacity": layer.capacity}
    if not layer.is_initialized:
        return {}, meta
    tensors = {
        f"{prefix}.keys": layer.keys[:, :, : layer.length].contiguous().cpu(),
        f"{prefix}.values": layer.values[:, :, : layer.length].contiguous().cpu(),
    }
    for name, tensor in layer.meta.items():
        tensors[f"{prefix}.meta.{name}"] = tensor[:, : layer.length].contiguous().cpu()
    return tensors, meta


def import_layer(
    layer: StreamCacheLayer, prefix: str, tensors: dict[str, torch.Tensor], meta: dict, device: torch.device
) -> None:
    """Restore a layer saved by `export_layer` with the same capacity (so resumed attention is bit-identical)."""
    layer.length, layer.cumulative_length = meta["length"], meta["cumulative_length"]
    if f"{prefix}.keys" not in tensors:
        return
    keys, values = tensors[f"{prefix}.keys"].to(device), tensors[f"{prefix}.values"].to(device)
    capacity = meta["capacity"]
    layer.lazy_initialization(keys[:, :, :0], values[:, :, :0])
    batch, heads, _, head_dim = keys.shape
    layer.keys = keys.new_empty(batch, heads, capacity, head_dim)
    layer.values = values.new_empty(batch, heads, capacity, values.shape[-1])
    layer.keys[:, :, : layer.length] = keys
    layer.values[:, :, : layer.length] = values
    layer.meta = TokenMeta.empty(batch, capacity, device)
    for name, tensor in layer.meta.items():
        tensor[:, : layer.length] = tensors[f"{prefix}.meta.{name}"].to(device)


__all__ = ["StreamCacheLayer", "export_layer", "import_layer"]
