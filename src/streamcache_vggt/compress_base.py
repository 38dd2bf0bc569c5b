"""Compressor interface: triage of one cache layer back to its budget.

Given a ranking ``r [B, T]`` (higher = keep, protected tokens at ``+inf``) and a budget ``B_l``, the top ``B_l``
tokens are *retained* and the others are *out*; a policy decides which of the out tokens are merged into retained
ones and which are evicted. Policies are small classes registered by name (``none``, ``evict``, ``merge``,
``hybrid``) that build themselves from the cache config (`Compressor.from_cache_config`); a new policy is one new
class.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import torch

from .registry import Registry

if TYPE_CHECKING:
    from .cache_protocols import CompressibleLayer
    from .configuration_streamvggt import StreamCacheConfig

COMPRESSORS = Registry("compressor")

# Triage labels (also used by the triage maps): retained, merged, evicted, protected.
RETAINED, MERGED, EVICTED, PROTECTED = 0, 1, 2, 3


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
    """

    #: Whether the policy bounds the cache at all (``none`` does not).
    bounded: bool = True
    merge_into_protected: bool = False

    @classmethod
    def from_cache_config(cls: type[CompressorT], cache_config: StreamCacheConfig) -> CompressorT:
        """The policy configured by ``cache_config`` (the base class takes no parameters)."""
        return cls()

    def merge_count(self, num_out: int) -> int:
        raise NotImplementedError

    def compress(self, layer: CompressibleLayer, ranking: torch.Tensor, budget: int) -> TriageResult | None:
        stored = layer.length
        protected = layer.meta.protected[:, :stored]
        if not self.bounded or stored <= budget:
            return None
        order, ranks = _order_and_ranks(ranking)
        keep = ranks < budget
        num_out = stored - budget
        num_merged = self.merge_count(num_out)
        merged = ~keep & (ranks < budget + num_merged)
        if num_merged:
            targets = keep & (self.merge_into_protected | ~protected)
            merge_into_targets(layer, merged, targets, source_slots=order[:, budget : budget + num_merged])
        # Labels with `where` rather than masked assignments (each of those would synchronise with the host).
        labels = torch.where(merged, MERGED, EVICTED)
        labels = torch.where(keep, RETAINED, labels)
        labels = torch.where(protected, PROTECTED, labels).to(torch.int8)
        layer.keep_slots(keep)
        return TriageResult(labels=labels)


def merge_into_targets(
    layer: CompressibleLayer, sources: torch.Tensor, targets: torch.Tensor, source_slots: torch.Tensor | None = None
) -> None:
    """Fuse every source token into its most similar target, mass-weighted, with one accumulating scatter
    (``index_put_(accumulate=True)``) per buffer.

    Similarity is the head-averaged cosine of keys. For a target ``j`` with sources ``S_j``:
    ``k_j <- (m_j k_j + sum_i m_i k_i) / (m_j + sum_i m_i)`` (the same for ``v_j``), ``m_j <- m_j + sum_i m_i`` and
    the merged counts add up; this equals the paper's sequential fusion with mass accumulation.

    Parameters
    ----------
    layer : CompressibleLayer
        The layer's storage (its first ``length`` slots).
    sources : torch.Tensor
        ``[B, T]`` bool, the same number per stream.
    targets : torch.Tensor
        ``[B, T]`` bool, candidate targets (at least one per stream).
    source_slots : torch.Tensor, optional
        ``[B, m]`` slot indices of the sources, if the caller has them (saves a host sync).
    """
    batch, stored = sources.shape
    if not bool(targets.any(-1).all()):
        return  # nothing to merge into (all retained tokens are protected): the sources are evicted
    keys, meta = layer.keys[:, :, :stored], layer.meta
    batch_index = torch.arange(batch, device=sources.device).unsqueeze(1)
    if source_slots is None:
        source_slots = sources.nonzero()[:, 1].view(batch, -1)  # [B, m]

    # Head-averaged cosine as one matmul: per-head normalised keys laid out [B, T, H*D], so the dot product of two
    # rows is the sum over heads of the per-head cosines (the 1/H factor does not change the argmax).
    normalised = torch.nn.functional.normalize(keys.float().transpose(1, 2), dim=-1).reshape(batch, stored, -1)
    similarity = torch.bmm(normalised[batch_index, source_slots], normalised.transpose(1, 2))  # [B, m, T]
    similarity = torch.where(targets.unsqueeze(1), similarity, float("-inf"))
    target_slots = similarity.max(dim=-1).indices  # [B, m]

    # k_j <- k_j * (m_j / M_j) + sum_i (m_i / M_j) k_i with M_j = m_j + sum_i m_i. Untouched slots are never
    # written; a target hit by several sources gets the same rescaled value written once per hit (idempotent),
    # then every source adds its share with one accumulating index_put.
    source_mass = meta.mass[batch_index, source_slots]  # [B, m]
    target_index = (batch_index.expand_as(target_slots), target_slots)
    total_mass = meta.mass[:, :stored].index_put(target_index, source_mass, accumulate=True)  # M_j on targets
    target_total = total_mass[batch_index, target_slots]  # [B, m]
    keep_share = (meta.mass[batch_index, target_slots] / target_total)[..., None, None]  # [B, m, 1, 1]
    source_share = (source_mass / target_total)[..., None, None]
    heads = torch.arange(keys.shape[1], device=keys.device).view(1, 1, -1)
    index = (batch_index.unsqueeze(-1), target_slots.unsqueeze(-1), heads)
    for buffer in (layer.keys, layer.values):
        view = buffer.transpose(1, 2)  # [B, capacity, H, D] view: (stream, slot, head) indexing
        contribution = (view[batch_index, source_slots].float() * source_share).to(buffer.dtype)
        view[batch_index, target_slots] = (view[batch_index, target_slots].float() * keep_share).to(buffer.dtype)
        view.index_put_(index, contribution, accumulate=True)
    meta.merged.index_put_(target_index, meta.merged[batch_index, source_slots], accumulate=True)
    meta.mass[:, :stored] = total_mass


@COMPRESSORS.register("none")
@dataclass
class NoCompressor(Compressor):
    """No budget: the cache keeps every token (upstream StreamVGGT; memory grows linearly)."""

    bounded = False

    def merge_count(self, num_out: int) -> int:
        return 0


__all__ = [
    "COMPRESSORS",
    "Compressor",
    "EVICTED",
    "MERGED",
    "NoCompressor",
    "PROTECTED",
    "RETAINED",
    "TriageResult",
    "merge_into_targets",
    "rank_slots",
]
