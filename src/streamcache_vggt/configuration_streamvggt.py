"""Configuration classes of StreamVGGT / StreamCacheVGGT.

`StreamVGGTConfig` describes the network (defaults = the official VGGT-1B / StreamVGGT checkpoints) and holds a
`StreamCacheConfig` sub-config describing how the streaming KV cache is bounded (defaults = the paper's).
The public field names are flat and named as VGGT users know them; modules receive only the small settings
objects they need (see the ``*_settings`` properties), never the whole config.

This module is a leaf, like transformers' ``configuration_*.py`` files: it imports only its sibling configuration
module (`configuration_stream_cache`, which holds `StreamCacheConfig`; re-exported here) and the transformers
compatibility module, so loading a config imports no compressor, scorer, cache or model module.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from huggingface_hub.dataclasses import strict
from transformers.configuration_utils import PreTrainedConfig

from .configuration_stream_cache import CAMERA_CACHE_MODES, DEFAULT_CAMERA_FRAMES, StreamCacheConfig, require
from .transformers_compat import build_sub_config, declare_sub_configs

if TYPE_CHECKING:
    from .loss_vggt import LossSettings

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


@declare_sub_configs(cache_config=StreamCacheConfig)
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
        self.cache_config = build_sub_config(StreamCacheConfig, self.cache_config, "cache_config")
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
            require(getattr(self, name) > 0, name, f"{getattr(self, name)}; expected a positive integer")
        require(self.num_register_tokens >= 0, "num_register_tokens", f"{self.num_register_tokens}; expected >= 0")
        require(self.track_corr_radius >= 0, "track_corr_radius", f"{self.track_corr_radius}; expected >= 0")
        require(
            self.embed_dim % self.num_heads == 0,
            "num_heads",
            f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}",
        )
        head_dim = self.embed_dim // self.num_heads
        require(
            head_dim % 4 == 0,
            "num_heads",
            f"head_dim = embed_dim / num_heads = {head_dim} must be divisible by 4 for the 2D RoPE "
            "(two halves, each rotated in pairs)",
        )
        require(
            self.embed_dim % self.patch_embed_num_heads == 0,
            "patch_embed_num_heads",
            f"embed_dim {self.embed_dim} is not divisible by patch_embed_num_heads {self.patch_embed_num_heads}",
        )
        require(
            (2 * self.embed_dim) % self.camera_num_heads == 0,
            "camera_num_heads",
            f"camera head width 2*embed_dim = {2 * self.embed_dim} is not divisible by {self.camera_num_heads}",
        )
        require(
            self.img_size % self.patch_size == 0,
            "img_size",
            f"{self.img_size} is not a multiple of patch_size {self.patch_size} (frames must tile into patches)",
        )
        require(
            self.patch_embed_img_size % self.patch_size == 0,
            "patch_embed_img_size",
            f"{self.patch_embed_img_size} is not a multiple of patch_size {self.patch_size}",
        )
        require(
            len(self._dpt_channels) == 4 and all(c > 0 for c in self._dpt_channels),
            "dpt_out_channels",
            f"{self.dpt_out_channels}; expected 4 positive channel counts (one per DPT stage)",
        )
        require(
            len(self._dpt_layers) == 4,
            "dpt_intermediate_layer_idx",
            f"{self.dpt_intermediate_layer_idx}; expected 4 aggregator layer indices",
        )
        for index in self._dpt_layers:
            require(
                0 <= index < self.depth,
                "dpt_intermediate_layer_idx",
                f"index {index} is outside the aggregator's {self.depth} layers (valid: 0..{self.depth - 1})",
            )
        require(self.dpt_features % 2 == 0, "dpt_features", f"{self.dpt_features}; expected an even number")
        for name in ("loss_camera_weight", "loss_depth_weight", "loss_point_weight", "loss_camera_fov_weight",
                     "loss_gradient_weight", "loss_conf_gamma", "loss_conf_alpha", "layer_scale_init",
                     "special_token_init_std", "initializer_range"):
            require(getattr(self, name) >= 0, name, f"{getattr(self, name)}; expected >= 0")
        require(
            self.dpt_frames_chunk_size >= 1, "dpt_frames_chunk_size", f"{self.dpt_frames_chunk_size}; expected >= 1"
        )
        require(0 < self.loss_camera_gamma <= 1, "loss_camera_gamma", f"{self.loss_camera_gamma}; expected in (0, 1]")
        require(0 <= self.loss_quantile <= 1, "loss_quantile", f"{self.loss_quantile}; expected in [0, 1]")
        require(self.loss_gradient_scales >= 1, "loss_gradient_scales", f"{self.loss_gradient_scales}; expected >= 1")
        require(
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
    "CAMERA_CACHE_MODES",
    "DEFAULT_CAMERA_FRAMES",
    "AggregatorSettings",
    "BackboneSettings",
    "CameraHeadSettings",
    "DPTHeadSettings",
    "StreamCacheConfig",
    "StreamVGGTConfig",
    "TransformerBlockSettings",
]
