"""VGGT's training objective (`loss_vggt.py`) on hand-built cases, and `forward(labels=...)`."""

from __future__ import annotations

import math

import pytest
import torch

from streamcache_vggt import StreamVGGTModel
from streamcache_vggt.geometry import extrinsics_intrinsics_to_pose_encoding
from streamcache_vggt.loss_vggt import (
    LossSettings,
    camera_loss,
    constant_pose_baseline,
    gradient_loss,
    normalize_labels,
    regression_loss,
)
from streamcache_vggt.training import preset_config


def _rotation_y(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _labels(batch=1, frames=2, height=6, width=8, depth_value=2.0):
    extrinsics = torch.zeros(batch, frames, 3, 4)
    for index in range(frames):
        extrinsics[:, index, :, :3] = _rotation_y(0.1 * index)
        extrinsics[:, index, :, 3] = torch.tensor([0.3 * index + 1.0, -0.5, 0.2])
    intrinsics = torch.tensor([[5.0, 0.0, width / 2], [0.0, 5.0, height / 2], [0.0, 0.0, 1.0]]).expand(
        batch, frames, 3, 3
    )
    depth = torch.full((batch, frames, height, width), depth_value)
    return {"depth": depth, "extrinsics": extrinsics, "intrinsics": intrinsics.clone()}


def test_normalize_labels_first_camera_and_unit_scale() -> None:
    labels = _labels()
    labels["depth"][0, 1, 0, 0] = float("nan")
    labels["depth"][0, 1, 0, 1] = -1.0
    gt = normalize_labels(labels)
    # World = camera of frame 0: its extrinsics become the identity.
    assert torch.allclose(gt["extrinsics"][0, 0], torch.eye(3, 4), atol=1e-6)
    # Non-finite / non-positive depth is invalid and zeroed.
    assert not gt["valid_mask"][0, 1, 0, 0] and not gt["valid_mask"][0, 1, 0, 1]
    assert gt["valid_mask"].sum() == 2 * 48 - 2
    assert torch.isfinite(gt["depth"]).all() and gt["depth"][0, 1, 0, 0] == 0
    # Unit mean distance of the valid points to the origin.
    distance = gt["world_points"].norm(dim=-1)[gt["valid_mask"]]
    assert distance.mean().item() == pytest.approx(1.0, abs=1e-5)
    # Frame 0's points are its camera-frame points, scaled like the depth.
    assert torch.allclose(gt["world_points"][0, 0, ..., 2], gt["depth"][0, 0], atol=1e-6)
    # Relative translation scaled by the same factor: E1 @ inv(E0), translation / scale.
    e0, e1 = labels["extrinsics"][0, 0], labels["extrinsics"][0, 1]
    relative_r = e1[:, :3] @ e0[:, :3].T
    relative_t = e1[:, 3] - relative_r @ e0[:, 3]
    assert torch.allclose(gt["extrinsics"][0, 1, :, :3], relative_r, atol=1e-6)
    assert torch.allclose(gt["extrinsics"][0, 1, :, 3], relative_t / gt["scale"][0], atol=1e-6)


def test_normalize_labels_uses_given_world_points() -> None:
    labels = _labels()
    derived = normalize_labels(labels)
    # World points in the original world frame: unproject with the camera-to-world of each frame.
    from streamcache_vggt.geometry import invert_extrinsics
    from streamcache_vggt.loss_vggt import depth_to_camera_points

    camera_points = depth_to_camera_points(labels["depth"], labels["intrinsics"])
    cam2world = invert_extrinsics(labels["extrinsics"])[:, :, None, None]
    world = (cam2world[..., :3, :3] @ camera_points[..., None]).squeeze(-1) + cam2world[..., :3, 3]
    given = normalize_labels({**labels, "world_points": world})
    assert torch.allclose(given["world_points"], derived["world_points"], atol=1e-5)
    assert torch.allclose(given["scale"], derived["scale"], atol=1e-6)


def test_camera_loss_by_hand() -> None:
    settings = LossSettings(camera_gamma=0.5, camera_fov_weight=0.5)
    gt = torch.zeros(1, 2, 9)
    first = torch.zeros(1, 2, 9)
    first[..., 0] = 0.3  # translation error 0.3 on one of 3 channels -> mean 0.1
    second = torch.zeros(1, 2, 9)
    second[..., 3] = 0.4  # quaternion error 0.4 on one of 4 channels -> mean 0.1
    second[..., 7] = 0.2  # fov error 0.2 on one of 2 channels -> mean 0.1
    weights = torch.ones(1, 2)
    parts = camera_loss([first, second], gt, weights, settings)
    # Iteration 0 weighted 0.5^1, iteration 1 weighted 0.5^0; summed, divided by K = 2.
    assert parts["loss_T"].item() == pytest.approx(0.5 * 0.1 / 2)
    assert parts["loss_R"].item() == pytest.approx(1.0 * 0.1 / 2)
    assert parts["loss_FL"].item() == pytest.approx(1.0 * 0.1 / 2)
    assert parts["loss_camera"].item() == pytest.approx(0.025 + 0.05 + 0.5 * 0.05)
    # A frame with weight 0 (too few valid pixels) is left out.
    first[0, 1, 0] = 100.0
    skipped = camera_loss([first, second], gt, torch.tensor([[1.0, 0.0]]), settings)
    assert skipped["loss_T"].item() == pytest.approx(0.025)


def test_regression_loss_by_hand() -> None:
    settings = LossSettings(conf_gamma=1.0, conf_alpha=0.2, quantile=0.0, gradient_weight=0.0)
    prediction = torch.zeros(1, 2, 1, 2, 1)
    target = torch.tensor([1.0, 3.0, 2.0, 2.0]).view(1, 2, 1, 2, 1)
    conf = torch.tensor([1.0, 2.0, 1.5, 1.5]).view(1, 2, 1, 2)
    mask = torch.ones(1, 2, 1, 2, dtype=torch.bool)
    result = regression_loss(prediction, target, mask, conf, settings)
    first = ((1 * 1 - 0.2 * math.log(1)) + (3 * 2 - 0.2 * math.log(2))) / 2
    other = 2 * 1.5 - 0.2 * math.log(1.5)
    assert result["conf"].item() == pytest.approx(first + other, rel=1e-6)
    assert result["reg"].item() == pytest.approx(2.0 + 2.0)
    # The quantile filter drops the largest per-pixel losses of each group.
    filtered = regression_loss(prediction, target, mask, conf, LossSettings(quantile=0.5, gradient_weight=0.0))
    assert filtered["conf"].item() == pytest.approx(1.0 + other, rel=1e-6)


def test_gradient_loss_by_hand() -> None:
    settings = LossSettings(conf_gamma=1.0, conf_alpha=0.2, gradient_clamp=100.0)
    # One 1x3 map with one channel; diff = pred - gt = [0, 1, 3] -> |grad_x| = [1, 2].
    prediction = torch.tensor([0.0, 1.0, 3.0]).view(1, 1, 3, 1)
    target = torch.zeros(1, 1, 3, 1)
    mask = torch.ones(1, 1, 3, dtype=torch.bool)
    conf = torch.tensor([1.0, 2.0, 4.0]).view(1, 1, 3)
    value = gradient_loss(prediction, target, mask, conf, settings)
    expected = (1 * 2 - 0.2 * math.log(2) + 2 * 4 - 0.2 * math.log(4)) / 3
    assert value.item() == pytest.approx(expected, rel=1e-6)
    # A masked pixel removes both pairs it belongs to.
    mask[0, 0, 1] = False
    assert gradient_loss(prediction, target, mask, conf, settings).item() == 0.0


def _tiny_model(**overrides) -> StreamVGGTModel:
    torch.manual_seed(0)
    return StreamVGGTModel(preset_config("test", 42, **overrides))


def _batch(model, batch=2, frames=3, height=28, width=42, seed=0):
    from streamcache_vggt.training import SyntheticClipDataset, collate_clips

    dataset = SyntheticClipDataset(batch, clip_frames=frames, image_size=(height, width), seed=seed)
    return collate_clips([dataset[i] for i in range(batch)])


def test_forward_with_labels_returns_loss_and_components() -> None:
    model = _tiny_model(loss_point_weight=1.0)
    batch = _batch(model)
    output = model(batch["pixel_values"], labels=batch["labels"])
    expected = {"loss_camera", "loss_T", "loss_R", "loss_FL", "loss_conf_depth", "loss_grad_depth",
                "loss_reg_depth", "loss_conf_point", "loss_grad_point", "loss_reg_point", "loss_camera_constant",
                "loss_R_constant"}
    assert set(output.loss_dict) == expected
    settings = model.config.loss_settings
    total = (settings.camera_weight * output.loss_dict["loss_camera"]
             + output.loss_dict["loss_conf_depth"] + output.loss_dict["loss_grad_depth"]
             + output.loss_dict["loss_conf_point"] + output.loss_dict["loss_grad_point"])
    assert output.loss.item() == pytest.approx(total.item(), rel=1e-5)
    # The camera part equals the loss recomputed from the public pieces.
    gt = normalize_labels(batch["labels"])
    target = extrinsics_intrinsics_to_pose_encoding(gt["extrinsics"], gt["intrinsics"], (28, 42))
    weights = (gt["valid_mask"].flatten(2).sum(-1) >= settings.min_valid_pixels).float()
    camera = camera_loss(output.pose_enc_list, target, weights, settings)
    assert output.loss_dict["loss_camera"].item() == pytest.approx(camera["loss_camera"].item(), rel=1e-6)
    # The logged constant-predictor baseline is that loss for the batch's median encoding, and no part of `loss`.
    constant = constant_pose_baseline(target, weights)
    baseline = camera_loss([constant] * len(output.pose_enc_list), target, weights, settings)
    assert output.loss_dict["loss_camera_constant"].item() == pytest.approx(baseline["loss_camera"].item(), rel=1e-6)
    assert output.loss_dict["loss_R_constant"].item() == pytest.approx(baseline["loss_R"].item(), rel=1e-6)
    # Without labels there is no loss.
    assert model(batch["pixel_values"]).loss is None


def test_constant_pose_baseline_is_the_median_of_the_counted_frames() -> None:
    target = torch.arange(2 * 3 * 9, dtype=torch.float32).view(2, 3, 9)
    target[1, 1] += 500.0  # an outlier that counts: it moves the mean, not the median
    target[1, 2] = -1000.0  # a frame that does not count must not move anything
    weights = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    constant = constant_pose_baseline(target, weights)
    assert constant.shape == (2, 3, 9)
    counted = target[weights > 0]  # 5 frames: rows 0, 1, 2 of clip 0 and rows 0, 1 of clip 1
    assert torch.equal(constant[0, 0], counted.median(dim=0).values) and torch.equal(constant[0, 0], target[0, 2])
    assert torch.equal(constant[1, 2], constant[0, 0])  # the same encoding for every frame
    # Under L1 the median beats any other constant on these frames, e.g. the mean.
    settings = LossSettings()
    mean = counted.mean(dim=0).expand_as(target)
    assert camera_loss([constant], target, weights, settings)["loss_camera"] < camera_loss(
        [mean], target, weights, settings)["loss_camera"]


def test_weights_zero_switch_terms_off_and_bad_labels_are_reported() -> None:
    model = _tiny_model(loss_depth_weight=0.0)
    batch = _batch(model)
    output = model(batch["pixel_values"], labels=batch["labels"])
    assert "loss_conf_depth" not in output.loss_dict and "loss_camera" in output.loss_dict
    with pytest.raises(ValueError, match="labels need"):
        model(batch["pixel_values"], labels={"depth": batch["labels"]["depth"]})
    with pytest.raises(ValueError, match="Unknown label keys"):
        model(batch["pixel_values"], labels={**batch["labels"], "normals": batch["labels"]["depth"]})


def test_non_finite_labels_are_masked_not_propagated() -> None:
    model = _tiny_model(loss_point_weight=1.0)
    batch = _batch(model)
    labels = {key: value.clone() for key, value in batch["labels"].items()}
    labels["depth"][0, 1, :5] = float("nan")
    labels["depth"][1, 0, 3, 3] = float("inf")
    labels["extrinsics"][1, 2, 0, 0] = float("nan")  # a whole camera is invalid
    output = model(batch["pixel_values"], labels=labels)
    assert torch.isfinite(output.loss)
    output.loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_gradients_reach_every_trainable_parameter() -> None:
    model = _tiny_model(loss_point_weight=1.0)
    batch = _batch(model)
    model(batch["pixel_values"], labels=batch["labels"]).loss.backward()
    untouched = [name for name, p in model.named_parameters()
                 if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert untouched == []
    # The DINOv2 mask token is the only frozen parameter (unused at inference, kept for checkpoints).
    frozen = [name for name, p in model.named_parameters() if not p.requires_grad]
    assert frozen == ["aggregator.patch_embed.mask_token"]


def test_a_few_optimiser_steps_reduce_the_loss_on_a_fixed_batch() -> None:
    model = _tiny_model(loss_point_weight=1.0)
    batch = _batch(model)
    optimiser = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(12):
        loss = model(batch["pixel_values"], labels=batch["labels"]).loss
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 0.2 * abs(losses[0]), losses


def test_bf16_autocast_training_step() -> None:
    model = _tiny_model()
    batch = _batch(model)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        output = model(batch["pixel_values"], labels=batch["labels"])
    assert output.depth.dtype == torch.float32  # the heads run in fp32
    assert torch.isfinite(output.loss)
    output.loss.backward()
    assert model.aggregator.frame_blocks[0].attn.qkv.weight.grad is not None


@pytest.mark.parametrize(
    "intrinsics",
    [torch.zeros(3, 3), torch.tensor([[0.0, 0.0, 21.0], [0.0, 5.0, 14.0], [0.0, 0.0, 1.0]]),
     torch.tensor([[5.0, 0.0, 21.0], [0.0, 5.0, 14.0], [0.0, 0.0, 0.0]])],
    ids=["all zero", "zero fx", "singular"],
)
def test_degenerate_intrinsics_mask_the_frame_like_a_non_finite_camera(intrinsics) -> None:
    model = _tiny_model(loss_point_weight=1.0)
    batch = _batch(model)
    degenerate = {key: value.clone() for key, value in batch["labels"].items()}
    degenerate["intrinsics"][1, 2] = intrinsics
    non_finite = {key: value.clone() for key, value in batch["labels"].items()}
    non_finite["extrinsics"][1, 2, 0, 0] = float("nan")  # the documented way a frame's camera is dropped
    gt = normalize_labels(degenerate)
    assert not gt["valid_mask"][1, 2].any() and gt["valid_mask"][0].all()
    for key, value in normalize_labels(non_finite).items():
        assert torch.equal(gt[key], value), key
    output = model(batch["pixel_values"], labels=degenerate)
    assert all(torch.isfinite(value) for value in output.loss_dict.values())
    expected = model(batch["pixel_values"], labels=non_finite)
    assert output.loss.item() == pytest.approx(expected.loss.item(), rel=1e-6)
    output.loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
