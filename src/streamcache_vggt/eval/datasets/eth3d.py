"""ETH3D high-resolution multi-view (DSLR) loader (reconstruction, Pi3 protocol, evaluation_protocol.md §5.2).

Layout (``multi_view_training_dslr_jpg.7z`` and ``<scene>_dslr_depth.7z`` extracted)::

    root/<scene>/images/dslr_images/DSC_XXXX.JPG
    root/<scene>/dslr_calibration_jpg/cameras.txt    COLMAP text: CAMERA_ID MODEL W H PARAMS...
    root/<scene>/dslr_calibration_jpg/images.txt     COLMAP text: world-to-camera qvec (w, x, y, z) + tvec
    root/<scene>/ground_truth_depth/dslr_images/DSC_XXXX.JPG   raw little-endian float32 H x W (inf/NaN invalid)

The JPG cameras are ``THIN_PRISM_FISHEYE`` (fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1). ``distortion=
"fisheye"`` (default, Pi3) undistorts image and depth with OpenCV's fisheye model using k1..k4 only, onto the
same pinhole K (our choice of output camera; the reference's is not recorded); ``"ignore"`` reads the first four
parameters as a pinhole camera (StreamVGGT's unused loader). Valid depth: ``> 1e-4``. Sampling: every 5th image
(sorted by name) from the first.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from .base import BaseSequenceDataset, SequenceData, read_rgb, sample_indices

__all__ = ["ETH3D_SCENES", "ETH3DDataset", "read_colmap_cameras", "read_colmap_images", "undistort_fisheye"]

logger = logging.getLogger(__name__)

#: The 13 training scenes of the DSLR benchmark.
ETH3D_SCENES: tuple[str, ...] = (
    "courtyard", "delivery_area", "electro", "facade", "kicker", "meadow", "office", "pipes", "playground",
    "relief", "relief_2", "terrace", "terrains",
)  # fmt: skip

_MIN_DEPTH = 1e-4


def _colmap_lines(path: Path) -> list[str]:
    # Keep blank lines: in images.txt an image without 2D points has an empty second line.
    return [line for line in Path(path).read_text().splitlines() if not line.startswith("#")]


def read_colmap_cameras(path: str | Path) -> dict[int, dict[str, Any]]:
    """Parse COLMAP ``cameras.txt``: ``camera_id -> {"model", "width", "height", "params" [P]}``."""
    cameras = {}
    for line in _colmap_lines(Path(path)):
        fields = line.split()
        if fields:
            cameras[int(fields[0])] = {
                "model": fields[1],
                "width": int(fields[2]),
                "height": int(fields[3]),
                "params": np.array(fields[4:], dtype=np.float64),
            }
    if not cameras:
        raise ValueError(f"No camera in {str(path)!r}.")
    return cameras


def read_colmap_images(path: str | Path) -> dict[str, dict[str, Any]]:
    """Parse COLMAP ``images.txt``: ``name -> {"camera_id", "cam2world" [4, 4]}`` (converted from world-to-cam)."""
    lines = _colmap_lines(Path(path))
    while lines and not lines[-1].strip():
        lines.pop()
    images = {}
    for line in lines[0::2]:
        fields = line.split()
        if len(fields) < 10:
            raise ValueError(f"Malformed image line in {str(path)!r}: {line!r}.")
        qw, qx, qy, qz, tx, ty, tz = map(float, fields[1:8])
        world2cam = np.eye(4)
        world2cam[:3, :3] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
        world2cam[:3, 3] = (tx, ty, tz)
        images[fields[9]] = {"camera_id": int(fields[8]), "cam2world": np.linalg.inv(world2cam)}
    return images


def undistort_fisheye(
    image: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, coefficients: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Resample an image and depth map from OpenCV's fisheye model (k1..k4) onto the pinhole ``intrinsics``.

    For each output pixel the distorted source is ``theta_d / r * (x, y)`` with ``theta = atan(r)`` and
    ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``. Image: bilinear; depth: nearest.

    Parameters
    ----------
    image : np.ndarray
        ``[H, W, 3]`` uint8.
    depth : np.ndarray
        ``[H, W]`` float32.
    intrinsics : np.ndarray
        ``[3, 3]`` pinhole part (shared by input and output).
    coefficients : np.ndarray
        ``[4]`` k1..k4.

    Returns
    -------
    tuple
        ``(image [H, W, 3] uint8, depth [H, W] float32)``.
    """
    height, width = depth.shape
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    v, u = np.meshgrid(np.arange(height, dtype=np.float32), np.arange(width, dtype=np.float32), indexing="ij")
    x, y = (u - cx) / fx, (v - cy) / fy
    radius = np.sqrt(x * x + y * y)
    theta = np.arctan(radius)
    theta2 = theta * theta
    k1, k2, k3, k4 = (float(value) for value in coefficients)
    theta_d = theta * (1 + theta2 * (k1 + theta2 * (k2 + theta2 * (k3 + theta2 * k4))))
    factor = np.where(radius > 1e-8, theta_d / np.maximum(radius, 1e-8), 1.0)
    source_u, source_v = fx * x * factor + cx, fy * y * factor + cy

    inside = (source_u >= 0) & (source_u <= width - 1) & (source_v >= 0) & (source_v <= height - 1)
    nearest_u = np.clip(np.rint(source_u).astype(np.int64), 0, width - 1)
    nearest_v = np.clip(np.rint(source_v).astype(np.int64), 0, height - 1)
    out_depth = np.where(inside, depth[nearest_v, nearest_u], 0.0).astype(np.float32)

    u0 = np.clip(np.floor(source_u).astype(np.int64), 0, width - 2)
    v0 = np.clip(np.floor(source_v).astype(np.int64), 0, height - 2)
    du, dv = (source_u - u0)[..., None], (source_v - v0)[..., None]
    pixels = image.astype(np.float32)
    blended = (
        pixels[v0, u0] * (1 - du) * (1 - dv)
        + pixels[v0, u0 + 1] * du * (1 - dv)
        + pixels[v0 + 1, u0] * (1 - du) * dv
        + pixels[v0 + 1, u0 + 1] * du * dv
    )
    out_image = np.where(inside[..., None], np.clip(np.rint(blended), 0, 255), 0).astype(np.uint8)
    return out_image, out_depth


class ETH3DDataset(BaseSequenceDataset):
    """ETH3D DSLR scenes (Pi3's multi-view reconstruction variant).

    Parameters
    ----------
    root : str or Path
        Folder holding ``<scene>/`` (see module docstring).
    stride : int
        Every ``stride``-th image (the protocol's ``kf_every``; Pi3: 5, giving 3-16 frames per scene).
    max_frames : int, optional
        Cap on sampled frames.
    distortion : {"fisheye", "ignore"}
        Undistort with k1..k4 (Pi3) or treat the camera as pinhole (StreamVGGT's loader).
    scenes : tuple[str, ...], optional
        Scenes to use (default: :data:`ETH3D_SCENES` present).
    resolution : tuple[int, int], optional
        ``(W, H)`` crop-resize target (Pi3 loads at width 518); ``None`` = native 6048x4032.
    """

    name = "eth3d"
    training_options: ClassVar[dict[str, Any] | None] = {"stride": 1}
    task = "mv_recon"
    default_metrics = ("recon",)
    default_crop_size = None  # Pi3 evaluates full images
    default_recon_alignment = "umeyama"
    default_aspect = 2 / 3  # 518x350: Pi3 resizes the 3:2 frames to width 518 (likely)

    def __init__(
        self,
        root: str | Path | None,
        stride: int = 5,
        max_frames: int | None = None,
        distortion: Literal["fisheye", "ignore"] = "fisheye",
        scenes: tuple[str, ...] | None = None,
        resolution: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(root, resolution)
        if distortion not in ("fisheye", "ignore"):
            raise ValueError(f"`distortion` must be 'fisheye' or 'ignore', got {distortion!r}.")
        sample_indices(1, stride, max_frames)
        self.stride, self.max_frames, self.distortion = stride, max_frames, distortion
        self.scenes = tuple(scenes) if scenes is not None else ETH3D_SCENES

    def protocol(self) -> dict[str, Any]:
        return super().protocol() | {
            "stride": self.stride,
            "max_frames": self.max_frames,
            "distortion": self.distortion,
            "min_depth": _MIN_DEPTH,
        }

    def sequence_names(self) -> list[str]:
        return [
            scene for scene in self.scenes if (self.root / scene / "dslr_calibration_jpg" / "images.txt").is_file()
        ]

    def _load(self, name: str) -> SequenceData:
        folder = self.root / name
        cameras = read_colmap_cameras(folder / "dslr_calibration_jpg" / "cameras.txt")
        entries = read_colmap_images(folder / "dslr_calibration_jpg" / "images.txt")
        names = sorted(entries)
        indices = sample_indices(len(names), self.stride, self.max_frames)
        images, depths, intrinsics, poses = [], [], [], []
        for index in indices:
            image_name = names[index]
            camera = cameras[entries[image_name]["camera_id"]]
            fx, fy, cx, cy = camera["params"][:4]
            matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
            image = read_rgb(folder / "images" / image_name)
            height, width = camera["height"], camera["width"]
            raw = np.fromfile(folder / "ground_truth_depth" / image_name, dtype="<f4")
            if raw.size != height * width or image.shape[:2] != (height, width):
                raise ValueError(f"ETH3D {name}/{image_name}: image or depth size differs from {width}x{height}.")
            depth = raw.reshape(height, width).copy()
            depth[~np.isfinite(depth) | (depth <= _MIN_DEPTH)] = 0.0
            if self.distortion == "fisheye":
                if camera["model"] != "THIN_PRISM_FISHEYE" or camera["params"].size < 10:
                    raise ValueError(f"ETH3D {name}: fisheye undistortion needs THIN_PRISM_FISHEYE parameters.")
                k1, k2, k3, k4 = camera["params"][[4, 5, 8, 9]]
                image, depth = undistort_fisheye(image, depth, matrix, np.array([k1, k2, k3, k4]))
            images.append(image)
            depths.append(depth)
            intrinsics.append(matrix)
            poses.append(entries[image_name]["cam2world"])
        return SequenceData(
            name=name,
            images=np.stack(images),
            depths=np.stack(depths),
            intrinsics=np.stack(intrinsics),
            cam2world=np.stack(poses),
            timestamps=indices.astype(np.float64),
            frame_ids=[Path(names[index]).stem for index in indices],
        )
