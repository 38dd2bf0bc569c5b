"""Correlation-pyramid point tracker of the track head (official VGGT `BaseTrackerPredictor`).

Given per-frame feature maps (output of the track head's DPT feature extractor) and query points on frame 0,
the tracker iteratively refines every track's position in every frame:

1. LayerNorm the feature maps over channels (``fmap_norm``), build a ``corr_levels``-level average-pool pyramid.
2. Scale the queries (input-image pixels) by ``1 / stride`` to feature-map pixels, sample their features from
   frame 0 (bilinear, border padding), start every frame's estimate at the query and every frame's track
   feature at the query feature.
3. Each iteration: correlate the track features with the pyramid in a ``(2r+1)^2`` window around the
   estimates (``corr_mlp``), embed the flow relative to frame 0 (2-D sin/cos + ``flow / max_scale`` twice),
   add the 2-D sin/cos positional embedding sampled at the query and the ``query_ref_token`` row (0 for frame 0,
   1 for the other frames), run the `EfficientUpdateFormer`, add its coordinate delta to the estimates and its
   feature delta (``ffeat_norm -> ffeat_updater``) to the track features, and pin frame 0 back to the query.
4. ``vis`` / ``conf`` = sigmoid of linear heads on the final track features.

Module names give ``state_dict()`` keys equal to the official ``track_head.tracker.*`` keys without the prefix.

Shape symbols: ``B`` batch, ``S`` frames, ``N`` query points, ``C`` = ``latent_dim``, ``h, w`` feature-map size
(``H / stride``, ``W / stride`` of the input image).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import nn

from .track_update_former import EfficientUpdateFormer, TrackMlp
from .track_utils import (
    build_correlation_pyramid,
    flow_embedding_2d,
    sample_correlation,
    sample_point_features,
    sincos_pos_embed_2d,
)


@dataclass(frozen=True)
class TrackerSettings:
    """Hyper-parameters of the tracker. Defaults are the VGGT-1B values.

    Parameters
    ----------
    latent_dim : int, default 128
        Feature channels C of the track features (= the DPT feature extractor's ``features``). Multiple of 4.
    hidden_size : int, default 384
        Width of the update former and of ``corr_mlp``'s hidden layer.
    corr_levels : int, default 7
        Levels of the correlation pyramid; the feature map must be at least ``2 ** (corr_levels - 1)`` pixels
        on each side.
    corr_radius : int, default 4
        Radius r of the correlation window (``(2r+1)^2`` samples per level).
    stride : int, default 2
        Input-image pixels per feature-map pixel.
    iters : int, default 4
        Refinement iterations (overridable per call).
    time_depth, space_depth : int, default 6, 6
        Time blocks and space steps of the update former (``space_depth`` divides ``time_depth``; 0 disables
        space attention).
    num_heads : int, default 8
        Attention heads of every update-former block (divides ``hidden_size``).
    num_virtual_tracks : int, default 64
        Learned virtual tracks that carry the space attention.
    mlp_ratio : float, default 4.0
        MLP expansion of the update-former blocks.
    max_scale : float, default 518
        Divisor of the raw flow channels of the transformer input.
    predict_conf : bool, default True
        Whether the ``conf_predictor`` head exists.
    flow_freq_scale : float, default 1000.0
        Frequency scale of the flow sin/cos embedding (fixed in the reference).
    layer_norm_eps, group_norm_eps : float, default 1e-5
        Epsilons of every LayerNorm / of ``ffeat_norm``.
    """

    latent_dim: int = 128
    hidden_size: int = 384
    corr_levels: int = 7
    corr_radius: int = 4
    stride: int = 2
    iters: int = 4
    time_depth: int = 6
    space_depth: int = 6
    num_heads: int = 8
    num_virtual_tracks: int = 64
    mlp_ratio: float = 4.0
    max_scale: float = 518.0
    predict_conf: bool = True
    flow_freq_scale: float = 1000.0
    layer_norm_eps: float = 1e-5
    group_norm_eps: float = 1e-5

    def __post_init__(self) -> None:
        positive = ("latent_dim", "hidden_size", "corr_levels", "stride", "iters", "time_depth", "num_heads")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"TrackerSettings.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("corr_radius", "space_depth", "num_virtual_tracks"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrackerSettings.{name} must be >= 0, got {getattr(self, name)}")
        if self.latent_dim % 4 != 0:
            # The flow embedding needs latent_dim // 2 even and the positional embedding transformer_dim % 4 == 0.
            raise ValueError(f"TrackerSettings.latent_dim must be a multiple of 4, got {self.latent_dim}")
        if self.hidden_size % self.num_heads != 0:
            raise ValueError(
                f"TrackerSettings.hidden_size ({self.hidden_size}) must be divisible by num_heads ({self.num_heads})"
            )
        if self.space_depth > 0 and (self.time_depth < self.space_depth or self.time_depth % self.space_depth):
            raise ValueError(
                f"TrackerSettings.space_depth ({self.space_depth}) must divide time_depth ({self.time_depth})"
            )
        if self.space_depth > 0 and self.num_virtual_tracks < 1:
            raise ValueError("TrackerSettings.num_virtual_tracks must be >= 1 when space attention is used")
        for name in ("mlp_ratio", "max_scale", "flow_freq_scale", "layer_norm_eps", "group_norm_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrackerSettings.{name} must be > 0, got {getattr(self, name)}")

    @property
    def flow_embed_dim(self) -> int:
        """Sin/cos channels per flow axis."""
        return self.latent_dim // 2

    @property
    def transformer_dim(self) -> int:
        """Transformer input width: flow embedding (C + 4) + correlation features (C) + track features (C)."""
        return 3 * self.latent_dim + 4

    @property
    def corr_dim(self) -> int:
        """Correlation samples per track and frame: ``corr_levels * (2r+1)^2``."""
        return self.corr_levels * (2 * self.corr_radius + 1) ** 2

    @property
    def min_feature_size(self) -> int:
        """Smallest feature-map side the pyramid supports (its coarsest level must keep one pixel)."""
        return 2 ** (self.corr_levels - 1)

    @classmethod
    def from_config(cls, config: Any, **overrides: Any) -> TrackerSettings:
        """Read the ``track_*`` fields of a `StreamVGGTConfig` (other fields keep the VGGT values)."""
        values = {
            "latent_dim": config.track_features,
            "hidden_size": config.track_hidden_size,
            "corr_levels": config.track_corr_levels,
            "corr_radius": config.track_corr_radius,
            "iters": config.track_iters,
        }
        values.update(overrides)
        return cls(**values)


class TrackerOutput(NamedTuple):
    """Tracker predictions.

    Attributes
    ----------
    coords_list
        one ``[B, S, N, 2]`` tensor per iteration, input-image pixels ``(x, y)``; frame 0 is the query.
    vis
        ``[B, S, N]`` visibility probability.
    conf
        ``[B, S, N]`` confidence probability (``None`` without ``predict_conf``).
    """

    coords_list: list[torch.Tensor]
    vis: torch.Tensor
    conf: torch.Tensor | None

    @property
    def coords(self) -> torch.Tensor:
        """``[B, S, N, 2]`` coordinates of the last iteration."""
        return self.coords_list[-1]


def check_query_points(query_points: Any, batch_size: int, image_size: tuple[int, int]) -> None:
    """Raise `ValueError` unless ``query_points`` is a finite ``[B, N, 2]`` tensor inside the image (`TypeError`
    if it is not a tensor).

    Inside means ``0 <= x <= W - 1`` and ``0 <= y <= H - 1`` (pixel-centre coordinates of the input image, the
    range the align-corners sampling interpolates rather than extrapolates).
    """
    if not isinstance(query_points, torch.Tensor):
        raise TypeError(f"query_points must be a torch.Tensor of shape [B, N, 2], got {type(query_points).__name__}")
    if query_points.ndim != 3 or query_points.shape[-1] != 2:
        raise ValueError(f"query_points must have shape [B, N, 2] (pixel x, y), got {list(query_points.shape)}")
    if query_points.shape[0] != batch_size:
        raise ValueError(f"query_points has batch size {query_points.shape[0]} but the feature maps have {batch_size}")
    if query_points.shape[1] == 0:
        raise ValueError("query_points must hold at least one point (N >= 1)")
    if not query_points.is_floating_point():
        raise ValueError(f"query_points must be floating point pixel coordinates, got {query_points.dtype}")
    if not torch.isfinite(query_points).all():
        raise ValueError("query_points contains NaN or infinite values")
    height, width = image_size
    x, y = query_points[..., 0], query_points[..., 1]
    outside = (x < 0) | (x > width - 1) | (y < 0) | (y > height - 1)
    if outside.any():
        first = query_points[outside][0].tolist()
        raise ValueError(
            f"{int(outside.sum())} query point(s) lie outside the {height}x{width} image "
            f"(expected 0 <= x <= {width - 1}, 0 <= y <= {height - 1}); first offender (x, y) = {first}"
        )


class TrackPredictor(nn.Module):
    """Iterative correlation tracker; see the module docstring for the algorithm.

    The steps are public so that `StreamingTracker` can cache per-frame work: `prepare_feature_maps`
    (LayerNorm + pyramid of a set of frames), `sample_query_features`, and `refine` (the iterations).
    """

    def __init__(self, settings: TrackerSettings | None = None) -> None:
        super().__init__()
        self.settings = settings = settings or TrackerSettings()
        latent_dim = settings.latent_dim
        self.corr_mlp = TrackMlp(settings.corr_dim, settings.hidden_size, latent_dim)
        self.query_ref_token = nn.Parameter(torch.randn(1, 2, settings.transformer_dim))
        self.updateformer = EfficientUpdateFormer(
            input_dim=settings.transformer_dim,
            hidden_size=settings.hidden_size,
            output_dim=latent_dim + 2,
            time_depth=settings.time_depth,
            space_depth=settings.space_depth,
            num_heads=settings.num_heads,
            mlp_ratio=settings.mlp_ratio,
            num_virtual_tracks=settings.num_virtual_tracks,
            eps=settings.layer_norm_eps,
        )
        self.fmap_norm = nn.LayerNorm(latent_dim, eps=settings.layer_norm_eps)
        self.ffeat_norm = nn.GroupNorm(1, latent_dim, eps=settings.group_norm_eps)
        self.ffeat_updater = nn.Sequential(nn.Linear(latent_dim, latent_dim), nn.GELU())
        self.vis_predictor = nn.Sequential(nn.Linear(latent_dim, 1))
        self.conf_predictor = nn.Sequential(nn.Linear(latent_dim, 1)) if settings.predict_conf else None

    # ------------------------------------------------------------------ per-frame preparation

    def check_feature_maps(self, feature_maps: torch.Tensor) -> None:
        """Raise `ValueError` unless ``feature_maps`` is ``[B, S, C, h, w]`` and deep enough for the pyramid."""
        if feature_maps.ndim != 5:
            raise ValueError(f"feature_maps must have shape [B, S, C, h, w], got {list(feature_maps.shape)}")
        channels, height, width = feature_maps.shape[2:]
        if channels != self.settings.latent_dim:
            raise ValueError(f"feature_maps have {channels} channels; the tracker expects {self.settings.latent_dim}")
        if min(height, width) < self.settings.min_feature_size:
            raise ValueError(
                f"a {self.settings.corr_levels}-level correlation pyramid needs feature maps of at least "
                f"{self.settings.min_feature_size}x{self.settings.min_feature_size} pixels (2**(corr_levels - 1)); "
                f"got {height}x{width} (input image about {height * self.settings.stride}x"
                f"{width * self.settings.stride} at stride {self.settings.stride}). Use larger images or fewer "
                f"corr_levels."
            )

    def prepare_feature_maps(self, feature_maps: torch.Tensor) -> list[torch.Tensor]:
        """``[B, S, C, h, w]`` raw maps -> pyramid of LayerNorm-ed maps, levels ``[B, S, C, h_i, w_i]``.

        Every operation is per frame, so pyramids of different frame sets can be concatenated on dim 1.
        """
        self.check_feature_maps(feature_maps)
        normalized = self.fmap_norm(feature_maps.permute(0, 1, 3, 4, 2)).permute(0, 1, 4, 2, 3)
        return build_correlation_pyramid(normalized, self.settings.corr_levels)

    def sample_query_features(self, query_frame_maps: torch.Tensor, query_coords: torch.Tensor) -> torch.Tensor:
        """Features ``[B, N, C]`` of the queries from the normalised query-frame map ``[B, C, h, w]``.

        ``query_coords`` are ``[B, N, 2]`` feature-map pixels (query points divided by the stride).
        """
        return sample_point_features(query_frame_maps, query_coords)

    # ------------------------------------------------------------------ iterations

    def refine(
        self,
        pyramid: list[torch.Tensor],
        query_features: torch.Tensor,
        query_coords: torch.Tensor,
        iters: int,
        init_coords: torch.Tensor | None = None,
    ) -> TrackerOutput:
        """Run the refinement iterations.

        Parameters
        ----------
        pyramid
            levels ``[B, S, C, h_i, w_i]`` from `prepare_feature_maps`; frame 0 is the query frame.
        query_features
            ``[B, N, C]`` from `sample_query_features`.
        query_coords
            ``[B, N, 2]`` queries in feature-map pixels.
        iters
            number of iterations (>= 1).
        init_coords
            optional ``[B, S, N, 2]`` starting estimates in feature-map pixels (default: the query in
            every frame, as in the reference); frame 0 is pinned to the query either way.

        Returns
        -------
        `TrackerOutput` with coordinates in input-image pixels.
        """
        if iters < 1:
            raise ValueError(f"iters must be >= 1, got {iters}")
        settings = self.settings
        batch, frames, channels, height, width = pyramid[0].shape
        points = query_coords.shape[1]

        query_row = query_coords.unsqueeze(1)  # [B, 1, N, 2]
        if init_coords is None:
            coords = query_row.expand(batch, frames, points, 2)
        else:
            coords = torch.cat([query_row, init_coords[:, 1:]], dim=1)
        track_features = query_features.unsqueeze(1).expand(batch, frames, points, channels)  # [B, S, N, C]

        # Constant over the iterations: the positional embedding read at the query (frame 0 is pinned to it)
        # plus the query_ref_token row of each frame (row 0 for the query frame, row 1 for all others).
        pos_embed = sincos_pos_embed_2d(settings.transformer_dim, height, width)
        pos_embed = pos_embed.to(device=query_features.device, dtype=query_features.dtype)
        sampled_pos_embed = sample_point_features(pos_embed.expand(batch, -1, -1, -1), query_coords)  # [B, N, D]
        query_ref = torch.cat(
            [self.query_ref_token[:, :1], self.query_ref_token[:, 1:].expand(-1, frames - 1, -1)], dim=1
        )  # [1, S, D]

        coords_list = []
        for _ in range(iters):
            coords = coords.detach()
            correlation = sample_correlation(pyramid, track_features, coords, settings.corr_radius)
            correlation_features = self.corr_mlp(correlation.transpose(1, 2))  # [B, N, S, C]

            flows = (coords - coords[:, :1]).transpose(1, 2)  # [B, N, S, 2], motion relative to the query frame
            scaled_flows = flows / settings.max_scale
            flow_embedding = flow_embedding_2d(flows, settings.flow_embed_dim, settings.flow_freq_scale)
            flow_features = torch.cat([flow_embedding, scaled_flows, scaled_flows], dim=-1)
            track_features_bnsc = track_features.transpose(1, 2)  # [B, N, S, C]

            transformer_input = torch.cat([flow_features, correlation_features, track_features_bnsc], dim=-1)
            transformer_input = transformer_input + sampled_pos_embed.unsqueeze(2)
            transformer_input = transformer_input + query_ref.to(transformer_input.dtype)
            delta = self.updateformer(transformer_input)  # [B, N, S, 2 + C]

            feature_delta = self.ffeat_updater(self.ffeat_norm(delta[..., 2:].reshape(-1, channels)))
            track_features_bnsc = feature_delta.reshape(batch, points, frames, channels) + track_features_bnsc
            track_features = track_features_bnsc.transpose(1, 2)

            coords = coords + delta[..., :2].transpose(1, 2)
            # The query frame is fixed by definition: reset it after every iteration.
            coords = torch.cat([query_row, coords[:, 1:]], dim=1)
            coords_list.append(coords * settings.stride)

        vis = torch.sigmoid(self.vis_predictor(track_features).squeeze(-1))
        conf = torch.sigmoid(self.conf_predictor(track_features).squeeze(-1)) if self.conf_predictor else None
        return TrackerOutput(coords_list=coords_list, vis=vis, conf=conf)

    # ------------------------------------------------------------------ batch entry point

    def forward(
        self,
        query_points: torch.Tensor,
        feature_maps: torch.Tensor,
        iters: int | None = None,
        image_size: tuple[int, int] | None = None,
    ) -> TrackerOutput:
        """Track ``query_points`` (given on frame 0) through all frames.

        Parameters
        ----------
        query_points
            ``[B, N, 2]`` input-image pixels ``(x, y)`` on frame 0.
        feature_maps
            ``[B, S, C, h, w]`` track features (before ``fmap_norm``).
        iters
            refinement iterations (default ``settings.iters``).
        image_size
            ``(H, W)`` of the input image for the range check (default ``stride * (h, w)``).

        Returns
        -------
        `TrackerOutput`: ``coords_list`` (``iters`` x ``[B, S, N, 2]``), ``vis`` and ``conf`` ``[B, S, N]``.
        """
        self.check_feature_maps(feature_maps)
        height, width = feature_maps.shape[-2:]
        if image_size is None:
            image_size = (height * self.settings.stride, width * self.settings.stride)
        check_query_points(query_points, feature_maps.shape[0], image_size)

        pyramid = self.prepare_feature_maps(feature_maps)
        query_coords = query_points.to(feature_maps.dtype) / float(self.settings.stride)
        query_features = self.sample_query_features(pyramid[0][:, 0], query_coords)
        return self.refine(pyramid, query_features, query_coords, self.settings.iters if iters is None else iters)


__all__ = ["TrackPredictor", "TrackerOutput", "TrackerSettings", "check_query_points"]
