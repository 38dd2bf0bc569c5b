"""Exporters of a `Reconstruction` to files: PLY, GLB, COLMAP, depth maps and poses (not part of the hub code).

>>> recon = Reconstruction.from_outputs(frame_outputs, pixel_values)
>>> export_reconstruction(recon, "out", formats="ply,glb,colmap,depth,poses", conf_threshold="50%")

A stream too long to hold in memory is exported while it runs with `StreamingExport` (per-frame products as frames
arrive, whole-scene products from the files at the end); both paths write the same files.
Conventions, units and file layouts are described in ``docs/exports.md``; the formats and their registry are in
`formats`.
"""

from __future__ import annotations

from .colmap import write_colmap
from .depth import write_depth
from .formats import (
    EXPORTERS,
    Exporter,
    ExportError,
    export_reconstruction,
    formats_help,
    parse_formats,
    register_exporter,
)
from .frame_store import FrameStore, StoredReconstruction
from .frame_writers import FrameWriter
from .glb import write_glb
from .ply import voxel_downsample, write_ply, write_ply_points
from .poses import write_poses, write_tum_trajectory
from .reconstruction import (
    BaseReconstruction,
    Reconstruction,
    confidence_mask,
    images_to_uint8,
    invert_extrinsics,
    quaternion_to_rotation_matrix,
    rotation_matrix_to_quaternion,
)
from .selection import PointReservoir, resolve_conf_threshold
from .streaming import ExportResult, StreamingExport, check_output_dir

__all__ = [
    "EXPORTERS",
    "BaseReconstruction",
    "ExportError",
    "ExportResult",
    "Exporter",
    "FrameStore",
    "FrameWriter",
    "PointReservoir",
    "Reconstruction",
    "StoredReconstruction",
    "StreamingExport",
    "check_output_dir",
    "confidence_mask",
    "export_reconstruction",
    "formats_help",
    "images_to_uint8",
    "invert_extrinsics",
    "parse_formats",
    "register_exporter",
    "quaternion_to_rotation_matrix",
    "resolve_conf_threshold",
    "rotation_matrix_to_quaternion",
    "voxel_downsample",
    "write_colmap",
    "write_depth",
    "write_glb",
    "write_ply",
    "write_ply_points",
    "write_poses",
    "write_tum_trajectory",
]
