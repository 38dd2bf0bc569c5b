"""Training support: initialisation, gradient checkpointing, freezing, distillation, data, Trainer integration."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import torch
from PIL import Image

from streamcache_vggt import StreamVGGTModel
from streamcache_vggt.eval.scene_renderer import make_sequence, write_7scenes_layout
from streamcache_vggt.training import (
    AugmentSettings,
    RGBDClipDataset,
    StreamVGGTTrainer,
    SyntheticClipDataset,
    TimeBudget,
    collate_clips,
    freeze_modules,
    preset_config,
    teacher_labels,
)
from streamcache_vggt.training.trainer import write_loss_curve, write_metrics_csv


def _model(causal: bool = True, seed: int = 0, **overrides) -> StreamVGGTModel:
    torch.manual_seed(seed)
    return StreamVGGTModel(preset_config("test", 42, causal=causal, **overrides))


def _batch(batch=2, frames=3, seed=0):
    dataset = SyntheticClipDataset(batch, clip_frames=frames, image_size=(28, 42), seed=seed)
    return collate_clips([dataset[i] for i in range(batch)])


# ---------------------------------------------------------------------------------------------- initialisation


def test_initialisation_fits_training_from_scratch() -> None:
    model = StreamVGGTModel(preset_config("tiny", 98))
    conv = model.depth_head.scratch.refinenet1.resConfUnit2.conv1
    fan_in = conv.weight[0].numel()
    # PyTorch's default: kaiming-uniform(a=sqrt(5)) = U(-1/sqrt(fan_in), 1/sqrt(fan_in)), std = bound / sqrt(3).
    assert conv.weight.abs().max().item() <= 1 / math.sqrt(fan_in) + 1e-7
    assert conv.weight.std().item() == pytest.approx(1 / math.sqrt(fan_in) / math.sqrt(3), rel=0.1)
    assert conv.bias.abs().max().item() <= 1 / math.sqrt(fan_in) + 1e-7 and conv.bias.abs().max().item() > 0
    linear = model.aggregator.frame_blocks[0].mlp.fc1
    assert linear.weight.std().item() == pytest.approx(model.config.initializer_range, rel=0.05)
    assert linear.bias.abs().max().item() == 0.0
    assert model.aggregator.frame_blocks[0].ls1.gamma.eq(0.01).all()
    assert model.aggregator.patch_embed.blocks[0].ls1.gamma.eq(1.0).all()
    # The dense heads' outputs vary at init (a normal(0.02) init of the convolutions made them ~constant).
    images = _batch_images(70, 98)
    with torch.no_grad():
        output = model(images)
        for module in model.modules():
            if isinstance(module, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
                module.weight.normal_(0.0, 0.02)
                module.bias is not None and module.bias.zero_()
        old_style = model(images)
    assert output.depth.std().item() > 1e-3 and output.world_points.std().item() > 3e-3
    assert output.depth.std().item() > 3 * old_style.depth.std().item()
    assert output.world_points.std().item() > 3 * old_style.world_points.std().item()
    # The training knobs of the init.
    tuned = StreamVGGTModel(preset_config("test", 42, layer_scale_init=0.1, special_token_init_std=0.02))
    assert tuned.aggregator.global_blocks[0].ls2.gamma.eq(0.1).all()
    assert tuned.camera_head.trunk[0].ls1.gamma.eq(0.1).all()
    assert tuned.aggregator.camera_token.std().item() == pytest.approx(0.02, rel=0.5)


def _batch_images(height, width, frames=2):
    sequence = make_sequence(frames, height, width, seed=3)
    return torch.from_numpy(sequence.images_float).permute(0, 3, 1, 2).unsqueeze(0)


def test_loading_a_checkpoint_is_unchanged_by_the_init(tmp_path) -> None:
    model = _model()
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.01)  # anything an init would not produce
    model.save_pretrained(tmp_path)
    loaded = StreamVGGTModel.from_pretrained(tmp_path)
    for (name, mine), (_, theirs) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(mine, theirs), name


# ---------------------------------------------------------------------------------------------- training modes


def test_gradient_checkpointing_gives_the_same_gradients() -> None:
    batch = _batch()
    reference = _model(loss_point_weight=1.0)
    reference.train()
    reference(batch["pixel_values"], labels=batch["labels"]).loss.backward()
    checkpointed = _model(loss_point_weight=1.0)
    assert checkpointed.supports_gradient_checkpointing
    checkpointed.activation_checkpointing_enable({"use_reentrant": False})
    assert checkpointed.aggregator.gradient_checkpointing
    checkpointed.train()
    calls = []
    original = checkpointed.aggregator._gradient_checkpointing_func
    checkpointed.aggregator._gradient_checkpointing_func = lambda *a, **k: calls.append(1) or original(*a, **k)
    loss = checkpointed(batch["pixel_values"], labels=batch["labels"]).loss
    loss.backward()
    assert len(calls) == 2 * checkpointed.config.depth  # every frame and global block is recomputed
    for (name, mine), (_, theirs) in zip(checkpointed.named_parameters(), reference.named_parameters()):
        if theirs.grad is not None:
            assert torch.allclose(mine.grad, theirs.grad, atol=1e-6, rtol=1e-4), name
    # Inference (no grad) and streaming never checkpoint.
    calls.clear()
    with torch.no_grad():
        checkpointed(batch["pixel_values"])
    assert calls == []


def test_camera_refinement_detaches_the_running_pose_like_the_reference() -> None:
    # VGGT's CameraHead detaches the previous estimate before adding the next delta ("no backprop through time"):
    # iteration k's output is detach(sum of deltas < k) + delta_k, so its loss trains only delta_k. The learned
    # empty pose tokens feed iteration 0 only, hence get no gradient from any later iteration's output.
    model = _model()
    head = model.camera_head
    with torch.no_grad():
        for parameter in head.parameters():
            parameter.add_(0.05 * torch.randn_like(parameter))
    tokens = torch.randn(2, 3, 2 * model.config.embed_dim)
    outputs = head(tokens, causal=True)
    assert len(outputs) == 2
    first = torch.autograd.grad(outputs[0].sum(), head.empty_pose_tokens, retain_graph=True)[0]
    assert first.abs().sum().item() > 1e-4  # the test can fail: iteration 0 does depend on the empty pose
    last = torch.autograd.grad(outputs[-1].sum(), head.empty_pose_tokens, allow_unused=True)[0]
    assert last is None or last.abs().sum().item() == 0.0
    # The forward values are unchanged by the detach (inference parity): the last output is the full sum.
    with torch.no_grad():
        again = head(tokens, causal=True)
    assert torch.equal(again[-1], outputs[-1].detach())


def test_bidirectional_and_causal_training_differ() -> None:
    batch = _batch()
    model = _model(causal=False)
    bidirectional = model(batch["pixel_values"], labels=batch["labels"]).loss
    causal = model(batch["pixel_values"], labels=batch["labels"], causal=True).loss
    assert torch.isfinite(bidirectional) and torch.isfinite(causal)
    assert not torch.allclose(bidirectional, causal)


def test_freeze_modules_by_name_and_glob() -> None:
    model = _model()
    frozen = freeze_modules(model, ["aggregator.patch_embed", "camera_head.trunk.*.mlp.*"])
    assert frozen and all(name.startswith(("aggregator.patch_embed.", "camera_head.trunk.")) for name in frozen)
    assert not model.aggregator.patch_embed.patch_embed.proj.weight.requires_grad
    assert not model.camera_head.trunk[0].mlp.fc1.weight.requires_grad
    assert model.camera_head.trunk[0].attn.qkv.weight.requires_grad
    batch = _batch()
    model(batch["pixel_values"], labels=batch["labels"]).loss.backward()
    assert model.aggregator.patch_embed.patch_embed.proj.weight.grad is None
    with pytest.raises(ValueError, match="matches no parameter"):
        freeze_modules(model, ["aggregator.patch_embedding"])


def test_distillation_from_a_tiny_bidirectional_teacher() -> None:
    teacher = _model(causal=False, seed=1, loss_point_weight=1.0)
    batch = _batch()
    labels = teacher_labels(teacher, batch["pixel_values"])
    assert set(labels) == {"depth", "extrinsics", "intrinsics", "weights", "world_points"}
    # Confidence weights are normalised to mean 1 per clip.
    assert torch.allclose(labels["weights"].flatten(1).mean(-1), torch.ones(2), atol=1e-5)
    # The teacher ran bidirectionally: its labels equal an offline forward.
    with torch.no_grad():
        offline = teacher(batch["pixel_values"], causal=False)
    assert torch.equal(labels["depth"], offline.depth[..., 0])

    student = _model(causal=True, seed=2, loss_point_weight=1.0)
    optimiser = torch.optim.AdamW(student.parameters(), lr=3e-3)
    losses = []
    for _ in range(8):
        loss = student(batch["pixel_values"], labels=labels).loss
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 0.1 * abs(losses[0]), losses
    assert all(not p.requires_grad or p.grad is None for p in teacher.parameters())


# ---------------------------------------------------------------------------------------------- renderer and data


def test_renderer_per_frame_motion_does_not_depend_on_clip_length() -> None:
    short = make_sequence(4, 14, 20, seed=5, path_frames=24)
    long = make_sequence(8, 14, 20, seed=5, path_frames=24)
    assert np.allclose(short.cam2world, long.cam2world[:4])
    # The default spans the whole path whatever the length: per-frame motion shrinks with longer clips.
    default_short, default_long = make_sequence(4, 14, 20, seed=5), make_sequence(8, 14, 20, seed=5)
    step = lambda s: np.linalg.norm(np.diff(s.cam2world[:, :3, 3], axis=0), axis=1).mean()  # noqa: E731
    assert step(default_short) > 1.8 * step(default_long)
    # A strided clip = every k-th frame of the contiguous path.
    strided = make_sequence(3, 14, 20, seed=5, path_frames=24, first_frame=1, frame_stride=2)
    assert np.allclose(strided.cam2world, long.cam2world[[1, 3, 5]])
    assert np.array_equal(strided.images[1], long.images[3])


def test_varied_scenes_are_deterministic_and_differ_from_classic() -> None:
    first = make_sequence(2, 14, 20, seed=9, scene_style="varied")
    again = make_sequence(2, 14, 20, seed=9, scene_style="varied")
    classic = make_sequence(2, 14, 20, seed=9)
    assert np.array_equal(first.images, again.images)
    assert not np.array_equal(first.images, classic.images)
    counts = {make_sequence(1, 8, 8, seed=s, scene_style="varied").scene["boxes_lo"].shape[0] for s in range(12)}
    assert len(counts) >= 3  # the number of boxes varies between rooms
    with pytest.raises(ValueError, match="scene_style"):
        make_sequence(2, 8, 8, scene_style="forest")
    with pytest.raises(ValueError, match="path_frames"):
        make_sequence(2, 8, 8, path_frames=0)


def test_synthetic_clips_collate_and_cache(tmp_path) -> None:
    dataset = SyntheticClipDataset(3, clip_frames=4, image_size=(28, 42), seed=10, stride_min=2, stride_max=2,
                                   cache_dir=tmp_path)
    item = dataset[1]
    assert item["pixel_values"].shape == (4, 3, 28, 42) and item["depth"].shape == (4, 28, 42)
    assert 0.0 <= item["pixel_values"].min() and item["pixel_values"].max() <= 1.0
    images, depths, intrinsics, cam2world = dataset.render(1)
    # Extrinsics are camera-from-world: the inverse of the renderer's poses.
    assert np.allclose(item["extrinsics"][0].numpy(), np.linalg.inv(cam2world[0])[:3], atol=1e-5)
    assert np.allclose(item["intrinsics"].numpy(), intrinsics, atol=1e-4)
    assert len(list(tmp_path.glob("*.npz"))) == 1  # rendered once, cached
    again = dataset[1]
    assert torch.equal(again["depth"], item["depth"])
    batch = collate_clips([dataset[0], dataset[1]])
    assert batch["pixel_values"].shape == (2, 4, 3, 28, 42)
    assert set(batch["labels"]) == {"depth", "extrinsics", "intrinsics", "valid_mask"}
    with pytest.raises(ValueError, match="share"):
        collate_clips([dataset[0], SyntheticClipDataset(1, clip_frames=2, image_size=(28, 42))[0]])


def test_augmentations_keep_the_geometry_consistent() -> None:
    plain = SyntheticClipDataset(1, clip_frames=2, image_size=(28, 56), seed=3)[0]
    settings = AugmentSettings(aspect_range=(1.0, 1.0), brightness=0.3, contrast=0.3, saturation=0.3)
    augmented = SyntheticClipDataset(1, clip_frames=2, image_size=(28, 56), seed=3, augment=settings)[0]
    # A square crop of a 2:1 image resized back doubles f_x and keeps f_y and the centred principal point.
    assert augmented["intrinsics"][0, 0, 0].item() == pytest.approx(2 * plain["intrinsics"][0, 0, 0].item())
    assert augmented["intrinsics"][0, 1, 1].item() == pytest.approx(plain["intrinsics"][0, 1, 1].item())
    assert augmented["intrinsics"][0, 0, 2].item() == pytest.approx(28.0)
    # The central GT column is unchanged by the symmetric crop.
    assert torch.allclose(augmented["depth"][:, :, 27:29].mean(), plain["depth"][:, :, 27:29].mean(), rtol=0.05)
    assert not torch.equal(augmented["pixel_values"], plain["pixel_values"])


def test_rgbd_clip_dataset_reads_an_evaluation_layout(tmp_path) -> None:
    from streamcache_vggt.eval.datasets import SevenScenesDataset

    sequence = make_sequence(6, 28, 42, seed=4)
    write_7scenes_layout(sequence, tmp_path, scene="chess", sequence_name="seq-01")
    source = SevenScenesDataset(tmp_path, stride=1, split="all")
    dataset = RGBDClipDataset(source, clip_frames=3, stride_min=1, stride_max=2, window_step=1)
    assert len(dataset) == (6 - 3 + 1) + (6 - 5 + 1)
    item = dataset[0]
    assert item["pixel_values"].shape[0] == 3
    data = source.load_sequence(source.sequence_names()[0])
    expected = np.linalg.inv(data.cam2world[0])[:3]
    assert np.allclose(item["extrinsics"][0].numpy(), expected, atol=1e-4)
    resized = RGBDClipDataset(source, clip_frames=3, image_size=(14, 21))[0]
    assert resized["depth"].shape == (3, 14, 21)
    assert resized["intrinsics"][0, 0, 0].item() == pytest.approx(data.intrinsics[0, 0, 0] * 21 / data.images.shape[2])


# ---------------------------------------------------------------------------------------------- Trainer


def test_trainer_runs_saves_resumes_and_reports(tmp_path) -> None:
    from streamcache_vggt.cli.main import main

    out = tmp_path / "run"
    common = ["train", "--out", str(out), "--preset", "test", "--image-size", "28", "42", "--clip-frames", "3",
              "--batch-size", "2", "--num-clips", "40", "--logging-steps", "1", "--save-steps", "2",
              "--eval-steps", "2", "--eval-seeds", "1", "--eval-frames", "4", "--workers", "0", "--no-progress",
              "--warmup-steps", "1", "--config-overrides", '{"loss_point_weight": 1.0}']
    assert main(common + ["--max-steps", "2"]) == 0
    assert (out / "checkpoint-2" / "model.safetensors").is_file()
    assert (out / "checkpoint-2" / "optimizer.pt").is_file()
    assert (out / "preprocessor_config.json").is_file()
    loaded = StreamVGGTModel.from_pretrained(out)
    assert loaded.config.causal and loaded.config.loss_point_weight == 1.0
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [row["step"] for row in rows if row.get("loss")][:2] == ["1", "2"]
    assert any(row.get("eval_abs_rel") for row in rows) and any(row.get("loss_camera") for row in rows)
    with Image.open(out / "loss_curve.png") as image:
        assert image.size == (720, 400)
    # Resume from checkpoint-2 and continue to step 3.
    assert main(common + ["--max-steps", "3", "--resume"]) == 0
    state = (out / "checkpoint-3" / "trainer_state.json").read_text()
    assert '"global_step": 3' in state


def test_time_budget_schedule_follows_the_clock_and_stops_with_a_checkpoint() -> None:
    from transformers import TrainerControl, TrainerState

    now = [100.0]
    budget = TimeBudget(10.0, warmup_steps=2, min_lr_rate=0.1, clock=lambda: now[0])
    assert [budget.lr_factor(0), budget.lr_factor(1)] == pytest.approx([1 / 3, 2 / 3])  # warm-up by steps
    budget.on_train_begin(None, None, None)
    assert budget.lr_factor(2) == pytest.approx(1.0)
    now[0] = 105.0  # half the budget: half-way down the cosine, whatever the step
    assert budget.lr_factor(3) == pytest.approx(0.1 + 0.9 * 0.5) == budget.lr_factor(3000)
    state, control = TrainerState(), TrainerControl()
    state.global_step = 7
    budget.on_step_end(None, state, control)
    assert not control.should_training_stop and budget.exhausted_at_step is None
    now[0] = 111.0
    assert budget.lr_factor(8) == pytest.approx(0.1)  # the floor, and no further
    budget.on_step_end(None, state, control)
    assert control.should_training_stop and control.should_save and budget.exhausted_at_step == 7
    with pytest.raises(ValueError, match="positive number of seconds"):
        TimeBudget(0.0)


def test_train_with_a_time_budget_stops_early_and_decays_the_learning_rate(tmp_path, capsys) -> None:
    from streamcache_vggt.cli.main import main

    out = tmp_path / "run"
    argv = ["train", "--out", str(out), "--preset", "test", "--image-size", "28", "42", "--clip-frames", "2",
            "--batch-size", "1", "--num-clips", "1000", "--logging-steps", "1", "--save-steps", "100000",
            "--eval-steps", "100000", "--eval-seeds", "1", "--eval-frames", "2", "--workers", "0", "--no-progress",
            "--warmup-steps", "1", "--lr", "1e-3", "--min-lr-rate", "0.05", "--max-steps", "100000",
            "--time-budget", "3"]
    assert main(argv) == 0
    checkpoints = sorted(out.glob("checkpoint-*"))
    assert len(checkpoints) == 1, checkpoints  # the budget's own save (save-steps is never reached)
    step = int(checkpoints[0].name.split("-")[1])
    assert 1 <= step < 100000 and (checkpoints[0] / "model.safetensors").is_file()
    assert f"stopped at step {step}" in capsys.readouterr().out
    rates = [float(row["learning_rate"]) for row in csv.DictReader((out / "metrics.csv").open())
             if row.get("learning_rate")]
    assert rates and rates[-1] < 0.5e-3  # the decay reached the second half of the cosine within the budget
    assert all(later <= earlier + 1e-12 for earlier, later in zip(rates[1:], rates[2:]))  # monotone after warm-up
    assert main(argv[:-1] + ["0"]) == 2
    assert capsys.readouterr().err.strip() == (
        "streamcache-vggt train: error: --time-budget must be a positive number of seconds, got 0.0")


def test_trainer_distillation_mode(tmp_path) -> None:
    from transformers import TrainingArguments

    teacher = _model(causal=False, seed=1)
    student = _model(causal=True, seed=2)
    dataset = SyntheticClipDataset(4, clip_frames=3, image_size=(28, 42))
    args = TrainingArguments(output_dir=str(tmp_path), max_steps=2, per_device_train_batch_size=2, report_to="none",
                             use_cpu=True, logging_steps=1, save_strategy="no", disable_tqdm=True,
                             remove_unused_columns=False)
    trainer = StreamVGGTTrainer(model=student, args=args, train_dataset=dataset, data_collator=collate_clips,
                                teacher=teacher, camera_lr_scale=2.0)
    trainer.train()
    losses = [entry["loss"] for entry in trainer.state.log_history if "loss" in entry]
    assert len(losses) == 2 and all(math.isfinite(value) for value in losses)
    camera_weight = student.camera_head.embed_pose.weight
    camera_groups = [g for g in trainer.optimizer.param_groups if any(p is camera_weight for p in g["params"])]
    assert camera_groups and all(g["initial_lr"] == pytest.approx(2 * args.learning_rate) for g in camera_groups)
    # The teacher is never updated.
    assert all(p.grad is None for p in teacher.parameters())


def test_report_writers(tmp_path) -> None:
    history = [{"step": 1, "loss": 2.0, "loss_camera": 0.5}, {"step": 2, "loss": -0.5, "eval_loss": 1.0},
               {"step": 3, "loss": 1.0, "loss_camera": 0.25}]
    path = write_metrics_csv(history, tmp_path / "m.csv")
    rows = list(csv.DictReader(path.open()))
    assert list(rows[0]) == ["step", "loss", "loss_camera", "eval_loss"]
    assert rows[1]["eval_loss"] == "1.0" and rows[1]["loss_camera"] == ""
    image_path = write_loss_curve(history, tmp_path / "c.png")
    with Image.open(image_path) as image:
        pixels = np.asarray(image)
    # The loss curve's colour is present (drawn), the background is white.
    assert (np.abs(pixels.astype(int) - [31, 119, 180]).sum(-1) < 10).sum() > 50


def test_dpt_frame_chunks_bound_memory_without_changing_outputs() -> None:
    batch = _batch(frames=5)
    whole = _model(dpt_frames_chunk_size=8)
    chunked = _model(dpt_frames_chunk_size=2)
    assert chunked.depth_head.settings.frames_chunk_size == 2
    with torch.no_grad():
        reference = whole(batch["pixel_values"])
        result = chunked(batch["pixel_values"])
    assert torch.allclose(reference.depth, result.depth, atol=1e-6)
    assert torch.allclose(reference.world_points, result.world_points, atol=1e-6)
    with pytest.raises(ValueError, match="dpt_frames_chunk_size"):
        preset_config("test", 42, dpt_frames_chunk_size=0)


# ---------------------------------------------------------------------------------- the train command's inputs

TRAIN_FAST = ["--preset", "test", "--image-size", "28", "42", "--clip-frames", "3", "--batch-size", "2",
              "--num-clips", "8", "--logging-steps", "1", "--eval-steps", "1", "--eval-seeds", "1", "--eval-frames",
              "2", "--workers", "0", "--no-progress", "--warmup-steps", "0"]


def _train_error(capsys, argv) -> str:
    from streamcache_vggt.cli.main import main

    assert main(["train", *argv]) == 2
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if "error" in line]
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


@pytest.mark.parametrize(
    "option, value, message",
    [
        ("--max-steps", "-5", "--max-steps must be >= 1, got -5"),
        ("--batch-size", "0", "--batch-size must be >= 1, got 0"),
        ("--lr", "-1e-3", "--lr must be > 0, got -0.001"),
        ("--lr", "nan", "--lr must be > 0, got nan"),
        ("--clip-frames", "0", "--clip-frames must be >= 1, got 0"),
        ("--workers", "-1", "--workers must be >= 0, got -1"),
        ("--min-lr-rate", "2", "--min-lr-rate must be <= 1, got 2.0"),
    ],
)
def test_train_refuses_numeric_options_out_of_range(tmp_path, capsys, option, value, message) -> None:
    out = tmp_path / "run"
    line = _train_error(capsys, ["--out", str(out), *TRAIN_FAST, f"{option}={value}"])
    assert line == f"streamcache-vggt train: error: {message}"
    assert not out.exists()


def test_train_refuses_a_negative_image_size(tmp_path, capsys) -> None:
    line = _train_error(capsys, ["--out", str(tmp_path / "run"), *TRAIN_FAST, "--image-size", "-14", "42"])
    assert "--image-size must be positive multiples of the patch size 14, got -14 42" in line


def test_train_refuses_unknown_config_overrides_naming_the_closest_field(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    argv = ["--out", str(out), *TRAIN_FAST, "--max-steps", "1", "--config-overrides", '{"loss_camera_weigt": 10}']
    line = _train_error(capsys, argv)
    assert "--config-overrides: unknown StreamVGGTConfig field 'loss_camera_weigt'" in line
    assert "did you mean 'loss_camera_weight'?" in line
    assert not out.exists()


@pytest.mark.parametrize(
    "extra, message",
    [(["--preset", "huge"], "Unknown model preset 'huge'"), (["--freeze", "no.such.module"], "matches no parameter")],
)
def test_a_refused_train_run_writes_nothing_into_out(tmp_path, capsys, extra, message) -> None:
    out = tmp_path / "run"
    out.mkdir()
    assert message in _train_error(capsys, ["--out", str(out), *TRAIN_FAST, "--max-steps", "1", *extra])
    assert list(out.iterdir()) == []  # no command.txt left behind


def test_train_refuses_an_out_with_checkpoints_unless_resume_or_overwrite(tmp_path, capsys) -> None:
    from streamcache_vggt.cli.main import main

    out = tmp_path / "run"
    (out / "checkpoint-7").mkdir(parents=True)
    (out / "checkpoint-7" / "trainer_state.json").write_text("{}")
    line = _train_error(capsys, ["--out", str(out), *TRAIN_FAST, "--max-steps", "1"])
    assert "already holds the checkpoints of a training run (checkpoint-7)" in line
    assert "--resume" in line and "--overwrite" in line
    assert sorted(path.name for path in out.iterdir()) == ["checkpoint-7"]
    # --overwrite starts over: the old checkpoints go, the new run's come.
    assert main(["train", "--out", str(out), *TRAIN_FAST, "--max-steps", "1", "--save-steps", "1", "--overwrite"]) == 0
    assert not (out / "checkpoint-7").exists() and (out / "checkpoint-1" / "model.safetensors").is_file()


def test_metrics_csv_columns_do_not_depend_on_the_order_keys_were_logged(tmp_path) -> None:
    from transformers import TrainerState

    state = TrainerState()
    state.log_history = [
        {"loss": 3.2, "grad_norm": 14.1, "learning_rate": 0.0, "loss_T": 0.01, "loss_R": 0.2, "epoch": 0.05, "step": 1},
        {"eval_loss": 3.7, "eval_abs_rel": 0.13, "epoch": 0.05, "step": 1},
        {"train_runtime": 1.5, "total_flos": 0.0, "train_loss": 3.0, "epoch": 0.1, "step": 2},
    ]
    first = write_metrics_csv(state.log_history, tmp_path / "first.csv").read_text().splitlines()[0]
    # A resumed run reads its history back from trainer_state.json, whose keys are sorted.
    state.save_to_json(str(tmp_path / "trainer_state.json"))
    resumed_history = TrainerState.load_from_json(str(tmp_path / "trainer_state.json")).log_history
    assert list(resumed_history[0]) != list(state.log_history[0])
    resumed = write_metrics_csv(resumed_history, tmp_path / "resumed.csv").read_text().splitlines()[0]
    assert resumed == first
    assert first.split(",") == ["step", "epoch", "loss", "loss_R", "loss_T", "grad_norm", "learning_rate", "eval_loss",
                                "eval_abs_rel", "total_flos", "train_loss", "train_runtime"]
