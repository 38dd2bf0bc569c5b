"""`SharedKVPool`: one buffer holding the keys, values and metadata of every global layer of an eager bounded cache.

The global layers' segments of an eager bounded cache, ``budget + P + slack`` slots in all instead of ``budget + L P``
with a buffer per layer. How it works — the circular layout, the view ``[stored | new]`` a layer attends over, the
suffix compaction that hands the freed room to the next layer, detours and repacks — is explained once, in
`docs/cache.md` ("Storage", "The pool's layout"); the sizes it takes are `cache_sizing`'s. `PooledLayer` is the
layer's side of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from .cache_sizing import flowing_room, pool_growth_room, pool_limit, pool_slack
from .cache_token_meta import TokenMeta


@dataclass
class PackedSlots:
    """Keys and values ``[2, B, H, T, D]`` and metadata of ``T`` slots, packed so that copying a run of slots is three
    tensor copies, not seven: ``ints [4, B, T]`` int32 holds frame, token, the float32 mass's bits and the merged
    count, ``protected [B, T]`` the flags. `views` gives them as keys, values and a `TokenMeta` of views."""

    kv: torch.Tensor
    ints: torch.Tensor
    protected: torch.Tensor

    @classmethod
    def empty(
        cls, batch: int, heads: int, slots: int, head_dim: int, dtype: torch.dtype, device: torch.device,
        zero: bool = True,
    ) -> "PackedSlots":
        make = torch.zeros if zero else torch.empty
        return cls(
            kv=make(2, batch, heads, slots, head_dim, dtype=dtype, device=device),
            ints=make(4, batch, slots, dtype=torch.int32, device=device),
            protected=torch.zeros(batch, slots, dtype=torch.bool, device=device) if zero
            else torch.empty(batch, slots, dtype=torch.bool, device=device),
        )

    @classmethod
    def from_tensors(cls, keys: torch.Tensor, values: torch.Tensor, meta: TokenMeta) -> "PackedSlots":
        ints = torch.stack([meta.frame.to(torch.int32), meta.token.to(torch.int32),
                            meta.mass.to(torch.float32).view(torch.int32), meta.merged.to(torch.int32)])
        return cls(kv=torch.stack([keys, values]), ints=ints, protected=meta.protected.to(torch.bool).clone())

    @property
    def slots(self) -> int:
        return self.kv.shape[3]

    def views(self) -> tuple[torch.Tensor, torch.Tensor, TokenMeta]:
        ints = self.ints
        meta = TokenMeta(frame=ints[0], token=ints[1], mass=ints[2].view(torch.float32), merged=ints[3],
                         protected=self.protected)
        return self.kv[0], self.kv[1], meta

    def copy_from(self, offset: int, source: "PackedSlots", start: int, stop: int) -> None:
        """Slots ``[offset, offset + stop - start)`` take ``source``'s slots ``[start, stop)``."""
        end = offset + stop - start
        self.kv[:, :, :, offset:end] = source.kv[:, :, :, start:stop]
        self.ints[:, :, offset:end] = source.ints[:, :, start:stop]
        self.protected[:, offset:end] = source.protected[:, start:stop]

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.kv, self.ints, self.protected))


@dataclass
class Working:
    """What layer ``layer`` attends over during its step: ``[stored | new]`` keys/values/metadata.

    ``transient`` holds them when they are a separate buffer (a detour) rather than a view of the pool.
    """

    layer: int
    stored: int
    new_tokens: int
    keys: torch.Tensor
    values: torch.Tensor
    meta: TokenMeta
    transient: PackedSlots | None


class SharedKVPool:
    """The global layers' keys ``[B, H, N, D]``, values and `TokenMeta` ``[B, N]``, in per-layer segments.

    Args:
        num_layers (`int`): the global layers sharing the pool.

    The cache calls `begin_step` with the step's budgets; layer ``l``'s update calls `open` (the working buffers),
    its compression keeps the survivors at the end of them, and `close` records where they now lie. Between steps
    a segment is read with `pieces` / `gather` (one piece, or two when it wraps around the end of the pool).
    """

    def __init__(self, num_layers: int):
        self.num_layers = num_layers
        self.starts = [0] * num_layers
        self.lengths = [0] * num_layers
        self.storage: PackedSlots | None = None
        #: Views of `storage` (set whenever it is allocated).
        self.keys: torch.Tensor | None = None
        self.values: torch.Tensor | None = None
        self.meta: TokenMeta | None = None
        self.budgets = [0] * num_layers
        #: Layers whose tokens live here (a layer on another device than the pool keeps buffers of its own).
        self.members = list(range(num_layers))
        self.step_tokens = 0
        self.slack = 0
        #: The capacity the pool may grow to by amortised growth: budget + one step + slack.
        self.limit = 0
        self.working: Working | None = None
        #: Repacks (reallocations of the whole pool) and detours (steps in a transient buffer) since the start.
        self.repacks = 0
        self.detours = 0

    # -- geometry ---------------------------------------------------------------------------------------------------

    @property
    def capacity(self) -> int:
        return self.storage.slots if self.storage is not None else 0

    @property
    def is_allocated(self) -> bool:
        return self.storage is not None

    @property
    def dtype(self) -> torch.dtype | None:
        return self.keys.dtype if self.keys is not None else None

    def _next(self, layer: int) -> int:
        """The member whose segment lies physically after ``layer``'s (its free room ends there): the next lower
        member index, cyclically."""
        members = self.members
        return members[(members.index(layer) - 1) % len(members)]

    def _previous(self, layer: int) -> int:
        members = self.members
        return members[(members.index(layer) + 1) % len(members)]

    def free_after(self, layer: int) -> int:
        """Free slots between the end of ``layer``'s segment and the next segment."""
        if len(self.members) == 1:
            return self.capacity - self.lengths[layer]
        end = self.starts[layer] + self.lengths[layer]
        return (self.starts[self._next(layer)] - end) % self.capacity

    def free_before(self, layer: int) -> int:
        return self.free_after(self._previous(layer)) if len(self.members) > 1 else 0

    def slots(self, layer: int) -> int:
        """The layer's share of the pool: its segment plus the free room after it (the shares add up to N)."""
        if not self.is_allocated or layer not in self.members:
            return 0
        return self.lengths[layer] + self.free_after(layer)

    def accepts(self, keys: torch.Tensor) -> bool:
        """Whether a layer whose keys are ``keys`` can live here: the pool is not allocated yet or on their device
        (with a ``device_map`` the blocks, and so their caches, may be spread over devices)."""
        return self.storage is None or self.storage.kv.device == keys.device

    def exclude(self, layer: int) -> None:
        """Take ``layer`` (which holds nothing here) out of the pool: it keeps buffers of its own."""
        if self.lengths[layer]:
            raise RuntimeError(f"layer {layer} holds tokens in the shared KV pool and cannot leave it")
        if layer in self.members and len(self.members) > 1:
            self.members.remove(layer)

    def pieces(self, layer: int) -> list[tuple[int, int]]:
        """The ``[start, stop)`` slot ranges of ``layer``'s segment: one, or two when it wraps around the end."""
        start, length, capacity = self.starts[layer], self.lengths[layer], self.capacity
        if start + length <= capacity:
            return [(start, start + length)]
        return [(start, capacity), (0, start + length - capacity)]

    # -- reading and writing a segment ----------------------------------------------------------------------------

    def tensors(self, layer: int) -> tuple[torch.Tensor, torch.Tensor, TokenMeta]:
        """Keys, values and metadata of ``layer``: the working buffers during its step; otherwise views of its
        segment, or copies when it wraps (so only reading them is meaningful: write through `meta_pieces`)."""
        working = self.working
        if working is not None and working.layer == layer:
            return working.keys, working.values, working.meta
        if self.keys is None or self.values is None or self.meta is None:
            raise RuntimeError("the shared KV pool is not allocated yet")
        parts = self.pieces(layer)
        if len(parts) == 1:
            (start, stop), = parts
            return self.keys[:, :, start:stop], self.values[:, :, start:stop], _meta_slice(self.meta, start, stop)
        return self.gather(layer)

    def gather(self, layer: int) -> tuple[torch.Tensor, torch.Tensor, TokenMeta]:
        """Contiguous copies of ``layer``'s keys, values and metadata, in stored order."""
        return self._gather(layer, 0).views()

    def _gather(self, layer: int, extra: int) -> PackedSlots:
        """``layer``'s slots copied, in stored order, into a new buffer with ``extra`` unwritten slots after them."""
        storage = self.storage
        assert storage is not None
        _, batch, heads, _, head_dim = storage.kv.shape
        out = PackedSlots.empty(batch, heads, self.lengths[layer] + extra, head_dim, storage.kv.dtype,
                                storage.kv.device, zero=False)
        offset = 0
        for a, b in self.pieces(layer):
            out.copy_from(offset, storage, a, b)
            offset += b - a
        return out

    def meta_pieces(self, layer: int) -> list[TokenMeta]:
        """Views of ``layer``'s metadata, one per piece of its segment (for in-place updates between steps)."""
        assert self.meta is not None
        return [_meta_slice(self.meta, a, b) for a, b in self.pieces(layer)]

    def _write(self, layer: int, start: int, source: PackedSlots, first: int, stop: int) -> None:
        """Make ``layer``'s segment ``source``'s slots ``[first, stop)``, starting at pool slot ``start``."""
        storage = self.storage
        assert storage is not None
        self.starts[layer], self.lengths[layer] = start % max(self.capacity, 1), stop - first
        offset = first
        for a, b in self.pieces(layer):
            storage.copy_from(a, source, offset, offset + b - a)
            offset += b - a

    # -- persistence ------------------------------------------------------------------------------------------------

    def layout(self) -> dict[str, Any]:
        """Where everything lies: capacity, each layer's segment start, the members (saved with a session)."""
        return {"capacity": self.capacity, "starts": list(self.starts), "members": list(self.members)}

    def prepare_restore(self, layout: dict[str, Any] | None, lengths: list[int], like: torch.Tensor) -> None:
        """Allocate the pool of a restored session before its layers `fill` their segments: as the saved `layout`
        gives it (slot for slot), or, ``layout=None`` (a session saved without a pool, e.g. with static shapes),
        the segments of ``lengths`` packed end to end in the pool's order — the first step then repacks with room.
        The layout's numbers were checked against the file's tensors before (`session_checks`)."""
        members = list(layout["members"]) if layout is not None else list(range(self.num_layers))
        for index in range(self.num_layers):
            if index not in members:
                self.exclude(index)
        batch, heads, _, head_dim = like.shape
        packed = sum(lengths[index] for index in self.members)
        self.allocate(batch, heads, head_dim, int(layout["capacity"]) if layout is not None else packed, like.device,
                      like.dtype)
        if layout is not None:
            self.starts = [int(start) for start in layout["starts"]]
            return
        position = 0
        for index in reversed(self.members):  # segments lie in the order L-1, ..., 0
            self.starts[index] = position
            position += lengths[index]

    def fill(self, layer: int, keys: torch.Tensor, values: torch.Tensor, meta: TokenMeta) -> None:
        """A restored layer's stored tokens, written into its segment at the start `prepare_restore` gave it."""
        source = PackedSlots.from_tensors(keys, values, meta)
        self._write(layer, self.starts[layer], source, 0, source.slots)

    def select_streams(self, indices: torch.Tensor) -> None:
        """Keep the streams ``indices`` of every segment (the `Cache` API's beam-search hook; unused by streaming)."""
        storage = self.storage
        if storage is not None:
            self._use(PackedSlots(storage.kv[:, indices], storage.ints[:, indices], storage.protected[indices]))

    # -- a step -----------------------------------------------------------------------------------------------------

    def begin_step(self, budgets: list[int], step_tokens: int, budget: int, moving: bool) -> None:
        """This step's per-layer budgets and new tokens per layer; ``moving``: whether budgets move (slack)."""
        self.budgets = list(budgets)
        self.step_tokens = step_tokens
        self.slack = pool_slack(budget, step_tokens, moving)
        self.limit = pool_limit(budget, step_tokens, self.slack)

    def open(self, layer: int, new_tokens: int, like: torch.Tensor, dtype: torch.dtype) -> Working:
        """The buffers layer ``layer`` attends over this step: ``[stored | new]`` with the new part unwritten."""
        # A step that failed after an update (never compressed) leaves its layer open; the pool itself is intact
        # (new tokens go to free slots or a transient), so the next step just drops it.
        self.working = None
        if self.keys is None:
            batch, heads, _, head_dim = like.shape
            self.allocate(batch, heads, head_dim, 0, like.device, dtype)
            self.repack(layer, new_tokens)
        stored = self.lengths[layer]
        kept = min(stored + new_tokens, self.budgets[layer])
        fits = self._fits_view(layer, new_tokens)
        if not fits and self._room_around(layer) < kept:
            self.repack(layer, new_tokens)  # it leaves the flowing room right after this layer's segment
            fits = self._fits_view(layer, new_tokens)
        assert self.keys is not None and self.values is not None and self.meta is not None
        if fits:
            start, stop = self.starts[layer], self.starts[layer] + stored + new_tokens
            keys, values = self.keys[:, :, start:stop], self.values[:, :, start:stop]
            meta, transient = _meta_slice(self.meta, start, stop), None
        else:  # the stored tokens copied into [0, stored); the update writes the new ones after them
            transient = self._gather(layer, new_tokens)
            keys, values, meta = transient.views()
            self.detours += 1
        self.working = Working(layer, stored, new_tokens, keys, values, meta, transient)
        return self.working

    def close(self, layer: int, kept: int) -> None:
        """After layer ``layer``'s step: its survivors are the last ``kept`` slots of the working buffers."""
        working = self.working
        if working is None or working.layer != layer:
            raise RuntimeError(f"layer {layer} of the shared KV pool is not open")
        self.working = None
        total = working.stored + working.new_tokens
        if working.transient is None:
            self.starts[layer] = (self.starts[layer] + total - kept) % self.capacity
            self.lengths[layer] = kept
            return
        # Written back at the far end of the free space around the segment: all of it then lies before the segment,
        # right after the next layer's, and keeps flowing.
        end = 0 + kept if len(self.members) == 1 else self.starts[self._next(layer)]
        self._write(layer, end - kept, working.transient, total - kept, total)

    def shrink_if_oversized(self, next_layer: int = 0) -> None:
        """Between steps: a pool that grew past its limit + slack (budgets that jumped) goes back to the limit once
        the stored tokens fit it again."""
        if self.storage is None or self.capacity <= self.limit + self.slack:
            return
        if sum(self.lengths) + self.step_tokens + self.slack <= self.limit:
            self.repack(next_layer, self.step_tokens, capacity=self.limit)

    # -- allocation -------------------------------------------------------------------------------------------------

    def _fits_view(self, layer: int, new_tokens: int) -> bool:
        start, stored = self.starts[layer], self.lengths[layer]
        return start + stored + new_tokens <= self.capacity and self.free_after(layer) >= new_tokens

    def _room_around(self, layer: int) -> int:
        if len(self.members) == 1:
            return self.capacity
        return self.free_before(layer) + self.lengths[layer] + self.free_after(layer)

    def allocate(
        self, batch: int, heads: int, head_dim: int, capacity: int, device: torch.device, dtype: torch.dtype
    ) -> None:
        """Zero-filled buffers of ``capacity`` slots (a restored session's pool; a new one starts empty)."""
        self._use(PackedSlots.empty(batch, heads, capacity, head_dim, dtype, device))

    def _use(self, storage: PackedSlots) -> None:
        self.storage = storage
        self.keys, self.values, self.meta = storage.views()

    def repack(self, first: int, new_tokens: int, capacity: int | None = None) -> None:
        """Reallocate the pool with the segments in order from layer ``first`` (whose step comes next) and room:
        the flowing frame plus slack after ``first``, growth room after every layer still below its budget."""
        storage = self.storage
        assert storage is not None
        lengths = self.lengths
        stored = sum(lengths)
        flowing = flowing_room(self.slack, stored, new_tokens)
        growth = [
            pool_growth_room(budget, length, new_tokens) if index in self.members else 0
            for index, (budget, length) in enumerate(zip(self.budgets, lengths))
        ]
        if capacity is None:
            capacity = max(stored + flowing, min(stored + sum(growth) + flowing, max(self.limit, self.capacity)))
        spare = capacity - stored - flowing
        members = self.members
        position_of_first = members.index(first)
        order = [members[(position_of_first - step) % len(members)] for step in range(len(members))]  # from `first`
        rooms = dict.fromkeys(order, 0)
        for index in order:  # growth room in the order the layers run, as far as the capacity goes
            rooms[index] = min(growth[index], max(spare, 0))
            spare -= rooms[index]
        rooms[first] += flowing + max(spare, 0)
        old = {index: self._gather(index, 0) for index in members}
        _, batch, heads, _, head_dim = storage.kv.shape
        self._use(PackedSlots.empty(batch, heads, capacity, head_dim, storage.kv.dtype, storage.kv.device))
        position = 0
        for index in order:
            self._write(index, position, old[index], 0, old[index].slots)
            position += lengths[index] + rooms[index]
        self.repacks += 1

    def nbytes(self) -> int:
        return self.storage.nbytes() if self.storage is not None else 0


def _meta_slice(meta: TokenMeta, start: int, stop: int) -> TokenMeta:
    """Views of slots ``[start, stop)`` of every metadata field."""
    return TokenMeta(
        frame=meta.frame[:, start:stop],
        token=meta.token[:, start:stop],
        mass=meta.mass[:, start:stop],
        merged=meta.merged[:, start:stop],
        protected=meta.protected[:, start:stop],
    )


__all__ = ["PackedSlots", "SharedKVPool", "Working"]
