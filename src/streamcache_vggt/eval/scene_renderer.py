"""Deterministic synthetic posed RGB-D sequences: textured indoor rooms rendered by vectorised ray casting.

The project's own test data (no real RGB-D data can be fetched in CI, evaluation_protocol.md §7). A scene is a
closed room box with axis-aligned boxes on the floor, a tilted rectangular panel and a sphere; surfaces carry
procedural textures (checkerboard, stripes, smooth value noise) and deliberately **low-texture** surfaces (flat
colour with shading only), so feature-poor regions are represented. A camera moves smoothly (Lissajous
translation, steady pan, gentle pitch) inside the room. Depth is the exact analytic z-depth; everything is a pure
function of ``seed``.

Conventions match the evaluation code: OpenCV cameras (x right, y down, z forward), camera-to-world 4x4 poses,
pixel ``(u, v)`` rays through integer pixel positions, ``K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]``. The world
frame has y pointing down (floor at ``+y``), so an upright camera has identity-like rotations.

The rays meet the room and take its colours in :mod:`.scene_raycast`; this module describes the rooms, moves the
camera and writes the frames. Writers produce a 7-Scenes-like layout (:func:`write_7scenes_layout`) and a
TUM-RGB-D-like layout (:func:`write_tum_layout`) that the loaders in :mod:`streamcache_vggt.eval.datasets` read back.

Shape symbols: ``N`` frames, ``H, W`` image size, ``R`` rays.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from .scene_raycast import NOISE_GRID, intersect, look_rotation, shade

__all__ = [
    "SyntheticSequence",
    "make_sequence",
    "write_7scenes_layout",
    "write_tum_layout",
]

logger = logging.getLogger(__name__)

_TEXTURES = ("checker", "stripes", "noise", "flat")


@dataclass
class SyntheticSequence:
    """A rendered posed RGB-D sequence (all arrays in memory).

    Attributes
    ----------
    images : np.ndarray
        ``[N, H, W, 3]`` uint8 RGB.
    depths : np.ndarray
        ``[N, H, W]`` float32 metric z-depth; 0 marks invalid pixels (simulated sensor holes).
    intrinsics : np.ndarray
        ``[N, 3, 3]`` float64 pinhole matrices (identical per frame).
    cam2world : np.ndarray
        ``[N, 4, 4]`` float64 camera-to-world poses (OpenCV axes).
    timestamps : np.ndarray
        ``[N]`` float64 seconds.
    seed : int
        Seed that produced the sequence.
    """

    images: np.ndarray
    depths: np.ndarray
    intrinsics: np.ndarray
    cam2world: np.ndarray
    timestamps: np.ndarray
    seed: int
    scene: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def images_float(self) -> np.ndarray:
        """``[N, H, W, 3]`` float32 RGB in [0, 1]."""
        return self.images.astype(np.float32) / 255.0

    @property
    def valid_mask(self) -> np.ndarray:
        """``[N, H, W]`` bool, ``depth > 0``."""
        return self.depths > 0


def _random_scene(rng: np.random.Generator) -> dict:
    half = np.array([rng.uniform(2.0, 3.0), rng.uniform(1.2, 1.5), rng.uniform(2.0, 3.0)])
    yaw0, yaw_sweep = rng.uniform(0, 2 * np.pi), rng.uniform(0.6, 1.2) * rng.choice([-1.0, 1.0])

    def angle_in_view() -> float:
        # Place objects where the panning camera looks (yaw measured from +z towards +x).
        return np.pi / 2 - (yaw0 + yaw_sweep * rng.uniform(-0.2, 1.2))

    boxes_lo, boxes_hi = [], []
    for _ in range(4):
        size = rng.uniform([0.4, 0.3, 0.4], [0.9, 1.0, 0.9])
        # Keep boxes out of the camera's region (|x|, |z| < ~1.2) so the camera never starts inside one.
        angle = angle_in_view()
        radius = rng.uniform(1.45, 1.0 + min(half[0], half[2]) - 0.55)
        center_xz = radius * np.array([np.cos(angle), np.sin(angle)])
        low = np.array([center_xz[0] - size[0] / 2, half[1] - size[1], center_xz[1] - size[2] / 2])
        boxes_lo.append(low)
        boxes_hi.append(low + size)
    panel_angle = angle_in_view()
    panel_center = np.array([1.6 * np.cos(panel_angle), rng.uniform(-0.5, 0.3), 1.6 * np.sin(panel_angle)])
    tilt = Rotation.from_euler("yx", [rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 0.8)]).as_matrix()
    sphere_angle = angle_in_view()
    sphere_radius = rng.uniform(0.25, 0.4)
    sphere_center = np.array([1.7 * np.cos(sphere_angle), rng.uniform(-0.6, 0.2), 1.7 * np.sin(sphere_angle)])
    num_surfaces = 6 + 4 + 2
    # The ceiling (face 3: y = -half) and one wall are always flat: low-texture regions are in every scene.
    textures = rng.integers(0, 3, size=num_surfaces)
    textures[3] = textures[rng.choice([0, 1, 4, 5])] = _TEXTURES.index("flat")
    return {
        "half": half,
        "boxes_lo": np.stack(boxes_lo),
        "boxes_hi": np.stack(boxes_hi),
        "panel_center": panel_center,
        "panel_axes": tilt[:, :2].T,  # [2, 3] in-plane unit axes
        "panel_half": rng.uniform([0.35, 0.25], [0.6, 0.45]),
        "sphere_center": sphere_center,
        "sphere_radius": sphere_radius,
        "textures": textures,
        "colors_a": rng.uniform(0.25, 0.95, size=(num_surfaces, 3)),
        "colors_b": rng.uniform(0.05, 0.6, size=(num_surfaces, 3)),
        "frequencies": rng.uniform(1.5, 4.0, size=num_surfaces),
        "noise": rng.uniform(0, 1, size=(num_surfaces, NOISE_GRID, NOISE_GRID)),
        "light": np.array([0.3, -1.0, 0.5]) / np.linalg.norm([0.3, -1.0, 0.5]),
        "path_phase": rng.uniform(0, 2 * np.pi, size=3),
        "yaw0": yaw0,
        "yaw_sweep": yaw_sweep,
    }


# Defaults of the camera path (the "classic" scenes use exactly these).
_PATH_AMPLITUDE = (0.45, 0.15, 0.45)
_PATH_FREQUENCY = (0.5, 0.7, 0.35)
_PITCH_BASE, _PITCH_AMPLITUDE, _PITCH_FREQUENCY = 0.3, 0.1, 0.6
SCENE_STYLES = ("classic", "varied")


def _varied_scene(rng: np.random.Generator) -> dict:
    """A room drawn from a wider distribution than `_random_scene` (training data).

    Room size, number (2-7), size and height of the boxes, light direction, texture frequencies, colours and the
    camera path's amplitudes, frequencies, pan and pitch are all random; the panel and the sphere float anywhere
    around the viewing directions.
    """
    half = np.array([rng.uniform(1.8, 3.5), rng.uniform(1.1, 1.8), rng.uniform(1.8, 3.5)])
    yaw0, yaw_sweep = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.4) * rng.choice([-1.0, 1.0])

    def angle_in_view() -> float:
        return np.pi / 2 - (yaw0 + yaw_sweep * rng.uniform(-0.4, 1.4))

    num_boxes = int(rng.integers(2, 8))
    boxes_lo, boxes_hi = [], []
    for _ in range(num_boxes):
        size = rng.uniform([0.25, 0.2, 0.25], [1.0, 1.4, 1.0])
        angle = angle_in_view()
        radius = rng.uniform(1.4, max(1.5, 1.0 + min(half[0], half[2]) - 0.55))
        center_xz = radius * np.array([np.cos(angle), np.sin(angle)])
        low = np.array([center_xz[0] - size[0] / 2, half[1] - size[1], center_xz[1] - size[2] / 2])
        boxes_lo.append(low)
        boxes_hi.append(low + size)
    panel_angle = angle_in_view()
    panel_radius = rng.uniform(1.4, max(1.5, min(half[0], half[2]) - 0.2))
    panel_center = np.array(
        [panel_radius * np.cos(panel_angle), rng.uniform(-0.7, 0.4), panel_radius * np.sin(panel_angle)]
    )
    tilt = Rotation.from_euler("yx", [rng.uniform(0, 2 * np.pi), rng.uniform(0.0, 1.2)]).as_matrix()
    sphere_angle = angle_in_view()
    sphere_radius = rng.uniform(0.15, 0.5)
    sphere_distance = rng.uniform(1.5, max(1.6, min(half[0], half[2]) - sphere_radius - 0.1))
    sphere_center = np.array(
        [sphere_distance * np.cos(sphere_angle), rng.uniform(-0.7, 0.3), sphere_distance * np.sin(sphere_angle)]
    )
    num_surfaces = 6 + num_boxes + 2
    textures = rng.integers(0, 3, size=num_surfaces)
    flat = rng.random(num_surfaces) < 0.2
    textures[flat] = _TEXTURES.index("flat")
    textures[3] = _TEXTURES.index("flat")
    light = rng.normal(size=3) + np.array([0.0, -1.5, 0.0])
    return {
        "half": half,
        "boxes_lo": np.stack(boxes_lo),
        "boxes_hi": np.stack(boxes_hi),
        "panel_center": panel_center,
        "panel_axes": tilt[:, :2].T,
        "panel_half": rng.uniform([0.25, 0.2], [0.8, 0.6]),
        "sphere_center": sphere_center,
        "sphere_radius": sphere_radius,
        "textures": textures,
        "colors_a": rng.uniform(0.2, 1.0, size=(num_surfaces, 3)),
        "colors_b": rng.uniform(0.0, 0.65, size=(num_surfaces, 3)),
        "frequencies": rng.uniform(1.0, 6.0, size=num_surfaces),
        "noise": rng.uniform(0, 1, size=(num_surfaces, NOISE_GRID, NOISE_GRID)),
        "light": light / np.linalg.norm(light),
        "path_phase": rng.uniform(0, 2 * np.pi, size=3),
        "path_amplitude": np.array(_PATH_AMPLITUDE) * rng.uniform(0.4, 1.4, size=3),
        "path_frequency": np.array(_PATH_FREQUENCY) * rng.uniform(0.6, 1.5, size=3),
        "pitch_base": rng.uniform(0.05, 0.45),
        "pitch_amplitude": rng.uniform(0.0, 0.15),
        "yaw0": yaw0,
        "yaw_sweep": yaw_sweep,
    }


def make_sequence(
    num_frames: int = 20,
    height: int = 48,
    width: int = 64,
    seed: int = 0,
    fov_deg: float = 65.0,
    fps: float = 30.0,
    motion_scale: float = 1.0,
    hole_fraction: float = 0.0,
    path_frames: int | None = None,
    first_frame: float = 0.0,
    frame_stride: float = 1.0,
    scene_style: str = "classic",
) -> SyntheticSequence:
    """Render a deterministic posed RGB-D sequence of a random textured room.

    Parameters
    ----------
    num_frames : int
        Number of frames ``N``.
    height, width : int
        Image size ``H, W``.
    seed : int
        Seed of the scene layout, textures, camera path and holes; equal seeds give identical arrays.
    fov_deg : float
        Horizontal field of view; ``f = (W / 2) / tan(fov / 2)`` for both axes.
    fps : float
        Frame rate used for the timestamps.
    motion_scale : float
        Multiplies the camera's translation amplitude and pan (0 gives a static camera).
    hole_fraction : float
        Share of pixels (random, per frame) whose depth is set to 0 (invalid), like sensor drop-outs.
    path_frames : int, optional
        ``None`` (default): the camera path is spanned over the ``num_frames`` frames whatever their number.
        An integer: the path advances ``1 / path_frames`` of its length per frame, so the per-frame motion does not
        depend on the clip length (frame ``i`` is at path position ``(first_frame + i * frame_stride) /
        path_frames``; positions past 1 continue the same smooth path).
    first_frame, frame_stride : float
        Start and step on the path, in frames (only with ``path_frames``): a clip of a longer sequence.
    scene_style : {"classic", "varied"}
        ``"classic"``: the evaluation rooms; ``"varied"``: a wider distribution of rooms and camera paths
        (training data, see `_varied_scene`). The two styles draw different scenes from the same seed.

    Returns
    -------
    SyntheticSequence
        Images, depths, intrinsics, camera-to-world poses and timestamps.
    """
    if num_frames < 1:
        raise ValueError(f"`num_frames` must be >= 1, got {num_frames}.")
    if height < 2 or width < 2:
        raise ValueError(f"Image size must be at least 2x2, got {height}x{width}.")
    if not 1.0 <= fov_deg <= 150.0:
        raise ValueError(f"`fov_deg` must be in [1, 150], got {fov_deg}.")
    if not 0.0 <= hole_fraction < 1.0:
        raise ValueError(f"`hole_fraction` must be in [0, 1), got {hole_fraction}.")
    if fps <= 0:
        raise ValueError(f"`fps` must be positive, got {fps}.")
    if scene_style not in SCENE_STYLES:
        raise ValueError(f"`scene_style` must be one of {SCENE_STYLES}, got {scene_style!r}.")
    if path_frames is not None and path_frames < 1:
        raise ValueError(f"`path_frames` must be >= 1 (or None), got {path_frames}.")
    if frame_stride <= 0 or first_frame < 0:
        raise ValueError(f"`frame_stride` must be > 0 and `first_frame` >= 0, got {frame_stride} and {first_frame}.")
    rng = np.random.default_rng(seed)
    scene = _random_scene(rng) if scene_style == "classic" else _varied_scene(rng)

    focal = (width / 2) / np.tan(np.radians(fov_deg) / 2)
    intrinsics = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])

    # Smooth camera path: Lissajous translation around the room centre, steady pan, gentle pitch.
    if path_frames is None:
        phase = np.linspace(0.0, 1.0, num_frames) if num_frames > 1 else np.zeros(1)
    else:
        phase = (first_frame + frame_stride * np.arange(num_frames, dtype=np.float64)) / path_frames
    offsets = scene["path_phase"]
    amplitude = np.asarray(scene.get("path_amplitude", _PATH_AMPLITUDE))
    frequency = np.asarray(scene.get("path_frequency", _PATH_FREQUENCY))
    positions = motion_scale * amplitude * np.sin(
        2 * np.pi * frequency * phase[:, None] + offsets
    ) + np.array([0.0, -0.1, 0.0])
    yaw = scene["yaw0"] + motion_scale * scene["yaw_sweep"] * phase
    pitch = scene.get("pitch_amplitude", _PITCH_AMPLITUDE) * np.sin(
        2 * np.pi * _PITCH_FREQUENCY * phase + offsets[1]
    ) + scene.get("pitch_base", _PITCH_BASE)
    forward = np.stack([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)], axis=1)
    cam2world = np.tile(np.eye(4), (num_frames, 1, 1))
    cam2world[:, :3, :3] = look_rotation(forward)
    cam2world[:, :3, 3] = positions

    # Rays through integer pixel positions; unnormalised (z = 1) so the hit parameter is the z-depth.
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    rays_camera = np.stack([(u - intrinsics[0, 2]) / focal, (v - intrinsics[1, 2]) / focal, np.ones_like(u)], -1)
    rays_world = np.einsum("nij,hwj->nhwi", cam2world[:, :3, :3], rays_camera).reshape(-1, 3)
    origins = np.repeat(positions, height * width, axis=0)
    depth, surface, normal, uv = intersect(scene, origins, rays_world)
    colors = shade(scene, surface, normal, uv)

    images = np.round(colors * 255).astype(np.uint8).reshape(num_frames, height, width, 3)
    depths = depth.astype(np.float32).reshape(num_frames, height, width)
    if hole_fraction > 0:
        depths[rng.random(depths.shape) < hole_fraction] = 0.0
    return SyntheticSequence(
        images=images,
        depths=depths,
        intrinsics=np.tile(intrinsics, (num_frames, 1, 1)),
        cam2world=cam2world,
        timestamps=np.arange(num_frames, dtype=np.float64) / fps,
        seed=seed,
        scene=scene,
    )


def _save_depth_png(path: Path, depth: np.ndarray, scale: float, invalid_value: int) -> None:
    # uint16 PNG with `depth * scale`; invalid (0) pixels get the dataset's sentinel.
    encoded = np.clip(np.round(depth * scale), 0, 65534).astype(np.uint16)
    encoded[depth <= 0] = invalid_value
    Image.fromarray(encoded).save(path)


def write_7scenes_layout(
    sequence: SyntheticSequence, root: str | Path, scene: str = "synthetic", sequence_name: str = "seq-01"
) -> Path:
    """Write ``root/<scene>/<sequence_name>/frame-%06d.{color.png,depth.png,depth.proj.png,pose.txt}``.

    Depth is uint16 millimetres: ``depth.png`` marks invalid pixels with 65535 (raw Kinect convention),
    ``depth.proj.png`` with 0. Poses are 4x4 camera-to-world text matrices. A ``TestSplit.txt`` listing the
    sequence (``sequence<k>``) is written next to it.

    Returns
    -------
    Path
        The sequence folder.
    """
    folder = Path(root) / scene / sequence_name
    folder.mkdir(parents=True, exist_ok=True)
    for index in range(len(sequence)):
        stem = folder / f"frame-{index:06d}"
        Image.fromarray(sequence.images[index]).save(f"{stem}.color.png")
        _save_depth_png(Path(f"{stem}.depth.png"), sequence.depths[index], 1000.0, 65535)
        _save_depth_png(Path(f"{stem}.depth.proj.png"), sequence.depths[index], 1000.0, 0)
        np.savetxt(f"{stem}.pose.txt", sequence.cam2world[index], fmt="%.10f")
    number = int("".join(ch for ch in sequence_name if ch.isdigit()) or 1)
    (folder.parent / "TestSplit.txt").write_text(f"sequence{number}\n")
    logger.debug("Wrote %d frames in the 7-Scenes layout to %s", len(sequence), folder)
    return folder


def write_tum_layout(
    sequence: SyntheticSequence,
    root: str | Path,
    name: str = "rgbd_dataset_synthetic",
    depth_time_offset: float = 0.004,
) -> Path:
    """Write a TUM RGB-D folder: ``rgb/``, ``depth/`` (uint16, metres * 5000), ``rgb.txt``, ``depth.txt``,
    ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera-to-world).

    Depth frames are stamped ``depth_time_offset`` seconds after their colour frame, as real TUM/Bonn streams
    are not synchronised, so loaders must associate by time. Timestamps start at 1000 s.

    Returns
    -------
    Path
        The sequence folder.
    """
    folder = Path(root) / name
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    rgb_times = 1000.0 + sequence.timestamps
    depth_times = rgb_times + depth_time_offset
    rgb_lines, depth_lines = ["# color images", "# file: synthetic", "# timestamp filename"], ["# depth maps"] * 3
    for index in range(len(sequence)):
        rgb_name, depth_name = f"rgb/{rgb_times[index]:.6f}.png", f"depth/{depth_times[index]:.6f}.png"
        Image.fromarray(sequence.images[index]).save(folder / rgb_name)
        _save_depth_png(folder / depth_name, sequence.depths[index], 5000.0, 0)
        rgb_lines.append(f"{rgb_times[index]:.6f} {rgb_name}")
        depth_lines.append(f"{depth_times[index]:.6f} {depth_name}")
    quaternions = Rotation.from_matrix(sequence.cam2world[:, :3, :3]).as_quat()  # x, y, z, w
    translations = sequence.cam2world[:, :3, 3]
    gt_lines = ["# ground truth trajectory", "# file: synthetic", "# timestamp tx ty tz qx qy qz qw"]
    gt_lines += [
        " ".join(f"{value:.9f}" for value in (time, *position, *quaternion))
        for time, position, quaternion in zip(rgb_times, translations, quaternions)
    ]
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    logger.debug("Wrote %d frames in the TUM layout to %s", len(sequence), folder)
    return folder
