"""Training on transformers' `Trainer`: VGGT's losses, distillation, held-out evaluation, curves and CSV.

`StreamVGGTTrainer` is a `transformers.Trainer` (so one script runs on CPU, one GPU or many with ``accelerate
launch`` / ``torchrun``, with checkpoints, resume, mixed precision and gradient checkpointing from
`TrainingArguments`) that adds:

- a separate learning-rate multiplier for the camera head (``camera_lr_scale``) and no weight decay on biases,
  norms, LayerScale and the special tokens;
- **distillation** (``teacher=``): a frozen `StreamVGGTModel` (run bidirectionally) labels each batch; the
  student (usually causal) learns the teacher's depth, points and cameras, each pixel weighted by the teacher's
  depth confidence (normalised to mean 1 per clip) — no ground truth needed;
- the loss components (``loss_camera``, ``loss_conf_depth``, ...) averaged over each logging window;
- evaluation on held-out synthetic sequences (`training.evaluation`: depth AbsRel / δ, ATE, RPE, and the same
  for scene-blind baselines) plus the mean loss of held-out clips;
- ``metrics.csv`` and ``loss_curve.png`` in the output folder at every save and at the end;
- an optional wall-time budget (``time_budget_s``, `TimeBudget`): training stops, with a checkpoint, once the budget
  is spent, and the cosine learning-rate decay follows the elapsed fraction of the budget instead of the step count.
"""

from __future__ import annotations

import csv
import fnmatch
import logging
import math
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from transformers import Trainer, TrainerCallback

from .evaluation import evaluate_model

logger = logging.getLogger(__name__)

__all__ = [
    "StreamVGGTTrainer",
    "TimeBudget",
    "TrainingReportCallback",
    "freeze_modules",
    "teacher_labels",
    "write_loss_curve",
    "write_metrics_csv",
]

NO_DECAY_NAMES = ("camera_token", "register_token", "register_tokens", "cls_token", "pos_embed", "gamma",
                  "empty_pose_tokens", "mask_token")


def freeze_modules(model: torch.nn.Module, patterns) -> list[str]:
    """Set ``requires_grad=False`` on parameters whose name matches any glob in ``patterns`` (e.g.
    ``"aggregator.patch_embed.*"``) or starts with one followed by a dot (a module name). Returns the frozen names.

    Raises `ValueError` when a pattern matches nothing (a typo would otherwise silently train everything).
    """
    frozen = []
    for pattern in patterns:
        matched = [
            name
            for name, _ in model.named_parameters()
            if fnmatch.fnmatchcase(name, pattern) or name.startswith(pattern.rstrip(".") + ".")
        ]
        if not matched:
            raise ValueError(f"--freeze pattern {pattern!r} matches no parameter (names look like 'aggregator.…')")
        frozen.extend(matched)
    frozen_set = set(frozen)
    for name, parameter in model.named_parameters():
        if name in frozen_set:
            parameter.requires_grad_(False)
    return sorted(frozen_set)


@torch.no_grad()
def teacher_labels(teacher, pixel_values: torch.Tensor) -> dict[str, torch.Tensor]:
    """Labels from a frozen teacher's bidirectional prediction (distillation targets, see the module docstring)."""
    was_training = teacher.training
    teacher.eval()
    try:
        output = teacher(pixel_values, causal=False)
    finally:
        teacher.train(was_training)
    if output.depth is None or output.extrinsics is None:
        raise ValueError("The distillation teacher needs a camera head and a depth head")
    conf = output.depth_conf.float()
    weights = conf / conf.flatten(1).mean(-1).clamp(min=1e-6).view(-1, 1, 1, 1)
    labels = {
        "depth": output.depth[..., 0].float(),
        "extrinsics": output.extrinsics.float(),
        "intrinsics": output.intrinsics.float(),
        "weights": weights,
    }
    if output.world_points is not None:
        labels["world_points"] = output.world_points.float()
    return labels


class StreamVGGTTrainer(Trainer):
    """`transformers.Trainer` for `StreamVGGTModel` (see the module docstring).

    Extra arguments:
        teacher: a frozen `StreamVGGTModel` for distillation (``None`` = train on the batch's labels).
        eval_sequences: held-out `SyntheticSequence` s evaluated at every evaluation.
        eval_streaming: evaluate those by streaming with the model's cache (else one frame-causal batch forward).
        camera_lr_scale: learning-rate multiplier of the camera head's parameters.
        time_budget_s: wall-time budget of the training loop in seconds (`TimeBudget`); ``None`` = steps only.
    """

    def __init__(self, *args, teacher=None, eval_sequences=None, eval_streaming: bool = False,
                 camera_lr_scale: float = 1.0, time_budget_s: float | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.time_budget: TimeBudget | None = None
        if time_budget_s is not None:
            lr_kwargs = self.args.lr_scheduler_kwargs if isinstance(self.args.lr_scheduler_kwargs, dict) else {}
            self.time_budget = TimeBudget(time_budget_s, min_lr_rate=float(lr_kwargs.get("min_lr_rate", 0.0)))
            self.add_callback(self.time_budget)
        self.teacher = teacher
        if teacher is not None:
            teacher.requires_grad_(False)
            teacher.to(self.args.device)
        self.eval_sequences = list(eval_sequences or [])
        self.eval_streaming = eval_streaming
        self.camera_lr_scale = float(camera_lr_scale)
        self._component_sums: dict[str, float] = defaultdict(float)
        self._component_count = 0

    # -------------------------------------------------------------------------------------------- optimisation

    def create_optimizer(self, model=None):
        if self.optimizer is not None:
            return self.optimizer
        opt_model = self.model if model is None else model
        decay = set(self.get_decay_parameter_names(opt_model))
        groups: dict[tuple[float, float], list[torch.nn.Parameter]] = defaultdict(list)
        for name, parameter in opt_model.named_parameters():
            if not parameter.requires_grad:
                continue
            no_decay = name not in decay or name.rsplit(".", 1)[-1] in NO_DECAY_NAMES
            weight_decay = 0.0 if no_decay else self.args.weight_decay
            lr = self.args.learning_rate * (self.camera_lr_scale if name.startswith("camera_head.") else 1.0)
            groups[(weight_decay, lr)].append(parameter)
        parameter_groups = [{"params": params, "weight_decay": wd, "lr": lr} for (wd, lr), params in groups.items()]
        optimizer_cls, optimizer_kwargs = self.get_optimizer_cls_and_kwargs(self.args, opt_model)
        self.optimizer = optimizer_cls(parameter_groups, **optimizer_kwargs)
        return self.optimizer

    def create_scheduler(self, num_training_steps: int, optimizer=None):
        if self.time_budget is None or self.lr_scheduler is not None:
            return super().create_scheduler(num_training_steps, optimizer)
        optimizer = optimizer if optimizer is not None else self.optimizer
        assert optimizer is not None, "create_optimizer runs first"
        self.time_budget.warmup_steps = self.args.get_warmup_steps(num_training_steps)  # a count or a ratio
        self.lr_scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, self.time_budget.lr_factor)
        return self.lr_scheduler

    def compute_loss(self, model, inputs, return_outputs: bool = False, num_items_in_batch=None):
        if self.teacher is not None:
            inputs = {"pixel_values": inputs["pixel_values"],
                      "labels": teacher_labels(self.teacher, inputs["pixel_values"])}
        outputs = model(**inputs)
        if model.training and outputs.loss_dict is not None:
            for key, value in outputs.loss_dict.items():
                self._component_sums[key] += float(value)
            self._component_count += 1
        return (outputs.loss, outputs) if return_outputs else outputs.loss

    def log(self, logs: dict[str, float], *args, **kwargs) -> None:
        if "loss" in logs and self._component_count:
            for key, total in self._component_sums.items():
                logs[key] = round(total / self._component_count, 6)
            self._component_sums.clear()
            self._component_count = 0
        super().log(logs, *args, **kwargs)

    # -------------------------------------------------------------------------------------------- evaluation

    def evaluate(self, eval_dataset=None, ignore_keys=None, metric_key_prefix: str = "eval") -> dict[str, float]:
        """Mean loss over the held-out clips and the held-out sequence metrics (model, baseline, ratios)."""
        metrics: dict[str, float] = {}
        dataset = eval_dataset if eval_dataset is not None else self.eval_dataset
        model = self.model
        assert model is not None
        was_training = model.training
        model.eval()
        try:
            if dataset is not None:
                losses = []
                with torch.no_grad():
                    for batch in self.get_eval_dataloader(dataset):  # type: ignore[arg-type]
                        batch = self._prepare_inputs(batch)
                        with self.compute_loss_context_manager():
                            losses.append(float(self.compute_loss(model, batch)))
                metrics[f"{metric_key_prefix}_loss"] = sum(losses) / max(len(losses), 1)
            if self.eval_sequences:
                result = evaluate_model(model, self.eval_sequences, streaming=self.eval_streaming)
                for key, value in result["mean"].items():
                    metrics[f"{metric_key_prefix}_{key}"] = value
                for key, value in result["ratio"].items():
                    metrics[f"{metric_key_prefix}_{key}_ratio"] = value
        finally:
            model.train(was_training)
        self.log(metrics)
        self.control = self.callback_handler.on_evaluate(self.args, self.state, self.control, metrics)
        return metrics


# ------------------------------------------------------------------------------------------------ reports


def _column_rank(key: str) -> tuple[int, str]:
    """Where a log key goes in ``metrics.csv``: step, epoch, the training loss and its components, the optimiser's
    numbers, the evaluation, the rest; by name within a group. Fixed by the names alone, because a resumed run's
    history comes back from ``trainer_state.json`` with its keys in another order than they were logged."""
    groups = (("step",), ("epoch",), ("loss",), ("loss_",), ("grad_norm", "learning_rate"), ("eval_loss",), ("eval_",))
    for rank, names in enumerate(groups):
        if key in names or any(name.endswith("_") and key.startswith(name) for name in names):
            return rank, key
    return len(groups), key


def write_metrics_csv(log_history: list[dict[str, Any]], path: str | Path) -> Path:
    """One row per log entry of ``Trainer.state.log_history``; the columns are the union of the keys in a fixed
    order (`_column_rank`: step first), the same for a run and its resumed continuation."""
    path = Path(path)
    ordered = sorted({key for entry in log_history for key in entry} | {"step"}, key=_column_rank)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=ordered)
        writer.writeheader()
        for entry in log_history:
            writer.writerow({key: entry.get(key, "") for key in ordered})
    return path


_CURVES = (("loss", (31, 119, 180)), ("loss_camera", (214, 39, 40)), ("loss_conf_depth", (44, 160, 44)),
           ("eval_loss", (148, 103, 189)))


def write_loss_curve(log_history: list[dict[str, Any]], path: str | Path, size: tuple[int, int] = (720, 400)) -> Path:
    """A PNG of the training curves (loss, camera, depth, eval loss) against the step, drawn with Pillow.

    The y axis is symmetric-log scaled (``sign(y) * log10(1 + |y|)``), since the confidence-aware losses can be
    negative; each curve's colour is named in the legend.
    """
    from PIL import Image, ImageDraw

    width, height = size
    margin_left, margin_right, margin_top, margin_bottom = 60, 20, 20, 40
    image = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(image)
    series = {}
    for key, _ in _CURVES:
        points = [(entry["step"], float(entry[key])) for entry in log_history
                  if key in entry and "step" in entry and math.isfinite(float(entry[key]))]
        if points:
            series[key] = points
    if not series:
        draw.text((margin_left, height // 2), "no losses logged yet", fill="black")
        image.save(path)
        return Path(path)

    def transform(value: float) -> float:
        return math.copysign(math.log10(1 + abs(value)), value)

    steps = [step for points in series.values() for step, _ in points]
    values = [transform(value) for points in series.values() for _, value in points]
    x0, x1 = min(steps), max(max(steps), min(steps) + 1)
    y0, y1 = min(values), max(max(values), min(values) + 1e-6)

    def to_pixel(step: float, value: float) -> tuple[float, float]:
        x = margin_left + (step - x0) / (x1 - x0) * (width - margin_left - margin_right)
        y = height - margin_bottom - (transform(value) - y0) / (y1 - y0) * (height - margin_top - margin_bottom)
        return x, y

    draw.rectangle([margin_left, margin_top, width - margin_right, height - margin_bottom], outline="black")
    for fraction in (0.0, 0.5, 1.0):
        level = y0 + fraction * (y1 - y0)
        raw = math.copysign(10 ** abs(level) - 1, level)
        y = height - margin_bottom - fraction * (height - margin_top - margin_bottom)
        draw.text((4, y - 6), f"{raw:.3g}", fill="black")
        step = x0 + fraction * (x1 - x0)
        x = margin_left + fraction * (width - margin_left - margin_right)
        draw.text((x - 10, height - margin_bottom + 6), f"{step:.0f}", fill="black")
    draw.text((width // 2 - 20, height - 16), "step", fill="black")
    for index, (key, colour) in enumerate(_CURVES):
        if key not in series:
            continue
        pixels = [to_pixel(step, value) for step, value in series[key]]
        if len(pixels) > 1:
            draw.line(pixels, fill=colour, width=2)
        else:
            x, y = pixels[0]
            draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=colour)
        draw.text((margin_left + 8, margin_top + 4 + 14 * index), key, fill=colour)
    image.save(path)
    return Path(path)


class TimeBudget(TrainerCallback):
    """A wall-time budget for `Trainer.train`: once ``seconds`` have passed since training began, the step that
    ends saves a checkpoint and stops training (``--max-steps`` stays an upper bound).

    `lr_factor` is the matching schedule: linear warm-up over ``warmup_steps`` steps, then a cosine from 1 down to
    ``min_lr_rate`` over the *elapsed fraction of the budget* — with a fixed time rather than a fixed step count, the
    learning rate still ends at its floor however fast the machine turns out to be. The clock starts at the first
    use (the scheduler's creation) and again at ``on_train_begin``; a resumed run gets a fresh budget.
    """

    def __init__(self, seconds: float, warmup_steps: int = 0, min_lr_rate: float = 0.0,
                 clock: Callable[[], float] = time.monotonic):
        if not seconds > 0:
            raise ValueError(f"the training time budget must be a positive number of seconds, got {seconds}")
        self.seconds = float(seconds)
        self.warmup_steps = int(warmup_steps)
        self.min_lr_rate = float(min_lr_rate)
        self.clock = clock
        self.started: float | None = None
        self.exhausted_at_step: int | None = None

    def elapsed_fraction(self) -> float:
        if self.started is None:
            self.started = self.clock()
        return min(1.0, max(0.0, (self.clock() - self.started) / self.seconds))

    def lr_factor(self, step: int) -> float:
        if step < self.warmup_steps:
            return (step + 1) / (self.warmup_steps + 1)
        cosine = 0.5 * (1.0 + math.cos(math.pi * self.elapsed_fraction()))
        return self.min_lr_rate + (1.0 - self.min_lr_rate) * cosine

    def on_train_begin(self, args, state, control, **kwargs):
        self.started = self.clock()

    def on_step_end(self, args, state, control, **kwargs):
        if self.elapsed_fraction() >= 1.0 and not control.should_training_stop:
            logger.info("training time budget of %.0f s spent at step %d: saving and stopping",
                        self.seconds, state.global_step)
            self.exhausted_at_step = state.global_step
            control.should_training_stop = True
            control.should_save = True
        return control


class TrainingReportCallback(TrainerCallback):
    """Writes ``metrics.csv`` and ``loss_curve.png`` into the output folder at every save and at the end."""

    def _write(self, args, state) -> None:
        if not state.is_world_process_zero:
            return
        folder = Path(args.output_dir)
        folder.mkdir(parents=True, exist_ok=True)
        write_metrics_csv(state.log_history, folder / "metrics.csv")
        write_loss_curve(state.log_history, folder / "loss_curve.png")

    def on_save(self, args, state, control, **kwargs):
        self._write(args, state)

    def on_train_end(self, args, state, control, **kwargs):
        self._write(args, state)
