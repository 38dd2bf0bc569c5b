"""Train a StreamVGGT (causal) or VGGT (bidirectional) model with VGGT's losses on transformers' `Trainer`.

Data: synthetic rooms rendered on the fly (default), or clips of an RGB-D dataset in one of the evaluation
layouts (``--data 7scenes:ROOT`` ...). ``--distill-from MODEL`` trains against a frozen bidirectional teacher
instead of ground truth. Checkpoints (``checkpoint-N/``, `save_pretrained` folders plus optimiser state) go to
``--out``; ``--resume`` continues from the last one; the final model, ``metrics.csv`` and ``loss_curve.png`` are
written to ``--out`` at the end. Runs under ``accelerate launch`` / ``torchrun`` unchanged. See docs/training.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shlex
import shutil
import sys
from pathlib import Path

from .arguments import LazyHelp, add_threads_argument

HELP = "train a model (synthetic scenes or an RGB-D dataset; ground truth or distillation) on transformers' Trainer"

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder (checkpoints, final model, metrics.csv, curves)")
    model = parser.add_argument_group("model")
    model.add_argument("--preset", default="tiny", help="network size for training from scratch: tiny, small, test")
    model.add_argument("--init-from", help="start from this model (folder / Hub id / 'demo') instead of scratch")
    model.add_argument("--init-partial", action="store_true",
                       help="--init-from may lack weights of the network (they are initialised and named in a "
                       "warning); without it a checkpoint that does not fill the network is refused")
    mode = model.add_mutually_exclusive_group()
    mode.add_argument("--causal", dest="causal", action="store_true", default=True,
                      help="train StreamVGGT's frame-causal model (default)")
    mode.add_argument("--bidirectional", dest="causal", action="store_false", help="train offline VGGT")
    model.add_argument("--config-overrides", default="{}",
                       help="JSON object of StreamVGGTConfig fields, e.g. '{\"loss_camera_weight\": 10}'")
    model.add_argument("--freeze", action="append", default=[],
                       help="freeze parameters by module name or glob (repeatable), e.g. aggregator.patch_embed")
    model.add_argument("--distill-from", help="frozen bidirectional teacher model: distil instead of using GT")
    data = parser.add_argument_group("data")
    data.add_argument("--data", default="synthetic", help=LazyHelp("'synthetic' or LAYOUT:ROOT", _data_help))
    data.add_argument("--image-size", type=int, nargs=2, default=(70, 98), metavar=("H", "W"),
                      help="training image size (multiples of 14)")
    data.add_argument("--clip-frames", type=int, default=8, help="frames S per clip")
    data.add_argument("--num-clips", type=int, default=100_000, help="synthetic clips (each a new scene)")
    data.add_argument("--path-frames", type=int, default=24, help="synthetic: frames per reference camera path")
    data.add_argument("--stride", type=int, nargs=2, default=(1, 3), metavar=("MIN", "MAX"), help="frame strides")
    data.add_argument("--max-start", type=float, default=12.0, help="synthetic: largest random start on the path")
    data.add_argument("--scene-style", default="varied", help="synthetic rooms: varied or classic")
    data.add_argument("--aspect-range", type=float, nargs=2, metavar=("LO", "HI"),
                      help="random aspect-ratio crops (W/H), resized back")
    data.add_argument("--color-jitter", type=float, default=0.2, help="brightness / contrast / saturation jitter")
    data.add_argument("--cache-dir", help="synthetic: store rendered clips here and reuse them")
    data.add_argument("--eval-seeds", type=int, default=4, help="held-out synthetic sequences per evaluation")
    data.add_argument("--eval-frames", type=int, default=32, help="frames per held-out sequence")
    optim = parser.add_argument_group("optimisation")
    optim.add_argument("--max-steps", type=int, default=8000)
    optim.add_argument("--time-budget", type=float, metavar="SECONDS",
                       help="stop after this many seconds of training, with a checkpoint; the cosine decay then "
                       "follows the elapsed fraction of it (--max-steps stays an upper bound)")
    optim.add_argument("--batch-size", type=int, default=4)
    optim.add_argument("--grad-accum", type=int, default=1)
    optim.add_argument("--lr", type=float, default=1e-3)
    optim.add_argument("--camera-lr-scale", type=float, default=1.0, help="learning-rate multiplier of the camera head")
    optim.add_argument("--min-lr-rate", type=float, default=0.05, help="cosine schedule floor (fraction of --lr)")
    optim.add_argument("--warmup-steps", type=int, default=200)
    optim.add_argument("--weight-decay", type=float, default=0.05)
    optim.add_argument("--max-grad-norm", type=float, default=1.0)
    optim.add_argument("--gradient-checkpointing", action="store_true", help="recompute aggregator blocks")
    precision = optim.add_mutually_exclusive_group()
    precision.add_argument("--bf16", action="store_true", help="bf16 autocast (heads stay fp32)")
    precision.add_argument("--fp16", action="store_true", help="fp16 autocast with loss scaling (GPU)")
    run = parser.add_argument_group("run")
    run.add_argument("--seed", type=int, default=0, help="seed of the initialisation and the data order")
    data.add_argument("--data-seed", type=int, default=0, help="synthetic: seed of the first training scene")
    run.add_argument("--workers", type=int, default=1, help="data-loader worker processes (render in parallel)")
    run.add_argument("--logging-steps", type=int, default=25)
    run.add_argument("--save-steps", type=int, default=500)
    run.add_argument("--eval-steps", type=int, default=500)
    run.add_argument("--save-total-limit", type=int, help="keep at most this many checkpoints")
    reuse = run.add_mutually_exclusive_group()
    reuse.add_argument("--resume", action="store_true", help="resume from the last checkpoint in --out")
    reuse.add_argument("--overwrite", action="store_true",
                       help="start over in an --out that holds checkpoints (they are deleted once the options are "
                       "checked)")
    run.add_argument("--device", help="cpu, cuda, ... (default: what accelerate picks)")
    add_threads_argument(run)
    run.add_argument("--no-progress", action="store_true", help="no progress bar")


def _parse_overrides(text: str) -> dict:
    from streamcache_vggt.hub.conversion import check_config_field_names

    try:
        overrides = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"--config-overrides must be a JSON object, got {text!r} ({error})") from None
    if not isinstance(overrides, dict):
        raise ValueError(f"--config-overrides must be a JSON object, got {text!r}")
    check_config_field_names(overrides, "--config-overrides")  # a typo is an error naming the closest field
    return overrides


#: ``(option, lowest value, whether the lowest is allowed)`` of the numeric options; upper bounds are checked below.
_LOWER_BOUNDS = (
    ("max_steps", 1, True), ("batch_size", 1, True), ("grad_accum", 1, True), ("clip_frames", 1, True),
    ("num_clips", 1, True), ("path_frames", 1, True), ("eval_frames", 1, True), ("logging_steps", 1, True),
    ("save_steps", 1, True), ("eval_steps", 1, True), ("save_total_limit", 1, True), ("workers", 0, True),
    ("warmup_steps", 0, True), ("eval_seeds", 0, True), ("lr", 0, False), ("camera_lr_scale", 0, True),
    ("min_lr_rate", 0, True), ("weight_decay", 0, True), ("max_grad_norm", 0, False), ("color_jitter", 0, True),
    ("max_start", 0, True),
)


def check_options(args: argparse.Namespace) -> None:
    """Every numeric option in its range (one `ValueError` naming the first that is not), before anything runs."""
    for name, lowest, inclusive in _LOWER_BOUNDS:
        value = getattr(args, name)
        if value is None:
            continue
        flag = "--" + name.replace("_", "-")
        if not math.isfinite(value) or value < lowest or (value == lowest and not inclusive):
            raise ValueError(f"{flag} must be {'>=' if inclusive else '>'} {lowest}, got {value}")
    for name, highest in (("min_lr_rate", 1), ("color_jitter", 1)):
        if getattr(args, name) > highest:
            raise ValueError(f"--{name.replace('_', '-')} must be <= {highest}, got {getattr(args, name)}")
    height, width = args.image_size
    if height < 14 or width < 14 or height % 14 or width % 14:
        raise ValueError(f"--image-size must be positive multiples of the patch size 14, got {height} {width}")
    low, high = args.stride
    if not 1 <= low <= high:
        raise ValueError(f"--stride must be 1 <= MIN <= MAX, got {low} {high}")
    if args.aspect_range is not None:
        low, high = args.aspect_range
        if not (math.isfinite(low) and math.isfinite(high) and 0 < low <= high):
            raise ValueError(f"--aspect-range must be 0 < LO <= HI, got {low} {high}")
    if args.init_partial and not args.init_from:
        raise ValueError("--init-partial applies to --init-from only")


def check_out_folder(args: argparse.Namespace) -> Path:
    """``--out`` writable, and not holding a run's checkpoints unless ``--resume`` or ``--overwrite`` says what to do
    with them (as ``reconstruct`` refuses to replace a previous run silently)."""
    from .arguments import check_output_folder

    out = check_output_folder(args.out, "--out")
    checkpoints = _checkpoints(out)
    if checkpoints and not (args.resume or args.overwrite):
        names = ", ".join(path.name for path in checkpoints[:3]) + (", ..." if len(checkpoints) > 3 else "")
        raise ValueError(
            f"--out {str(out)!r} already holds the checkpoints of a training run ({names}); pass --resume to continue "
            "it, --overwrite to start over (deletes them), or choose another folder"
        )
    return out


def _data_help() -> str:
    from streamcache_vggt.eval.registry import training_datasets

    return f"'synthetic' or LAYOUT:ROOT with LAYOUT in {', '.join(training_datasets())}"


def rgbd_source(spec: str):
    """The evaluation loader for ``LAYOUT:ROOT`` with its `training_options` (every frame of every sequence, not the
    protocol's sparse evaluation sampling), looked up in the one dataset table (`eval.registry.DATASETS`). KITTI
    depth has no poses: use it for distillation only."""
    from streamcache_vggt.eval.registry import training_datasets

    layout, _, root = spec.partition(":")
    classes = training_datasets()
    if layout not in classes or not root:
        raise ValueError(f"--data must be 'synthetic' or LAYOUT:ROOT with LAYOUT in {sorted(classes)}, got {spec!r}")
    cls = classes[layout]
    return cls(root, **(cls.training_options or {}))


def build_datasets(args):
    from streamcache_vggt.training import HELD_OUT_SEED_BASE, AugmentSettings, RGBDClipDataset, SyntheticClipDataset

    jitter = args.color_jitter
    augment = AugmentSettings(
        aspect_range=tuple(args.aspect_range) if args.aspect_range else None,
        brightness=jitter, contrast=jitter, saturation=jitter,
    )
    height, width = args.image_size
    common = dict(
        clip_frames=args.clip_frames, image_size=(height, width), path_frames=args.path_frames,
        stride_min=args.stride[0], stride_max=args.stride[1], max_start=args.max_start, scene_style=args.scene_style,
    )
    if args.data == "synthetic":
        if args.num_clips >= HELD_OUT_SEED_BASE:
            raise ValueError(f"--num-clips must stay below {HELD_OUT_SEED_BASE} (held-out seeds start there)")
        train = SyntheticClipDataset(args.num_clips, seed=args.data_seed, augment=augment, cache_dir=args.cache_dir,
                                     **common)
    else:
        source = rgbd_source(args.data)
        train = RGBDClipDataset(source, clip_frames=args.clip_frames, image_size=(height, width),
                                stride_min=args.stride[0], stride_max=args.stride[1], augment=augment, seed=args.seed,
                                require_poses=not args.distill_from)
    # Held-out clips for the eval loss: seeds far above the training range.
    evaluation = SyntheticClipDataset(16, seed=HELD_OUT_SEED_BASE + 500_000, **common)
    return train, evaluation


def build_model(args):
    from streamcache_vggt import StreamVGGTModel
    from streamcache_vggt.training import preset_config

    overrides = _parse_overrides(args.config_overrides)
    if args.init_from:
        from streamcache_vggt.hub.loading import load_model

        model = load_model(args.init_from, strict=not args.init_partial)
        for key, value in {**overrides, "causal": args.causal}.items():
            setattr(model.config, key, value)  # the names were checked by _parse_overrides
        return model
    height, width = args.image_size
    config = preset_config(args.preset, width, causal=args.causal, **overrides)
    return StreamVGGTModel(config)


def run(args: argparse.Namespace) -> int:
    import torch
    from transformers import TrainingArguments, set_seed

    from streamcache_vggt import StreamVGGTImageProcessor
    from streamcache_vggt.training import (
        HELD_OUT_SEED_BASE,
        SequenceSpec,
        StreamVGGTTrainer,
        TrainingReportCallback,
        collate_clips,
        freeze_modules,
        held_out_sequences,
    )

    # Check every input before anything is written to --out (a refused run leaves no trace there).
    check_options(args)
    height, width = args.image_size
    if args.time_budget is not None and not args.time_budget > 0:
        raise ValueError(f"--time-budget must be a positive number of seconds, got {args.time_budget}")
    out = check_out_folder(args)
    set_seed(args.seed)
    model = build_model(args)
    frozen = freeze_modules(model, args.freeze) if args.freeze else []
    teacher = None
    if args.distill_from:
        from streamcache_vggt.hub.loading import load_model

        teacher = load_model(args.distill_from)
        teacher.config.causal = False
    train_dataset, eval_dataset = build_datasets(args)
    spec = SequenceSpec(num_frames=args.eval_frames, height=height, width=width, path_frames=args.path_frames,
                        scene_style=args.scene_style)
    eval_sequences = held_out_sequences(range(HELD_OUT_SEED_BASE, HELD_OUT_SEED_BASE + args.eval_seeds), spec)
    processor = StreamVGGTImageProcessor.from_model_config(model.config)
    use_cpu = args.device == "cpu" or (args.device is None and not torch.cuda.is_available())
    training_args = _training_arguments(TrainingArguments, args, out, use_cpu)
    out.mkdir(parents=True, exist_ok=True)
    if args.overwrite:
        for checkpoint in _checkpoints(out):
            shutil.rmtree(checkpoint)
    command = "streamcache-vggt train " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    with (out / "command.txt").open("a") as handle:
        handle.write(command + "\n")
    trainer = StreamVGGTTrainer(
        model=model,
        args=training_args,
        train_dataset=train_dataset,
        eval_dataset=eval_dataset,
        data_collator=collate_clips,
        processing_class=processor,
        callbacks=[TrainingReportCallback()],
        teacher=teacher,
        eval_sequences=eval_sequences,
        camera_lr_scale=args.camera_lr_scale,
        time_budget_s=args.time_budget,
    )
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    print(f"training {trainable:,} parameters ({len(frozen)} frozen tensors), causal={model.config.causal}, "
          f"distillation={'yes' if teacher is not None else 'no'}; {command}", flush=True)
    trainer.train(resume_from_checkpoint=True if args.resume and _has_checkpoint(out) else None)
    if trainer.time_budget is not None and trainer.time_budget.exhausted_at_step is not None:
        print(f"time budget of {args.time_budget:g} s spent: stopped at step {trainer.state.global_step}", flush=True)
    trainer.save_model(str(out))
    final = trainer.evaluate()
    (out / "final_eval.json").write_text(json.dumps(final, indent=2))
    TrainingReportCallback()._write(training_args, trainer.state)
    print(f"wrote {out} (step {trainer.state.global_step}); metrics.csv, loss_curve.png", flush=True)
    return 0


def _checkpoints(folder: Path) -> list[Path]:
    """The Trainer's ``checkpoint-N`` folders in ``folder``, by step."""
    found = [path for path in folder.glob("checkpoint-*") if path.is_dir() and path.name[11:].isdigit()]
    return sorted(found, key=lambda path: int(path.name[11:]))


def _has_checkpoint(folder: Path) -> bool:
    return bool(_checkpoints(folder))


def _training_arguments(cls, args, out: Path, use_cpu: bool):
    return cls(
        output_dir=str(out),
        max_steps=args.max_steps,
        per_device_train_batch_size=args.batch_size,
        per_device_eval_batch_size=args.batch_size,
        gradient_accumulation_steps=args.grad_accum,
        learning_rate=args.lr,
        weight_decay=args.weight_decay,
        adam_beta1=0.9,
        adam_beta2=0.95,
        max_grad_norm=args.max_grad_norm,
        lr_scheduler_type="cosine_with_min_lr",
        lr_scheduler_kwargs={"min_lr_rate": args.min_lr_rate},
        warmup_steps=args.warmup_steps,
        logging_steps=args.logging_steps,
        save_strategy="steps",
        save_steps=args.save_steps,
        save_total_limit=args.save_total_limit,
        eval_strategy="steps",
        eval_steps=args.eval_steps,
        dataloader_num_workers=args.workers,
        dataloader_persistent_workers=args.workers > 0,
        dataloader_prefetch_factor=4 if args.workers > 0 else None,
        **_checkpointing_arguments(cls, args.gradient_checkpointing),
        bf16=args.bf16,
        fp16=args.fp16,
        use_cpu=use_cpu,
        seed=args.seed,
        report_to="none",
        disable_tqdm=args.no_progress,
        remove_unused_columns=False,
    )


def _checkpointing_arguments(cls, enabled: bool) -> dict:
    """Non-reentrant activation checkpointing, under the argument name this transformers version uses."""
    if not enabled:
        return {}
    fields = getattr(cls, "__dataclass_fields__", {})
    name = "activation_checkpointing" if "activation_checkpointing" in fields else "gradient_checkpointing"
    return {name: True, f"{name}_kwargs": {"use_reentrant": False}}
