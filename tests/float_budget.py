"""The float32 error budget of a streamed output, for comparisons that must hold on any CPU's kernels (issue 31).

Two float32 runs of the same model that sum in different orders — another kernel family (AVX-512, AVX2 or the
default kernels, `ATEN_CPU_CAPABILITY`), attention over a padded static-shape cache instead of the exact prefix, a
compiled graph — differ by rounding, and by how much depends on the CPU. What does not depend on it is each run's
distance to the exact result, which a float64 run of the same model and inputs gives to about 1e-16 relative (far
below any float32 effect, whatever the kernels). So a cross-path test checks that every path is float32-accurate:

- **Network outputs** (depth, confidences, points, the pose encoding): within `FLOAT32_ACCURACY` of the float64 run,
  relative to the output's scale ``max(1, max|x|)``. ``1e-5`` is 168 float32 unit roundoffs (``u = 2**-24``): the
  statistical rounding error ``sqrt(n) * u`` of a length-``n`` reduction is at most ``sqrt(512) * u = 1.4e-6`` in the
  fixture model (widths 64 and 128, MLP ratio 4), and the residual stream carries the error of every block it passes
  (8 aggregator, 4 camera-trunk blocks and 4 refinement iterations here) — about 6e-6 if they all added up. Two paths
  within it of the exact result are within twice it of each other.
- **Cameras derived from the pose encoding** (extrinsics, intrinsics): the encoding's budget propagated through
  `pose_encoding_to_extrinsics_intrinsics` to first order, ``|J| @ delta`` with the conversion's Jacobian ``J``
  evaluated in float64 at the exact encoding, plus the conversion's own rounding (`CONVERSION_ROUNDOFFS` roundoffs of
  each value: a tangent, a division, the quaternion's products). A focal length ``f = (W/2) / tan(fov/2)`` moves by
  ``f * dfov / sin(fov)``: at a narrow field of view its relative error is several times the encoding's (1/sin(fov)
  = 4.7 at the fixture's 0.21 rad first frame), which a bound relative to ``f`` alone does not allow for. That was
  the failure on AVX-512 kernels: ``1.1e-5`` relative on the first frame's focal length, for a field-of-view error of
  ``2.2e-6`` — float32 rounding, the eager path's as much as the compiled one's.
"""

from __future__ import annotations

import torch

from streamcache_vggt.geometry import pose_encoding_to_extrinsics_intrinsics

FLOAT32_ACCURACY = 1e-5
UNIT_ROUNDOFF = 2.0**-24
CONVERSION_ROUNDOFFS = 16
DERIVED_FROM_POSE = ("extrinsics", "intrinsics")


def camera_bounds(pose_enc: torch.Tensor, image_size: tuple[int, int]) -> dict[str, torch.Tensor]:
    """Per-entry error bounds of the extrinsics and intrinsics of one frame's float64 encoding ``[9]``."""
    exact = pose_enc.double()
    delta = FLOAT32_ACCURACY * max(1.0, exact.abs().max().item())
    values = pose_encoding_to_extrinsics_intrinsics(exact, image_size)
    jacobians = torch.func.jacrev(lambda p: pose_encoding_to_extrinsics_intrinsics(p, image_size))(exact)
    return {
        name: jacobian.abs().sum(-1) * delta + CONVERSION_ROUNDOFFS * UNIT_ROUNDOFF * value.abs()
        for name, value, jacobian in zip(DERIVED_FROM_POSE, values, jacobians)
    }


def assert_float32_accurate(mine: list[dict], exact: list[dict], image_size: tuple[int, int], label: str) -> None:
    """Every frame's outputs of one float32 path within the budget of the float64 run ``exact`` (which must hold
    ``pose_enc`` when cameras are compared)."""
    assert len(mine) == len(exact), f"{label}: {len(mine)} frames against {len(exact)}"
    for t, (path, reference) in enumerate(zip(mine, exact)):
        cameras = camera_bounds(reference["pose_enc"], image_size) if "pose_enc" in reference else {}
        for name, value in path.items():
            if name not in reference:
                continue
            error = (value.double() - reference[name].double()).abs()
            if name in DERIVED_FROM_POSE:
                excess = (error - cameras[name]).max().item()
                assert excess <= 0, f"{label}: frame {t} {name} exceeds its propagated budget by {excess:.2e}"
            else:
                bound = FLOAT32_ACCURACY * max(1.0, reference[name].abs().max().item())
                assert error.max().item() <= bound, (
                    f"{label}: frame {t} {name} is {error.max().item():.2e} from float64 > {bound:.2e}"
                )
