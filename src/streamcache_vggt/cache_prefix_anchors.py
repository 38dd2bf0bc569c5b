"""History anchors registered by coverage, for the prefix protection (``prefix_anchor_coverage``; OVGGT's default
``history_anchor_strategy="coverage"``, VAISR/OVGGT @ e58ab59, ``utils/history_anchor.py``).

After every frame but the first, the latest anchor's depth pixels (frame 0 is the first reference) are lifted to
3D with the anchor's predicted camera and projected into the current frame's predicted camera; when the share that
lands inside the image is below the threshold, the frame registers a history anchor and becomes the reference. A
registration grows the protected prefix from the next frame on (`cache_selection.prefix_length`) and, at once,
moves the frame's camera entries into the camera caches' prefix (`PerLayerCameraCache.register_prefix_anchor`),
as upstream's ``sync_anchor_change`` after its coverage decision.

Upstream samples ``int(H * W * 0.1)`` of the valid pixels (depth > 1e-6) with ``torch.randperm`` on torch's
default generator of the depth's device. This module makes the same draw, in the same order (one per frame after
the first, only when more pixels are valid than sampled), so the same ``torch.manual_seed`` before both runs gives
the same pixels; the package draws nothing else from that generator while streaming in eval mode. The decision
reads the predicted pose, so it is a host synchronisation per frame, and it inherits the pose's dependence on how
exact camera-score ties are broken (``docs/cache.md``, "Ties in the camera trunk").
"""

from __future__ import annotations

import torch

from .geometry import invert_extrinsics, pose_encoding_to_extrinsics_intrinsics

#: ``HistoryAnchorConfig.sample_ratio``, which upstream's ``inference`` never sets.
COVERAGE_SAMPLE_RATIO = 0.1
#: Pixels with at most this depth are not sampled (upstream's ``valid_mask``).
MIN_DEPTH = 1e-6


def coverage(
    anchor_depth: torch.Tensor, anchor_pose: torch.Tensor, current_pose: torch.Tensor, sample_ratio: float
) -> float:
    """The share of sampled anchor pixels (``anchor_depth [H, W]``, camera ``anchor_pose [9]``) that project inside
    the image of the camera ``current_pose [9]``; the arithmetic in upstream's order, so that equal inputs give
    equal in-bounds decisions."""
    height, width = anchor_depth.shape
    valid = torch.nonzero((anchor_depth > MIN_DEPTH).flatten(), as_tuple=False).squeeze(-1)
    if valid.numel() == 0:
        return 0.0
    samples = max(1, int(height * width * sample_ratio))
    if valid.numel() > samples:  # the draw upstream makes, on the same generator
        valid = valid[torch.randperm(valid.numel(), device=anchor_depth.device)[:samples]]
    rows, cols = valid // width, valid % width
    depths = anchor_depth[rows, cols]
    (anchor_extrinsics, current_extrinsics), (anchor_intrinsics, current_intrinsics) = (
        pose_encoding_to_extrinsics_intrinsics(torch.stack([anchor_pose, current_pose]), (height, width))
    )
    fx, fy, cx, cy = (
        anchor_intrinsics[0, 0],
        anchor_intrinsics[1, 1],
        anchor_intrinsics[0, 2],
        anchor_intrinsics[1, 2],
    )
    camera = torch.stack([(cols.float() - cx) * depths / fx, (rows.float() - cy) * depths / fy, depths], dim=-1)
    to_world = invert_extrinsics(anchor_extrinsics)
    world = camera @ to_world[:3, :3].T + to_world[:3, 3]
    current = world @ current_extrinsics[:3, :3].T + current_extrinsics[:3, 3]
    z = current[:, 2]
    in_front = z > MIN_DEPTH
    safe_z = torch.where(in_front, z, torch.ones_like(z))  # no division by the points behind the camera
    u = torch.where(in_front, current[:, 0] / safe_z * current_intrinsics[0, 0] + current_intrinsics[0, 2], 0.0)
    v = torch.where(in_front, current[:, 1] / safe_z * current_intrinsics[1, 1] + current_intrinsics[1, 2], 0.0)
    inside = in_front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return inside.float().mean().item()


class CoverageAnchors:
    """The coverage-registered history anchors of one stream: how many the prefix counts, and the reference.

    Parameters
    ----------
    threshold : float
        A frame registers an anchor when its coverage of the reference is below this (upstream's
        ``coverage_threshold``).
    max_anchors : int
        The most anchors the prefix counts; a registration beyond it is FIFO (the count stays, the camera caches
        demote the oldest anchor's entries).
    """

    def __init__(self, threshold: float, max_anchors: int, sample_ratio: float = COVERAGE_SAMPLE_RATIO):
        self.threshold, self.max_anchors, self.sample_ratio = threshold, max_anchors, sample_ratio
        self.registered = 0
        self.registered_frames: list[int] = []
        self.reference: tuple[torch.Tensor, torch.Tensor] | None = None

    def check_batch(self, batch: int) -> None:
        if batch != 1:
            raise ValueError(
                f"prefix_anchor_coverage registers anchors per stream, as upstream, for one stream; got batch size "
                f"{batch}: expected 1 (stream the videos in separate sessions)"
            )

    def after_frame(self, frame: int, depth: torch.Tensor, pose: torch.Tensor) -> bool | None:
        """Decide after stream frame ``frame`` (its ``depth [H, W]`` and ``pose [9]``): `None` if it registers no
        anchor, else whether the registration is FIFO (the prefix already counted ``max_anchors``)."""
        depth, pose = depth.detach().float(), pose.detach().float()
        if frame == 0 or self.reference is None:  # frame 0 is the global anchor: the first reference
            self.reference = (depth.clone(), pose.clone())
            return None
        if coverage(*self.reference, pose, self.sample_ratio) >= self.threshold:
            return None
        fifo = self.registered >= self.max_anchors
        self.registered = min(self.registered + 1, self.max_anchors)
        self.registered_frames.append(frame)
        self.reference = (depth.clone(), pose.clone())
        return fifo

    def reset(self) -> None:
        self.registered = 0
        self.registered_frames = []
        self.reference = None


def prefix_anchors_for(prefix_anchor_coverage: float, protection: str, max_anchors: int) -> CoverageAnchors | None:
    """The coverage anchors a config asks for (``protection="prefix"`` with ``prefix_anchor_coverage > 0``)."""
    if protection != "prefix" or prefix_anchor_coverage <= 0:
        return None
    return CoverageAnchors(prefix_anchor_coverage, max_anchors)


__all__ = ["COVERAGE_SAMPLE_RATIO", "CoverageAnchors", "coverage", "prefix_anchors_for"]
