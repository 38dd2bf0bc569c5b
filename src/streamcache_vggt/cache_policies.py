"""The cache policies that ship with the package, by registry.

Importing this module registers every built-in compressor (``none``, ``evict``, ``merge``, ``hybrid``, ``window``),
scorer (``ffn``, ``clces``, ``key_diversity``, ``repr_shift``) and budget allocation (``uniform``, ``dynamic``,
``softmax``). A cache validates the names of its `StreamCacheConfig` against these registries when it is built
(`check_policy_names`; the config itself imports none of them). A policy defined elsewhere registers itself with
the same decorator and is then accepted by name like the built-in ones (`docs/cache.md`, "Adding a policy"). The
published codes' policies are presets of these parts (`upstream_presets.upstream_cache_config`, re-exported here
so that remote code ships them).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .cache_budget import BUDGET_ALLOCATORS, DynamicBudgetAllocator, SoftmaxBudgetAllocator, UniformBudgetAllocator
from .compress_base import COMPRESSORS, NoCompressor
from .compress_evict import EvictCompressor
from .compress_hybrid import HybridCompressor
from .compress_merge import MergeCompressor
from .compress_window import WindowCompressor
from .score_base import SCORERS
from .score_clces import CLCESScorer
from .score_ffn_norm import FFNNormScorer
from .score_key_diversity import KeyDiversityScorer
from .score_repr_shift import ReprShiftScorer
from .upstream_presets import upstream_cache_config

if TYPE_CHECKING:
    from .configuration_streamvggt import StreamCacheConfig

BUILTIN_POLICIES = (
    NoCompressor,
    EvictCompressor,
    MergeCompressor,
    HybridCompressor,
    WindowCompressor,
    FFNNormScorer,
    CLCESScorer,
    KeyDiversityScorer,
    ReprShiftScorer,
    UniformBudgetAllocator,
    DynamicBudgetAllocator,
    SoftmaxBudgetAllocator,
)

#: The cache config fields that name a registered policy, with their registry.
POLICY_FIELDS = (("compressor", COMPRESSORS), ("scorer", SCORERS), ("budget_allocation", BUDGET_ALLOCATORS))


def check_policy_names(cache_config: StreamCacheConfig) -> None:
    """Refuse a cache config naming an unregistered policy, naming the field and the known names.

    Called when a cache is built, before any policy is, so a rejected config builds nothing.
    """
    for field, registry in POLICY_FIELDS:
        registry.check(getattr(cache_config, field), field)


def compressor_bounds_the_cache(name: str) -> bool:
    """Whether the compressor registered as ``name`` bounds the cache (``none`` does not); an unknown name is the
    registry's `ValueError` naming the known ones."""
    COMPRESSORS.check(name, "compressor")
    return bool(COMPRESSORS.get(name).bounded)


__all__ = [
    "BUDGET_ALLOCATORS",
    "BUILTIN_POLICIES",
    "COMPRESSORS",
    "POLICY_FIELDS",
    "SCORERS",
    "check_policy_names",
    "compressor_bounds_the_cache",
    "upstream_cache_config",
]
