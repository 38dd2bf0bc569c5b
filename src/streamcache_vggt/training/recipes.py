"""Model presets for training from scratch (the demo model's size and smaller / larger variants)."""

from __future__ import annotations

from typing import Any

from ..configuration_streamvggt import StreamVGGTConfig

__all__ = ["MODEL_PRESETS", "preset_config"]

# Network sizes (aggregator width / depth, backbone depth, DPT widths). Every preset keeps head_dim % 4 == 0.
MODEL_PRESETS: dict[str, dict[str, Any]] = {
    # ~1.6 M parameters, ~6.5 MB of float32 safetensors: the shipped demo model.
    "tiny": dict(
        embed_dim=64, depth=4, num_heads=2, num_register_tokens=4,
        patch_embed_depth=2, patch_embed_num_heads=2, patch_embed_num_register_tokens=4,
        camera_trunk_depth=2, camera_num_heads=2, camera_iterations=4,
        dpt_features=32, dpt_out_channels=[32, 64, 64, 64], dpt_intermediate_layer_idx=[0, 1, 2, 3],
    ),
    # ~6.5 M parameters.
    "small": dict(
        embed_dim=128, depth=6, num_heads=4, num_register_tokens=4,
        patch_embed_depth=3, patch_embed_num_heads=4, patch_embed_num_register_tokens=4,
        camera_trunk_depth=2, camera_num_heads=4, camera_iterations=4,
        dpt_features=48, dpt_out_channels=[48, 96, 96, 96], dpt_intermediate_layer_idx=[1, 3, 4, 5],
    ),
    # A few thousand parameters: tests only.
    "test": dict(
        embed_dim=16, depth=2, num_heads=1, num_register_tokens=1,
        patch_embed_depth=1, patch_embed_num_heads=1, patch_embed_num_register_tokens=1,
        camera_trunk_depth=1, camera_num_heads=1, camera_iterations=2, mlp_ratio=2.0,
        patch_embed_mlp_ratio=2.0, camera_mlp_ratio=2.0,
        dpt_features=8, dpt_out_channels=[8, 8, 8, 8], dpt_intermediate_layer_idx=[0, 1, 1, 1],
    ),
}


def preset_config(preset: str, image_width: int, causal: bool = True, **overrides: Any) -> StreamVGGTConfig:
    """A `StreamVGGTConfig` of ``preset`` for images ``image_width`` wide (sets both `img_size` and
    `patch_embed_img_size`, which must be a multiple of the patch size 14); no track head."""
    if preset not in MODEL_PRESETS:
        raise ValueError(f"Unknown model preset {preset!r}; known: {sorted(MODEL_PRESETS)}")
    values: dict[str, Any] = dict(MODEL_PRESETS[preset])
    values.update(img_size=image_width, patch_embed_img_size=image_width, enable_track=False, causal=causal)
    values.update(overrides)
    return StreamVGGTConfig(**values)
