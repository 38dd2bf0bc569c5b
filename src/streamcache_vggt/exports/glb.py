"""GLB scene (binary glTF) with the confident points and one frustum per camera, written with trimesh.

glTF viewers expect y up and cameras looking along -z, whereas the reconstruction uses OpenCV axes (y down,
z forward). By default the whole scene is therefore rotated by 180 degrees about x (``diag(1, -1, -1)``), so that
the first camera looks into the screen upright; ``gltf_axes=False`` keeps the raw OpenCV world coordinates.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .atomic import write_bytes_atomic
from .reconstruction import BaseReconstruction

logger = logging.getLogger(__name__)

GLB_FILENAME = "scene.glb"

# OpenCV world (x right, y down, z forward) -> glTF viewing axes (x right, y up, z backward).
OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0])

# Each frustum is an open pyramid: apex 0 and image corners 1..4; both windings so that it shows from either side.
_FRUSTUM_FACES = np.array(
    [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1], [0, 2, 1], [0, 3, 2], [0, 4, 3], [0, 1, 4]], dtype=np.int64
)


def _import_trimesh():
    try:
        import trimesh
    except ImportError as error:
        raise ImportError("The GLB export needs trimesh: `pip install trimesh`.") from error
    return trimesh


def camera_frustums(recon: BaseReconstruction, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Frustum meshes of all cameras, in world coordinates.

    Parameters
    ----------
    recon : BaseReconstruction
        Provides ``intrinsics [S, 3, 3]``, the camera poses and the frame size.
    depth : float
        Distance of the frustum's image plane from the camera centre.

    Returns
    -------
    tuple of np.ndarray
        ``vertices [S * 5, 3]`` (per camera: centre, then the corners at pixels (0, 0), (W, 0), (W, H), (0, H)) and
        ``faces [S * 8, 3]``.
    """
    corners = np.array(
        [[0, 0, 1], [recon.width, 0, 1], [recon.width, recon.height, 1], [0, recon.height, 1]], dtype=np.float64
    )
    rays = np.einsum("sij,cj->sci", np.linalg.inv(recon.intrinsics), corners)  # [S, 4, 3], z = 1
    camera_vertices = np.concatenate([np.zeros((recon.num_frames, 1, 3)), rays * depth], axis=1)  # [S, 5, 3]
    camera_to_world = recon.camera_to_world
    world = np.einsum("sij,svj->svi", camera_to_world[:, :3, :3], camera_vertices) + camera_to_world[:, None, :3, 3]
    faces = _FRUSTUM_FACES[None] + 5 * np.arange(recon.num_frames)[:, None, None]
    return world.reshape(-1, 3), faces.reshape(-1, 3)


def write_glb(
    recon: BaseReconstruction,
    out_dir: str | os.PathLike[str],
    conf_threshold: float | str | None = None,
    source: str = "world_points",
    max_points: int | None = 2_000_000,
    frustum_scale: float | None = None,
    gltf_axes: bool = True,
    filename: str = GLB_FILENAME,
) -> list[Path]:
    """Export ``out_dir/scene.glb``: a coloured point cloud (node ``points``) and camera frustums (node ``cameras``).

    Parameters
    ----------
    recon : BaseReconstruction
        The reconstruction.
    out_dir : str or Path
        Output folder (created).
    conf_threshold : float, str or None
        Absolute value or ``"P%"`` percentile, see `confidence_mask`.
    source : {"world_points", "depth"}
        Point head map or unprojected depth.
    max_points : int, optional
        Random (seeded) subset size, default two million, to keep viewers responsive; ``None`` keeps all.
    frustum_scale : float, optional
        Frustum depth in scene units; default 5% of the extent of the points (5th-95th percentile box).
    gltf_axes : bool, default True
        Rotate the scene from OpenCV axes to glTF's y-up axes (see the module docstring).
    filename : str
        Name of the file in `out_dir`.

    Returns
    -------
    list of Path
        The written file.
    """
    trimesh = _import_trimesh()
    selection = recon.confident_points(conf_threshold, source=source, max_points=max_points, with_origin=False)
    points = selection["points"].astype(np.float64)

    if frustum_scale is None:
        extent = 0.0
        if len(points) > 1:
            extent = float(np.linalg.norm(np.percentile(points, 95, axis=0) - np.percentile(points, 5, axis=0)))
        frustum_scale = 0.05 * extent if extent > 0 else 0.1
    if not frustum_scale > 0:
        raise ValueError(f"`frustum_scale` must be > 0, got {frustum_scale}.")
    frustum_vertices, frustum_faces = camera_frustums(recon, frustum_scale)

    axes = OPENCV_TO_GLTF if gltf_axes else np.eye(3)
    scene = trimesh.Scene()
    if len(points):
        colors = np.concatenate([selection["colors"], np.full((len(points), 1), 255, np.uint8)], axis=1)
        scene.add_geometry(trimesh.PointCloud(points @ axes.T, colors=colors), geom_name="points", node_name="points")
    # Frame order as a blue -> red gradient, one colour per camera.
    ramp = np.linspace(0.0, 1.0, recon.num_frames)[:, None]
    camera_colors = np.concatenate([ramp * 255, np.full_like(ramp, 64), (1 - ramp) * 255, np.full_like(ramp, 255)], 1)
    mesh = trimesh.Trimesh(
        vertices=frustum_vertices @ axes.T,
        faces=frustum_faces,
        face_colors=np.repeat(camera_colors.astype(np.uint8), len(_FRUSTUM_FACES), axis=0),
        process=False,  # keep the 5-vertices-per-camera layout (no merging of coincident vertices)
    )
    scene.add_geometry(mesh, geom_name="cameras", node_name="cameras")

    path = Path(out_dir) / filename
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, scene.export(file_type="glb"))  # never a 0-byte scene.glb
    return [path]


__all__ = ["GLB_FILENAME", "OPENCV_TO_GLTF", "camera_frustums", "write_glb"]
