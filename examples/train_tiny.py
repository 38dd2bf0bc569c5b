"""Train a tiny causal StreamVGGT for a few steps on synthetic rooms, through the Python route of docs/training.md.

    python examples/train_tiny.py --out runs/example --steps 20

Everything runs offline on a CPU in well under a minute: a `training.preset_config` model (``--preset test``: a
few thousand parameters; ``tiny`` is the demo model's size), `SyntheticClipDataset` clips rendered on the fly,
`transformers.TrainingArguments` and `StreamVGGTTrainer` (VGGT's losses from ``forward(labels=...)``). It prints the
loss on a fixed held-out batch before and after training and saves the model with ``save_pretrained``, so the
folder loads with ``StreamVGGTModel.from_pretrained`` or ``--model`` in the CLI. For real training use the
``streamcache-vggt train`` command (same trainer, plus held-out evaluation, curves and resume).
"""

from __future__ import annotations

import argparse
import time

import torch
from transformers import TrainingArguments

from streamcache_vggt import StreamVGGTModel
from streamcache_vggt.training import StreamVGGTTrainer, SyntheticClipDataset, collate_clips, preset_config


@torch.no_grad()
def held_out_loss(model: StreamVGGTModel, batch: dict) -> float:
    model.eval()
    loss = model(batch["pixel_values"], labels=batch["labels"]).loss.item()
    model.train()
    return loss


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="output folder (the trained model is saved here)")
    parser.add_argument("--preset", default="test", help="network size: test (seconds), tiny (the demo model's)")
    parser.add_argument("--steps", type=int, default=20, help="optimiser steps")
    parser.add_argument("--image-size", type=int, nargs=2, default=(28, 42), metavar=("H", "W"),
                        help="multiples of the patch size 14")
    parser.add_argument("--clip-frames", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    height, width = args.image_size
    torch.manual_seed(args.seed)
    model = StreamVGGTModel(preset_config(args.preset, image_width=width, causal=True, loss_camera_weight=10.0))
    train = SyntheticClipDataset(10_000, clip_frames=args.clip_frames, image_size=(height, width), path_frames=40)
    # A fixed batch of scenes the training never sees (training seeds are 0 .. 9,999).
    held_out = SyntheticClipDataset(args.batch_size, clip_frames=args.clip_frames, image_size=(height, width),
                                    path_frames=40, seed=500_000)
    batch = collate_clips([held_out[i] for i in range(len(held_out))])
    before = held_out_loss(model, batch)

    training_args = TrainingArguments(
        output_dir=args.out,
        max_steps=args.steps,
        per_device_train_batch_size=args.batch_size,
        learning_rate=args.lr,
        warmup_steps=min(5, args.steps),
        lr_scheduler_type="cosine",
        max_grad_norm=1.0,
        logging_steps=max(1, args.steps // 4),
        save_strategy="no",
        remove_unused_columns=False,  # the collator's "labels" dict goes to forward() as is
        dataloader_num_workers=0,
        use_cpu=not torch.cuda.is_available(),
        report_to="none",
        seed=args.seed,
        disable_tqdm=True,
    )
    started = time.perf_counter()
    trainer = StreamVGGTTrainer(model=model, args=training_args, train_dataset=train, data_collator=collate_clips)
    trainer.train()
    elapsed = time.perf_counter() - started
    after = held_out_loss(model, batch)
    model.save_pretrained(args.out)
    print(f"{args.steps} steps of a {sum(p.numel() for p in model.parameters()):,}-parameter {args.preset!r} model "
          f"in {elapsed:.1f} s; held-out loss {before:.4f} -> {after:.4f}; saved to {args.out}")
    return {"before": before, "after": after}


if __name__ == "__main__":
    main()
