"""Track head: DPT feature extractor (feature-only, down-ratio 2) + correlation-pyramid tracker.

Shape symbols: ``B`` batch, ``S`` frames, ``N`` query points, ``H, W`` input image, ``P`` tokens per frame,
``C2`` aggregated token width, ``C`` track feature channels.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from .track_predictor import TrackerOutput, TrackerSettings, TrackPredictor, check_query_points


class TrackHead(nn.Module):
    """Point tracking head of VGGT (official ``TrackHead``); keys ``feature_extractor.*`` and ``tracker.*``.

    Parameters
    ----------
    tracker_settings
        `TrackerSettings` of the tracker (``latent_dim`` = the extractor's ``features``).
    feature_extractor
        a constructed feature extractor mapping ``(aggregated_tokens, (H, W), patch_start_idx)``
        to ``[B, S, C, H / stride, W / stride]`` maps. If omitted, a `DPTHead` is built from
        ``feature_extractor_settings`` (the config's ``dpt_head_settings("track")``).
    feature_extractor_settings
        settings for the default `DPTHead`; required when ``feature_extractor`` is
        not given.
    """

    def __init__(
        self,
        tracker_settings: TrackerSettings | None = None,
        feature_extractor: nn.Module | None = None,
        feature_extractor_settings: Any | None = None,
    ) -> None:
        super().__init__()
        if feature_extractor is None:
            if feature_extractor_settings is None:
                raise ValueError("TrackHead needs either a feature_extractor module or feature_extractor_settings")
            # Imported here so that the tracker stays usable (and testable) on its own.
            from .head_dpt import DPTHead

            feature_extractor = DPTHead(feature_extractor_settings)
        self.feature_extractor = feature_extractor
        self.tracker = TrackPredictor(tracker_settings)

    @classmethod
    def from_config(cls, config: Any) -> TrackHead:
        """Build from a `StreamVGGTConfig` (``track_*`` fields and ``dpt_head_settings("track")``)."""
        extractor_settings = config.dpt_head_settings("track")
        return cls(
            TrackerSettings.from_config(config, stride=extractor_settings.down_ratio),
            feature_extractor_settings=extractor_settings,
        )

    @property
    def iters(self) -> int:
        """Default number of refinement iterations."""
        return self.tracker.settings.iters

    @property
    def layers_read(self) -> tuple[int, ...]:
        """Aggregator layers the feature extractor reads (empty if it does not say)."""
        return tuple(getattr(self.feature_extractor, "layers_read", ()))

    def extract_feature_maps(
        self,
        aggregated_tokens: Sequence[torch.Tensor | None],
        image_size: tuple[int, int],
        patch_start_idx: int,
    ) -> torch.Tensor:
        """``[B, S, C, H / stride, W / stride]`` track feature maps, computed per frame (so the streaming path can
        call it on one frame at a time and feed `StreamingTracker`)."""
        return self.feature_extractor(aggregated_tokens, image_size, patch_start_idx)

    def forward(
        self,
        aggregated_tokens: Sequence[torch.Tensor | None],
        images: torch.Tensor,
        patch_start_idx: int,
        query_points: torch.Tensor,
        iters: int | None = None,
    ) -> TrackerOutput:
        """Track ``query_points`` given on frame 0.

        Parameters
        ----------
        aggregated_tokens
            aggregator layers, each ``[B, S, P, C2]``.
        images
            ``[B, S, 3, H, W]`` input images in [0, 1].
        patch_start_idx
            index of the first patch token.
        query_points
            ``[B, N, 2]`` pixels ``(x, y)`` of frame 0, inside the image.
        iters
            refinement iterations (default: the settings' ``iters``).

        Returns
        -------
        `TrackerOutput`: ``coords_list`` (per iteration, ``[B, S, N, 2]`` pixels), ``vis``, ``conf`` ``[B, S, N]``.
        """
        if images.ndim != 5:
            raise ValueError(f"images must have shape [B, S, 3, H, W], got {list(images.shape)}")
        image_size = (int(images.shape[-2]), int(images.shape[-1]))
        # Validate before the (expensive) feature extractor runs.
        check_query_points(query_points, images.shape[0], image_size)
        feature_maps = self.extract_feature_maps(aggregated_tokens, image_size, patch_start_idx)
        return self.tracker(query_points, feature_maps, iters=iters, image_size=image_size)


__all__ = ["TrackHead"]
