"""Held-out evaluation of a model on synthetic sequences, with scene-blind baselines computed alike.

Metrics (the project's own, `eval.metrics`): scale-aligned depth AbsRel and δ < 1.25 over the whole sequence
(one scale, `evaluate_video_depth`), Sim(3)-aligned ATE and RPE-rotation / -translation (`evaluate_trajectory`).
Baselines (they know nothing about the scene):

- depth: every frame predicts a constant depth equal to its own GT median;
- pose: a straight camera path with constant spacing and no rotation (Sim(3)-aligned like the prediction, so
  it is scaled and oriented optimally).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

logger = logging.getLogger(__name__)

__all__ = [
    "HELD_OUT_SEED_BASE",
    "SequenceSpec",
    "baseline_predictions",
    "evaluate_predictions",
    "held_out_sequences",
    "predict_sequence",
]

# Training scenes use seeds below this; held-out scenes start here (training data never reaches it).
HELD_OUT_SEED_BASE = 1_000_000


@dataclass(frozen=True)
class SequenceSpec:
    """How held-out sequences are rendered (defaults: the demo model's evaluation, `streamcache-vggt demo`)."""

    num_frames: int = 32
    height: int = 70
    width: int = 98
    path_frames: int = 40
    scene_style: str = "varied"
    fov_deg: float = 65.0


def held_out_sequences(seeds, spec: SequenceSpec = SequenceSpec()) -> list:
    """Render `SyntheticSequence` s for ``seeds`` (use seeds >= `HELD_OUT_SEED_BASE`)."""
    from ..eval.scene_renderer import make_sequence

    return [
        make_sequence(
            num_frames=spec.num_frames,
            height=spec.height,
            width=spec.width,
            seed=int(seed),
            fov_deg=spec.fov_deg,
            path_frames=spec.path_frames,
            scene_style=spec.scene_style,
        )
        for seed in seeds
    ]


def _cam2world(extrinsics: np.ndarray) -> np.ndarray:
    """``[N, 3, 4]`` camera-from-world -> ``[N, 4, 4]`` camera-to-world."""
    poses = np.tile(np.eye(4), (extrinsics.shape[0], 1, 1))
    poses[:, :3, :4] = extrinsics
    return np.linalg.inv(poses)


@torch.no_grad()
def predict_sequence(model, sequence, streaming: bool = True, cache_options: dict | None = None) -> dict:
    """Run ``model`` over a sequence: ``depth [N, H, W]`` and ``cam2world [N, 4, 4]`` (numpy).

    ``streaming=True`` streams frame by frame with the model's cache config (updated by ``cache_options``);
    ``False`` runs one batch forward (frame-causal when ``model.config.causal``).
    """
    was_training = model.training
    model.eval()
    parameter = next(model.parameters())
    pixels = torch.from_numpy(sequence.images_float).permute(0, 3, 1, 2).to(parameter.device, parameter.dtype)
    try:
        if streaming:
            depths, extrinsics = [], []
            for output in model.stream(pixels.unsqueeze(1), **(cache_options or {})):
                depths.append(output.depth[0, 0, ..., 0].float().cpu())
                extrinsics.append(output.extrinsics[0, 0].float().cpu())
            depth = torch.stack(depths).numpy()
            extrinsic = torch.stack(extrinsics).numpy()
        else:
            output = model(pixels.unsqueeze(0))
            depth = output.depth[0, ..., 0].float().cpu().numpy()
            extrinsic = output.extrinsics[0].float().cpu().numpy()
    finally:
        model.train(was_training)
    return {"depth": depth, "cam2world": _cam2world(extrinsic.astype(np.float64))}


def baseline_predictions(sequence) -> dict:
    """Scene-blind predictions: constant per-frame GT-median depth; straight, non-rotating, evenly spaced path."""
    depths = sequence.depths
    medians = np.array([np.median(frame[frame > 0]) if (frame > 0).any() else 1.0 for frame in depths])
    depth = np.broadcast_to(medians[:, None, None], depths.shape).astype(np.float32)
    poses = np.tile(np.eye(4), (len(sequence), 1, 1))
    poses[:, 2, 3] = np.arange(len(sequence), dtype=np.float64)  # unit steps along the optical axis
    return {"depth": depth, "cam2world": poses}


def evaluate_predictions(prediction: dict, sequence) -> dict[str, float]:
    """AbsRel, δ < 1.25, ATE, RPE-trans and RPE-rot (degrees) of a prediction against the sequence's GT."""
    from ..eval.metrics.depth import evaluate_video_depth
    from ..eval.metrics.pose import evaluate_trajectory

    depth = evaluate_video_depth(prediction["depth"], sequence.depths, mode="scale", max_depth=None)
    pose = evaluate_trajectory(prediction["cam2world"], sequence.cam2world)
    return {
        "abs_rel": float(depth["Abs Rel"]),
        "delta_1_25": float(depth["δ < 1.25"]) if "δ < 1.25" in depth else float("nan"),
        "ate": float(pose["ATE"]),
        "rpe_trans": float(pose["RPE_trans"]),
        "rpe_rot_deg": float(pose["RPE_rot_deg"]),
        "sim3_scale": float(pose["debug"]["sim3_pred_to_gt"]["scale"]),
    }


def evaluate_model(model, sequences, streaming: bool = True, cache_options: dict | None = None) -> dict[str, Any]:
    """Per-sequence and mean metrics of ``model`` and of the baselines, plus model / baseline ratios."""
    rows = []
    for sequence in sequences:
        model_metrics = evaluate_predictions(predict_sequence(model, sequence, streaming, cache_options), sequence)
        base_metrics = evaluate_predictions(baseline_predictions(sequence), sequence)
        rows.append({"seed": sequence.seed, "model": model_metrics, "baseline": base_metrics})
    keys = ("abs_rel", "delta_1_25", "ate", "rpe_trans", "rpe_rot_deg")
    mean = {key: float(np.mean([row["model"][key] for row in rows])) for key in keys}
    base = {key: float(np.mean([row["baseline"][key] for row in rows])) for key in keys}
    ratios = {
        key: mean[key] / base[key] if base[key] > 0 else float("nan") for key in ("abs_rel", "ate", "rpe_rot_deg")
    }
    return {"per_sequence": rows, "mean": mean, "baseline": base, "ratio": ratios}


__all__ += ["evaluate_model"]
