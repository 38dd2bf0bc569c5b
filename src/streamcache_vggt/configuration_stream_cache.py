"""The streaming KV cache's configuration: `StreamCacheConfig`, the sub-config `StreamVGGTConfig.cache_config` holds.

A leaf like every ``configuration_*.py`` module (see `configuration_streamvggt`): it imports nothing of its package
besides the transformers compatibility module, so loading a config imports no compressor, scorer, cache or model.
The cache policy names it stores (``compressor``, ``scorer``, ``budget_allocation``) are validated by their
registries when a cache is built (`cache_policies.check_policy_names`), so a saved config naming a policy that a
plugin registers later still loads.
"""

from __future__ import annotations

from huggingface_hub.dataclasses import strict
from transformers.configuration_utils import PreTrainedConfig

# Frames every camera-head cache keeps when `camera_budget` is None: the total then scales with the model's camera
# head (iterations x trunk blocks caches). One camera entry per frame is tiny next to a frame of global tokens
# (VGGT-1B: 256 frames x 16 caches = 33 MB in bf16, 4 % of the default global budget); see docs/cache.md.
DEFAULT_CAMERA_FRAMES = 256

# How the camera head's caches are laid out (a closed set, unlike the registered cache policies): `cache_camera.py`.
CAMERA_CACHE_MODES = ("exact", "reference")
#: When a global layer compresses, whether its heads share one selection, what it protects (issue 29 options).
COMPRESSION_ORDERS = ("after_attention", "before_attention")
HEAD_SELECTIONS = ("shared", "per_head")
PROTECTIONS = ("tokens", "prefix")
#: How the camera budget is split over the camera caches: `cache_camera.py` (uniform) or `cache_camera_per_layer.py`.
CAMERA_BUDGET_ALLOCATIONS = ("uniform", "softmax")


def require(condition: bool, field: str, message: str) -> None:
    """Raise a `ValueError` that names the offending field (configs never use `assert`)."""
    if not condition:
        raise ValueError(f"Invalid value for `{field}`: {message}")


#: The largest token count a budget may name: buffers are indexed with int64, and no device holds 2**48 tokens.
MAX_TOKENS = 2**48


def whole_number(config: object, field: str, allow_none: bool = False) -> None:
    """Check that ``config.<field>`` is an integer, or a float that is one (a JSON ``1e6``), and store it as an int.

    A ``config.json`` may hold anything: a string, ``null``, ``1e12`` written as a float, ``true``. Without this
    check they reached the cache as ``'>' not supported`` or ``zeros(): got float`` tracebacks.
    """
    value = getattr(config, field)
    if value is None and allow_none:
        return
    if isinstance(value, float) and value.is_integer():  # NaN and inf are not integers
        value = int(value)
        object.__setattr__(config, field, value)
    require(
        isinstance(value, int) and not isinstance(value, bool),
        field,
        f"{value!r}; expected an integer{' or None' if allow_none else ''} (a whole float such as 1e6 is accepted)",
    )


@strict
class StreamCacheConfig(PreTrainedConfig):
    r"""
    How the streaming KV cache of the global blocks and the camera head is bounded (see `docs/cache.md`).

    compressor (`str`, defaults to `"hybrid"`): `"none"` (unbounded), `"evict"`, `"merge"` or `"hybrid"` (HCC), or
        any other name registered in `COMPRESSORS`.
    scorer (`str`, defaults to `"clces"`): token scorer, `"ffn"` (FFN-residual magnitude) or `"clces"` (or any name
        registered in `SCORERS`).
    budget (`int`, defaults to 200000): total stored tokens summed over the global layers.
    budget_allocation (`str`, defaults to `"dynamic"`): `"uniform"` or `"dynamic"` per-layer split (or any name
        registered in `BUDGET_ALLOCATORS`).
    budget_temperature (`float`, defaults to 0.5): softmax temperature of the dynamic allocation.
    clces_window (`int`, defaults to 5): number of previous global layers in the rank-consistency window.
    clces_lambda (`float`, defaults to 0.5): strength of the consistency boost (0 reproduces `"ffn"`).
    spatial_alpha (`float`, defaults to 0.5): weight of the 3x3 binomial smoothing of patch scores.
    hybrid_beta (`float`, defaults to 0.5): weight of new-token scores against old-token key diversity.
    merge_ratio (`float`, defaults to 0.15): fraction of the tokens leaving the cache that are merged (hybrid).
    merge_into_protected (`bool`, defaults to `False`): whether protected tokens may be merge targets.
    anchor_tau (`float`, defaults to 0.2): coverage below which a frame becomes a history anchor.
    anchor_eta (`float`, defaults to 0.05): fraction of an anchor's tokens protected (by depth confidence).
    anchor_max (`int`, defaults to 3): maximum number of history anchors (0 disables dynamic anchors).
    anchor_min_interval (`int`, defaults to 100): minimum number of frames between two anchors.
    camera_budget (`int`, *optional*, defaults to 384): tokens over all camera-head caches (`camera_budget //
        num_caches` each; 384 is the default fixed by design/cache.md §11). `None` scales with the model instead: every
        camera cache keeps `DEFAULT_CAMERA_FRAMES` (256) frames (see docs/cache.md, camera-cache study).
    track_window (`int`, defaults to 16): frames the streaming tracker sees per step (query frame included); the
        window bounds tracking memory.
    camera_cache_mode (`str`, defaults to `"exact"`): `"exact"` (one camera cache per refinement iteration,
        streaming equals the batch causal forward) or `"reference"` (upstream StreamVGGT behaviour: one cache per
        trunk block shared by all iterations, to reproduce published numbers).

    Upstream-policy options (issue 29; `docs/cache.md`, "Published policies"), usable with any policy:

    compression_order (`str`, defaults to `"after_attention"`): when a global layer is brought back to its budget:
        `"after_attention"` (the new frame attends to everything, then the layer compresses, ranked by the block's
        own FFN scores) or `"before_attention"` (as the OVGGT and InfiniteVGGT codes: the new frame's keys are
        appended, the layer compresses, then the frame attends to what is left; one frame per step).
    head_selection (`str`, defaults to `"shared"`): `"shared"` (one kept set for all heads of a layer) or
        `"per_head"` (each head keeps its own tokens, ranked by its own keys; the `"evict"` and `"window"`
        compressors, eager storage).
    protection (`str`, defaults to `"tokens"`): what a layer never evicts: `"tokens"` (the tokens flagged protected:
        frame 0 and the dynamic anchors' tokens) or `"prefix"` (OVGGT: the first `P + int(n * P *
        prefix_anchor_keep_ratio)` slots in cache order, `n` the history anchors registered so far: by interval or by
        coverage).
    prefix_anchor_interval (`int`, defaults to 0): with `"prefix"` protection, a history anchor registers every
        this many frames (0: none, the prefix is frame 0).
    prefix_max_anchors (`int`, defaults to 3): the most history anchors the prefix counts.
    prefix_anchor_keep_ratio (`float`, defaults to 0.05): the share of a frame's tokens each history anchor adds to
        the prefix.
    prefix_anchor_coverage (`float`, defaults to 0.0): with `"prefix"` protection, register history anchors by
        coverage instead of by interval (OVGGT's default, `cache_prefix_anchors.py`): after each frame, when less than
        this share of the latest anchor's depth pixels (sampled with `torch.randperm` on torch's default generator, as
        upstream) projects into the frame's predicted camera, the frame becomes an anchor (0: off; one stream per
        session; excludes `prefix_anchor_interval`).
    new_frame_keep_ratio (`float`, defaults to 1.0): below 1, each global layer, after its new frame attended to the
        whole cache, keeps only the top `max(int(P * ratio), 1)` of the frame's tokens by the layer's own scores, then
        compresses with those scores (OVGGT's two-stage `intra_frame_keep_ratio`; frames after the first;
        `compression_order="after_attention"`, `head_selection="per_head"`, one frame per step).
    camera_budget_allocation (`str`, defaults to `"uniform"`): how a bounded policy splits `camera_budget` over the
        camera caches: `"uniform"` (every cache `camera_budget // num_caches` entries, all compressed by key
        diversity after the step) or `"softmax"` (OVGGT's camera trunk, `cache_camera_per_layer.py`: each trunk
        block's cache gets `int(camera_budget * softmax((1 - s) / budget_temperature))` entries and compresses before
        every attention call, protecting a prefix of one frame's entries per anchor; needs
        `camera_cache_mode="reference"`).
    """

    model_type = "streamvggt_cache"
    base_config_key = "cache_config"

    compressor: str = "hybrid"
    scorer: str = "clces"
    budget: int = 200_000
    budget_allocation: str = "dynamic"
    budget_temperature: float = 0.5
    clces_window: int = 5
    clces_lambda: float = 0.5
    spatial_alpha: float = 0.5
    hybrid_beta: float = 0.5
    merge_ratio: float = 0.15
    merge_into_protected: bool = False
    anchor_tau: float = 0.2
    anchor_eta: float = 0.05
    anchor_max: int = 3
    anchor_min_interval: int = 100
    camera_budget: int | None = 384
    track_window: int = 16
    camera_cache_mode: str = "exact"
    # -- issue 29: upstream-policy options (kept together: see docs/cache.md, "Published policies") -------------
    compression_order: str = "after_attention"
    head_selection: str = "shared"
    protection: str = "tokens"
    prefix_anchor_interval: int = 0
    prefix_max_anchors: int = 3
    prefix_anchor_keep_ratio: float = 0.05
    prefix_anchor_coverage: float = 0.0
    new_frame_keep_ratio: float = 1.0
    camera_budget_allocation: str = "uniform"
    # -- end of the issue 29 options ---------------------------------------------------------------------------

    def __post_init__(self, **kwargs):
        # Policy names are checked by their registries when a cache is built (see the module docstring).
        for name in ("compressor", "scorer", "budget_allocation"):
            value = getattr(self, name)
            require(bool(value), name, f"{value!r}; expected the name of a registered policy")
        require(
            self.camera_cache_mode in CAMERA_CACHE_MODES,
            "camera_cache_mode",
            f"{self.camera_cache_mode!r}; known: {list(CAMERA_CACHE_MODES)}",
        )
        for name in ("budget", "track_window", "clces_window", "anchor_max", "anchor_min_interval"):
            whole_number(self, name)
        whole_number(self, "camera_budget", allow_none=True)
        require(
            0 < self.budget <= MAX_TOKENS, "budget", f"{self.budget}; expected a positive number of tokens <= 2**48"
        )
        require(
            self.camera_budget is None or 0 < self.camera_budget <= MAX_TOKENS,
            "camera_budget",
            f"{self.camera_budget}; expected a positive number or None (scale with the model)",
        )
        require(self.track_window >= 2, "track_window", f"{self.track_window}; expected >= 2 (query frame + one)")
        require(self.budget_temperature > 0, "budget_temperature", f"{self.budget_temperature}; expected > 0")
        require(self.clces_window >= 1, "clces_window", f"{self.clces_window}; expected >= 1")
        require(self.clces_lambda >= 0, "clces_lambda", f"{self.clces_lambda}; expected >= 0")
        for name in ("spatial_alpha", "hybrid_beta", "merge_ratio", "anchor_tau", "anchor_eta"):
            value = getattr(self, name)
            require(0.0 <= value <= 1.0, name, f"{value}; expected a value in [0, 1]")
        require(self.anchor_max >= 0, "anchor_max", f"{self.anchor_max}; expected >= 0 (0 disables anchors)")
        require(self.anchor_min_interval >= 1, "anchor_min_interval", f"{self.anchor_min_interval}; expected >= 1")
        # -- issue 29: upstream-policy options -------------------------------------------------------------------
        for name, known in (("compression_order", COMPRESSION_ORDERS), ("head_selection", HEAD_SELECTIONS),
                            ("protection", PROTECTIONS), ("camera_budget_allocation", CAMERA_BUDGET_ALLOCATIONS)):
            require(getattr(self, name) in known, name, f"{getattr(self, name)!r}; known: {list(known)}")
        for name in ("prefix_anchor_interval", "prefix_max_anchors"):
            whole_number(self, name)
            require(getattr(self, name) >= 0, name, f"{getattr(self, name)}; expected an integer >= 0")
        for name in ("prefix_anchor_keep_ratio", "prefix_anchor_coverage"):
            require(0.0 <= getattr(self, name) <= 1.0, name, f"{getattr(self, name)}; expected a value in [0, 1]")
        require(0.0 < self.new_frame_keep_ratio <= 1.0, "new_frame_keep_ratio",
                f"{self.new_frame_keep_ratio}; expected a share in (0, 1]")
        require(self.prefix_anchor_coverage == 0 or self.prefix_anchor_interval == 0, "prefix_anchor_coverage",
                f"{self.prefix_anchor_coverage} registers anchors by coverage, prefix_anchor_interval="
                f"{self.prefix_anchor_interval} by interval; expected one of them (the other 0)")
        require(self.camera_budget_allocation == "uniform" or self.camera_cache_mode == "reference",
                "camera_budget_allocation", f"{self.camera_budget_allocation!r} splits the budget over one cache per "
                f'trunk block shared by the iterations; expected camera_cache_mode="reference", got '
                f"{self.camera_cache_mode!r}")
        super().__post_init__(**kwargs)

    @classmethod
    def option_names(cls) -> frozenset[str]:
        """Names accepted as cache options (the dataclass fields; ``model_type`` is the class's own)."""
        return frozenset(cls.__dataclass_fields__) - {"model_type"}

    @classmethod
    def from_options(cls, values: dict) -> "StreamCacheConfig":
        """Build from a dict such as ``to_dict()`` output, ignoring entries that are not options."""
        names = cls.option_names()
        return cls(**{key: value for key, value in values.items() if key in names})



__all__ = ["CAMERA_BUDGET_ALLOCATIONS", "CAMERA_CACHE_MODES", "DEFAULT_CAMERA_FRAMES", "StreamCacheConfig", "require"]
