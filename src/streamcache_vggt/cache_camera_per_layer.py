"""`PerLayerCameraCache`: camera-trunk caches of different lengths, one budget per trunk block (OVGGT's camera policy).

Chosen by ``camera_budget_allocation="softmax"`` (`camera_cache_for`); the default ``"uniform"`` keeps
`StreamCameraCache`, whose caches all hold the same number of entries in one storage. Here each trunk block has one
cache shared by the refinement iterations (``camera_cache_mode="reference"``), in a `PerHeadLayer` of its own, and:

* **budgets**: once per frame, ``int(camera_budget * softmax((1 - s_l) / budget_temperature))`` per block, ``s_l``
  the block's score at its last compression of the frame's *last* iteration (0 before any: an equal split) — the
  `SoftmaxBudgetAllocator` of the global layers over the trunk blocks. The stream's first frame never compresses.
* **when**: in every attention call, after the call's entry (``frame * iterations + iteration``) is appended and
  before it attends, so an entry can leave before its own call sees it.
* **what is kept**: a protected *prefix* of ``iterations * (1 + n)`` entries in cache order (``n`` history anchors,
  `cache_selection.history_anchor_count`); of the rest, block 0 keeps per head the keys least similar to the head's
  mean key (no previous block to read), blocks 1.. rank with ``repr_shift`` at a new-entry weight of
  `CAMERA_NEW_ENTRY_WEIGHT`, one selection for the heads. The survivors keep their order.
* **anchors**: at the step end of a frame that registers a history anchor, the last ``iterations`` entries move into
  the prefix; once the anchors are full (FIFO) the oldest history anchor's entries move to the end, as candidates
  (`anchor_reordering`).

Ties: a call has one new entry, whose min-max normalised score is therefore exactly 0, as is the least diverse old
entry's; at a boundary between the two the stable ranking keeps the older one (``docs/cache.md``, "Published
policies"). A budget at or below the protected prefix keeps the prefix (the whole cache when it is shorter), where
OVGGT's code fails with a negative split size.
"""

from __future__ import annotations

import torch

from .cache_budget import SoftmaxBudgetAllocator
from .cache_camera import StreamCameraCache
from .cache_layer_per_head import PerHeadLayer
from .cache_prefix_anchors import CoverageAnchors
from .cache_selection import compress_without_ffn_scores, history_anchor_count
from .cache_token_meta import TokenMeta
from .compress_base import Compressor
from .compress_evict import EvictCompressor
from .configuration_streamvggt import DEFAULT_CAMERA_FRAMES, StreamCacheConfig
from .score_ranking import TokenRanker
from .score_repr_shift import ReprShiftScorer

#: The camera trunk's new-entry weight: OVGGT's camera head calls its blocks with the default ``importance_weight``
#: (0.5), whatever the aggregator's is. With one new entry per call its normalised score is 0 anyway, so the weight
#: only scales the old entries' scores (and the budget score).
CAMERA_NEW_ENTRY_WEIGHT = 0.5


def anchor_reordering(length: int, prefix: int, entries: int, fifo: bool) -> torch.Tensor:
    """The slot order after an anchor registration: ``[length']`` slot positions (``prefix`` is the anchor zone
    *after* the registration, ``entries`` one frame's entries).

    Without FIFO the last ``entries`` slots move to the end of the old zone; with FIFO the slots of the oldest
    history anchor (right after frame 0's) leave the zone for the end and the last ``entries`` slots take their
    place. The slices follow Python's slicing rules, so a cache barely longer than the zone gets OVGGT's exact
    result (some entries twice).
    """
    slots = torch.arange(length)
    newest = length - entries
    if fifo:
        oldest = slice(entries, 2 * entries)
        pieces = [slots[:entries], slots[2 * entries : prefix], slots[newest:], slots[prefix:newest], slots[oldest]]
    else:
        zone = prefix - entries
        pieces = [slots[:zone], slots[newest:], slots[zone:newest]]
    return torch.cat(pieces)


class PerLayerCameraCache:
    """One cache per camera-trunk block, each with its own budget (see the module docstring).

    Parameters
    ----------
    trunk_depth : int
        Blocks of the camera trunk.
    iterations : int
        Refinement iterations (entries a frame adds to every cache).
    cache_config : StreamCacheConfig
        ``camera_budget`` (the total; `None`: `DEFAULT_CAMERA_FRAMES` frames per cache), ``budget_temperature`` and
        the prefix-anchor options.
    """

    mode = "reference"

    def __init__(
        self, trunk_depth: int, iterations: int, cache_config: StreamCacheConfig,
        prefix_anchors: CoverageAnchors | None = None,
    ):
        self.trunk_depth = trunk_depth
        self.prefix_anchors = prefix_anchors  # the global cache's coverage anchors (shared: one count for both)
        self.iterations = iterations
        self.num_caches = trunk_depth
        self.cache_config = cache_config
        total = cache_config.camera_budget
        if total is None:
            total = DEFAULT_CAMERA_FRAMES * iterations * trunk_depth
        self.budgets = SoftmaxBudgetAllocator(total, trunk_depth, anchor_max=0,
                                              temperature=cache_config.budget_temperature)
        self.ranker = TokenRanker(scorer=ReprShiftScorer(weight=CAMERA_NEW_ENTRY_WEIGHT))
        self.compressor = EvictCompressor()
        self.layers = [PerHeadLayer(0, tokens_per_frame=iterations) for _ in range(trunk_depth)]
        self.frames_seen = 0
        self._calls = [0] * trunk_depth
        self._step_meta: TokenMeta | None = None
        self._step_budgets: list[int] | None = None

    def layer_index(self, iteration: int, block: int) -> int:
        return block

    @property
    def entries_per_frame(self) -> int:
        return self.iterations

    def prefix(self, frame_index: int) -> int:
        """The protected entries of every cache while frame ``frame_index`` streams (frame 0's plus one frame's per
        history anchor)."""
        return self.iterations * (1 + history_anchor_count(self.cache_config, frame_index, self.prefix_anchors))

    @property
    def layer_budgets(self) -> list[int]:
        """This frame's budget per trunk block (the equal split before the first compression)."""
        return self.budgets.budgets

    @property
    def last_scores(self) -> list[float]:
        """Every block's score at its last compression of a frame's last iteration (0 before the first)."""
        return [0.0 if score is None else score for score in self.budgets.mean_scores]

    def reserve(self, budget: int, frames_per_step: int, static_shapes: bool) -> None:
        """Bound every cache (on a bounded stream's first frame): the largest budget a block can get, or the
        largest prefix, plus a frame's entries."""
        if static_shapes:
            raise ValueError('camera_budget_allocation="softmax" runs with eager storage only; expected '
                             "static_shapes=False")
        reserve = self.block_reservation()
        self.layers = [PerHeadLayer(reserve, 0, tokens_per_frame=self.iterations) for _ in range(self.trunk_depth)]

    def block_reservation(self) -> int:
        """The entries every block's cache reserves (its budgets configured): the largest budget a block can get or
        the largest prefix, plus one frame's calls and an anchor reordering's repeats (a restored session's blocks
        are checked against it)."""
        self.budgets.configure(self.iterations, (0, 0))
        largest = max(self.budgets.max_layer_budget(), self.prefix(2**62))
        return largest + 2 * self.iterations

    def enable_static_shapes(self) -> None:
        raise ValueError(
            'camera_budget_allocation="softmax" runs with eager storage only; expected static_shapes=False'
        )

    def begin_step(self, batch: int, frame_indices: torch.Tensor, device: torch.device) -> None:
        # One frame per step (reference mode): entry `iteration` of the frame is token `iteration` of its meta.
        self._step_meta = TokenMeta.for_new_tokens(batch, frame_indices, self.iterations, device)
        self._calls = [0] * self.trunk_depth
        self._step_budgets = None
        if self.frames_seen > 0 and self.layers[0].bounded:
            self.budgets.reallocate()
            self._step_budgets = self.budgets.budgets

    def update(
        self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Append this call's entry to block ``layer_idx``'s cache, bring it back to its budget, and return what is
        left to attend to."""
        if self._step_meta is None:
            raise RuntimeError("PerLayerCameraCache.update called outside a step (the model calls begin_step first)")
        iteration = self._calls[layer_idx]
        self._calls[layer_idx] = iteration + 1
        meta = self._step_meta.to(key_states.device)
        entry = TokenMeta(**{name: tensor[:, iteration : iteration + 1] for name, tensor in meta.items()})
        layer = self.layers[layer_idx]
        layer.update(key_states, value_states, token_meta=entry)
        if self._step_budgets is not None:
            # Block 0 has no previous block's score: the key-diversity fallback, per head. The later blocks' one new
            # entry normalises to 0 whatever its score, so a zero stands for the previous block's.
            new_scores = None if layer_idx == 0 else layer.place_new(key_states.new_zeros(key_states.shape[0], 1))
            _, score = compress_without_ffn_scores(
                layer, self.compressor, self.ranker, self._step_budgets[layer_idx], self.prefix(self.frames_seen),
                new_scores,
            )
            if score is not None and iteration == self.iterations - 1:  # the frame's last iteration sets the score
                self.budgets.observe(layer_idx, score)
        length = layer.length
        return layer.keys[:, :, :length], layer.values[:, :, :length]

    def attention_mask(self, layer_idx: int) -> torch.Tensor | None:
        return None  # one entry per call attends to the whole cache

    def commit(self) -> None:
        if len(set(self._calls)) > 1:
            raise RuntimeError(f"camera caches received unequal numbers of entries this step: {self._calls}")
        self.frames_seen += 1
        self._step_meta = None

    def compress(self, budget: int, compressor: Compressor) -> None:
        """The step end (after `commit`): every call compressed already; a frame that registered a history anchor
        moves its entries into the prefix (`anchor_reordering`). ``budget`` and ``compressor`` are the uniform
        split's, unused."""
        frame = self.frames_seen - 1
        interval = self.cache_config.prefix_anchor_interval
        if interval <= 0 or frame == 0 or frame % interval != 0:
            return
        self._reorder(self.prefix(frame), frame // interval > self.cache_config.prefix_max_anchors)

    def register_prefix_anchor(self, fifo: bool) -> None:
        """A coverage anchor registered after the last frame (`CoverageAnchors.after_frame`, which counted it): its
        entries move into the prefix at once (upstream's ``sync_anchor_change`` after its coverage decision)."""
        self._reorder(self.prefix(self.frames_seen), fifo)

    def _reorder(self, prefix: int, fifo: bool) -> None:
        for layer in self.layers:
            if layer.length > prefix:
                layer.reorder_slots(anchor_reordering(layer.length, prefix, self.iterations, fifo))

    def set_protection(self, frames: torch.Tensor, value: bool) -> None:
        """Dynamic anchors do not reach these caches: what they protect is their prefix."""

    def token_identities(self, layer_idx: int) -> torch.Tensor:
        """``[B, heads, N]`` ``frame * iterations + iteration`` of every entry block ``layer_idx``'s cache holds, per
        head, in cache order."""
        layer = self.layers[layer_idx]
        if not layer.is_initialized:
            return torch.empty(0, 0, 0, dtype=torch.long)
        return layer.token_identities().clone()

    def stored_tokens(self) -> list[int]:
        return [layer.length for layer in self.layers]

    def memory_bytes(self) -> int:
        return sum(layer.memory_bytes() for layer in self.layers)

    def reset(self) -> None:
        self.layers = [PerHeadLayer(0, tokens_per_frame=self.iterations) for _ in range(self.trunk_depth)]
        self.budgets.reset()
        self.frames_seen = 0
        self._calls = [0] * self.trunk_depth
        self._step_meta = None
        self._step_budgets = None


def camera_cache_for(
    trunk_depth: int, iterations: int, cache_config: StreamCacheConfig, prefix_anchors: CoverageAnchors | None = None
) -> StreamCameraCache | PerLayerCameraCache:
    """The camera caches a config asks for: per-layer budgets (``camera_budget_allocation="softmax"``, protecting the
    prefix of ``prefix_anchors``' count when given) or the uniform split in one storage (the default)."""
    if cache_config.camera_budget_allocation == "softmax":
        return PerLayerCameraCache(trunk_depth, iterations, cache_config, prefix_anchors)
    return StreamCameraCache(trunk_depth, iterations, cache_config.camera_cache_mode)


__all__ = ["CAMERA_NEW_ENTRY_WEIGHT", "PerLayerCameraCache", "anchor_reordering", "camera_cache_for"]
