"""The storage interface of one streaming cache layer; the strategies that implement it live in their own files.

A layer stores keys ``[B, H, C, D]`` (after k-norm and RoPE), values, and a `TokenMeta` per slot (the tokens'
identities: frame, token index, mass, merged count, protection). A step of a layer is always the same five calls,
whatever the storage (`docs/cache.md`, "Storage"):

1. `begin_step` — this step's budget (bounded layers that size their buffers from it);
2. `update` — the new tokens are written after the stored ones; it returns the keys/values to attend over (and
   `attention_mask` says which of them each query sees);
3. the block attends; the compressor reads ``keys`` / ``meta`` over the layer's `extent` and calls `keep_slots`;
4. `finish_step` — the storage settles (a pooled layer hands its survivors back to the pool, an own buffer trims);
5. `end_step` — after the whole model step (host counters a compiled step cannot keep).

Three strategies, chosen once by `StreamVGGTCache` (when its bounded storage is built on the first frame, when a
layer's block runs on another device than the shared pool, or when the cache switches to static shapes):

* `GrowingLayer` (`cache_layer_growing.py`): buffers of its own that grow by amortised growth — unbounded layers,
  the camera caches, a global layer kept out of the pool by device placement;
* `PooledLayer` (`cache_layer_pooled.py`): a thin view of the layer's segment of the `SharedKVPool` (eager bounded
  global layers);
* `StaticWindowLayer` (`cache_layer_static.py`): one window allocated once at its largest size, the stored count on
  the device (static shapes, for `torch.compile`).

The step's new tokens are described by where they start (`_step_start`) and how many there are: a Python int in
eager storage (the helpers below), a device tensor with static shapes (`StaticWindowLayer` overrides them). The
compressors see only `compress_base.CompressibleLayer` (keys, values, meta, `keep_slots` with a ``keep [B, extent]``
mask): a per-head selection (issue 29) is a mask of another shape and a strategy's `keep_slots`, not a new branch.
Persistence goes through `export_tokens` / `load_tokens` (and the pool's own `layout` / `restore`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from transformers.cache_utils import DynamicLayer

from .cache_token_meta import TokenMeta
from .model_masks import frame_causal_mask

if TYPE_CHECKING:
    from .cache_pool import SharedKVPool


def compute_dtype(tensor: torch.Tensor) -> torch.dtype:
    """The dtype attention computes in for ``tensor``'s device: the autocast dtype if autocast is on, else its own.

    Keys and values are stored in it: the global blocks under ``--dtype bfloat16`` keep half the bytes.
    """
    device_type = tensor.device.type
    try:
        if torch.is_autocast_enabled(device_type):
            return torch.get_autocast_dtype(device_type)
    except RuntimeError:  # a device type autocast does not know (e.g. "meta")
        pass
    return tensor.dtype


class StreamCacheLayer(DynamicLayer):
    """The storage interface of one layer (see the module docstring for the step and the strategies).

    Args:
        reserve_tokens (`int`, defaults to 0): the most slots the layer can need in a step (largest budget plus one
            step, `cache_sizing.reservation`); 0 for an unbounded layer.
        min_budget (`int`, defaults to 0): the smallest budget the layer can be given (bounds the static-shape
            compaction's window).
    """

    is_croppable = False  # eviction and merging cannot be undone
    is_compileable = False
    #: The shared pool holding this layer's tokens (`PooledLayer` only).
    pool: SharedKVPool | None = None

    def __init__(self, reserve_tokens: int = 0, min_budget: int = 0):
        self._keys = self._values = torch.empty(0)
        self._meta = TokenMeta.empty(0, 0, "cpu")
        super().__init__()
        self.reserve_tokens = reserve_tokens
        self.min_budget = min_budget
        self.cumulative_length = 0
        self.dtype = torch.float32
        self._step_start: int | torch.Tensor = 0
        self._step_tokens = 0
        self._step_frames = 1

    @property
    def bounded(self) -> bool:
        return self.reserve_tokens > 0

    # -- what the layer holds (own buffers by default; `PooledLayer` reads its pool) -------------------------------

    @property
    def keys(self) -> torch.Tensor:
        return self._keys

    @keys.setter
    def keys(self, value: torch.Tensor | None) -> None:
        self._keys = value if value is not None else torch.empty(0)

    @property
    def values(self) -> torch.Tensor:
        return self._values

    @values.setter
    def values(self, value: torch.Tensor | None) -> None:
        self._values = value if value is not None else torch.empty(0)

    @property
    def meta(self) -> TokenMeta:
        return self._meta

    @meta.setter
    def meta(self, value: TokenMeta) -> None:
        self._meta = value

    @property
    def capacity(self) -> int:
        """Allocated slots."""
        raise NotImplementedError

    @property
    def length(self) -> int:
        """Stored tokens (a Python int; with static shapes this reads the device count)."""
        raise NotImplementedError

    @property
    def filled(self) -> int | torch.Tensor:
        """Stored tokens as the step sees them (a Python int, or the device count with static shapes)."""
        raise NotImplementedError

    @property
    def extent(self) -> int:
        """Slots a step's attention and compression span."""
        raise NotImplementedError

    def memory_bytes(self) -> int:
        """Bytes the layer's own buffers hold (allocated capacity, not only the filled part)."""
        if not self.is_initialized:
            return 0
        return (
            self.keys.numel() * self.keys.element_size()
            + self.values.numel() * self.values.element_size()
            + self.meta.nbytes()
        )

    def allocate(
        self, batch: int, heads: int, head_dim: int, capacity: int, like: torch.Tensor, dtype: torch.dtype | None = None
    ) -> None:
        """Zero-filled own buffers of ``capacity`` slots on ``like``'s device, in ``dtype`` (default: ``like``'s)."""
        self.device, self.dtype = like.device, dtype if dtype is not None else like.dtype
        self.keys = torch.zeros(batch, heads, capacity, head_dim, dtype=self.dtype, device=like.device)
        self.values = torch.zeros(batch, heads, capacity, head_dim, dtype=self.dtype, device=like.device)
        self.meta = TokenMeta.empty(batch, capacity, like.device)
        self.is_initialized = True

    def bytes_per_slot(self) -> int:
        """Bytes one slot of one stream holds: its key and value (all heads) plus its metadata."""
        if not self.is_initialized:
            return 0
        keys = self.keys
        return 2 * keys.shape[1] * keys.shape[3] * keys.element_size() + TokenMeta.bytes_per_slot()

    # -- a step ---------------------------------------------------------------------------------------------------

    def begin_step(self, budget: int, step_tokens: int) -> None:
        """This step's budget and new tokens (before `update`); storage that does not size by them ignores them."""

    def update(
        self,
        key_states: torch.Tensor,
        value_states: torch.Tensor,
        token_meta: TokenMeta | None = None,
        num_frames: int = 1,
        **kwargs: object,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Append ``[B, H, n, D]`` new keys/values (``num_frames`` frames of ``n / num_frames`` tokens) and their
        metadata; return the keys/values to attend to."""
        raise NotImplementedError

    def keep_slots(
        self, keep: torch.Tensor, new_count: int | torch.Tensor | None = None, max_movers: int | None = None
    ) -> None:
        """Keep the slots where ``keep [B, extent]`` is True (``new_count`` per stream), compacting in place; at most
        the tokens that left move (``max_movers``: a Python bound on them)."""
        raise NotImplementedError

    def finish_step(self) -> None:
        """After the layer's compression (or when nothing had to leave)."""

    def end_step(self) -> None:
        """After the whole model step."""

    def _record_step(self, start: int | torch.Tensor, new_tokens: int, num_frames: int) -> None:
        self._step_start, self._step_tokens, self._step_frames = start, new_tokens, num_frames

    def keep_new_tokens(self, count: int) -> None:
        """After a compaction kept ``count`` of the step's new tokens, in order, where the step started."""
        self._step_tokens = count

    # -- the step's new tokens (eager: they are the slots [start, start + n), known on the host) -------------------

    def attention_mask(self) -> torch.Tensor | None:
        """Boolean mask (True = attend) of the last update's queries over the returned keys, or `None` for all:
        frame-causal among the step's own frames."""
        per_frame = self._step_tokens // max(self._step_frames, 1)
        assert isinstance(self._step_start, int)
        return frame_causal_mask(self._step_frames, per_frame, self._step_start, self.keys.device)

    def valid_slots(self) -> torch.Tensor | None:
        """``[1, extent]`` bool of the filled slots, or `None` when the extent is exactly the filled slots."""
        return None

    def new_slots(self) -> torch.Tensor:
        """``[1, extent]`` bool: the slots written by the last update."""
        slots = torch.arange(self.extent, device=self.keys.device)
        start = self._step_start
        return ((slots >= start) & (slots < start + self._step_tokens)).unsqueeze(0)

    def place_new(self, values: torch.Tensor) -> torch.Tensor:
        """``[B, extent]``: ``values [B, n]`` of the last update's tokens at their slots, zeros elsewhere."""
        placed = values.new_zeros(values.shape[0], self.extent)
        start = int(self._step_start)
        placed[:, start : start + values.shape[1]] = values
        return placed

    def write_new_mass(self, mass: torch.Tensor) -> None:
        """Set the masses ``[B, n]`` of the last update's tokens."""
        start = int(self._step_start)
        self.meta.mass[:, start : start + mass.shape[1]] = mass

    def new_token_labels(self, labels: torch.Tensor) -> torch.Tensor:
        """The columns of ``labels [B, extent]`` that belong to the last update's tokens, ``[B, n]``."""
        start = int(self._step_start)
        return labels[:, start : start + self._step_tokens]

    def max_out(self, budget: int | torch.Tensor) -> int:
        """A Python bound on the tokens that can leave in one compression to ``budget``."""
        return max(0, self.length - int(budget))

    def meta_pieces(self) -> list[TokenMeta]:
        """Views of the stored tokens' metadata for in-place updates between steps (anchor protection)."""
        extent = self.extent
        return [TokenMeta(**{name: tensor[:, :extent] for name, tensor in self.meta.items()})]

    # -- persistence and strategy switches ------------------------------------------------------------------------

    def export_tokens(self) -> tuple[torch.Tensor, torch.Tensor, TokenMeta] | None:
        """The stored tokens' keys, values and metadata in stored order (views or copies), `None` before the first
        update."""
        if not self.is_initialized:
            return None
        length = self.length
        meta = TokenMeta(**{name: tensor[:, :length] for name, tensor in self.meta.items()})
        return self.keys[:, :, :length], self.values[:, :, :length], meta

    def load_tokens(self, keys: torch.Tensor, values: torch.Tensor, meta: TokenMeta, capacity: int) -> None:
        """Hold exactly these stored tokens (keys ``[B, H, n, D]``, values, metadata ``[B, n]``) with ``capacity``
        slots where the strategy has buffers of its own (a restored session, a switch to static shapes)."""
        raise NotImplementedError

    def stored_keys(self) -> torch.Tensor | None:
        """``[B, H, length, D]`` keys of the stored tokens (`None` before the first update)."""
        held = self.export_tokens()
        return held[0] if held is not None else None

    def stored_values(self) -> torch.Tensor | None:
        held = self.export_tokens()
        return held[1] if held is not None else None

    # -- transformers' layer API ----------------------------------------------------------------------------------

    def lazy_initialization(self, key_states: torch.Tensor, value_states: torch.Tensor) -> None:
        raise NotImplementedError("a streaming cache layer allocates in its own update")

    def get_seq_length(self) -> int:
        """Tokens ever seen by this layer (not the stored count; see `length`)."""
        return self.cumulative_length

    def get_mask_sizes(self, query_length: int) -> tuple[int, int]:
        return self.extent + query_length, 0

    def get_max_length(self) -> int:
        return self.reserve_tokens if self.bounded else -1

    def crop(self, max_length: int) -> None:
        raise NotImplementedError("StreamCacheLayer cannot be cropped: compressed tokens cannot be restored")


def move_into_holes(
    layer: StreamCacheLayer, window: torch.Tensor, movers: torch.Tensor, holes: torch.Tensor, hole_offset: int,
    extent: int,
) -> None:
    """The k-th mover of ``window [B, W]`` (where ``movers`` is set) moves into the k-th hole (``holes [B, n]``
    covers slots ``hole_offset ..``): the first slot where the running hole count reaches k. Slots of the window
    that do not move are written onto themselves. The compaction every strategy's `keep_slots` is made of."""
    destination = hole_offset + torch.searchsorted(holes.cumsum(1), movers.cumsum(1), side="left")
    destination = torch.where(movers, destination.clamp_max(extent - 1), window)
    streams = torch.arange(window.shape[0], device=window.device).unsqueeze(1)
    keys, values = layer.keys, layer.values  # one read each (pooled: the working buffers)
    keys[streams, :, destination] = keys[streams, :, window]
    values[streams, :, destination] = values[streams, :, window]
    layer.meta.move(streams, destination, window)


def set_frame_protection(
    layer: StreamCacheLayer, frames: torch.Tensor, token_mask: torch.Tensor, value: bool
) -> None:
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


__all__ = ["StreamCacheLayer", "compute_dtype", "move_into_holes", "set_frame_protection"]
