"""Long synthetic sequences whose camera leaves earlier views and comes back to them (cache-fidelity benchmark).

A bounded KV cache only matters when the model must remember: on a short clip, or on a camera that keeps moving
forward, what the cache dropped is never needed again. These sequences (300 - 1,000 frames) make the camera leave
and later revisit earlier views, so that what the cache kept decides the pose and geometry of the revisits:

* ``"loop"``: a steady pan around the room on a small circle; after one lap every view comes back (more laps, more
  revisits);
* ``"sweep"``: back-and-forth sweeps of the yaw (and of the position along a line), each backward sweep revisiting
  the forward one in reverse order;
* ``"return"``: an outward path for half the sequence, then the way back to the start on a slightly offset path.

The motion per frame is fixed (``yaw_rate`` degrees per frame), not the whole path, so a longer sequence means more
laps / sweeps, never a slower camera. Scenes, textures and ray casting are the renderer's
(:mod:`streamcache_vggt.eval.scene_renderer`); only the camera paths are new here. Everything is a pure function of
``seed``.

Revisit frames are found from the ground truth alone: with ``coverage(s -> t)`` the fraction of a subsample of
frame ``s``'s GT surface points that frame ``t`` sees (inside the image, in front of the camera and not occluded
according to ``t``'s GT depth), frame ``t`` is a **revisit** of an earlier frame ``s <= t - min_gap`` when
``coverage(s -> t) >= overlap`` and the camera *left* ``s`` in between (``coverage(s -> u) < leave`` for some
``s < u < t``).

Shape symbols: ``N`` frames, ``H, W`` image size, ``M`` sampled points per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .datasets.base import SequenceData
from .scene_raycast import intersect, look_rotation, shade
from .scene_renderer import _random_scene

__all__ = [
    "REVISIT_PATHS",
    "LongSequence",
    "camera_path",
    "make_long_sequence",
    "revisit_frames",
    "view_coverage",
]

#: Camera path kinds of :func:`make_long_sequence`.
REVISIT_PATHS: tuple[str, ...] = ("loop", "sweep", "return")

_SWEEP_AMPLITUDE_DEG = 120.0  # yaw range of one sweep
_LOOP_RADIUS = 0.35  # metres; objects stand >= 1.3 m from the room centre
_SWEEP_HALF_LENGTH = 0.4
_RETURN_OFFSET = 0.06  # lateral offset of the way back (the return views are close to, not copies of, the outward)
_PITCH_BASE, _PITCH_AMPLITUDE, _PITCH_PERIOD = 0.25, 0.08, 97.0  # radians, frames (incommensurate with the laps)
_RAY_CHUNK = 400_000


@dataclass
class LongSequence:
    """A rendered long sequence with its revisit flags.

    Attributes
    ----------
    name : str
        ``"<path>-<seed>"``.
    path : str
        Camera path kind (one of :data:`REVISIT_PATHS`).
    images : np.ndarray
        ``[N, H, W, 3]`` uint8 RGB.
    depths : np.ndarray
        ``[N, H, W]`` float32 exact z-depth.
    intrinsics : np.ndarray
        ``[N, 3, 3]`` float64.
    cam2world : np.ndarray
        ``[N, 4, 4]`` float64 camera-to-world poses (OpenCV axes).
    revisit : np.ndarray
        ``[N]`` bool, the revisit frames.
    revisit_of : np.ndarray
        ``[N]`` int, for a revisit frame the earliest frame it revisits, else -1.
    seed : int
        Seed of the scene and the path.
    """

    name: str
    path: str
    images: np.ndarray
    depths: np.ndarray
    intrinsics: np.ndarray
    cam2world: np.ndarray
    revisit: np.ndarray
    revisit_of: np.ndarray
    seed: int

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def valid_mask(self) -> np.ndarray:
        """``[N, H, W]`` bool, ``depth > 0``."""
        return self.depths > 0

    def to_sequence_data(self) -> SequenceData:
        """The sequence as the evaluation runner's :class:`SequenceData` (revisit flags dropped)."""
        return SequenceData(
            name=self.name,
            images=self.images,
            depths=self.depths,
            intrinsics=self.intrinsics,
            cam2world=self.cam2world,
            timestamps=np.arange(len(self), dtype=np.float64),
            frame_ids=[f"frame-{index:06d}" for index in range(len(self))],
        )


def camera_path(path: str, num_frames: int, scene: dict, yaw_rate_deg: float = 2.0) -> np.ndarray:
    """``[N, 4, 4]`` camera-to-world poses of a leave-and-revisit path inside ``scene``.

    Parameters
    ----------
    path : {"loop", "sweep", "return"}
        Path kind (see the module docstring).
    num_frames : int
        ``N``.
    scene : dict
        The renderer's scene (its ``yaw0`` / ``yaw_sweep`` say where the objects stand).
    yaw_rate_deg : float
        Camera yaw per frame in degrees (the motion per frame, independent of ``N``).
    """
    if path not in REVISIT_PATHS:
        raise ValueError(f"Unknown camera path {path!r}; known: {', '.join(REVISIT_PATHS)}.")
    if num_frames < 2:
        raise ValueError(f"A revisit path needs at least 2 frames, got {num_frames}.")
    if not yaw_rate_deg > 0:
        raise ValueError(f"`yaw_rate_deg` must be > 0, got {yaw_rate_deg}.")
    frames = np.arange(num_frames, dtype=np.float64)
    rate = np.radians(yaw_rate_deg)
    direction = 1.0 if scene["yaw_sweep"] >= 0 else -1.0
    yaw0 = float(scene["yaw0"])
    if path == "loop":
        angle = rate * frames  # one lap every 360 / rate frames
        yaw = yaw0 + direction * angle
        positions = _LOOP_RADIUS * np.stack([np.sin(angle), np.zeros_like(angle), np.cos(angle) - 1.0], axis=1)
    elif path == "sweep":
        amplitude = np.radians(_SWEEP_AMPLITUDE_DEG)
        period = 2.0 * amplitude / rate
        phase = (frames % period) / period
        triangle = 1.0 - np.abs(2.0 * phase - 1.0)  # 0 -> 1 -> 0 per period
        yaw = yaw0 + direction * amplitude * triangle
        along = _SWEEP_HALF_LENGTH * (2.0 * triangle - 1.0)
        positions = np.stack([along, np.zeros_like(along), 0.15 * np.sin(np.pi * triangle)], axis=1)
    else:  # "return": out for the first half, back to the start on an offset path
        half = (num_frames - 1) / 2.0
        outward = np.minimum(frames, 2.0 * half - frames)  # 0 .. half .. 0
        yaw = yaw0 + direction * rate * outward
        progress = outward / max(half, 1.0)
        back = (frames > half).astype(np.float64)
        positions = np.stack(
            [0.5 * np.sin(np.pi * progress), _RETURN_OFFSET * back, 0.4 * progress - 0.2 + _RETURN_OFFSET * back],
            axis=1,
        )
    positions = positions + np.array([0.0, -0.1, 0.0])
    pitch = _PITCH_BASE + _PITCH_AMPLITUDE * np.sin(2.0 * np.pi * frames / _PITCH_PERIOD)
    forward = np.stack([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)], axis=1)
    cam2world = np.tile(np.eye(4), (num_frames, 1, 1))
    cam2world[:, :3, :3] = look_rotation(forward)
    cam2world[:, :3, 3] = positions
    return cam2world


def _render(scene: dict, cam2world: np.ndarray, intrinsics: np.ndarray, height: int, width: int):
    """Ray-cast every frame (in chunks of frames, so memory stays bounded): uint8 images and z-depths."""
    focal, cx, cy = intrinsics[0, 0], intrinsics[0, 2], intrinsics[1, 2]
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    rays_camera = np.stack([(u - cx) / focal, (v - cy) / focal, np.ones_like(u)], -1)  # z = 1: t is the z-depth
    images = np.empty((cam2world.shape[0], height, width, 3), dtype=np.uint8)
    depths = np.empty((cam2world.shape[0], height, width), dtype=np.float32)
    step = max(1, _RAY_CHUNK // (height * width))
    for start in range(0, cam2world.shape[0], step):
        poses = cam2world[start : start + step]
        rays_world = np.einsum("nij,hwj->nhwi", poses[:, :3, :3], rays_camera).reshape(-1, 3)
        origins = np.repeat(poses[:, :3, 3], height * width, axis=0)
        depth, surface, normal, uv = intersect(scene, origins, rays_world)
        colors = shade(scene, surface, normal, uv)
        count = poses.shape[0]
        images[start : start + count] = np.round(colors * 255).astype(np.uint8).reshape(count, height, width, 3)
        depths[start : start + count] = depth.astype(np.float32).reshape(count, height, width)
    return images, depths


def _sample_points(depths: np.ndarray, intrinsics: np.ndarray, cam2world: np.ndarray, grid: int) -> np.ndarray:
    """``[N, M, 3]`` world points of a ``grid x grid`` pixel lattice of every frame (NaN where depth is invalid)."""
    num_frames, height, width = depths.shape
    rows = np.linspace(0, height - 1, grid).round().astype(np.int64)
    cols = np.linspace(0, width - 1, grid).round().astype(np.int64)
    v, u = np.meshgrid(rows, cols, indexing="ij")
    z = depths[:, v, u].reshape(num_frames, -1).astype(np.float64)
    z = np.where(z > 0, z, np.nan)
    focal_x, focal_y = intrinsics[:, 0, 0, None], intrinsics[:, 1, 1, None]
    cx, cy = intrinsics[:, 0, 2, None], intrinsics[:, 1, 2, None]
    camera = np.stack([(u.reshape(1, -1) - cx) * z / focal_x, (v.reshape(1, -1) - cy) * z / focal_y, z], axis=-1)
    return np.einsum("nij,nmj->nmi", cam2world[:, :3, :3], camera) + cam2world[:, None, :3, 3]


def view_coverage(
    depths: np.ndarray,
    intrinsics: np.ndarray,
    cam2world: np.ndarray,
    grid: int = 12,
    occlusion_tolerance: float = 0.05,
) -> np.ndarray:
    """``coverage [N, N]``: ``coverage[t, s]`` = share of frame ``s``'s sampled GT points that frame ``t`` sees.

    A point is seen when it projects inside frame ``t``'s image with ``z > 0`` and its depth agrees with ``t``'s GT
    depth at that pixel within ``occlusion_tolerance`` (relative), i.e. it is not hidden behind something else.

    Parameters
    ----------
    depths, intrinsics, cam2world : np.ndarray
        The sequence's GT (``[N, H, W]``, ``[N, 3, 3]``, ``[N, 4, 4]``).
    grid : int
        Points are sampled on a ``grid x grid`` pixel lattice of each frame.
    occlusion_tolerance : float
        Relative depth agreement needed to count a point as visible.
    """
    num_frames, height, width = depths.shape
    points = _sample_points(depths, intrinsics, cam2world, grid)  # [N, M, 3]
    valid = np.isfinite(points).all(-1)  # [N, M]
    world2cam = np.linalg.inv(cam2world)
    coverage = np.zeros((num_frames, num_frames), dtype=np.float64)
    flat = points.reshape(-1, 3)
    for target in range(num_frames):
        camera = flat @ world2cam[target, :3, :3].T + world2cam[target, :3, 3]  # [N*M, 3]
        z = camera[:, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            u = intrinsics[target, 0, 0] * camera[:, 0] / z + intrinsics[target, 0, 2]
            v = intrinsics[target, 1, 1] * camera[:, 1] / z + intrinsics[target, 1, 2]
        # Inside the image: within half a pixel of a pixel centre of the H x W grid.
        inside = (z > 0) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
        pixel_u = np.clip(np.nan_to_num(np.round(u)), 0, width - 1).astype(np.int64)
        pixel_v = np.clip(np.nan_to_num(np.round(v)), 0, height - 1).astype(np.int64)
        observed = depths[target, pixel_v, pixel_u]
        with np.errstate(invalid="ignore"):
            visible = inside & (observed > 0) & (np.abs(observed - z) <= occlusion_tolerance * z)
        visible = visible.reshape(num_frames, -1) & valid
        coverage[target] = visible.sum(1) / np.maximum(valid.sum(1), 1)
    return coverage


def revisit_frames(
    coverage: np.ndarray, min_gap: int = 10, overlap: float = 0.5, leave: float = 0.2
) -> tuple[np.ndarray, np.ndarray]:
    """Revisit flags from a coverage matrix (see the module docstring).

    Returns
    -------
    tuple
        ``(revisit [N] bool, revisit_of [N] int)``; ``revisit_of[t]`` is the earliest frame that ``t`` revisits
        (-1 where ``t`` is no revisit).
    """
    num_frames = coverage.shape[0]
    # left[t, s]: the camera saw less than `leave` of frame s at some frame u with s < u < t.
    below = (coverage < leave) & np.tril(np.ones((num_frames, num_frames), dtype=bool), k=-1)  # [u, s], u > s
    seen_low = np.maximum.accumulate(below, axis=0)  # [t, s]: some u <= t with coverage[u, s] < leave
    left = np.zeros_like(seen_low)
    left[1:] = seen_low[:-1]  # strictly before t
    frames = np.arange(num_frames)
    old_enough = frames[None, :] <= frames[:, None] - min_gap  # [t, s]: s <= t - gap
    candidate = (coverage >= overlap) & left & old_enough
    revisit = np.asarray(candidate.any(axis=1), dtype=bool)
    revisit_of = np.where(revisit, candidate.argmax(axis=1), -1)
    return revisit, revisit_of


def make_long_sequence(
    path: str = "loop",
    num_frames: int = 300,
    height: int = 70,
    width: int = 98,
    seed: int = 0,
    fov_deg: float = 65.0,
    yaw_rate_deg: float = 2.0,
    min_gap: int = 10,
    overlap: float = 0.5,
    leave: float = 0.2,
) -> LongSequence:
    """Render a deterministic leave-and-revisit sequence and flag its revisit frames.

    Parameters
    ----------
    path : {"loop", "sweep", "return"}
        Camera path kind.
    num_frames : int
        ``N`` (300 - 1,000 for the fidelity benchmark; any ``N >= 2`` works).
    height, width : int
        Image size (for a model, multiples of its patch size).
    seed : int
        Seed of the scene (layout, textures); equal arguments give identical arrays.
    fov_deg : float
        Horizontal field of view.
    yaw_rate_deg : float
        Camera yaw per frame in degrees.
    min_gap, overlap, leave : optional
        Revisit detection (see :func:`revisit_frames`).
    """
    if height < 2 or width < 2:
        raise ValueError(f"Image size must be at least 2x2, got {height}x{width}.")
    if not 1.0 <= fov_deg <= 150.0:
        raise ValueError(f"`fov_deg` must be in [1, 150], got {fov_deg}.")
    scene = _random_scene(np.random.default_rng(seed))
    cam2world = camera_path(path, num_frames, scene, yaw_rate_deg)
    focal = (width / 2) / np.tan(np.radians(fov_deg) / 2)
    intrinsics = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    images, depths = _render(scene, cam2world, intrinsics, height, width)
    intrinsics_all = np.tile(intrinsics, (num_frames, 1, 1))
    coverage = view_coverage(depths, intrinsics_all, cam2world)
    revisit, revisit_of = revisit_frames(coverage, min_gap, overlap, leave)
    return LongSequence(
        name=f"{path}-{seed}",
        path=path,
        images=images,
        depths=depths,
        intrinsics=intrinsics_all,
        cam2world=cam2world,
        revisit=revisit,
        revisit_of=revisit_of,
        seed=seed,
    )
