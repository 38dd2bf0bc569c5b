"""Rigid registration and normals for the reconstruction metrics (`recon`): point-to-point ICP and unoriented
normals, steps 4 and 5 of evaluation_protocol.md §1.

Both use Open3D by default, exactly as the reference (``registration_icp`` with ``ICPConvergenceCriteria()``,
``estimate_normals()`` with ``KDTreeSearchParamKNN()``); ``backend="numpy"`` re-implements the same loops with scipy's
``cKDTree`` and numpy, for machines without Open3D (close, not identical: a different protocol, recorded as such by
the runner).

Shape symbols: ``N`` / ``M`` points.
"""

from __future__ import annotations

import ctypes
from typing import Any, Literal

import numpy as np
from scipy.spatial import cKDTree

from .pose import umeyama_alignment

__all__ = ["Backend", "check_points", "estimate_normals", "icp_point_to_point", "transform_points"]

Backend = Literal["open3d", "numpy"]

# Open3D defaults the protocol relies on (ICPConvergenceCriteria(), KDTreeSearchParamKNN()).
_ICP_MAX_ITERATION = 30
_ICP_RELATIVE_FITNESS = 1e-6
_ICP_RELATIVE_RMSE = 1e-6
_NORMALS_KNN = 30


def _preload_libusb() -> None:
    """Load the ``libusb-package`` wheel's libusb-1.0 so Open3D imports without the system library.

    Open3D's Linux wheels link against ``libusb-1.0.so.0`` (a system package on Debian / Ubuntu). The
    ``libusb-package`` wheel ships that library; loading it globally first satisfies Open3D's dynamic link, so the
    evaluation extra needs nothing outside pip. Where the system library exists, or the wheel is absent, this
    does nothing and Open3D resolves the library as usual.
    """
    try:
        import libusb_package
    except ImportError:
        return
    library = libusb_package.get_library_path()
    if library is not None:
        ctypes.CDLL(str(library), mode=ctypes.RTLD_GLOBAL)


def _import_open3d() -> Any:
    _preload_libusb()
    try:
        import open3d
    except ImportError as error:  # pragma: no cover - depends on the machine
        raise ImportError(
            "The reference reconstruction protocol uses Open3D for ICP and normals: `pip install open3d "
            "libusb-package` (the `eval` extra), or pass backend='numpy' for the scipy re-implementation "
            f"(a different protocol). Import failed with: {error}"
        ) from error
    return open3d


def check_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"`{name}` must have shape [N, 3], got {tuple(points.shape)}.")
    if points.shape[0] == 0:
        raise ValueError(f"`{name}` is empty.")
    return points


def _check_backend(backend: str) -> None:
    if backend not in ("open3d", "numpy"):
        raise ValueError(f"Unknown backend {backend!r}; known: 'open3d', 'numpy'.")


def transform_points(points: np.ndarray, transformation: np.ndarray) -> np.ndarray:
    return points @ transformation[:3, :3].T + transformation[:3, 3]


def _kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rigid 4x4 minimising ``sum ||T source - target||^2`` (Open3D's point-to-point estimation)."""
    scale, rotation, translation = umeyama_alignment(source, target, with_scale=False)
    transformation = np.eye(4)
    transformation[:3, :3], transformation[:3, 3] = rotation, translation
    return transformation


def icp_point_to_point(
    source: np.ndarray,
    target: np.ndarray,
    max_correspondence_distance: float = 0.1,
    init: np.ndarray | None = None,
    backend: Backend = "open3d",
) -> dict[str, Any]:
    """Rigid point-to-point ICP of ``source`` onto ``target`` with Open3D's default convergence criteria.

    Parameters
    ----------
    source : np.ndarray
        ``[N, 3]`` cloud to move (the prediction).
    target : np.ndarray
        ``[M, 3]`` fixed cloud (the GT).
    max_correspondence_distance : float
        Inlier distance (0.1 m in the protocol; 100 for DTU in millimetres).
    init : np.ndarray, optional
        ``[4, 4]`` initial transform, identity by default.
    backend : {"open3d", "numpy"}
        ``"open3d"`` calls ``registration_icp`` (the reference); ``"numpy"`` runs the same loop with scipy.

    Returns
    -------
    dict
        ``transformation`` (``[4, 4]`` float64, source -> target), ``fitness``, ``inlier_rmse``,
        ``correspondence_count``.
    """
    _check_backend(backend)
    source = check_points(source, "source").astype(np.float64)
    target = check_points(target, "target").astype(np.float64)
    if max_correspondence_distance <= 0:
        raise ValueError(f"`max_correspondence_distance` must be > 0, got {max_correspondence_distance}.")
    init = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
    if init.shape != (4, 4):
        raise ValueError(f"`init` must be a 4x4 matrix, got {tuple(init.shape)}.")

    if backend == "open3d":
        o3d = _import_open3d()
        source_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
        target_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
        result = o3d.pipelines.registration.registration_icp(
            source_cloud,
            target_cloud,
            max_correspondence_distance,
            init,
            o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        )
        return {
            "transformation": np.asarray(result.transformation, dtype=np.float64).copy(),
            "fitness": float(result.fitness),
            "inlier_rmse": float(result.inlier_rmse),
            "correspondence_count": int(np.asarray(result.correspondence_set).shape[0]),
        }

    tree = cKDTree(target)

    def correspondences(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        distances, indices = tree.query(points, k=1, distance_upper_bound=max_correspondence_distance, workers=-1)
        inliers = np.isfinite(distances)
        count = int(inliers.sum())
        fitness = count / points.shape[0]
        rmse = float(np.sqrt(np.sum(distances[inliers] ** 2) / count)) if count else 0.0
        return inliers, indices, fitness, rmse

    # Same loop as Open3D's RegistrationICP: estimate, compose, re-match, stop on small fitness/RMSE change.
    transformation = init.copy()
    moved = transform_points(source, transformation)
    inliers, indices, fitness, rmse = correspondences(moved)
    for _ in range(_ICP_MAX_ITERATION):
        if not inliers.any():
            break
        update = _kabsch(moved[inliers], target[indices[inliers]])
        transformation = update @ transformation
        moved = transform_points(moved, update)
        previous_fitness, previous_rmse = fitness, rmse
        inliers, indices, fitness, rmse = correspondences(moved)
        if abs(previous_fitness - fitness) < _ICP_RELATIVE_FITNESS and abs(previous_rmse - rmse) < _ICP_RELATIVE_RMSE:
            break
    return {
        "transformation": transformation,
        "fitness": float(fitness),
        "inlier_rmse": float(rmse),
        "correspondence_count": int(inliers.sum()),
    }


def estimate_normals(points: np.ndarray, backend: Backend = "open3d") -> np.ndarray:
    """Unoriented normals, Open3D ``estimate_normals()`` defaults (KNN 30, fast solver, no orientation).

    Parameters
    ----------
    points : np.ndarray
        ``[N, 3]`` cloud.
    backend : {"open3d", "numpy"}
        ``"numpy"``: PCA over the 30 nearest neighbours (the point included) with ``numpy.linalg.eigh``.

    Returns
    -------
    np.ndarray
        ``[N, 3]`` float64 unit normals of arbitrary sign.
    """
    _check_backend(backend)
    points = check_points(points, "points").astype(np.float64)
    if backend == "open3d":
        o3d = _import_open3d()
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.estimate_normals()
        return np.asarray(cloud.normals, dtype=np.float64).copy()

    knn = min(_NORMALS_KNN, points.shape[0])
    _, indices = cKDTree(points).query(points, k=knn, workers=-1)
    neighbours = points[indices.reshape(points.shape[0], knn)]
    centered = neighbours - neighbours.mean(axis=1, keepdims=True)
    covariance = np.einsum("nki,nkj->nij", centered, centered) / knn
    _, eigenvectors = np.linalg.eigh(covariance)
    normals = eigenvectors[:, :, 0]
    if knn < 3:  # Open3D's fallback for degenerate neighbourhoods
        normals = np.tile(np.array([0.0, 0.0, 1.0]), (points.shape[0], 1))
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)
