"""Live view: log every streamed frame to a Rerun recording (``.rrd``), optional dependency ``rerun-sdk``.

Entity layout (timeline ``frame``): ``world/camera`` (camera-to-world transform), ``world/camera/image`` (pinhole,
OpenCV axes RDF), ``world/camera/image/rgb``, ``world/camera/image/depth`` and ``world/points`` (the frame's
confident world points, coloured). Open the file with ``rerun FILE.rrd``; widen the 3D view's visible time range to
accumulate the points of several frames.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

RERUN_INSTALL_HINT = "the --rerun live view needs the optional package rerun-sdk: pip install rerun-sdk"


def require_rerun() -> Any:
    """Import ``rerun`` or raise an ImportError that says how to install it."""
    try:
        import rerun
    except ImportError as error:
        raise ImportError(RERUN_INSTALL_HINT) from error
    return rerun


class RerunRecorder:
    """Writes one frame at a time to a Rerun ``.rrd`` file.

    Parameters
    ----------
    path : str or Path
        The recording to write (its folder is created).
    conf_threshold : float, str or None
        Confidence threshold of the logged points, per frame (see `exports.confidence_mask`).
    max_points : int, default 50_000
        At most this many points per frame (a seeded random subset), to keep the recording small.
    """

    def __init__(
        self, path: str | os.PathLike[str], conf_threshold: float | str | None = None, max_points: int = 50_000
    ) -> None:
        rerun = require_rerun()
        self._rr = rerun
        self.path = os.fspath(path)
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        self.conf_threshold = conf_threshold
        self.max_points = max_points
        self._rng = np.random.default_rng(0)
        self.recording = rerun.RecordingStream("streamcache-vggt")
        self.recording.save(self.path)
        self.recording.log("world", rerun.ViewCoordinates.RDF, static=True)  # OpenCV axes: x right, y down, z forward

    def log_frame(self, result: dict[str, Any]) -> None:
        """Log one pipeline result (a dict from `StreamingReconstructionPipeline`, NumPy arrays)."""
        from ..exports import confidence_mask, invert_extrinsics

        rr = self._rr
        self.recording.set_time("frame", sequence=int(result["frame_index"]))
        image = np.asarray(result["image"])
        height, width = image.shape[:2]
        if result.get("extrinsics") is not None:
            camera_to_world = invert_extrinsics(np.asarray(result["extrinsics"], dtype=np.float64))
            self.recording.log(
                "world/camera", rr.Transform3D(translation=camera_to_world[:3, 3], mat3x3=camera_to_world[:3, :3])
            )
            self.recording.log(
                "world/camera/image",
                rr.Pinhole(
                    image_from_camera=np.asarray(result["intrinsics"]),
                    resolution=[width, height],
                    camera_xyz=rr.ViewCoordinates.RDF,
                ),
            )
        self.recording.log("world/camera/image/rgb", rr.Image(image))
        if result.get("depth") is not None:
            self.recording.log("world/camera/image/depth", rr.DepthImage(np.asarray(result["depth"], dtype=np.float32)))
        if result.get("world_points") is not None:
            points = np.asarray(result["world_points"]).reshape(-1, 3)
            keep = confidence_mask(np.asarray(result["world_points_conf"]).reshape(-1), self.conf_threshold)
            keep &= np.isfinite(points).all(axis=-1)
            indices = np.flatnonzero(keep)
            if indices.size > self.max_points:
                indices = np.sort(self._rng.choice(indices, size=self.max_points, replace=False))
            self.recording.log("world/points", rr.Points3D(points[indices], colors=image.reshape(-1, 3)[indices]))

    def close(self) -> None:
        """Flush everything to the file."""
        self.recording.flush()
        self.recording.disconnect()


__all__ = ["RERUN_INSTALL_HINT", "RerunRecorder", "require_rerun"]
