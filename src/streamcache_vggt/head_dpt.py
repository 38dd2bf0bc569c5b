"""DPT dense prediction head (depth head, point head, and the track head's feature extractor).

Reads four aggregated layers, projects their patch tokens to feature maps at four scales, fuses them coarse to
fine with RefineNet-style blocks and upsamples to the image size. Frames are decoded ``frames_chunk_size`` at a
time, so memory is bounded for long sequences. Module names follow the official checkpoints (``projects``,
``resize_layers``, ``scratch.refinenet{1..4}``, ...).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .configuration_streamvggt import DPTHeadSettings
from .head_activations import activate_dense_head
from .model_table_cache import ConstantTableCache

POS_EMBED_RATIO = 0.1
POS_EMBED_OMEGA_0 = 100.0


def uv_axes(
    height: int, width: int, aspect_ratio: float, dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """The x ``[width]`` and y ``[height]`` coordinates of `uv_grid`: pixel centres spanning the image diagonal."""
    diagonal = (aspect_ratio**2 + 1.0) ** 0.5
    span_x, span_y = aspect_ratio / diagonal, 1.0 / diagonal
    x = torch.linspace(-span_x * (width - 1) / width, span_x * (width - 1) / width, width, dtype=dtype, device=device)
    y = torch.linspace(
        -span_y * (height - 1) / height, span_y * (height - 1) / height, height, dtype=dtype, device=device
    )
    return x, y


def uv_grid(height: int, width: int, aspect_ratio: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Normalised ``[height, width, 2]`` (x, y) grid spanning the image diagonal, centred on pixel centres."""
    x, y = uv_axes(height, width, aspect_ratio, dtype, device)
    grid_x, grid_y = torch.meshgrid(x, y, indexing="xy")
    return torch.stack([grid_x, grid_y], dim=-1)


def sincos_embedding(positions: torch.Tensor, dim: int, omega_0: float = POS_EMBED_OMEGA_0) -> torch.Tensor:
    """``[M] -> [M, dim]``: ``[sin(p*w), cos(p*w)]`` with ``w_k = omega_0^(-k / (dim/2))``.

    Computed in float64 like the reference (float32 on MPS, which has no float64), returned as float32.
    """
    compute_dtype = torch.float32 if positions.device.type == "mps" else torch.float64
    omega = torch.arange(dim // 2, dtype=compute_dtype, device=positions.device) / (dim / 2.0)
    omega = 1.0 / omega_0**omega
    angles = positions.reshape(-1, 1).to(compute_dtype) * omega
    return torch.cat([angles.sin(), angles.cos()], dim=1).float()


def uv_position_tables(
    channels: int, height: int, width: int, image_height: int, image_width: int, dtype: torch.dtype, device
) -> tuple[torch.Tensor, torch.Tensor]:
    """The DPT UV embedding of a ``[N, channels, height, width]`` map, scaled by ``POS_EMBED_RATIO``, as two tables.

    The embedding is separable: its first ``channels/2`` channels are the sin/cos embedding of the pixel's x
    coordinate, the others that of its y coordinate. Returns ``x_table [channels/2, 1, width]`` and
    ``y_table [channels/2, height, 1]``, which broadcast over the map; every value equals the reference's full
    ``[channels, height, width]`` embedding (float64 trigonometry, cast to ``dtype``, times 0.1) bit for bit.
    """
    if channels % 4:
        raise ValueError(f"The DPT position embedding needs a channel count divisible by 4, got {channels}")
    x, y = uv_axes(height, width, image_width / image_height, dtype, device)
    half = channels // 2
    x_table = sincos_embedding(x, half).to(dtype).t().unsqueeze(1)
    y_table = sincos_embedding(y, half).to(dtype).t().unsqueeze(2)
    return POS_EMBED_RATIO * x_table, POS_EMBED_RATIO * y_table


def add_uv_position_tables_(features: torch.Tensor, tables: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Add `uv_position_tables` to ``features [N, C, h, w]`` in place (x half, then y half) and return it."""
    half = features.shape[1] // 2
    features[:, :half] += tables[0]
    features[:, half:] += tables[1]
    return features


def add_uv_position_embedding(features: torch.Tensor, image_height: int, image_width: int) -> torch.Tensor:
    """``features [N, C, h, w]`` plus the DPT sin/cos UV embedding (x then y, each ``C/2`` channels) times 0.1."""
    _, channels, height, width = features.shape
    tables = uv_position_tables(channels, height, width, image_height, image_width, features.dtype, features.device)
    return add_uv_position_tables_(features.clone(), tables)


class ResidualConvUnit(nn.Module):
    """``conv2(relu(conv1(relu(x)))) + relu(x)``, with the reference's in-place ReLUs.

    As in the reference, the first ReLU runs in place on the unit's input, so the skip connection adds ``relu(x)``
    and the input tensor is overwritten with ``relu(x)``; callers pass tensors nothing else reads (a fresh
    convolution or sum). The second ReLU and the residual sum run in place on fresh convolution outputs.
    """

    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1)

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        activated = F.relu(hidden_states, inplace=True)
        return self.conv2(F.relu(self.conv1(activated), inplace=True)).add_(activated)


class FeatureFusionBlock(nn.Module):
    """Adds a refined skip input (if any), refines, upsamples (bilinear, align_corners) and projects."""

    def __init__(self, features: int, has_residual: bool = True):
        super().__init__()
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, kernel_size=1)
        self.has_residual = has_residual

    def forward(
        self, hidden_states: torch.Tensor, skip: torch.Tensor | None = None, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        if skip is not None:
            hidden_states = hidden_states + self.resConfUnit1(skip)
        hidden_states = self.resConfUnit2(hidden_states)
        if size is None:
            hidden_states = F.interpolate(hidden_states, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            hidden_states = F.interpolate(hidden_states, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(hidden_states)


class DPTScratch(nn.Module):
    """The decoder: per-scale 3x3 projections to ``features`` and the coarse-to-fine fusion chain."""

    def __init__(self, settings: DPTHeadSettings):
        super().__init__()
        features = settings.features
        for index, channels in enumerate(settings.out_channels, start=1):
            setattr(self, f"layer{index}_rn", nn.Conv2d(channels, features, kernel_size=3, padding=1, bias=False))
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        head_features = features if settings.feature_only else features // 2
        self.output_conv1 = nn.Conv2d(features, head_features, kernel_size=3, padding=1)
        if not settings.feature_only:
            self.output_conv2 = nn.Sequential(
                nn.Conv2d(head_features, 32, kernel_size=3, padding=1),
                nn.ReLU(inplace=True),
                nn.Conv2d(32, settings.output_dim, kernel_size=1),
            )

    def fuse(self, stages: list[torch.Tensor]) -> torch.Tensor:
        layer1, layer2, layer3, layer4 = (
            self.layer1_rn(stages[0]),  # type: ignore[operator]  # registered by name
            self.layer2_rn(stages[1]),  # type: ignore[operator]  # registered by name
            self.layer3_rn(stages[2]),  # type: ignore[operator]  # registered by name
            self.layer4_rn(stages[3]),  # type: ignore[operator]  # registered by name
        )
        fused = self.refinenet4(layer4, size=layer3.shape[2:])
        fused = self.refinenet3(fused, layer3, size=layer2.shape[2:])
        fused = self.refinenet2(fused, layer2, size=layer1.shape[2:])
        fused = self.refinenet1(fused, layer1)
        return self.output_conv1(fused)


class DPTHead(nn.Module):
    """``forward(aggregated_tokens, image_size, patch_start_idx)`` -> ``(values, conf)`` or feature maps.

    Returns ``values [B, S, H, W, output_dim-1]`` and ``conf [B, S, H, W]``; with ``feature_only`` the fused
    feature maps ``[B, S, features, H/down_ratio, W/down_ratio]``.
    """

    def __init__(self, settings: DPTHeadSettings):
        super().__init__()
        self.settings = settings
        channels = settings.out_channels
        self.norm = nn.LayerNorm(settings.dim_in, eps=settings.norm_eps)
        self.projects = nn.ModuleList([nn.Conv2d(settings.dim_in, c, kernel_size=1) for c in channels])
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(channels[0], channels[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(channels[1], channels[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(channels[3], channels[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        self.scratch = DPTScratch(settings)
        # The UV embedding tables of each (map size, image size): 5 per image size, reused by every frame.
        self.position_tables = ConstantTableCache()

    @property
    def layers_read(self) -> tuple[int, ...]:
        return self.settings.intermediate_layer_idx

    def forward(
        self, aggregated_tokens: tuple[torch.Tensor | None, ...], image_size: tuple[int, int], patch_start_idx: int
    ):
        first = aggregated_tokens[self.layers_read[0]]
        if first is None:
            raise ValueError(f"the DPT head reads aggregator layer {self.layers_read[0]}, which was not kept")
        batch, frames = first.shape[:2]
        chunk = self.settings.frames_chunk_size
        if frames <= chunk:
            return self._forward_frames(aggregated_tokens, image_size, patch_start_idx, slice(None))
        # Decode a few frames at a time: the fused maps at image resolution dominate memory.
        results = [
            self._forward_frames(aggregated_tokens, image_size, patch_start_idx, slice(start, start + chunk))
            for start in range(0, frames, chunk)
        ]
        if self.settings.feature_only:
            return torch.cat(results, dim=1)
        return torch.cat([r[0] for r in results], dim=1), torch.cat([r[1] for r in results], dim=1)

    def _forward_frames(self, aggregated_tokens, image_size, patch_start_idx, frames: slice):
        height, width = image_size
        patch = self.settings.patch_size
        grid_h, grid_w = height // patch, width // patch
        stages = []
        # Reduced precision decodes channels-last (the weights are, `precision.prepare_for_inference`): oneDNN's
        # bf16 convolutions are much faster on it on the CPU. Float32 keeps NCHW, and its results.
        channels_last = self.norm.weight.dtype in (torch.bfloat16, torch.float16)
        for stage, layer in enumerate(self.layers_read):
            tokens = aggregated_tokens[layer][:, frames, patch_start_idx:]
            batch, num_frames = tokens.shape[:2]
            tokens = self.norm(tokens.reshape(batch * num_frames, grid_h * grid_w, -1))
            if channels_last:  # [N, h*w, C] is already a channels-last map: a view, no copy
                feature_map = tokens.view(batch * num_frames, grid_h, grid_w, -1).permute(0, 3, 1, 2)
            else:
                feature_map = tokens.permute(0, 2, 1).reshape(batch * num_frames, -1, grid_h, grid_w)
            feature_map = self.projects[stage](feature_map)
            if self.settings.pos_embed:
                feature_map = self._add_position_embedding(feature_map, image_size)
            stages.append(self.resize_layers[stage](feature_map))
        fused = self.scratch.fuse(stages)
        out_size = (grid_h * patch // self.settings.down_ratio, grid_w * patch // self.settings.down_ratio)
        fused = F.interpolate(fused, size=out_size, mode="bilinear", align_corners=True)
        if self.settings.pos_embed:
            fused = self._add_position_embedding(fused, image_size)
        if self.settings.feature_only:
            return fused.view(batch, num_frames, *fused.shape[1:])
        # The activations (exp, expm1) and the outputs are float32 whatever the head's dtype (a no-op in float32):
        # bf16 would round every depth to 3 significant digits.
        values, conf = activate_dense_head(
            self.scratch.output_conv2(fused).float(), self.settings.activation, self.settings.conf_activation
        )
        return values.view(batch, num_frames, *values.shape[1:]), conf.view(batch, num_frames, *conf.shape[1:])

    def _add_position_embedding(self, features: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """Add the cached UV tables in place to ``features``, a fresh convolution / interpolation output."""
        _, channels, height, width = features.shape
        key = (channels, height, width, *image_size, features.dtype, features.device)
        tables = self.position_tables.get(
            key, lambda: uv_position_tables(channels, height, width, *image_size, features.dtype, features.device)
        )
        return add_uv_position_tables_(features, tables)


__all__ = [
    "DPTHead",
    "FeatureFusionBlock",
    "ResidualConvUnit",
    "add_uv_position_embedding",
    "uv_position_tables",
]
