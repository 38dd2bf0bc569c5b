"""Dynamic Anchor Protection (DAP): which frames' tokens the cache must keep (`docs/design/cache.md` §6).

Frame 0 is protected forever by the cache itself (global anchor, coordinate frame). After every streamed frame the
policy measures how much of the latest anchor the new frame still sees — the *coverage* ``rho_t``: a
deterministic subsample (every ``stride``-th pixel with a valid depth) of the anchor's predicted depth is
back-projected with its predicted camera, transformed into frame ``t``'s predicted camera, and counted if it lands
inside the image with ``z > 0``. When ``rho_t < tau`` and at least ``min_interval`` frames passed since the last
anchor, frame ``t`` becomes an anchor and the new coverage reference: in every layer its stored tokens among the top
``eta`` fraction of its patches by patch-averaged depth confidence (and its camera token) become protected. At
most ``K_max`` history anchors are kept (FIFO). Decisions are per stream. The policy lives with the streaming loop
because it needs the heads' outputs; the cache only exposes ``protect`` / ``release``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from .geometry import depth_to_world_points, project_points

if TYPE_CHECKING:
    from .cache_protocols import FramePredictions, ProtectableCache
    from .configuration_streamvggt import StreamCacheConfig

NO_FRAME = -1


def _predicted(output: FramePredictions, name: str) -> torch.Tensor:
    value = getattr(output, name)
    if value is None:
        raise ValueError(f"dynamic anchors need the step's predicted {name} (enable the camera and depth heads)")
    return value


@dataclass
class AnchorState:
    """Per-stream anchor bookkeeping, all tensors (saved with a session).

    Attributes
    ----------
    reference_points : torch.Tensor
        ``[B, M, 3]`` world points sampled from the latest anchor's depth.
    reference_valid : torch.Tensor
        ``[B, M]`` which of them are valid.
    last_anchor : torch.Tensor
        ``[B]`` frame index of the latest anchor (0 = frame 0).
    anchors : torch.Tensor
        ``[B, K_max]`` history anchor frame indices, oldest first, ``-1`` = empty.
    """

    reference_points: torch.Tensor
    reference_valid: torch.Tensor
    last_anchor: torch.Tensor
    anchors: torch.Tensor

    def to_dict(self) -> dict[str, torch.Tensor]:
        return {f"anchors.{k}": v for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, values: dict[str, torch.Tensor]) -> "AnchorState | None":
        if "anchors.anchors" not in values:
            return None
        return cls(**{k[len("anchors.") :]: v for k, v in values.items() if k.startswith("anchors.")})


@dataclass
class AnchorPolicy:
    """
    Parameters
    ----------
    tau : float, default 0.2
        Coverage below which a frame becomes an anchor.
    eta : float, default 0.05
        Fraction of the anchor's patches protected (by patch-averaged depth confidence).
    max_anchors : int, default 3
        ``K_max``; 0 disables history anchors (frame 0 stays protected).
    min_interval : int, default 100
        Minimum number of frames between two anchors of a stream.
    stride : int, default 10
        Pixel subsampling of the coverage test.
    """

    tau: float = 0.2
    eta: float = 0.05
    max_anchors: int = 3
    min_interval: int = 100
    stride: int = 10

    @classmethod
    def from_cache_config(cls, cache_config: StreamCacheConfig) -> "AnchorPolicy":
        return cls(
            tau=cache_config.anchor_tau,
            eta=cache_config.anchor_eta,
            max_anchors=cache_config.anchor_max,
            min_interval=cache_config.anchor_min_interval,
        )

    @property
    def enabled(self) -> bool:
        return self.max_anchors > 0

    def _sample(self, output: FramePredictions, frame: int) -> tuple[torch.Tensor, torch.Tensor]:
        depth = _predicted(output, "depth")[:, frame, ..., 0].float()  # [B, H, W]
        intrinsics, extrinsics = _predicted(output, "intrinsics"), _predicted(output, "extrinsics")
        points = depth_to_world_points(depth, intrinsics[:, frame].float(), extrinsics[:, frame].float())
        points = points.flatten(1, 2)[:, :: self.stride]
        valid = torch.isfinite(depth) & (depth > 0)
        return points, valid.flatten(1)[:, :: self.stride]

    def coverage(self, state: AnchorState, output: FramePredictions, frame: int) -> torch.Tensor:
        """``rho_t [B]``: fraction of the reference anchor's valid samples visible in frame ``frame`` of ``output``."""
        height, width = _predicted(output, "depth").shape[2:4]
        extrinsics, intrinsics = _predicted(output, "extrinsics"), _predicted(output, "intrinsics")
        pixels, z = project_points(state.reference_points, extrinsics[:, frame].float(), intrinsics[:, frame].float())
        inside = (z > 0) & (pixels[..., 0] >= 0) & (pixels[..., 0] <= width - 1)
        inside &= (pixels[..., 1] >= 0) & (pixels[..., 1] <= height - 1)
        valid = state.reference_valid
        return (inside & valid).sum(-1).float() / valid.sum(-1).clamp_min(1).float()

    def protected_tokens(
        self, output: FramePredictions, frame: int, patch_size: int, patch_start_idx: int
    ) -> torch.Tensor:
        """``[B, P]`` bool: the camera token and the top ``eta`` patches by patch-averaged depth confidence."""
        depth_conf = _predicted(output, "depth_conf")
        confidence = F.avg_pool2d(depth_conf[:, frame].float().unsqueeze(1), patch_size).flatten(1)  # [B, h*w]
        count = math.ceil(self.eta * confidence.shape[1])
        top = confidence.topk(count, dim=1).indices + patch_start_idx
        mask = torch.zeros(confidence.shape[0], patch_start_idx + confidence.shape[1], dtype=torch.bool,
                           device=confidence.device)
        mask.scatter_(1, top, True)
        mask[:, 0] = True  # the camera token is always kept
        return mask

    def after_frame(
        self,
        cache: ProtectableCache,
        state: AnchorState | None,
        output: FramePredictions,
        first_frame: int | None = None,
    ) -> AnchorState | None:
        """Update anchors after the heads predicted the frames of ``output`` (one step); returns the new state.

        The decision is made on the device for every stream at once: a stream that places no anchor gets a no-op
        protect / release (frame ``-1``), so the step never waits for the host. ``first_frame`` is the stream index
        of the step's first frame (the session passes it; otherwise it is read from ``output.frame_indices``).
        """
        frame_indices = _predicted(output, "frame_indices")
        if first_frame is None:
            first_frame = int(frame_indices[0])  # a host synchronisation the session avoids
        frames = range(first_frame, first_frame + frame_indices.shape[0])
        for position, frame in enumerate(frames):
            if state is None:  # the stream's first frame: frame 0 is the first coverage reference
                points, valid = self._sample(output, position)
                batch = points.shape[0]
                state = AnchorState(
                    reference_points=points,
                    reference_valid=valid,
                    last_anchor=torch.zeros(batch, dtype=torch.long, device=points.device),
                    anchors=torch.full((batch, self.max_anchors), NO_FRAME, dtype=torch.long, device=points.device),
                )
                continue
            if not self.enabled or frame < self.min_interval:
                # No stream can place an anchor yet (every last anchor is at frame >= 0): skip the device work.
                continue
            coverage = self.coverage(state, output, position)
            new_anchor = (coverage < self.tau) & (frame - state.last_anchor >= self.min_interval)
            self._add_anchor(cache, state, output, position, frame, new_anchor)
        return state

    def _add_anchor(
        self,
        cache: ProtectableCache,
        state: AnchorState,
        output: FramePredictions,
        position: int,
        frame: int,
        streams: torch.Tensor,
    ) -> None:
        # FIFO: streams at capacity release their oldest anchor first.
        oldest = state.anchors[:, 0]
        full = streams & (oldest != NO_FRAME) & (state.anchors != NO_FRAME).all(-1)
        cache.release(torch.where(full, oldest, torch.full_like(oldest, NO_FRAME)))
        shifted = torch.cat([state.anchors[:, 1:], torch.full_like(oldest[:, None], NO_FRAME)], dim=1)
        anchors = torch.where(full.unsqueeze(1), shifted, state.anchors)
        free_slot = (anchors == NO_FRAME).float().argmax(dim=1)
        write = torch.zeros_like(anchors, dtype=torch.bool).scatter_(1, free_slot.unsqueeze(1), True) & streams[:, None]
        state.anchors = torch.where(write, torch.full_like(anchors, frame), anchors)
        mask = self.protected_tokens(output, position, cache.config.patch_size, cache.config.patch_start_idx)
        cache.protect(torch.where(streams, torch.full_like(oldest, frame), torch.full_like(oldest, NO_FRAME)), mask)
        points, valid = self._sample(output, position)
        state.reference_points = torch.where(streams[:, None, None], points, state.reference_points)
        state.reference_valid = torch.where(streams[:, None], valid, state.reference_valid)
        state.last_anchor = torch.where(streams, torch.full_like(state.last_anchor, frame), state.last_anchor)


__all__ = ["AnchorPolicy", "AnchorState"]
