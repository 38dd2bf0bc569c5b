"""Compressor interface: triage of one cache layer back to its budget.

Given a ranking ``r [B, T]`` (higher = keep, protected tokens at ``+inf``) and a budget ``B_l``, the top ``B_l``
tokens are *retained* and the others are *out*; a policy decides which of the out tokens are merged into retained
ones and which are evicted. Policies are small classes registered by name (``none``, ``evict``, ``merge``,
``hybrid``) that build themselves from the cache config (`Compressor.from_cache_config`); a new policy is one new
class.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import torch

from .registry import Registry

if TYPE_CHECKING:
    from .cache_layer_per_head import PerHeadLayer
    from .cache_protocols import CompressibleLayer
    from .configuration_streamvggt import StreamCacheConfig

COMPRESSORS = Registry("compressor")

# Triage labels (also used by the triage maps): retained, merged, evicted, protected; EMPTY marks the unfilled slots
# a static-shape layer's triage spans (never a stored token, never counted).
RETAINED, MERGED, EVICTED, PROTECTED, EMPTY = 0, 1, 2, 3, 4


@dataclass
class TriageResult:
    """What happened to the ``T`` tokens of one layer in one step.

    Attributes
    ----------
    labels : torch.Tensor
        ``[B, T]`` int8 labels (``RETAINED``, ``MERGED``, ``EVICTED``, ``PROTECTED``) in the slot order before
        compaction. `retained`, `merged` and `evicted` count them per stream (``[B]``; retained excludes protected
        tokens).
    """

    labels: torch.Tensor

    @property
    def retained(self) -> torch.Tensor:
        return (self.labels == RETAINED).sum(-1)

    @property
    def merged(self) -> torch.Tensor:
        return (self.labels == MERGED).sum(-1)

    @property
    def evicted(self) -> torch.Tensor:
        return (self.labels == EVICTED).sum(-1)


def _order_and_ranks(ranking: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    order = ranking.argsort(dim=-1, descending=True, stable=True)
    ranks = torch.empty_like(order)
    ranks.scatter_(-1, order, torch.arange(order.shape[-1], device=order.device).expand_as(order))
    return order, ranks


def rank_slots(ranking: torch.Tensor) -> torch.Tensor:
    """Position of every slot in the descending order of ``ranking`` (0 = best), ``[B, T]``; ties keep slot order."""
    return _order_and_ranks(ranking)[1]


CompressorT = TypeVar("CompressorT", bound="Compressor")


class Compressor:
    """Base policy. Subclasses implement `merge_count` (how many out tokens are merged, the rest are evicted).

    ``compress(layer, ranking, budget)`` runs the triage on a layer's storage in place and returns a `TriageResult`.
    Nothing happens when the layer holds at most ``budget`` tokens. A policy with parameters overrides
    `from_cache_config` to read them from the `StreamCacheConfig`.

    With a static-shape layer (`torch.compile`), ``budget`` and the layer's filled count are device tensors and
    `merge_count` receives an integer tensor: a policy written with plain arithmetic (``num_out // 2``) works on
    both; the triage then never branches on a value on the device (no host synchronisation).
    """

    #: Whether the policy bounds the cache at all (``none`` does not).
    bounded: bool = True
    merge_into_protected: bool = False
    #: Whether the policy can keep a different set per head (``head_selection="per_head"``): evicting ones only.
    selects_per_head: bool = False
    #: Whether the policy ignores the ranking and decides from the tokens' metadata alone (``window``).
    ranks_itself: bool = False

    @classmethod
    def from_cache_config(cls: type[CompressorT], cache_config: StreamCacheConfig) -> CompressorT:
        """The policy configured by ``cache_config`` (the base class takes no parameters)."""
        return cls()

    def merge_count(self, num_out: Any) -> Any:
        """How many of the ``num_out`` tokens that leave are merged (an int, or an int64 tensor with static shapes);
        must not decrease when ``num_out`` grows."""
        raise NotImplementedError

    def compress(
        self, layer: CompressibleLayer, ranking: torch.Tensor, budget: int | torch.Tensor
    ) -> TriageResult | None:
        """Retain the top ``budget`` slots of ``ranking [B, extent]``; merge or evict the others; compact."""
        stored = layer.filled
        if not self.bounded or (isinstance(stored, int) and isinstance(budget, int) and stored <= budget):
            return None
        extent = ranking.shape[1]
        protected = layer.meta.protected[:, :extent]
        valid = layer.valid_slots()  # None: every slot of the extent is filled
        if valid is not None:
            ranking = torch.where(valid, ranking, float("-inf"))  # unfilled slots rank last
        order, ranks = _order_and_ranks(ranking)
        keep = ranks < budget
        if valid is not None:
            keep &= valid
        num_out = stored - budget
        num_out = num_out.clamp_min(0) if isinstance(num_out, torch.Tensor) else max(num_out, 0)
        num_merged = self.merge_count(num_out)
        merged = ~keep & (ranks < budget + num_merged)
        if valid is not None:
            merged &= valid
        max_merged = int(self.merge_count(layer.max_out(budget)))  # a Python bound: the sources' static size
        if max_merged > 0:
            positions = budget + torch.arange(max_merged, device=ranking.device)
            source_slots = order.gather(1, positions.clamp_max(extent - 1).expand(order.shape[0], -1))
            source_valid = (torch.arange(max_merged, device=ranking.device) < num_merged).unsqueeze(0)
            targets = keep & (self.merge_into_protected | ~protected)
            merge_into_targets(layer, merged, targets, source_slots=source_slots, source_valid=source_valid)
        # Labels with `where` rather than masked assignments (each of those would synchronise with the host).
        labels = torch.where(merged, MERGED, EVICTED)
        labels = torch.where(keep, RETAINED, labels)
        if valid is None:
            labels = torch.where(protected, PROTECTED, labels).to(torch.int8)
        else:
            labels = torch.where(protected & valid, PROTECTED, labels)
            labels = torch.where(valid, labels, EMPTY).to(torch.int8)
        new_count = torch.clamp(stored, max=budget) if isinstance(stored, torch.Tensor) else min(stored, budget)
        layer.keep_slots(keep, new_count, max_movers=layer.max_out(budget))
        return TriageResult(labels=labels)


    def compress_unranked(self, layer: CompressibleLayer, budget: int | torch.Tensor) -> TriageResult | None:
        """Compress with no ranking, for a policy that decides from the tokens' metadata (`ranks_itself`)."""
        raise ValueError(f"compressor {type(self).__name__} needs a ranking (it does not rank by itself)")

    def compress_per_head(self, layer: PerHeadLayer, ranking: torch.Tensor, budget: int) -> TriageResult | None:
        """Per-head eviction: every head keeps its own top ``budget`` slots of ``ranking [B, H, extent]`` (protected
        slots at ``+inf``, so kept by every head), in slot order; the labels are head 0's."""
        if not self.selects_per_head:
            raise ValueError(f"compressor {type(self).__name__} cannot select per head (it merges)")
        stored = layer.filled
        if stored <= budget:
            return None
        keep = rank_slots(ranking) < budget  # [B, H, extent]
        protected = layer.meta.protected[:, : ranking.shape[-1]].clone()  # read before the compaction moves it
        labels = torch.where(keep[:, 0], RETAINED, EVICTED)
        labels = torch.where(protected, PROTECTED, labels).to(torch.int8)
        layer.keep_heads(keep, min(stored, budget))
        return TriageResult(labels=labels)


def merge_into_targets(
    layer: CompressibleLayer,
    sources: torch.Tensor,
    targets: torch.Tensor,
    source_slots: torch.Tensor | None = None,
    source_valid: torch.Tensor | None = None,
) -> None:
    """Fuse every source token into its most similar target, mass-weighted, with one accumulating scatter
    (``index_put_(accumulate=True)``) per buffer.

    Similarity is the head-averaged cosine of keys. For a target ``j`` with sources ``S_j``:
    ``k_j <- (m_j k_j + sum_i m_i k_i) / (m_j + sum_i m_i)`` (the same for ``v_j``), ``m_j <- m_j + sum_i m_i`` and
    the merged counts add up; this equals the paper's sequential fusion with mass accumulation. A stream without
    any target keeps its targets unchanged (its sources are then evicted).

    Parameters
    ----------
    layer : CompressibleLayer
        The layer's storage; ``sources`` and ``targets`` cover its first ``T`` slots.
    sources : torch.Tensor
        ``[B, T]`` bool, the same number per stream.
    targets : torch.Tensor
        ``[B, T]`` bool, candidate targets.
    source_slots : torch.Tensor, optional
        ``[B, m]`` slot indices of the sources, if the caller has them (otherwise found with a host sync).
    source_valid : torch.Tensor, optional
        ``[1 or B, m]`` bool: which of ``source_slots`` are real sources (static shapes pad them to a fixed ``m``).
    """
    batch, stored = sources.shape
    keys, meta = layer.keys[:, :, :stored], layer.meta
    batch_index = torch.arange(batch, device=sources.device).unsqueeze(1)
    if source_slots is None:
        source_slots = sources.nonzero()[:, 1].view(batch, -1)  # [B, m]
    weight = targets.any(-1, keepdim=True)  # [B, 1]: a stream without targets merges nothing
    if source_valid is not None:
        weight = weight & source_valid

    # Head-averaged cosine as one matmul: per-head normalised keys laid out [B, T, H*D], so the dot product of two
    # rows is the sum over heads of the per-head cosines (the 1/H factor does not change the argmax).
    normalised = torch.nn.functional.normalize(keys.float().transpose(1, 2), dim=-1).reshape(batch, stored, -1)
    similarity = torch.bmm(normalised[batch_index, source_slots], normalised.transpose(1, 2))  # [B, m, T]
    similarity = torch.where(targets.unsqueeze(1), similarity, float("-inf"))
    target_slots = similarity.max(dim=-1).indices  # [B, m]

    # k_j <- k_j * (m_j / M_j) + sum_i (m_i / M_j) k_i with M_j = m_j + sum_i m_i. Untouched slots are never
    # written; a target hit by several sources gets the same rescaled value written once per hit (idempotent),
    # then every source adds its share with one accumulating index_put. A padded source carries no mass: its target
    # is rescaled by exactly 1 and receives exactly 0.
    source_mass = torch.where(weight, meta.mass[batch_index, source_slots], 0.0)  # [B, m]
    target_index = (batch_index.expand_as(target_slots), target_slots)
    total_mass = meta.mass[:, :stored].index_put(target_index, source_mass, accumulate=True)  # M_j on targets
    target_total = total_mass[batch_index, target_slots]  # [B, m]
    keep_share = (meta.mass[batch_index, target_slots] / target_total)[..., None, None]  # [B, m, 1, 1]
    source_share = (source_mass / target_total)[..., None, None]
    heads = torch.arange(keys.shape[1], device=keys.device).view(1, 1, -1)
    index = (batch_index.unsqueeze(-1), target_slots.unsqueeze(-1), heads)
    for buffer in (layer.keys, layer.values):
        view = buffer.transpose(1, 2)  # [B, capacity, H, D] view: (stream, slot, head) indexing
        contribution = view[batch_index, source_slots].float() * source_share
        contribution = torch.where(weight[..., None, None], contribution, 0.0).to(buffer.dtype)
        view[batch_index, target_slots] = (view[batch_index, target_slots].float() * keep_share).to(buffer.dtype)
        view.index_put_(index, contribution, accumulate=True)
    merged_counts = torch.where(weight, meta.merged[batch_index, source_slots], 0)
    meta.merged.index_put_(target_index, merged_counts, accumulate=True)
    meta.mass[:, :stored] = total_mass


@COMPRESSORS.register("none")
@dataclass
class NoCompressor(Compressor):
    """No budget: the cache keeps every token (upstream StreamVGGT; memory grows linearly)."""

    bounded = False

    def merge_count(self, num_out: Any) -> Any:
        return 0


__all__ = [
    "COMPRESSORS",
    "Compressor",
    "EMPTY",
    "EVICTED",
    "MERGED",
    "NoCompressor",
    "PROTECTED",
    "RETAINED",
    "TriageResult",
    "merge_into_targets",
    "rank_slots",
]
