"""The cache policies that ship with the package, by registry.

Importing this module registers every built-in compressor (``none``, ``evict``, ``merge``, ``hybrid``), scorer
(``ffn``, ``clces``) and budget allocation (``uniform``, ``dynamic``); `StreamCacheConfig` validates its names
against these registries. A policy defined elsewhere registers itself with the same decorator and is then accepted
by name like the built-in ones (`docs/cache.md`, "Adding a policy").
"""

from __future__ import annotations

from .cache_budget import BUDGET_ALLOCATORS, DynamicBudgetAllocator, UniformBudgetAllocator
from .compress_base import COMPRESSORS, NoCompressor
from .compress_evict import EvictCompressor
from .compress_hybrid import HybridCompressor
from .compress_merge import MergeCompressor
from .score_base import SCORERS
from .score_clces import CLCESScorer
from .score_ffn_norm import FFNNormScorer

BUILTIN_POLICIES = (
    NoCompressor,
    EvictCompressor,
    MergeCompressor,
    HybridCompressor,
    FFNNormScorer,
    CLCESScorer,
    UniformBudgetAllocator,
    DynamicBudgetAllocator,
)

__all__ = ["BUDGET_ALLOCATORS", "BUILTIN_POLICIES", "COMPRESSORS", "SCORERS"]
