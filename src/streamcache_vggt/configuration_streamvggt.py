"""Configuration classes of StreamVGGT / StreamCacheVGGT.

`StreamVGGTConfig` describes the network (defaults = the official VGGT-1B / StreamVGGT checkpoints) and holds a
`StreamCacheConfig` sub-config describing how the streaming KV cache is bounded (defaults = the paper's).
The public field names are flat and named as VGGT users know them; modules receive only the small settings
objects they need (see the ``*_settings`` properties), never the whole config.

This module is a leaf, like transformers' ``configuration_*.py`` files: it imports nothing of its package, so
loading a config imports no compressor, scorer, cache or model module. The cache policy names it stores
(``compressor``, ``scorer``, ``budget_allocation``) are validated by their registries when a cache is built
(`cache_policies.check_policy_names`), so a saved config naming a policy that a plugin registers later still loads.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from huggingface_hub.dataclasses import strict
from transformers.configuration_utils import PreTrainedConfig, SubConfigSpec

if TYPE_CHECKING:
    from .loss_vggt import LossSettings

# Frames every camera-head cache keeps when `camera_budget` is None: the total then scales with the model's camera
# head (iterations x trunk blocks caches). One camera entry per frame is tiny next to a frame of global tokens
# (VGGT-1B: 256 frames x 16 caches = 33 MB in bf16, 4 % of the default global budget); see docs/cache.md.
DEFAULT_CAMERA_FRAMES = 256

# How the camera head's caches are laid out (a closed set, unlike the registered cache policies): `cache_camera.py`.
CAMERA_CACHE_MODES = ("exact", "reference")
#: When a global layer compresses, and whether its heads share one selection (issue 29 options).
COMPRESSION_ORDERS = ("after_attention", "before_attention")
HEAD_SELECTIONS = ("shared", "per_head")
PROTECTIONS = ("tokens", "prefix")


def _require(condition: bool, field: str, message: str) -> None:
    """Raise a `ValueError` that names the offending field (configs never use `assert`)."""
    if not condition:
        raise ValueError(f"Invalid value for `{field}`: {message}")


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
        prefix_anchor_keep_ratio)` slots in cache order, `n` the fixed-interval history anchors registered so far).
    prefix_anchor_interval (`int`, defaults to 0): with `"prefix"` protection, a history anchor registers every
        this many frames (0: none, the prefix is frame 0).
    prefix_max_anchors (`int`, defaults to 3): the most history anchors the prefix counts.
    prefix_anchor_keep_ratio (`float`, defaults to 0.05): the share of a frame's tokens each history anchor adds to
        the prefix.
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
    # -- end of the issue 29 options ---------------------------------------------------------------------------

    def __post_init__(self, **kwargs):
        # Policy names are checked by their registries when a cache is built (see the module docstring).
        for name in ("compressor", "scorer", "budget_allocation"):
            value = getattr(self, name)
            _require(bool(value), name, f"{value!r}; expected the name of a registered policy")
        _require(
            self.camera_cache_mode in CAMERA_CACHE_MODES,
            "camera_cache_mode",
            f"{self.camera_cache_mode!r}; known: {list(CAMERA_CACHE_MODES)}",
        )
        _require(self.budget > 0, "budget", f"{self.budget}; expected a positive number of tokens")
        _require(
            self.camera_budget is None or self.camera_budget > 0,
            "camera_budget",
            f"{self.camera_budget}; expected a positive number or None (scale with the model)",
        )
        _require(self.track_window >= 2, "track_window", f"{self.track_window}; expected >= 2 (query frame + one)")
        _require(self.budget_temperature > 0, "budget_temperature", f"{self.budget_temperature}; expected > 0")
        _require(self.clces_window >= 1, "clces_window", f"{self.clces_window}; expected >= 1")
        _require(self.clces_lambda >= 0, "clces_lambda", f"{self.clces_lambda}; expected >= 0")
        for name in ("spatial_alpha", "hybrid_beta", "merge_ratio", "anchor_tau", "anchor_eta"):
            value = getattr(self, name)
            _require(0.0 <= value <= 1.0, name, f"{value}; expected a value in [0, 1]")
        _require(self.anchor_max >= 0, "anchor_max", f"{self.anchor_max}; expected >= 0 (0 disables anchors)")
        _require(self.anchor_min_interval >= 1, "anchor_min_interval", f"{self.anchor_min_interval}; expected >= 1")
        # -- issue 29: upstream-policy options -------------------------------------------------------------------
        for name, known in (("compression_order", COMPRESSION_ORDERS), ("head_selection", HEAD_SELECTIONS),
                            ("protection", PROTECTIONS)):
            _require(getattr(self, name) in known, name, f"{getattr(self, name)!r}; known: {list(known)}")
        for name in ("prefix_anchor_interval", "prefix_max_anchors"):
            value = getattr(self, name)
            _require(isinstance(value, int) and not isinstance(value, bool) and value >= 0, name,
                     f"{value!r}; expected an integer >= 0")
        _require(0.0 <= self.prefix_anchor_keep_ratio <= 1.0, "prefix_anchor_keep_ratio",
                 f"{self.prefix_anchor_keep_ratio}; expected a value in [0, 1]")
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


# ----------------------------------------------------------------------------------------------------------------
# Small frozen settings handed to the modules (each module gets only what it needs).
# ----------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TransformerBlockSettings:
    """Settings of one pre-norm transformer block (DINOv2, aggregator or camera trunk)."""

    dim: int
    num_heads: int
    mlp_ratio: float
    qkv_bias: bool
    proj_bias: bool
    ffn_bias: bool
    qk_norm: bool
    layer_norm_eps: float
    qk_norm_eps: float = 1e-5

    @classmethod
    def plain(cls, dim: int, num_heads: int, mlp_ratio: float, layer_norm_eps: float) -> "TransformerBlockSettings":
        """A block with every bias and no qk-norm (the DINOv2 and camera-trunk blocks)."""
        return cls(dim, num_heads, mlp_ratio, qkv_bias=True, proj_bias=True, ffn_bias=True, qk_norm=False,
                   layer_norm_eps=layer_norm_eps)

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads

    @property
    def mlp_hidden_dim(self) -> int:
        return int(self.dim * self.mlp_ratio)


@dataclass(frozen=True)
class BackboneSettings:
    """DINOv2-with-registers patch embedding."""

    img_size: int
    patch_size: int
    num_register_tokens: int
    depth: int
    block: TransformerBlockSettings

    @property
    def pos_embed_grid(self) -> int:
        return self.img_size // self.patch_size


@dataclass(frozen=True)
class AggregatorSettings:
    """Alternating frame / global attention aggregator."""

    depth: int
    num_register_tokens: int
    rope_freq: float
    block: TransformerBlockSettings
    backbone: BackboneSettings
    layer_scale_init: float = 0.01

    @property
    def patch_start_idx(self) -> int:
        # One camera token, then the aggregator's own register tokens, then the patches.
        return 1 + self.num_register_tokens


@dataclass(frozen=True)
class CameraHeadSettings:
    """Camera head (iterative pose refinement with an adaLN-modulated trunk)."""

    dim_in: int
    trunk_depth: int
    iterations: int
    block: TransformerBlockSettings
    pose_encoding_dim: int = 9
    adaln_eps: float = 1e-6
    layer_scale_init: float = 0.01


@dataclass(frozen=True)
class DPTHeadSettings:
    """DPT head (depth, points, or the track head's feature extractor)."""

    dim_in: int
    patch_size: int
    features: int
    out_channels: tuple[int, ...]
    intermediate_layer_idx: tuple[int, ...]
    output_dim: int = 4
    activation: str = "inv_log"
    conf_activation: str = "expp1"
    pos_embed: bool = True
    feature_only: bool = False
    down_ratio: int = 1
    norm_eps: float = 1e-5
    frames_chunk_size: int = 8


@strict
class StreamVGGTConfig(PreTrainedConfig):
    r"""
    Configuration of [`StreamVGGTModel`]. Defaults reproduce VGGT-1B (and StreamVGGT, which has the same layout).

    img_size (`int`, defaults to 518): reference image size (the DINOv2 pos-embed grid is ``img_size // patch_size``).
    patch_size (`int`, defaults to 14): ViT patch size.
    embed_dim (`int`, defaults to 1024): aggregator width C (heads read ``2 * C``-wide aggregated tokens).
    depth (`int`, defaults to 24): number of frame blocks (and of global blocks).
    num_heads (`int`, defaults to 16): attention heads of the aggregator (head dim must be divisible by 4 for 2D RoPE).
    mlp_ratio (`float`, defaults to 4.0): MLP expansion of the aggregator blocks.
    num_register_tokens (`int`, defaults to 4): the aggregator's own register tokens (besides DINOv2's).
    qkv_bias / proj_bias / ffn_bias (`bool`, defaults to `True`): linear biases of the aggregator blocks.
    qk_norm (`bool`, defaults to `True`): per-head LayerNorm on queries and keys (before RoPE).
    qk_norm_eps (`float`, defaults to 1e-5): epsilon of the qk-norm.
    rope_freq (`float`, defaults to 100.0): 2D RoPE frequency base.
    layer_norm_eps (`float`, defaults to 1e-5): epsilon of the aggregator and camera-trunk LayerNorms.
    patch_embed_depth / patch_embed_num_heads / patch_embed_mlp_ratio / patch_embed_num_register_tokens /
    patch_embed_img_size / patch_embed_layer_norm_eps: the DINOv2-with-registers backbone (ViT-L/14 by default;
        its width is `embed_dim`).
    camera_trunk_depth (`int`, defaults to 4), camera_num_heads (`int`, defaults to 16),
    camera_iterations (`int`, defaults to 4), camera_mlp_ratio (`float`, defaults to 4.0): the camera head.
    dpt_features (`int`, defaults to 256), dpt_out_channels (`list[int]`, defaults to [256, 512, 1024, 1024]),
    dpt_intermediate_layer_idx (`list[int]`, defaults to [4, 11, 17, 23]): the DPT depth / point heads (and the
        track head's feature extractor).
    track_features (`int`, defaults to 128), track_hidden_size (`int`, defaults to 384),
    track_corr_levels (`int`, defaults to 7), track_corr_radius (`int`, defaults to 4),
    track_iters (`int`, defaults to 4): the track head.
    enable_camera / enable_depth / enable_point / enable_track (`bool`): which heads exist.
    causal (`bool`, defaults to `False`): default attention mode of `forward` — `False` is offline VGGT
        (bidirectional global attention), `True` the StreamVGGT frame-causal batch forward.
    initializer_range (`float`, defaults to 0.02): std of the truncated-normal init of linear layers (training from
        scratch; loading a checkpoint overwrites every initialised weight). Convolutions get PyTorch's default init.
    layer_scale_init (`float`, defaults to 0.01): initial LayerScale of the aggregator and camera-trunk blocks (the
        reference's 0.01; DINOv2 blocks start at 1.0). Only affects a fresh initialisation.
    special_token_init_std (`float`, defaults to 1e-6): std of the normal init of the camera and register tokens.
    dpt_frames_chunk_size (`int`, defaults to 8): frames the DPT heads decode at a time; their full-resolution
        feature maps dominate activation memory, so a smaller chunk fits longer clips (training and inference).
    loss_camera_weight (`float`, defaults to 5.0), loss_depth_weight (`float`, defaults to 1.0),
    loss_point_weight (`float`, defaults to 0.0): weights of the camera, depth and point terms of
        `forward(labels=...)` (VGGT's training defaults; 0 switches a term off).
    loss_camera_gamma (`float`, defaults to 0.6): iteration ``k`` of ``K`` of the camera head is weighted
        ``gamma^(K-1-k)``.
    loss_camera_fov_weight (`float`, defaults to 0.5): weight of the field-of-view part of the camera loss.
    loss_conf_gamma (`float`, defaults to 1.0) and loss_conf_alpha (`float`, defaults to 0.2): the dense
        regression ``gamma * ||pred - gt|| * conf - alpha * log(conf)``.
    loss_gradient_weight (`float`, defaults to 1.0), loss_gradient_scales (`int`, defaults to 3): the multi-scale
        gradient term of the dense losses.
    loss_quantile (`float`, defaults to 0.98): per-pixel dense losses above this quantile are dropped (0 keeps all).
    loss_min_valid_pixels (`int`, defaults to 100): frames with fewer valid GT pixels get no camera loss.
    cache_config (`StreamCacheConfig`): how the streaming cache is bounded.
    """

    model_type = "streamvggt"
    sub_configs_defaults = {"cache_config": SubConfigSpec(config_class=StreamCacheConfig)}

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    qk_norm: bool = True
    qk_norm_eps: float = 1e-5
    rope_freq: float = 100.0
    layer_norm_eps: float = 1e-5
    patch_embed_depth: int = 24
    patch_embed_num_heads: int = 16
    patch_embed_mlp_ratio: float = 4.0
    patch_embed_num_register_tokens: int = 4
    patch_embed_img_size: int = 518
    patch_embed_layer_norm_eps: float = 1e-6
    camera_trunk_depth: int = 4
    camera_num_heads: int = 16
    camera_iterations: int = 4
    camera_mlp_ratio: float = 4.0
    dpt_features: int = 256
    dpt_out_channels: list[int] | None = None
    dpt_intermediate_layer_idx: list[int] | None = None
    track_features: int = 128
    track_hidden_size: int = 384
    track_corr_levels: int = 7
    track_corr_radius: int = 4
    track_iters: int = 4
    enable_camera: bool = True
    enable_depth: bool = True
    enable_point: bool = True
    enable_track: bool = True
    causal: bool = False
    initializer_range: float = 0.02
    layer_scale_init: float = 0.01
    special_token_init_std: float = 1e-6
    dpt_frames_chunk_size: int = 8
    loss_camera_weight: float = 5.0
    loss_depth_weight: float = 1.0
    loss_point_weight: float = 0.0
    loss_camera_gamma: float = 0.6
    loss_camera_fov_weight: float = 0.5
    loss_conf_gamma: float = 1.0
    loss_conf_alpha: float = 0.2
    loss_gradient_weight: float = 1.0
    loss_gradient_scales: int = 3
    loss_quantile: float = 0.98
    loss_min_valid_pixels: int = 100
    cache_config: dict | StreamCacheConfig | None = None

    def __post_init__(self, **kwargs):
        self.dpt_out_channels = list(self.dpt_out_channels or [256, 512, 1024, 1024])
        self.dpt_intermediate_layer_idx = list(self.dpt_intermediate_layer_idx or [4, 11, 17, 23])
        self._validate_network()
        super().__post_init__(**kwargs)

    @property
    def _dpt_channels(self) -> list[int]:
        return list(self.dpt_out_channels or [])  # filled in __post_init__

    @property
    def _dpt_layers(self) -> list[int]:
        return list(self.dpt_intermediate_layer_idx or [])  # filled in __post_init__

    def _validate_network(self) -> None:
        for name in ("img_size", "patch_size", "embed_dim", "depth", "num_heads", "patch_embed_depth",
                     "patch_embed_num_heads", "patch_embed_img_size", "camera_trunk_depth", "camera_num_heads",
                     "camera_iterations", "dpt_features", "track_features", "track_hidden_size", "track_iters",
                     "track_corr_levels"):
            _require(getattr(self, name) > 0, name, f"{getattr(self, name)}; expected a positive integer")
        _require(self.num_register_tokens >= 0, "num_register_tokens", f"{self.num_register_tokens}; expected >= 0")
        _require(self.track_corr_radius >= 0, "track_corr_radius", f"{self.track_corr_radius}; expected >= 0")
        _require(
            self.embed_dim % self.num_heads == 0,
            "num_heads",
            f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}",
        )
        head_dim = self.embed_dim // self.num_heads
        _require(
            head_dim % 4 == 0,
            "num_heads",
            f"head_dim = embed_dim / num_heads = {head_dim} must be divisible by 4 for the 2D RoPE "
            "(two halves, each rotated in pairs)",
        )
        _require(
            self.embed_dim % self.patch_embed_num_heads == 0,
            "patch_embed_num_heads",
            f"embed_dim {self.embed_dim} is not divisible by patch_embed_num_heads {self.patch_embed_num_heads}",
        )
        _require(
            (2 * self.embed_dim) % self.camera_num_heads == 0,
            "camera_num_heads",
            f"camera head width 2*embed_dim = {2 * self.embed_dim} is not divisible by {self.camera_num_heads}",
        )
        _require(
            self.img_size % self.patch_size == 0,
            "img_size",
            f"{self.img_size} is not a multiple of patch_size {self.patch_size} (frames must tile into patches)",
        )
        _require(
            self.patch_embed_img_size % self.patch_size == 0,
            "patch_embed_img_size",
            f"{self.patch_embed_img_size} is not a multiple of patch_size {self.patch_size}",
        )
        _require(
            len(self._dpt_channels) == 4 and all(c > 0 for c in self._dpt_channels),
            "dpt_out_channels",
            f"{self.dpt_out_channels}; expected 4 positive channel counts (one per DPT stage)",
        )
        _require(
            len(self._dpt_layers) == 4,
            "dpt_intermediate_layer_idx",
            f"{self.dpt_intermediate_layer_idx}; expected 4 aggregator layer indices",
        )
        for index in self._dpt_layers:
            _require(
                0 <= index < self.depth,
                "dpt_intermediate_layer_idx",
                f"index {index} is outside the aggregator's {self.depth} layers (valid: 0..{self.depth - 1})",
            )
        _require(self.dpt_features % 2 == 0, "dpt_features", f"{self.dpt_features}; expected an even number")
        for name in ("loss_camera_weight", "loss_depth_weight", "loss_point_weight", "loss_camera_fov_weight",
                     "loss_gradient_weight", "loss_conf_gamma", "loss_conf_alpha", "layer_scale_init",
                     "special_token_init_std", "initializer_range"):
            _require(getattr(self, name) >= 0, name, f"{getattr(self, name)}; expected >= 0")
        _require(
            self.dpt_frames_chunk_size >= 1, "dpt_frames_chunk_size", f"{self.dpt_frames_chunk_size}; expected >= 1"
        )
        _require(0 < self.loss_camera_gamma <= 1, "loss_camera_gamma", f"{self.loss_camera_gamma}; expected in (0, 1]")
        _require(0 <= self.loss_quantile <= 1, "loss_quantile", f"{self.loss_quantile}; expected in [0, 1]")
        _require(self.loss_gradient_scales >= 1, "loss_gradient_scales", f"{self.loss_gradient_scales}; expected >= 1")
        _require(
            self.loss_min_valid_pixels >= 0, "loss_min_valid_pixels", f"{self.loss_min_valid_pixels}; expected >= 0"
        )

    # ------------------------------------------------------------------------------------------------------------
    # Derived numbers, named (never literals in the modules).
    # ------------------------------------------------------------------------------------------------------------

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def aggregated_dim(self) -> int:
        """Width of the aggregated tokens read by the heads: frame half + global half."""
        return 2 * self.embed_dim

    @property
    def patch_start_idx(self) -> int:
        return 1 + self.num_register_tokens

    @property
    def aggregator_settings(self) -> AggregatorSettings:
        block = TransformerBlockSettings(
            dim=self.embed_dim,
            num_heads=self.num_heads,
            mlp_ratio=self.mlp_ratio,
            qkv_bias=self.qkv_bias,
            proj_bias=self.proj_bias,
            ffn_bias=self.ffn_bias,
            qk_norm=self.qk_norm,
            layer_norm_eps=self.layer_norm_eps,
            qk_norm_eps=self.qk_norm_eps,
        )
        backbone = BackboneSettings(
            img_size=self.patch_embed_img_size,
            patch_size=self.patch_size,
            num_register_tokens=self.patch_embed_num_register_tokens,
            depth=self.patch_embed_depth,
            block=TransformerBlockSettings.plain(
                self.embed_dim, self.patch_embed_num_heads, self.patch_embed_mlp_ratio, self.patch_embed_layer_norm_eps
            ),
        )
        return AggregatorSettings(
            depth=self.depth,
            num_register_tokens=self.num_register_tokens,
            rope_freq=self.rope_freq,
            block=block,
            backbone=backbone,
            layer_scale_init=self.layer_scale_init,
        )

    @property
    def camera_head_settings(self) -> CameraHeadSettings:
        return CameraHeadSettings(
            dim_in=self.aggregated_dim,
            trunk_depth=self.camera_trunk_depth,
            iterations=self.camera_iterations,
            block=TransformerBlockSettings.plain(
                self.aggregated_dim, self.camera_num_heads, self.camera_mlp_ratio, self.layer_norm_eps
            ),
            layer_scale_init=self.layer_scale_init,
        )

    @property
    def loss_settings(self) -> "LossSettings":
        """The constants of the training objective (`loss_vggt.py`)."""
        from .loss_vggt import LossSettings

        return LossSettings(
            camera_weight=self.loss_camera_weight,
            depth_weight=self.loss_depth_weight,
            point_weight=self.loss_point_weight,
            camera_gamma=self.loss_camera_gamma,
            camera_fov_weight=self.loss_camera_fov_weight,
            conf_gamma=self.loss_conf_gamma,
            conf_alpha=self.loss_conf_alpha,
            gradient_weight=self.loss_gradient_weight,
            gradient_scales=self.loss_gradient_scales,
            quantile=self.loss_quantile,
            min_valid_pixels=self.loss_min_valid_pixels,
        )

    def dpt_head_settings(self, kind: str) -> DPTHeadSettings:
        """Settings of the ``"depth"`` head, the ``"point"`` head or the ``"track"`` feature extractor."""
        common = DPTHeadSettings(
            dim_in=self.aggregated_dim,
            patch_size=self.patch_size,
            features=self.dpt_features,
            out_channels=tuple(self._dpt_channels),
            intermediate_layer_idx=tuple(self._dpt_layers),
            frames_chunk_size=self.dpt_frames_chunk_size,
        )
        if kind == "depth":
            return replace(common, output_dim=2, activation="exp")
        if kind == "point":
            return replace(common, output_dim=4, activation="inv_log")
        if kind == "track":
            return replace(common, features=self.track_features, feature_only=True, down_ratio=2, pos_embed=False)
        raise ValueError(f"Unknown DPT head kind {kind!r}; expected 'depth', 'point' or 'track'")


__all__ = [
    "AggregatorSettings",
    "BackboneSettings",
    "CameraHeadSettings",
    "DPTHeadSettings",
    "StreamCacheConfig",
    "StreamVGGTConfig",
    "TransformerBlockSettings",
]
