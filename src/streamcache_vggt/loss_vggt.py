"""VGGT's training objective: camera, depth and point losses on normalised ground truth.

Shape symbols: ``B`` clips, ``S`` frames per clip, ``H, W`` image size, ``K`` camera refinement iterations.

What is computed (VGGT ``training/loss.py``, with the constants in `StreamVGGTConfig`, ``loss_*`` fields):

1. **Normalisation** (`normalize_labels`): the world becomes the first frame's camera; points, depths and camera
   translations are divided by the mean distance of the valid points to that origin, so every clip has unit scale.
   Non-finite label values and non-positive depths are removed from the valid mask and replaced by zeros, so they
   never reach a loss or a gradient; so are frames whose camera is degenerate (`usable_cameras`: non-finite
   extrinsics, non-finite or singular intrinsics such as an all-zero matrix).
2. **Camera** (`camera_loss`): L1 between each refinement iteration's pose encoding and the GT encoding
   (translation, quaternion, field of view; the field of view weighted by ``loss_camera_fov_weight``), iteration
   ``k`` of ``K`` weighted ``gamma^(K-1-k)``, summed and divided by ``K``. Frames with fewer than
   ``loss_min_valid_pixels`` valid pixels are left out. Logged beside it, never trained on: the same loss for the
   best constant prediction of the batch (`constant_pose_baseline`), ``loss_camera_constant`` / ``loss_R_constant``.
3. **Depth / points** (`regression_loss`): ``gamma * ||pred - gt|| * conf - alpha * log(conf)`` over the valid
   pixels (first frame and the other frames averaged separately, then added), with an optional quantile filter
   that drops the largest per-pixel losses, plus a multi-scale, confidence-weighted gradient term
   (`gradient_loss_multi_scale`).

An optional per-pixel ``weights [B, S, H, W]`` label (distillation: the teacher's confidence) multiplies the
per-pixel losses and the camera loss of each frame (its mean weight).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .geometry import extrinsics_intrinsics_to_pose_encoding, invert_extrinsics

LABEL_KEYS = ("depth", "extrinsics", "intrinsics", "world_points", "valid_mask", "weights")


@dataclass(frozen=True)
class LossSettings:
    """The constants of the objective (`StreamVGGTConfig.loss_settings`)."""

    camera_weight: float = 5.0
    depth_weight: float = 1.0
    point_weight: float = 0.0
    camera_gamma: float = 0.6
    camera_fov_weight: float = 0.5
    camera_clamp: float = 100.0
    conf_gamma: float = 1.0
    conf_alpha: float = 0.2
    gradient_weight: float = 1.0
    gradient_scales: int = 3
    gradient_clamp: float = 100.0
    quantile: float = 0.98
    min_valid_pixels: int = 100


def _homogeneous(extrinsics: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros_like(extrinsics[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([extrinsics[..., :3, :], bottom], dim=-2)


def depth_to_camera_points(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """``depth [B, S, H, W]`` and ``intrinsics [B, S, 3, 3]`` -> camera-frame points ``[B, S, H, W, 3]``.

    Pixel ``(u, v)`` is the ray through the integer position, as the renderer and the evaluation use.
    """
    height, width = depth.shape[-2:]
    v, u = torch.meshgrid(
        torch.arange(height, dtype=depth.dtype, device=depth.device),
        torch.arange(width, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    fx, fy = intrinsics[..., 0, 0, None, None], intrinsics[..., 1, 1, None, None]
    cx, cy = intrinsics[..., 0, 2, None, None], intrinsics[..., 1, 2, None, None]
    return torch.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], dim=-1)


#: Smallest focal length (pixels) of a usable camera: below it the back-projection divides by (almost) zero.
MIN_FOCAL_PIXELS = 1e-6


def usable_cameras(extrinsics: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """``[B, S]`` bool: the frame's camera can be used, i.e. finite extrinsics ``[B, S, 3, 4]`` and finite, invertible
    intrinsics ``[B, S, 3, 3]`` (both focal lengths at least `MIN_FOCAL_PIXELS`, a non-zero determinant).

    An all-zero (or otherwise singular) intrinsics matrix would make the depth back-projection divide by zero and
    turn the whole clip's normalisation into NaN; such frames are masked out of every term like non-finite ones.
    """
    finite = torch.isfinite(extrinsics).flatten(2).all(-1) & torch.isfinite(intrinsics).flatten(2).all(-1)
    safe = torch.where(finite[..., None, None], intrinsics, torch.eye(3).to(intrinsics))
    focal = torch.minimum(safe[..., 0, 0].abs(), safe[..., 1, 1].abs())
    return finite & (focal >= MIN_FOCAL_PIXELS) & (torch.linalg.det(safe.double()).abs() > 0)


def normalize_labels(labels: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """GT in VGGT's training frame: world = first camera, unit mean point distance (see the module docstring).

    Args:
        labels: ``depth [B, S, H, W]``, ``extrinsics [B, S, 3, 4]`` (camera-from-world, OpenCV),
            ``intrinsics [B, S, 3, 3]``, optional ``world_points [B, S, H, W, 3]`` (derived from depth and cameras
            when absent), ``valid_mask [B, S, H, W]`` and ``weights [B, S, H, W]``.

    Returns:
        ``depth``, ``world_points``, ``extrinsics`` (relative to frame 0, scaled), ``intrinsics``, ``valid_mask``
        (bool, finite and positive depth only), ``scale [B]`` (the divisor) and ``weights`` when given.
    """
    missing = [key for key in ("depth", "extrinsics", "intrinsics") if key not in labels]
    if missing:
        raise ValueError(f"labels need {missing} (got {sorted(labels)}); expected keys among {LABEL_KEYS}")
    unknown = sorted(set(labels) - set(LABEL_KEYS))
    if unknown:
        raise ValueError(f"Unknown label keys {unknown}; expected keys among {LABEL_KEYS}")
    depth = labels["depth"].float()
    extrinsics = labels["extrinsics"].float()[..., :3, :]
    intrinsics = labels["intrinsics"].float()
    if depth.dim() != 4:
        raise ValueError(f"labels['depth'] must be [B, S, H, W], got {tuple(depth.shape)}")
    if extrinsics.shape[:2] != depth.shape[:2] or intrinsics.shape[:2] != depth.shape[:2]:
        raise ValueError(
            f"labels' extrinsics {tuple(extrinsics.shape)} / intrinsics {tuple(intrinsics.shape)} must share "
            f"[B, S] with depth {tuple(depth.shape)}"
        )
    valid = torch.isfinite(depth) & (depth > 0)
    if labels.get("valid_mask") is not None:
        valid &= labels["valid_mask"].bool()
    cameras_usable = usable_cameras(extrinsics, intrinsics)
    valid &= cameras_usable[..., None, None]
    extrinsics = torch.where(cameras_usable[..., None, None], extrinsics, torch.eye(3, 4).to(extrinsics))
    intrinsics = torch.where(cameras_usable[..., None, None], intrinsics, torch.eye(3).to(intrinsics))
    depth = torch.where(valid, depth, torch.zeros_like(depth))

    # World = camera of frame 0: E_rel = E_i @ inv(E_0).
    reference_inverse = _homogeneous(invert_extrinsics(extrinsics[:, :1]))  # [B, 1, 4, 4]
    relative = _homogeneous(extrinsics) @ reference_inverse
    relative = relative[..., :3, :]
    if labels.get("world_points") is not None:
        world = labels["world_points"].float()
        valid &= torch.isfinite(world).all(-1)
        world = torch.where(valid[..., None], world, torch.zeros_like(world))
        # Express the given points in frame 0's camera.
        ref = extrinsics[:, :1, None, None]  # [B, 1, 1, 1, 3, 4]
        points = (ref[..., :3, :3] @ world[..., None]).squeeze(-1) + ref[..., :3, 3]
    else:
        camera_points = depth_to_camera_points(depth, intrinsics)
        cam_to_ref = invert_extrinsics(relative)[:, :, None, None]  # [B, S, 1, 1, 3, 4]
        points = (cam_to_ref[..., :3, :3] @ camera_points[..., None]).squeeze(-1) + cam_to_ref[..., :3, 3]
    points = torch.where(valid[..., None], points, torch.zeros_like(points))

    distance = points.norm(dim=-1)
    count = valid.flatten(1).sum(-1)
    scale = (distance * valid).flatten(1).sum(-1) / count.clamp(min=1)
    scale = torch.where(count > 0, scale, torch.ones_like(scale)).clamp(min=1e-6)  # [B]
    inv = (1.0 / scale).view(-1, 1, 1, 1)
    relative = torch.cat([relative[..., :3], relative[..., 3:] * inv], dim=-1)
    result = {
        "depth": depth * inv,
        "world_points": points * inv[..., None],
        "extrinsics": relative,
        "intrinsics": intrinsics,
        "valid_mask": valid,
        "scale": scale,
    }
    if labels.get("weights") is not None:
        weights = labels["weights"].float()
        result["weights"] = torch.where(torch.isfinite(weights), weights, torch.zeros_like(weights))
    return result


def camera_loss(
    pose_enc_list: tuple[torch.Tensor, ...] | list[torch.Tensor],
    gt_pose_encoding: torch.Tensor,
    frame_weights: torch.Tensor,
    settings: LossSettings,
) -> dict[str, torch.Tensor]:
    """Weighted L1 over the refinement iterations (``[B, S, 9]`` each); ``frame_weights [B, S]`` (0 = skip).

    Returns ``loss_camera`` (T + R + fov_weight * FoV) and its parts ``loss_T``, ``loss_R``, ``loss_FL``.
    """
    iterations = len(pose_enc_list)
    total_weight = frame_weights.sum().clamp(min=1e-6)
    zero = gt_pose_encoding.new_zeros(())
    parts: dict[str, torch.Tensor] = {"loss_T": zero, "loss_R": zero, "loss_FL": zero}
    slices = {"loss_T": slice(0, 3), "loss_R": slice(3, 7), "loss_FL": slice(7, 9)}
    for index, prediction in enumerate(pose_enc_list):
        weight = settings.camera_gamma ** (iterations - 1 - index)
        error = (prediction.float() - gt_pose_encoding).abs().clamp(max=settings.camera_clamp)
        error = torch.nan_to_num(error, nan=0.0, posinf=settings.camera_clamp)
        for key, channels in slices.items():
            per_frame = error[..., channels].mean(-1)
            parts[key] = parts[key] + weight * (per_frame * frame_weights).sum() / total_weight
    parts = {key: value / iterations for key, value in parts.items()}
    parts["loss_camera"] = parts["loss_T"] + parts["loss_R"] + settings.camera_fov_weight * parts["loss_FL"]
    return parts


def constant_pose_baseline(gt_pose_encoding: torch.Tensor, frame_weights: torch.Tensor) -> torch.Tensor:
    """The trivial camera predictor: one pose encoding for every frame of the batch, the per-component median of the
    GT encodings of the frames that count (the best constant under L1 for this batch, so slightly optimistic).

    Returns ``[B, S, 9]``. A camera loss that stays above this one has not even learned the trivial solution: on the
    CPU, small-batch training sat there (docs/training.md, "Camera pose on a CPU").
    """
    counted = gt_pose_encoding[frame_weights > 0]
    if counted.shape[0] == 0:
        counted = gt_pose_encoding.flatten(0, -2)
    return counted.median(dim=0).values.expand_as(gt_pose_encoding)


def gradient_loss(
    prediction: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    conf: torch.Tensor | None,
    settings: LossSettings,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Confidence-weighted L1 on the image gradients of ``pred - gt`` (``[N, H, W, C]``, mask ``[N, H, W]``).

    Only neighbour pairs with both pixels valid count (also in the ``-alpha log conf`` term); the sum is
    divided by the number of valid pixels.
    """
    mask_f = mask.float()
    diff = (prediction - target) * mask_f[..., None]
    grad_x = (diff[:, :, 1:] - diff[:, :, :-1]).abs().sum(-1).clamp(max=settings.gradient_clamp)
    grad_y = (diff[:, 1:] - diff[:, :-1]).abs().sum(-1).clamp(max=settings.gradient_clamp)
    mask_x = mask_f[:, :, 1:] * mask_f[:, :, :-1]
    mask_y = mask_f[:, 1:] * mask_f[:, :-1]
    if conf is not None:
        conf_x, conf_y = conf[:, :, 1:], conf[:, 1:]
        grad_x = settings.conf_gamma * grad_x * conf_x - settings.conf_alpha * torch.log(conf_x)
        grad_y = settings.conf_gamma * grad_y * conf_y - settings.conf_alpha * torch.log(conf_y)
    if weights is not None:
        mask_x = mask_x * weights[:, :, 1:]
        mask_y = mask_y * weights[:, 1:]
    divisor = mask_f.sum()
    if divisor == 0:
        return prediction.sum() * 0.0
    return ((grad_x * mask_x).sum() + (grad_y * mask_y).sum()) / divisor


def gradient_loss_multi_scale(
    prediction: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    conf: torch.Tensor | None,
    settings: LossSettings,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """`gradient_loss` at strides ``1, 2, 4, ...`` (``settings.gradient_scales`` of them), averaged."""
    total = prediction.sum() * 0.0
    for scale in range(settings.gradient_scales):
        step = 2**scale
        total = total + gradient_loss(
            prediction[:, ::step, ::step],
            target[:, ::step, ::step],
            mask[:, ::step, ::step],
            conf[:, ::step, ::step] if conf is not None else None,
            settings,
            weights[:, ::step, ::step] if weights is not None else None,
        )
    return total / settings.gradient_scales


def _filter_by_quantile(values: torch.Tensor, quantile: float, weights: torch.Tensor | None):
    """Drop the per-pixel losses above the ``quantile`` (VGGT's ``valid_range``); ``quantile <= 0`` keeps all."""
    if quantile <= 0 or quantile >= 1 or values.numel() < 2:
        return values, weights
    # torch.quantile has an input-size limit; a sort-based threshold has none.
    threshold = values.detach().sort().values[int(quantile * (values.numel() - 1))]
    keep = values <= threshold
    return values[keep], (weights[keep] if weights is not None else None)


def _weighted_mean(values: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    if values.numel() == 0:
        return values.sum() * 0.0
    if weights is None:
        return values.mean()
    return (values * weights).sum() / weights.sum().clamp(min=1e-6)


def regression_loss(
    prediction: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    conf: torch.Tensor,
    settings: LossSettings,
    weights: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Confidence-aware regression: ``prediction / target [B, S, H, W, C]``, ``mask / conf [B, S, H, W]``.

    Returns ``conf`` (the confidence-weighted term, first frame + other frames), ``reg`` (plain L2 distance,
    for logging) and ``grad`` (the multi-scale gradient term, first + others).
    """
    prediction, target, conf = prediction.float(), target.float(), conf.float()
    result = {"conf": prediction.sum() * 0.0, "reg": prediction.sum() * 0.0, "grad": prediction.sum() * 0.0}
    for frames in (slice(0, 1), slice(1, None)):
        frame_mask = mask[:, frames]
        if frame_mask.shape[1] == 0:
            continue
        frame_pred, frame_gt, frame_conf = prediction[:, frames], target[:, frames], conf[:, frames]
        frame_weights = weights[:, frames] if weights is not None else None
        distance = torch.linalg.vector_norm(frame_gt[frame_mask] - frame_pred[frame_mask], dim=-1)
        pixel_conf = frame_conf[frame_mask]
        per_pixel = settings.conf_gamma * distance * pixel_conf - settings.conf_alpha * torch.log(pixel_conf)
        per_pixel = torch.nan_to_num(per_pixel, nan=0.0, posinf=0.0, neginf=0.0)
        pixel_weights = frame_weights[frame_mask] if frame_weights is not None else None
        filtered, filtered_weights = _filter_by_quantile(per_pixel, settings.quantile, pixel_weights)
        result["conf"] = result["conf"] + _weighted_mean(filtered, filtered_weights)
        result["reg"] = result["reg"] + _weighted_mean(distance.detach(), pixel_weights)
        if settings.gradient_weight > 0:
            flat = (-1, *frame_pred.shape[2:])
            result["grad"] = result["grad"] + gradient_loss_multi_scale(
                frame_pred.reshape(flat),
                frame_gt.reshape(flat),
                frame_mask.reshape(flat[:-1]),
                frame_conf.reshape(flat[:-1]),
                settings,
                frame_weights.reshape(flat[:-1]) if frame_weights is not None else None,
            )
    return result


def vggt_loss(outputs, labels: dict[str, torch.Tensor], settings: LossSettings) -> dict[str, torch.Tensor]:
    """The whole objective for model ``outputs`` (a `StreamVGGTOutput`) and raw ``labels``.

    Returns ``loss`` (the weighted sum) and the named components (``loss_camera``, ``loss_T``, ``loss_R``,
    ``loss_FL``, ``loss_conf_depth``, ``loss_grad_depth``, ``loss_reg_depth``, ``loss_conf_point``, ...), plus
    ``loss_camera_constant`` and ``loss_R_constant``: the camera loss of `constant_pose_baseline` (logged only).
    A head whose weight is 0 (or that the model does not have) contributes nothing.
    """
    gt = normalize_labels(labels)
    valid = gt["valid_mask"]
    weights = gt.get("weights")
    image_size = (int(valid.shape[-2]), int(valid.shape[-1]))
    components: dict[str, torch.Tensor] = {}
    total = None

    def add(term: torch.Tensor, weight: float) -> None:
        nonlocal total
        total = weight * term if total is None else total + weight * term

    if settings.camera_weight > 0 and outputs.pose_enc_list is not None:
        target = extrinsics_intrinsics_to_pose_encoding(gt["extrinsics"], gt["intrinsics"], image_size)
        frame_weights = (valid.flatten(2).sum(-1) >= settings.min_valid_pixels).float()
        if weights is not None:
            frame_weights = frame_weights * weights.flatten(2).mean(-1)
        camera = camera_loss(outputs.pose_enc_list, target, frame_weights, settings)
        components.update(camera)
        with torch.no_grad():  # a yardstick for the logs, not a training term
            constant = [constant_pose_baseline(target, frame_weights)] * len(outputs.pose_enc_list)
            baseline = camera_loss(constant, target, frame_weights, settings)
        components["loss_camera_constant"] = baseline["loss_camera"]
        components["loss_R_constant"] = baseline["loss_R"]
        add(camera["loss_camera"], settings.camera_weight)
    for name, weight, prediction, conf, target in (
        ("depth", settings.depth_weight, outputs.depth, outputs.depth_conf, gt["depth"][..., None]),
        ("point", settings.point_weight, outputs.world_points, outputs.world_points_conf, gt["world_points"]),
    ):
        if weight <= 0 or prediction is None:
            continue
        dense = regression_loss(prediction, target, valid, conf, settings, weights)
        components[f"loss_conf_{name}"] = dense["conf"]
        components[f"loss_grad_{name}"] = dense["grad"]
        components[f"loss_reg_{name}"] = dense["reg"]
        add(dense["conf"] + settings.gradient_weight * dense["grad"], weight)
    if total is None:
        raise ValueError("No loss term is active: every loss weight is 0 or the model lacks the matching heads")
    components["loss"] = total
    return components


__all__ = [
    "LABEL_KEYS",
    "LossSettings",
    "camera_loss",
    "constant_pose_baseline",
    "depth_to_camera_points",
    "gradient_loss",
    "gradient_loss_multi_scale",
    "normalize_labels",
    "regression_loss",
    "usable_cameras",
    "vggt_loss",
]
