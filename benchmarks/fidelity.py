"""Cache fidelity against ground truth on long leave-and-revisit sequences: the seed paper's ablations.

Streams long synthetic sequences (loops, back-and-forth sweeps, a return to the start) through a model once per
cache setting — `none`, evict / hybrid with FFN and CLCES scores, merge, the OVGGT configuration, at several budgets
(frames per layer), the paper's sweeps (merge ratio, CLCES λ and W, DAP on / off, budget allocation) and a
camera-cache budget study, and the memory policies chosen by name (``--policies``: none, window, the infinitevggt /
ovggt presets, evict, merge, hybrid by default) at equal budgets — and scores depth, pose and reconstruction against
the ground truth, overall and on the revisit frames, the drift from the unbounded stream, plus attention recall
replayed on the full-cache stream. Writes ``results.md`` (the tables), ``results.json``, ``sequences/*.json`` and the
PNG plots (``policies_vs_budget.png``: the policy comparison) into ``--out``. See docs/cache.md, "Fidelity".

    python benchmarks/fidelity.py --model /path/to/model --out fidelity-results
    python benchmarks/fidelity.py --model tiny --frames 60 --budgets 2,4 --sweeps none      # quick look
    python benchmarks/fidelity.py --model demo --methods "" --sweeps none --policies default  # the policies only
    accelerate launch --multi_gpu --num_processes 2 benchmarks/fidelity.py --model ...  # sequences in parallel

``--model`` takes anything `streamcache-vggt` takes (a save_pretrained folder or Trainer checkpoint folder, a Hub
repo, an official checkpoint), ``demo`` for the package's demo model, or ``tiny`` for the parity-fixture model.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import torch
from _common import tiny_model


def _numbers(text: str, kind=float) -> list:
    try:
        return [kind(item) for item in text.split(",") if item.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _names(text: str) -> list[str]:
    """``"a, b,,c"`` -> ``["a", "b", "c"]``."""
    return [name.strip() for name in text.split(",") if name.strip()]


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(side) for side in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 98x70, got {text!r}") from None
    return width, height


def _policies(text: str) -> list[str]:
    """``--policies``: ``default`` (none, window, infinitevggt, ovggt, evict, merge, hybrid), ``off``, or a comma
    list of policy names (`policy_choices`: the registered compressors and the upstream presets)."""
    from streamcache_vggt.eval.fidelity_config import DEFAULT_POLICIES
    from streamcache_vggt.hub.policy_choices import check_policy

    if text == "default":
        return list(DEFAULT_POLICIES)
    if text == "off":
        return []
    names = _names(text)
    for name in names:
        try:
            check_policy(name, "--policies:")
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error)) from None
    return names


def load(spec: str, device: str | None):
    if spec == "tiny":
        return tiny_model()
    if spec == "demo":
        import streamcache_vggt

        spec = getattr(streamcache_vggt, "DEMO_MODEL", None)
        if spec is None:
            raise ValueError("this version of the package ships no demo model; pass --model PATH")
    from streamcache_vggt.hub.loading import load_model

    return load_model(spec, device or "cpu")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="demo", help="model folder / repo / checkpoint, 'demo' or 'tiny'")
    parser.add_argument("--out", default="fidelity-results", help="results folder")
    parser.add_argument("--paths", default="loop,sweep,return", help="camera paths (loop, sweep, return)")
    parser.add_argument("--seeds", type=lambda text: _numbers(text, int), default=[0], help="scene seeds")
    parser.add_argument("--frames", type=int, default=300, help="frames per sequence")
    parser.add_argument("--size", type=_size, default=None, help="rendered WxH (default: the model's img_size, 4:3)")
    parser.add_argument("--yaw-rate", type=float, default=2.0, help="camera yaw per frame in degrees")
    parser.add_argument("--budgets", type=_numbers, default=[2, 4, 8, 16], help="budgets in frames per layer")
    parser.add_argument("--methods", default=None,
                        help="main-table rows, ';'-separated labels (default all: evict (ffn); evict (clces); merge; "
                        "hybrid (ffn); hybrid (clces); OVGGT)")
    parser.add_argument("--policies", type=_policies, default="default",
                        help="the policy comparison at equal budgets: 'default' (none, window, infinitevggt, ovggt, "
                        "evict, merge, hybrid), 'off', or comma-separated names of registered compressors and "
                        "upstream presets (streamcache-vggt reconstruct --help lists them)")
    parser.add_argument("--sweep-budget", type=float, default=4, help="budget of the sweeps and camera study")
    parser.add_argument("--sweeps", default="all",
                        help="sweeps to run: all, none, or a comma list of merge_ratio, clces_lambda, clces_window, "
                        "dap, budget_allocation")
    parser.add_argument("--camera-frames", type=lambda text: _numbers(text, int), default=[],
                        help="camera-cache study: entries per camera cache, e.g. 8,24,96,1000")
    parser.add_argument("--no-recall", action="store_true", help="skip the attention-recall replay")
    parser.add_argument("--recall-groups", default="main,merge_ratio,policies",
                        help="row groups replayed for attention recall (main and sweep names)")
    parser.add_argument("--recon-stride", type=int, default=5, help="frame stride of the reconstruction metrics")
    parser.add_argument("--pixel-stride", type=int, default=2, help="pixel stride of the reconstruction metrics")
    parser.add_argument("--recon-backend", choices=("open3d", "numpy"), default="open3d")
    parser.add_argument("--device", default=None, help="device (default: the accelerate process's)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--no-plots", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    if args.threads:
        torch.set_num_threads(args.threads)

    from streamcache_vggt.eval.fidelity import FidelityConfig, run_fidelity

    try:
        config = FidelityConfig(
            paths=_names(args.paths),
            seeds=args.seeds,
            num_frames=args.frames,
            image_size=args.size,
            yaw_rate_deg=args.yaw_rate,
            budgets=args.budgets,
            sweep_budget=args.sweep_budget,
            methods=None if args.methods is None else [label.strip() for label in args.methods.split(";")
                                                       if label.strip()],
            policies=args.policies,
            sweeps={"all": True, "none": False}.get(args.sweeps) if args.sweeps in ("all", "none")
            else _names(args.sweeps),
            camera_frames=args.camera_frames,
            attention_recall=not args.no_recall,
            recall_groups=_names(args.recall_groups),
            recon_stride=args.recon_stride,
            pixel_stride=args.pixel_stride,
            recon_backend=args.recon_backend,
            out_dir=args.out,
            device=args.device,
            plots=not args.no_plots,
        )
        model = load(args.model, args.device)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    result = run_fidelity(config, model)
    if result.tables:
        print(result.tables)
        print(f"wrote {args.out}/results.md, results.json, sequences/ and {len(result.plots)} plots "
              f"in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
