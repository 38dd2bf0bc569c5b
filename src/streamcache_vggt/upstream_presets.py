"""`upstream_cache_config`: the published streaming memory policies as cache configs of this package.

Each preset takes the upstream code's own argument names and defaults and returns a `StreamCacheConfig` built from
the package's named options (`docs/cache.md`, "Published policies"): nothing is copied from the upstream codes, the
presets only choose options that any policy can use.

* ``"streamvggt"`` (StreamVGGT): no policy, every token kept, the camera cache shared by the refinement iterations
  as upstream's streaming code does.
* ``"infinitevggt"`` (x2zz007/InfiniteVGGT @ 0217633): ``total_budget`` tokens over the global layers, split by
  ``int(total * softmax((1 - last_scores) / 0.5))`` (``budget_allocation="softmax"``); frame 0 kept; each head keeps
  the keys least similar to its mean normalised key (``scorer="key_diversity"``, ``head_selection="per_head"``,
  ``compressor="evict"``); compression runs before the new frame attends (``compression_order=
  "before_attention"``); the camera caches are unbounded (upstream has no camera policy) and there are no history
  anchors.
* ``"ovggt"`` (VAISR/OVGGT @ e58ab59): ``total_budget`` tokens over the global layers split by the same softmax;
  ``repr_shift`` (``eviction_strategy``: ``"repr_shift_spatial"`` smooths the patch scores by ``spatial_alpha``,
  ``"repr_shift"`` does not; new tokens weighted by ``importance_weight``), global layer 0 per head; compression before
  attention; a protected prefix grown by history anchors (``max_anchors``, ``anchor_keep_ratio``), registered by
  coverage (upstream's default, ``coverage_threshold``: ``prefix_anchor_coverage``, `cache_prefix_anchors`, the same
  ``torch.randperm`` draws as upstream, so equal runs need the same ``torch.manual_seed``) or every
  ``anchor_interval`` frames. Its camera trunk too (``camera_budget_allocation="softmax"``, `cache_camera_per_layer`):
  ``camera_budget`` entries split per trunk block by the softmax, compressed before every camera attention call, a
  prefix of one frame's entries per anchor, reordered at each registration. Where upstream crashes (a block's camera
  budget below its prefix while its cache is shorter, e.g. ``camera_budget=64`` on the fixture) the block keeps its
  prefix. ``intra_frame_keep_ratio < 1`` (upstream's two-stage path) attends first, keeps the frame's top share by the
  layer's own FFN shift and evicts with it (``compression_order="after_attention"``, ``new_frame_keep_ratio``); a ratio
  <= 0 (upstream keeps one token) is refused. Exact camera-score ties are broken
  toward the older entry (``docs/cache.md``, "Ties in the camera trunk").
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .configuration_streamvggt import StreamCacheConfig

#: A camera budget no stream reaches: the upstream codes bound no camera cache (`camera_budget` must be a number
#: for a bounded policy; the camera caches only grow by one entry per trunk block and frame).
UNBOUNDED_CAMERA_BUDGET = 2**40


def _require_positive_count(preset: str, name: str, value: object, what: str) -> None:
    """Refuse an upstream budget argument that is not a positive integer (``True`` is not a count)."""
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{preset}: {name}={value!r}; expected a positive number of {what}")


def _streamvggt() -> StreamCacheConfig:
    return StreamCacheConfig(compressor="none", camera_cache_mode="reference", anchor_max=0)


def _infinitevggt(total_budget: int = 1_200_000) -> StreamCacheConfig:
    _require_positive_count("infinitevggt", "total_budget", total_budget, "tokens")
    return StreamCacheConfig(
        compressor="evict",
        scorer="key_diversity",
        budget=total_budget,
        budget_allocation="softmax",
        budget_temperature=0.5,
        head_selection="per_head",
        compression_order="before_attention",
        anchor_max=0,
        camera_budget=UNBOUNDED_CAMERA_BUDGET,
        camera_cache_mode="reference",
    )


#: The camera budget of the fixture's camera-unbounded OVGGT run (1e9: no camera cache ever reaches its share).
LIFTED_CAMERA_BUDGET = 10**9
OVGGT_EVICTION_STRATEGIES = {"repr_shift_spatial": True, "repr_shift": False}  # -> whether patch scores are smoothed
OVGGT_ANCHOR_STRATEGIES = ("coverage", "fixed_interval", "none")


def _ovggt(
    total_budget: int = 200_000,
    camera_budget: int = 384,
    eviction_strategy: str = "repr_shift_spatial",
    spatial_alpha: float = 0.5,
    importance_weight: float = 0.5,
    intra_frame_keep_ratio: float = 1.0,
    history_anchor_strategy: str = "coverage",
    anchor_interval: int = 250,
    max_anchors: int = 3,
    anchor_keep_ratio: float = 0.05,
    coverage_threshold: float = 0.2,
) -> StreamCacheConfig:
    _require_positive_count("ovggt", "total_budget", total_budget, "tokens")
    if eviction_strategy not in OVGGT_EVICTION_STRATEGIES:
        raise ValueError(f"ovggt: eviction_strategy={eviction_strategy!r}; known: {list(OVGGT_EVICTION_STRATEGIES)}")
    if not 0.0 < intra_frame_keep_ratio <= 1.0:
        raise ValueError(f"ovggt: intra_frame_keep_ratio={intra_frame_keep_ratio!r}; expected a share in (0, 1]")
    if history_anchor_strategy not in OVGGT_ANCHOR_STRATEGIES:
        raise ValueError(
            f"ovggt: history_anchor_strategy={history_anchor_strategy!r}; known: {list(OVGGT_ANCHOR_STRATEGIES)}"
        )
    if history_anchor_strategy == "coverage" and not 0.0 <= coverage_threshold <= 1.0:
        raise ValueError(f"ovggt: coverage_threshold={coverage_threshold!r}; expected a share in [0, 1]")
    _require_positive_count("ovggt", "camera_budget", camera_budget, "camera entries")
    return StreamCacheConfig(
        compressor="evict",
        scorer="repr_shift",
        budget=total_budget,
        budget_allocation="softmax",
        budget_temperature=0.5,
        spatial_alpha=spatial_alpha if OVGGT_EVICTION_STRATEGIES[eviction_strategy] else 0.0,
        hybrid_beta=importance_weight,
        head_selection="per_head",  # layer 0 (no previous layer's scores) selects per head; the others share one
        # upstream's two-stage path (intra_frame_keep_ratio < 1) attends first, then prunes the frame and evicts
        compression_order="before_attention" if intra_frame_keep_ratio == 1.0 else "after_attention",
        new_frame_keep_ratio=intra_frame_keep_ratio,
        protection="prefix",
        prefix_anchor_interval=anchor_interval if history_anchor_strategy == "fixed_interval" else 0,
        prefix_max_anchors=max_anchors,
        prefix_anchor_keep_ratio=anchor_keep_ratio,
        prefix_anchor_coverage=coverage_threshold if history_anchor_strategy == "coverage" else 0.0,
        anchor_max=0,
        camera_budget=camera_budget,
        camera_budget_allocation="softmax",
        camera_cache_mode="reference",
    )


#: The presets by upstream name, each with the upstream arguments it accepts.
PRESETS: dict[str, tuple[Callable[..., StreamCacheConfig], tuple[str, ...]]] = {
    "streamvggt": (_streamvggt, ()),
    "infinitevggt": (_infinitevggt, ("total_budget",)),
    "ovggt": (
        _ovggt,
        ("total_budget", "camera_budget", "eviction_strategy", "spatial_alpha", "importance_weight",
         "intra_frame_keep_ratio", "history_anchor_strategy", "anchor_interval", "max_anchors", "anchor_keep_ratio",
         "coverage_threshold"),
    ),
}


def upstream_cache_config(name: str, **kwargs: Any) -> StreamCacheConfig:
    """The cache config that reproduces the upstream code ``name`` called with ``kwargs`` (its own argument names).

    Use it as ``session = model.new_session(upstream_cache_config("infinitevggt", total_budget=272))`` and stream
    with ``model.stream(frames, session=session)``. An unknown ``name`` or argument is refused with the known ones.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown upstream policy {name!r}; known: {sorted(PRESETS)}")
    build, arguments = PRESETS[name]
    unknown = sorted(set(kwargs) - set(arguments))
    if unknown:
        raise TypeError(f"upstream policy {name!r} got unknown argument(s) {unknown}; known: {list(arguments)}")
    return build(**kwargs)


__all__ = ["LIFTED_CAMERA_BUDGET", "PRESETS", "UNBOUNDED_CAMERA_BUDGET", "upstream_cache_config"]
