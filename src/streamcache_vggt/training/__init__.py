"""Training StreamVGGT / VGGT models: clip datasets, VGGT's losses on transformers' `Trainer`, distillation.

Not part of the hub core (the flat modules never import it). The losses themselves live in the core
(`loss_vggt.py`, used by `StreamVGGTModel.forward(labels=...)`). See `docs/training.md`.
"""

from .data import AugmentSettings, RGBDClipDataset, SyntheticClipDataset, augment_clip, collate_clips
from .evaluation import HELD_OUT_SEED_BASE, SequenceSpec, evaluate_model, held_out_sequences
from .recipes import MODEL_PRESETS, preset_config
from .trainer import StreamVGGTTrainer, TimeBudget, TrainingReportCallback, freeze_modules, teacher_labels

__all__ = [
    "HELD_OUT_SEED_BASE",
    "MODEL_PRESETS",
    "AugmentSettings",
    "RGBDClipDataset",
    "SequenceSpec",
    "StreamVGGTTrainer",
    "SyntheticClipDataset",
    "TimeBudget",
    "TrainingReportCallback",
    "augment_clip",
    "collate_clips",
    "evaluate_model",
    "freeze_modules",
    "held_out_sequences",
    "preset_config",
    "teacher_labels",
]
