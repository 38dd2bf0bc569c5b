"""Bounded-memory point selection: confidence thresholds over a whole sequence and a capped random subset.

Both work on a sequence given frame by frame, so that whole-scene exports of an arbitrarily long stream can be built
from per-frame chunks on disk with host memory independent of the number of frames:

- `resolve_conf_threshold` turns ``"P%"`` into an absolute confidence: the exact percentile of all the finite values
  (linear interpolation between the two nearest order statistics, NumPy's default method), found by a two-pass
  radix selection over the chunks (memory: two 65,536-bin histograms);
- `PointReservoir` keeps a uniform random subset of at most ``capacity`` points of a stream (Algorithm R,
  vectorised per chunk, seeded), returned in stream order. Below the cap it keeps every point.

In-memory reconstructions use the same two functions, so an export built from chunks equals the in-memory one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

import numpy as np

_DIGIT_BITS = 16
_BINS = 1 << _DIGIT_BITS
_SIGN = np.uint32(0x80000000)
#: Values gathered per histogram update of `order_statistics` (4 MiB of keys): small frames are batched.
KEY_BATCH = 1 << 20


def conf_threshold_from_text(value: str | None) -> float | str | None:
    """A user's ``--conf-threshold`` text (CLI, web demo).

    ``"50%"`` stays a percentile string, ``"3"`` becomes ``3.0``, ``"none"`` keeps every point. Checked in full here
    (a percentile outside ``[0%, 100%]`` included), so that a bad value is refused before any frame is streamed.
    """
    if value is None or value.strip().lower() == "none":
        return None
    text = value.strip()
    if text.endswith("%"):
        try:
            parse_conf_threshold(text)
        except ValueError as error:
            raise ValueError(f"--conf-threshold {value!r}: {error}") from None
        return text
    try:
        number = float(text)
    except ValueError:
        raise ValueError(
            f"--conf-threshold must be a percentile like '50%' or a number like 3.0, got {value!r}"
        ) from None
    if not math.isfinite(number):  # 'nan', 'inf', '1e400': every comparison with them drops every point
        raise ValueError(f"--conf-threshold must be a finite number or a percentile like '50%', got {value!r}")
    return number


def parse_conf_threshold(threshold: float | str | None) -> float | None | tuple[str, float]:
    """Validate a confidence threshold: ``None``, an absolute number, or ``("percentile", P)`` for ``"P%"``."""
    if threshold is None:
        return None
    if isinstance(threshold, str):
        text = threshold.strip()
        if not text.endswith("%"):
            raise ValueError(
                f"A string confidence threshold must be a percentile such as '50%', got {threshold!r}; pass a "
                "number for an absolute threshold."
            )
        try:
            percentile = float(text[:-1])
        except ValueError as error:
            raise ValueError(f"Cannot parse the percentile in confidence threshold {threshold!r}.") from error
        if not 0.0 <= percentile <= 100.0:
            raise ValueError(f"The confidence percentile must lie in [0, 100], got {percentile}.")
        return ("percentile", percentile)
    if isinstance(threshold, (int, float, np.number)) and not isinstance(threshold, (bool, np.bool_)):
        if not math.isfinite(float(threshold)):
            raise ValueError(f"An absolute confidence threshold must be a finite number, got {threshold!r}.")
        return float(threshold)
    raise ValueError(f"`threshold` must be None, a number or a percentile string like '50%', got {threshold!r}.")


def percentile_position(count: int, percentile: float) -> tuple[int, float]:
    """Rank ``k`` (0-based) and fraction ``g`` of the ``percentile`` of ``count`` sorted values (linear method).

    The percentile is ``x[k] + g * (x[k + 1] - x[k])`` with ``h = (count - 1) * percentile / 100``, ``k = floor(h)``.
    """
    position = (count - 1) * (percentile / 100.0)
    rank = min(int(math.floor(position)), count - 1)
    fraction = position - rank if rank < count - 1 else 0.0
    return rank, fraction


def interpolate_percentile(lower: float, upper: float, fraction: float) -> float:
    """``lower + fraction * (upper - lower)`` in float64 (``lower`` itself when ``fraction == 0``)."""
    lower = float(lower)
    if fraction == 0.0:
        return lower
    return lower + (float(upper) - lower) * fraction


def _sortable_keys(values: np.ndarray) -> np.ndarray:
    """Map finite float32 values to uint32 keys with the same order (sign bit flipped, negatives inverted)."""
    bits = np.ascontiguousarray(values, dtype=np.float32).reshape(-1).view(np.uint32)
    return np.where(bits & _SIGN, ~bits, bits | _SIGN)


def _value_of_key(key: int) -> float:
    key_array = np.array([key], dtype=np.uint32)
    bits = np.where(key_array & _SIGN, key_array & ~_SIGN, ~key_array)
    return float(bits.view(np.float32)[0])


def _key_batches(chunks: Callable[[], Iterable[np.ndarray]]) -> Iterable[np.ndarray]:
    """The sortable keys of the finite values of the chunks, in batches of about `KEY_BATCH` values (small frames
    are gathered, so that each histogram pass costs one `np.bincount` per million values, not one per frame)."""
    batch = KEY_BATCH
    pending: list[np.ndarray] = []
    size = 0
    for chunk in chunks():
        values = np.asarray(chunk, dtype=np.float32).reshape(-1)
        pending.append(_sortable_keys(values[np.isfinite(values)]))
        size += pending[-1].size
        if size >= batch:
            yield np.concatenate(pending)
            pending, size = [], 0
    if pending:
        yield np.concatenate(pending)


def order_statistics(chunks: Callable[[], Iterable[np.ndarray]], ranks: Sequence[int]) -> tuple[int, list[float]]:
    """The values at 0-based ``ranks`` in the sorted finite values of all chunks, exactly, with bounded memory.

    Parameters
    ----------
    chunks : callable
        Returns a fresh iterable of float arrays each time it is called (it is called twice: one pass per 16-bit
        digit of the float32 keys). Non-finite values are ignored; values are compared as float32.
    ranks : sequence of int
        Ranks to return, each in ``[0, count)``.

    Returns
    -------
    tuple
        ``(count, values)``: the number of finite values and the values at ``ranks``.
    """
    high = np.zeros(_BINS, dtype=np.int64)
    for keys in _key_batches(chunks):
        high += np.bincount(keys >> _DIGIT_BITS, minlength=_BINS)
    count = int(high.sum())
    if not ranks:
        return count, []
    if any(not 0 <= rank < count for rank in ranks):
        raise ValueError(f"ranks {list(ranks)} are outside [0, {count}).")
    cumulative = np.cumsum(high)
    targets = []
    for rank in ranks:
        top = int(np.searchsorted(cumulative, rank, side="right"))
        targets.append((top, rank - (int(cumulative[top - 1]) if top else 0)))
    low = {top: np.zeros(_BINS, dtype=np.int64) for top, _ in targets}
    for keys in _key_batches(chunks):
        tops = keys >> _DIGIT_BITS
        for top, histogram in low.items():
            histogram += np.bincount(keys[tops == top] & (_BINS - 1), minlength=_BINS)
    results = []
    for top, within in targets:
        bottom = int(np.searchsorted(np.cumsum(low[top]), within, side="right"))
        results.append(_value_of_key((top << _DIGIT_BITS) | bottom))
    return count, results


def resolve_conf_threshold(
    threshold: float | str | None, confidences: Callable[[], Iterable[np.ndarray]]
) -> float | None:
    """The absolute confidence threshold ``threshold`` stands for over all the (finite) values of ``confidences``.

    Parameters
    ----------
    threshold : float, str or None
        ``None`` (no threshold), an absolute value, or ``"P%"``: the ``P``-th percentile of all finite values.
    confidences : callable
        Returns a fresh iterable of per-frame confidence arrays (see `order_statistics`); only read for a percentile.

    Returns
    -------
    float or None
        Keep ``confidence >= value``; ``None`` keeps every finite value (also for a percentile of no finite value).
    """
    parsed = parse_conf_threshold(threshold)
    if not isinstance(parsed, tuple):
        return parsed
    percentile = parsed[1]
    count, _ = order_statistics(confidences, [])
    if count == 0:
        return None
    rank, fraction = percentile_position(count, percentile)
    ranks = [rank] if fraction == 0.0 else [rank, rank + 1]
    _, values = order_statistics(confidences, ranks)
    return interpolate_percentile(values[0], values[-1], fraction)


class PointReservoir:
    """A uniform random subset of at most ``capacity`` items of a stream of arrays, in stream order.

    Items arrive in chunks (`add`, one call per frame); each field is an array whose first dimension indexes the
    items. Algorithm R: item ``i >= capacity`` replaces a uniformly drawn slot ``j in [0, i]`` when
    ``j < capacity``; the draws of a chunk are vectorised and later items win a contested slot, exactly as one item
    at a time. Memory: ``capacity`` items, whatever the stream length. ``capacity=None`` keeps everything.

    Parameters
    ----------
    capacity : int or None
        Maximum number of items kept (>= 1), or ``None`` for no cap.
    seed : int, default 0
        Seed of the draws (the subset is reproducible for a given sequence of chunks).
    """

    def __init__(self, capacity: int | None, seed: int = 0) -> None:
        if capacity is not None and capacity < 1:
            raise ValueError(f"`max_points` must be >= 1, got {capacity}.")
        self.capacity = capacity
        self.seen = 0
        self._rng = np.random.default_rng(seed)
        self._parts: list[dict[str, np.ndarray]] = []
        self._part_orders: list[np.ndarray] = []
        self._handed_over = False
        # Capped mode: one preallocated array per field, plus each kept item's position in the stream.
        self._store: dict[str, np.ndarray] = {}
        self._order = np.empty(0, dtype=np.int64)

    def add(self, order: np.ndarray | None = None, **fields: np.ndarray) -> None:
        """Offer the items of one chunk (all fields with the same first dimension).

        ``order`` (optional, int64, increasing along the stream) is each item's sort key in `result`; by default
        the running item count. A caller whose items already carry such a key (``frame * pixels + pixel`` for the
        point exports) passes it instead of a separate field, so the key is stored once (8 bytes per item).
        """
        sizes = {len(array) for array in fields.values()}
        if len(sizes) != 1 or (order is not None and len(order) not in sizes):
            raise ValueError(f"Reservoir fields must have one length, got {sorted(sizes)}.")
        (count,) = sizes
        if count == 0:
            return
        start = self.seen
        self.seen += count
        if order is None:
            order = np.arange(start, start + count, dtype=np.int64)
        if self.capacity is None:
            self._parts.append({name: np.array(array) for name, array in fields.items()})
            self._part_orders.append(np.asarray(order, dtype=np.int64))
            return
        if not self._store:
            self._store = {
                name: np.empty((self.capacity, *array.shape[1:]), dtype=array.dtype) for name, array in fields.items()
            }
            self._order = np.empty(self.capacity, dtype=np.int64)
        stored = min(start, self.capacity)
        fill = min(count, self.capacity - stored)
        if fill:
            for name, array in fields.items():
                self._store[name][stored : stored + fill] = array[:fill]
            self._order[stored : stored + fill] = order[:fill]
        if fill == count:
            return
        positions = np.arange(start + fill, start + count, dtype=np.int64)
        slots = self._rng.integers(0, positions + 1)
        accepted = np.flatnonzero(slots < self.capacity)
        if accepted.size == 0:
            return
        # Keep the last item drawn for each slot (a later item overwrites an earlier one, as sequentially).
        reversed_slots = slots[accepted][::-1]
        unique_slots, first_in_reversed = np.unique(reversed_slots, return_index=True)
        winners = accepted[::-1][first_in_reversed]
        for name, array in fields.items():
            self._store[name][unique_slots] = array[fill:][winners]
        self._order[unique_slots] = order[fill:][winners]

    def __len__(self) -> int:
        return self.seen if self.capacity is None else min(self.seen, self.capacity)

    def nbytes(self) -> int:
        """Bytes the kept items take (capped: the preallocated arrays, whatever the stream length)."""
        if self.capacity is None:
            return sum(a.nbytes for part in self._parts for a in part.values()) + sum(
                o.nbytes for o in self._part_orders
            )
        return sum(array.nbytes for array in self._store.values()) + self._order.nbytes

    def result(
        self, empty: dict[str, tuple[tuple[int, ...], np.dtype]] | None = None, with_order: bool = False
    ) -> dict[str, np.ndarray]:
        """The kept items, in the order they arrived (and their ``order`` keys as ``"order"`` if ``with_order``).
        ``empty`` gives each field's item shape and dtype when no item arrived (``{"points": ((3,), np.float32),
        ...}``). A capped reservoir hands its arrays over one field at a time: call it once, at the end."""
        if self.seen == 0:
            result = {name: np.empty((0, *shape), dtype=dtype) for name, (shape, dtype) in (empty or {}).items()}
            return {**result, "order": np.empty(0, dtype=np.int64)} if with_order else result
        if self.capacity is None:
            names = self._parts[0].keys()
            result = {name: np.concatenate([part[name] for part in self._parts]) for name in names}
            if with_order:
                result["order"] = np.concatenate(self._part_orders)
            return result
        if self._handed_over:
            raise RuntimeError("PointReservoir.result() hands the kept items over once; it was already called")
        self._handed_over = True
        size = len(self)
        permutation = np.argsort(self._order[:size], kind="stable")
        result = {"order": self._order[:size][permutation]} if with_order else {}
        self._order = np.empty(0, dtype=np.int64)
        # One field at a time, dropping the stored copy as it goes: at most one field is held twice.
        for name in list(self._store):
            result[name] = self._store.pop(name)[:size][permutation]
        return result


__all__ = [
    "PointReservoir",
    "interpolate_percentile",
    "order_statistics",
    "conf_threshold_from_text",
    "parse_conf_threshold",
    "percentile_position",
    "resolve_conf_threshold",
]
