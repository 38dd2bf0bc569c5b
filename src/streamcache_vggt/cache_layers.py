"""Storage of one streaming cache layer: keys/values plus per-token metadata in buffers that grow as needed.

A step writes its new tokens after the stored ones, the block attends, and the compressor then shrinks the stored
set back to the layer's budget in place ("attend, then compress", `docs/cache.md`): survivors beyond the new count
move into the freed slots before it, so a step moves at most the tokens that left (about one frame), never the whole
cache.

How much is allocated (issue 21: memory is what is stored):

* **unbounded** (``reserve_tokens == 0``, ``compressor="none"``): a full buffer grows to
  ``needed + needed // 10 + growth_step`` slots (`grown_capacity`), so it never holds more than 1.1x its tokens plus
  one step, and each token is copied about ten times in its life (amortised, never a copy per frame);
* **bounded, eager, global layers** (the cache attaches a `cache_pool.SharedKVPool`): the layers' tokens are
  segments of one pool holding budget + *one* step + a little slack for all layers together, grown as the stream
  fills; a step attends over a view ``[stored | new]`` of the pool and the compressor keeps the survivors at the
  *end* of it (suffix compaction), which hands the freed slots to the next layer (`cache_pool`);
* **bounded, eager, own buffers** (``reserve_tokens > 0`` without a pool: the camera caches, or a session saved
  before the pool): the same growth as an unbounded buffer, capped at the layer's *limit* — its budget + one step
  plus the slack the cache allows (`bound_capacity`); after a compression a layer holding more than its limit is
  reallocated to it (`trim`);
* **bounded, static shapes** (``static_shapes=True``, for `torch.compile`): allocated once, on the first update, at
  ``reserve_tokens`` — the layer's largest possible budget plus one step — since no shape may change later. Its
  stored count lives on the device (`count`), new tokens are written with ``index_copy_`` at device positions, and
  attention and compression always span the whole capacity with a validity mask. Without static shapes the count
  is a Python int (`length`) and attention spans exactly the filled prefix.

Every size decision reads Python ints only (lengths, budgets), so growing adds no host synchronisation.

Keys and values are stored in the compute dtype: the autocast dtype when the first update runs under autocast (the
global blocks under ``--dtype bfloat16``: half the bytes), otherwise the dtype of the keys.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from transformers.cache_utils import DynamicLayer

from .cache_token_meta import TokenMeta
from .model_masks import frame_causal_mask

if TYPE_CHECKING:
    from .cache_pool import SharedKVPool

#: Growth of a full buffer: 10 % of what it must hold, plus one step (issue 21: within 1.10x of the stored tokens).
GROWTH_DIVISOR = 10
#: The smallest growth step (the camera caches add one entry per frame: do not regrow every other frame).
MIN_GROWTH_STEP = 16


def grown_capacity(needed: int, step: int) -> int:
    """Slots a full buffer grows to when it must hold ``needed``: ``needed + needed // 10 + max(step, 16)``."""
    return needed + needed // GROWTH_DIVISOR + max(step, MIN_GROWTH_STEP)


def compute_dtype(tensor: torch.Tensor) -> torch.dtype:
    """The dtype attention computes in for ``tensor``'s device: the autocast dtype if autocast is on, else its own."""
    device_type = tensor.device.type
    try:
        if torch.is_autocast_enabled(device_type):
            return torch.get_autocast_dtype(device_type)
    except RuntimeError:  # a device type autocast does not know (e.g. "meta")
        pass
    return tensor.dtype


class StreamCacheLayer(DynamicLayer):
    """Keys ``[B, H, C, D]`` (after k-norm and RoPE), values, and `TokenMeta` for one attention layer.

    Args:
        reserve_tokens (`int`, defaults to 0): the largest capacity of a bounded layer (the cache sets it to the
            largest budget plus one step of tokens): allocated at once with static shapes, approached by growth
            otherwise; 0 for an unbounded layer, whose buffers grow by `grown_capacity` without a cap.
        static_shapes (`bool`, defaults to `False`): keep the stored count on the device and let attention and
            compression span the whole capacity with a validity mask (bounded layers; for `torch.compile`).
        min_budget (`int`, defaults to 0): the smallest budget the layer can be given (bounds the per-step work of
            the static-shape compaction).

    The filled slots are ``[0, length)``; `is_initialized` says whether buffers exist at all.
    """

    is_croppable = False  # eviction and merging cannot be undone
    is_compileable = False

    def __init__(self, reserve_tokens: int = 0, static_shapes: bool = False, min_budget: int = 0):
        #: The shared pool holding this layer's tokens (eager bounded global layers), and the layer's index in it.
        self.pool: SharedKVPool | None = None
        self.pool_index = 0
        self._keys = self._values = torch.empty(0)
        self._meta = TokenMeta.empty(0, 0, "cpu")
        super().__init__()
        self.reserve_tokens = reserve_tokens
        self.static_shapes = static_shapes
        self.min_budget = min_budget
        self._length = 0
        self.cumulative_length = 0
        #: Static shapes: the number of filled slots, a 0-dim int64 tensor on the layer's device.
        self.count: torch.Tensor | None = None
        self._step_start: int | torch.Tensor = 0
        self._step_tokens = 0
        self._step_frames = 1
        #: Eager bounded layers: (budget + one step, slack) of the current step, set by the cache (`bound_capacity`).
        self._target: int | None = None
        self._slack = 0
        #: How many times the buffers were reallocated (grown or trimmed) since the last reset.
        self.reallocations = 0
        self._drop_buffers()

    def _drop_buffers(self) -> None:
        self.keys = self.values = torch.empty(0)
        self.meta = TokenMeta.empty(0, 0, "cpu")
        self.count = None
        self.is_initialized = False

    # Keys / values / metadata: the layer's own buffers, or (pooled) what the pool holds for it — the working
    # ``[stored | new]`` buffers during its step, its segment between steps (a copy when the segment wraps around
    # the end of the pool: write between steps through `meta_pieces`).

    @property
    def keys(self) -> torch.Tensor:
        pooled = self._pooled_tensors()
        return pooled[0] if pooled is not None else self._keys

    @keys.setter
    def keys(self, value: torch.Tensor | None) -> None:
        self._keys = value if value is not None else torch.empty(0)

    @property
    def values(self) -> torch.Tensor:
        pooled = self._pooled_tensors()
        return pooled[1] if pooled is not None else self._values

    @values.setter
    def values(self, value: torch.Tensor | None) -> None:
        self._values = value if value is not None else torch.empty(0)

    @property
    def meta(self) -> TokenMeta:
        pooled = self._pooled_tensors()
        return pooled[2] if pooled is not None else self._meta

    @meta.setter
    def meta(self, value: TokenMeta) -> None:
        self._meta = value

    def _pooled_tensors(self) -> tuple[torch.Tensor, torch.Tensor, TokenMeta] | None:
        pool = self.pool
        if pool is None or not self.is_initialized or not pool.is_allocated:
            return None
        return pool.tensors(self.pool_index)

    def attach_pool(self, pool: SharedKVPool, index: int) -> None:
        """Keep this layer's tokens in ``pool`` as segment ``index`` (before its first update)."""
        if self.is_initialized:
            raise RuntimeError("StreamCacheLayer.attach_pool must be called before the layer's first update")
        self.pool, self.pool_index = pool, index

    def detach_pool(self) -> None:
        """Move the stored tokens into buffers of the layer's own (``reserve_tokens`` slots: static shapes)."""
        pool = self.pool
        if pool is None:
            return
        if not self.is_initialized or not pool.is_allocated:
            self.pool = None
            return
        keys, values, meta = pool.gather(self.pool_index)
        length = keys.shape[2]
        self.pool = None
        batch, heads, _, head_dim = keys.shape
        self.allocate(batch, heads, head_dim, max(self.reserve_tokens, length), keys)
        self.length = length
        self.keys[:, :, :length] = keys
        self.values[:, :, :length] = values
        for name, tensor in self.meta.items():
            tensor[:, :length] = getattr(meta, name)

    def meta_pieces(self) -> list[TokenMeta]:
        """Views of the stored tokens' metadata for in-place updates: one, or two for a segment that wraps around
        the end of the pool (with static shapes: the whole capacity)."""
        if self.pool is not None and self.is_initialized and not self._pool_open:
            return self.pool.meta_pieces(self.pool_index)
        extent = self.extent
        return [TokenMeta(**{name: tensor[:, :extent] for name, tensor in self.meta.items()})]

    def reserve(self, capacity: int, min_budget: int, static_shapes: bool) -> None:
        """Make the layer bounded with ``capacity`` slots (before its first update)."""
        if self.is_initialized:
            raise RuntimeError("StreamCacheLayer.reserve must be called before the layer's first update")
        self.reserve_tokens, self.min_budget, self.static_shapes = capacity, min_budget, static_shapes

    def enable_static_shapes(self) -> None:
        """Run with static shapes from now on; a bounded layer holding tokens keeps them (its buffers grow to the
        full reservation once and its count moves to the device)."""
        self.static_shapes = True
        self._target = None
        self.detach_pool()
        if self.is_initialized and self.bounded and self.count is None:
            if self.capacity != self.reserve_tokens:
                self._reallocate(max(self.reserve_tokens, self._length))
                self.reserve_tokens = self.capacity
            self.count = torch.tensor(self._length, dtype=torch.long, device=self.keys.device)

    def bound_capacity(self, target: int, slack: int) -> None:
        """Eager bounded layers, once per step: this step needs at most ``target`` slots (budget + one step); the
        buffers may hold up to ``target + slack`` (growth stops there, `trim` comes back below it)."""
        self._target, self._slack = target, slack

    @property
    def capacity_limit(self) -> int | None:
        """The most slots the buffers may grow to now (`None`: no cap, an unbounded layer)."""
        if not self.bounded:
            return None
        if self._target is None:
            return self.reserve_tokens
        return min(self._target + self._slack, self.reserve_tokens)

    def finish_step(self) -> None:
        """After the layer's compression (or when nothing had to leave): hand a pooled layer's survivors back to the
        pool, or `trim` the layer's own buffers."""
        if self.pool is not None:
            if self._pool_open:
                self.pool.close(self.pool_index, self._length)
            return
        self.trim()

    def trim(self) -> None:
        """After a compression (eager): reallocate buffers that hold more than the limit to it (a layer whose
        dynamic budget fell while the others need the room); a copy of the stored tokens, not one per frame."""
        limit = self.capacity_limit
        if self.static or limit is None or self._target is None or self.capacity <= limit:
            return
        self._reallocate(max(self._length, limit))

    @property
    def bounded(self) -> bool:
        return self.reserve_tokens > 0

    @property
    def static(self) -> bool:
        """Whether the layer currently runs with static shapes (bounded layers only)."""
        return self.static_shapes and self.bounded

    # -- storage --------------------------------------------------------------------------------------------------

    def initial_capacity(self, new_tokens: int) -> int:
        """Slots of the first allocation: the whole reservation with static shapes, else what the first step
        needs plus growth room (capped at the limit)."""
        if self.static:
            return self.reserve_tokens
        capacity = grown_capacity(new_tokens, new_tokens)
        limit = self.capacity_limit
        return capacity if limit is None else max(new_tokens, min(capacity, limit))

    def lazy_initialization(self, key_states: torch.Tensor, value_states: torch.Tensor) -> None:
        batch, heads, new_tokens, head_dim = key_states.shape
        capacity = self.initial_capacity(new_tokens)
        self.allocate(batch, heads, head_dim, capacity, key_states, dtype=compute_dtype(key_states))

    def allocate(
        self,
        batch: int,
        heads: int,
        head_dim: int,
        capacity: int,
        like: torch.Tensor,
        dtype: torch.dtype | None = None,
    ) -> None:
        """Allocate zero-filled buffers on the device of ``like``, in ``dtype`` (default: ``like``'s dtype)."""
        self.device, self.dtype = like.device, dtype if dtype is not None else like.dtype
        self.keys = torch.zeros(batch, heads, capacity, head_dim, dtype=self.dtype, device=like.device)
        self.values = torch.zeros(batch, heads, capacity, head_dim, dtype=self.dtype, device=like.device)
        self.meta = TokenMeta.empty(batch, capacity, like.device)
        if self.static:
            self.count = torch.zeros((), dtype=torch.long, device=like.device)
        self.is_initialized = True

    @property
    def capacity(self) -> int:
        """Allocated slots (pooled: the layer's share of the pool, its segment plus the free room after it)."""
        if self.pool is not None:
            return self.pool.slots(self.pool_index) if self.is_initialized else 0
        return self._keys.shape[2] if self.is_initialized else 0

    @property
    def _pool_open(self) -> bool:
        return self.pool is not None and self.pool.working is not None and self.pool.working.layer == self.pool_index

    @property
    def length(self) -> int:
        """Filled slots (with static shapes this reads the device count: a host synchronisation)."""
        if self.count is not None:
            return int(self.count)
        if self.pool is not None and self.is_initialized and not self._pool_open:
            return self.pool.lengths[self.pool_index]
        return self._length

    @length.setter
    def length(self, value: int) -> None:
        self._length = value
        if self.count is not None:
            self.count.fill_(value)

    @property
    def filled(self) -> int | torch.Tensor:
        """Filled slots as the step sees them: a Python int, or the device count with static shapes."""
        return self.count if self.count is not None else self._length

    @property
    def extent(self) -> int:
        """Slots a step's attention and compression span: the filled prefix, or the whole capacity (static)."""
        return self.capacity if self.static else self._length

    def ensure_capacity(self, needed: int, step: int | None = None) -> None:
        """Grow the buffers (eager) so that they hold ``needed`` slots: to `grown_capacity`, capped at the limit."""
        if needed <= self.capacity:
            return
        capacity = grown_capacity(needed, needed - self._length if step is None else step)
        limit = self.capacity_limit
        if limit is not None:
            capacity = max(needed, min(capacity, limit))
        if self.bounded and needed > self.reserve_tokens:
            # Only a step with more frames than the first one outgrows the reservation.
            self.reserve_tokens = needed
        self._reallocate(capacity)

    def _reallocate(self, capacity: int) -> None:
        """New buffers of ``capacity`` slots keeping the old contents (all of them when growing: a camera step may
        have written entries of some caches beyond the stored count; the stored prefix when trimming)."""
        kept = min(self.capacity, capacity) if capacity > self.capacity else self._length
        for name in ("keys", "values"):
            old = getattr(self, name)
            new = old.new_zeros(old.shape[0], old.shape[1], capacity, old.shape[3])
            new[:, :, :kept] = old[:, :, :kept]
            setattr(self, name, new)
        self.meta = self.meta.grown(capacity, kept)
        self.reallocations += 1

    def update(
        self,
        key_states: torch.Tensor,
        value_states: torch.Tensor,
        token_meta: TokenMeta | None = None,
        num_frames: int = 1,
        **kwargs: object,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Append ``[B, H, n, D]`` new keys/values (``num_frames`` frames of ``n / num_frames`` tokens); return the
        keys/values to attend to (see `attention_mask` for which of them are valid)."""
        if token_meta is None:
            raise ValueError("StreamCacheLayer.update needs the new tokens' metadata (use StreamVGGTCache.update)")
        new_tokens = key_states.shape[2]
        if self.pool is not None:
            return self._pooled_update(key_states, value_states, token_meta, new_tokens, num_frames)
        if not self.is_initialized:
            self.lazy_initialization(key_states, value_states)
        self._step_tokens, self._step_frames = new_tokens, num_frames
        if self.count is not None:
            first = self.count.clone()
            positions = first + torch.arange(new_tokens, device=self.keys.device)
            self.keys.index_copy_(2, positions, key_states.to(self.dtype))
            self.values.index_copy_(2, positions, value_states.to(self.dtype))
            self.meta.write(first, token_meta)
            self.count.add_(new_tokens)
            self._step_start = first
            return self.keys, self.values
        start = self._length
        self.ensure_capacity(start + new_tokens, new_tokens)
        end = start + new_tokens
        self.keys[:, :, start:end] = key_states
        self.values[:, :, start:end] = value_states
        self.meta.write(start, token_meta)
        self._length = end
        self.cumulative_length += new_tokens
        self._step_start = start
        return self.keys[:, :, :end], self.values[:, :, :end]

    def _pooled_update(
        self, key_states: torch.Tensor, value_states: torch.Tensor, token_meta: TokenMeta, new_tokens: int,
        num_frames: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`update` of a pooled layer: the pool's ``[stored | new]`` working buffers, the new part written here."""
        assert self.pool is not None
        if not self.is_initialized:
            if not self.pool.accepts(key_states):
                # Its block runs on another device than the pool's (a device_map): it keeps buffers of its own.
                self.pool.exclude(self.pool_index)
                self.pool = None
                return self.update(key_states, value_states, token_meta, num_frames)
            self.device, self.dtype = key_states.device, compute_dtype(key_states)
        working = self.pool.open(self.pool_index, new_tokens, key_states, self.dtype)
        self.is_initialized = True
        self._step_tokens, self._step_frames = new_tokens, num_frames
        start, end = working.stored, working.stored + new_tokens
        working.keys[:, :, start:end] = key_states
        working.values[:, :, start:end] = value_states
        working.meta.write(start, token_meta)
        self._length = end
        self.cumulative_length += new_tokens
        self._step_start = start
        return working.keys, working.values

    def attention_mask(self) -> torch.Tensor | None:
        """Boolean mask (True = attend) of the last update's queries over the returned keys, or `None` for all.

        Frame-causal among the step's own frames; with static shapes it also hides the unfilled slots, so it is
        ``[1, 1, n, C]`` (or ``[1, 1, 1, C]`` for one frame) whatever the frame index.
        """
        frames, new_tokens = self._step_frames, self._step_tokens
        per_frame = new_tokens // max(frames, 1)
        start = self._step_start
        if isinstance(start, int):
            return frame_causal_mask(frames, per_frame, start, self.keys.device)
        slots = torch.arange(self.capacity, device=self.keys.device)
        if frames == 1:
            return (slots < start + new_tokens).view(1, 1, 1, -1)
        limits = start + per_frame * torch.arange(1, frames + 1, device=slots.device).repeat_interleave(per_frame)
        return (slots.unsqueeze(0) < limits.unsqueeze(1)).view(1, 1, new_tokens, -1)

    # -- what the step's scoring and compression read ---------------------------------------------------------------

    def valid_slots(self) -> torch.Tensor | None:
        """``[1, extent]`` bool of the filled slots (static shapes), or `None` when the extent is exactly filled."""
        if self.count is None:
            return None
        return (torch.arange(self.capacity, device=self.count.device) < self.count).unsqueeze(0)

    def new_slots(self) -> torch.Tensor:
        """``[1, extent]`` bool: the slots written by the last update."""
        slots = torch.arange(self.extent, device=self.keys.device)
        start = self._step_start
        return ((slots >= start) & (slots < start + self._step_tokens)).unsqueeze(0)

    def place_new(self, values: torch.Tensor) -> torch.Tensor:
        """``[B, extent]``: ``values [B, n]`` of the last update's tokens at their slots, zeros elsewhere."""
        placed = values.new_zeros(values.shape[0], self.extent)
        start = self._step_start
        if isinstance(start, int):
            placed[:, start : start + values.shape[1]] = values
            return placed
        positions = start + torch.arange(values.shape[1], device=values.device)
        return placed.index_copy(1, positions, values)

    def write_new_mass(self, mass: torch.Tensor) -> None:
        """Set the masses ``[B, n]`` of the last update's tokens."""
        start = self._step_start
        if isinstance(start, int):
            self.meta.mass[:, start : start + mass.shape[1]] = mass
        else:
            self.meta.mass.index_copy_(1, start + torch.arange(mass.shape[1], device=mass.device), mass)

    def new_token_labels(self, labels: torch.Tensor) -> torch.Tensor:
        """The columns of ``labels [B, extent]`` that belong to the last update's tokens, ``[B, n]``."""
        start = self._step_start
        if isinstance(start, int):
            return labels[:, start : start + self._step_tokens]
        return labels.index_select(1, start + torch.arange(self._step_tokens, device=labels.device))

    def max_out(self, budget: int | torch.Tensor) -> int:
        """A Python bound on the tokens that can leave in one compression to ``budget``: exact without static
        shapes, ``extent - min_budget`` with them."""
        if self.count is None and isinstance(budget, int):
            return max(0, self._length - budget)
        return max(0, self.extent - self.min_budget)

    def keep_slots(
        self, keep: torch.Tensor, new_count: int | torch.Tensor | None = None, max_movers: int | None = None
    ) -> None:
        """Keep the slots where ``keep [B, extent]`` is True (``new_count`` per stream), compacting in place.

        The i-th kept slot at or beyond ``new_count`` moves into the i-th freed slot before it, so a step moves at
        most as many tokens as left (about one frame), never the whole cache. The movers are looked for in a window
        of ``max_movers`` slots from ``new_count`` (static shapes) — no shape depends on how many actually move.
        """
        if new_count is None:
            new_count = int(keep[0].sum())  # a host synchronisation; the compressors pass the count they know
        if self.pool is not None:
            self._keep_slots_at_end(keep, int(new_count))
            return
        if max_movers is None:
            max_movers = self.extent - new_count if isinstance(new_count, int) else self.extent
        batch, extent = keep.shape
        if max_movers > 0:
            device = keep.device
            if isinstance(new_count, int):  # the exact window [new_count, new_count + max_movers) and holes
                window = torch.arange(new_count, new_count + max_movers, device=device).expand(batch, -1)
                movers = keep[:, new_count : new_count + max_movers]
                holes = ~keep[:, :new_count]
            else:
                window = new_count + torch.arange(max_movers, device=device)  # [W] slots from the new count
                in_range = window < extent
                window = window.clamp_max(extent - 1).unsqueeze(0).expand(batch, -1)
                movers = keep.gather(1, window) & in_range  # [B, W]
                holes = ~keep & (torch.arange(extent, device=device) < new_count)  # [B, extent]
            self._move_into_holes(window, movers, holes, 0, extent)
        if self.count is None:
            self._length = int(new_count)
        elif isinstance(new_count, torch.Tensor):
            self.count.copy_(new_count)
        else:
            self.count.fill_(new_count)

    def _keep_slots_at_end(self, keep: torch.Tensor, new_count: int) -> None:
        """Pooled `keep_slots`: the kept slots end up in the *last* ``new_count`` slots of the working buffers (the
        i-th kept slot before them moves into the i-th freed slot among them), and the pool learns where they are:
        the freed slots at the start are the next layer's room."""
        batch, extent = keep.shape
        first = extent - new_count
        if first > 0:
            window = torch.arange(first, device=keep.device).expand(batch, -1)
            self._move_into_holes(window, keep[:, :first], ~keep[:, first:], first, extent)
        self._length = new_count
        assert self.pool is not None
        self.pool.close(self.pool_index, new_count)

    def _move_into_holes(
        self, window: torch.Tensor, movers: torch.Tensor, holes: torch.Tensor, hole_offset: int, extent: int
    ) -> None:
        """The k-th mover of ``window [B, W]`` (where ``movers`` is set) moves into the k-th hole (``holes [B, n]``
        covers slots ``hole_offset ..``): the first slot where the running hole count reaches k. Slots of the window
        that do not move are written onto themselves."""
        destination = hole_offset + torch.searchsorted(holes.cumsum(1), movers.cumsum(1), side="left")
        destination = torch.where(movers, destination.clamp_max(extent - 1), window)
        streams = torch.arange(window.shape[0], device=window.device).unsqueeze(1)
        keys, values = self.keys, self.values  # one read each (pooled: the working buffers)
        keys[streams, :, destination] = keys[streams, :, window]
        values[streams, :, destination] = values[streams, :, window]
        self.meta.move(streams, destination, window)

    # -- introspection ----------------------------------------------------------------------------------------------

    def get_seq_length(self) -> int:
        """Tokens ever seen by this layer (not the stored count; see `stored_tokens`)."""
        return self.cumulative_length

    def get_mask_sizes(self, query_length: int) -> tuple[int, int]:
        return self.extent + query_length, 0

    def get_max_length(self) -> int:
        return self.reserve_tokens if self.bounded else -1

    @property
    def stored_tokens(self) -> int:
        return self.length

    def stored_keys(self) -> torch.Tensor | None:
        return self.keys[:, :, : self.length] if self.is_initialized else None

    def stored_values(self) -> torch.Tensor | None:
        return self.values[:, :, : self.length] if self.is_initialized else None

    def bytes_per_slot(self) -> int:
        """Bytes one slot of one stream holds: its key and value (all heads) plus its metadata."""
        if not self.is_initialized:
            return 0
        keys = self.pool.keys if self.pool is not None and self.pool.keys is not None else self._keys
        heads, head_dim = keys.shape[1], keys.shape[3]
        return 2 * heads * head_dim * keys.element_size() + TokenMeta.bytes_per_slot()

    def memory_bytes(self) -> int:
        """Bytes held by this layer's buffers (allocated capacity, not only the filled part). Pooled: the slots of
        its stored tokens — the pool's free room moves between the layers within a step, and the cache counts it
        once (`StreamVGGTCache.memory_bytes`)."""
        if not self.is_initialized:
            return 0
        if self.pool is not None:
            batch = self.pool.keys.shape[0] if self.pool.keys is not None else 0
            return self.length * batch * self.bytes_per_slot()
        return (
            self.keys.numel() * self.keys.element_size()
            + self.values.numel() * self.values.element_size()
            + self.meta.nbytes()
        )

    def reset(self) -> None:
        self._drop_buffers()
        self.pool = None  # the cache attaches a new pool for the next stream
        self._length = 0
        self.cumulative_length = 0
        self._target = None
        self._slack = 0
        self.reallocations = 0

    def batch_select_indices(self, indices: torch.Tensor) -> None:
        self.detach_pool()
        if self.is_initialized:
            self.keys, self.values = self.keys[indices], self.values[indices]
            for name, tensor in self.meta.items():
                setattr(self.meta, name, tensor[indices])

    def reorder_cache(self, beam_idx: torch.LongTensor) -> None:
        self.batch_select_indices(beam_idx)

    def crop(self, max_length: int) -> None:
        raise NotImplementedError("StreamCacheLayer cannot be cropped: compressed tokens cannot be restored")


__all__ = ["StreamCacheLayer", "compute_dtype", "grown_capacity"]
