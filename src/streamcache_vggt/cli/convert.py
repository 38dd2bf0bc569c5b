"""Convert an official VGGT-1B / StreamVGGT checkpoint into a `save_pretrained` folder (safetensors).

The folder holds the weights, ``config.json`` and ``preprocessor_config.json``: ``AutoModel`` and
``AutoImageProcessor`` load it. The attention mode is ``--causal`` / ``--no-causal``, or decided by the checkpoint's
name (StreamVGGT: causal); the summary line says which, and why.
"""

from __future__ import annotations

import argparse

from .arguments import check_output_folder, load_config_argument

HELP = "convert an official checkpoint (.pt/.pth/.safetensors or Hub repo id) to a transformers directory"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="official checkpoint file, a folder holding one, or a Hub repo id")
    parser.add_argument(
        "out_dir", help="output folder (new or existing, not a file): weights, config.json, preprocessor_config.json"
    )
    parser.add_argument(
        "--config",
        help="StreamVGGTConfig as a JSON file or an inline JSON object (default: VGGT-1B)",
    )
    parser.add_argument("--filename", help="file inside the Hub repo (default: the repo's official file)")
    parser.add_argument("--revision", help="Hub revision")
    parser.add_argument(
        "--causal",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="default attention of the converted model: --causal (StreamVGGT, frame-causal) or --no-causal (VGGT, "
        "bidirectional); default: causal when the checkpoint's name says StreamVGGT (checkpoints.pth, 'streamvggt')",
    )
    parser.add_argument("--max-shard-size", default="5GB", help="shard size for save_pretrained")


def causal_choice(flag: bool | None, source: str) -> tuple[bool, str]:
    """The attention mode and the sentence explaining it: the flag when given, else the checkpoint's name."""
    from ..hub.conversion import default_causal

    if flag is not None:
        return flag, "as --causal asked" if flag else "as --no-causal asked"
    causal, reason = default_causal(source)
    override = "--no-causal if it is a VGGT checkpoint" if causal else "--causal if it is a StreamVGGT checkpoint"
    return causal, f"{reason}; pass {override}"


def run(args: argparse.Namespace) -> int:
    from ..hub.checkpoints import resolve_checkpoint_file
    from ..hub.conversion import convert_official_checkpoint

    # Everything that can be checked without the weights is checked first, so nothing is written on a bad input.
    out_dir = check_output_folder(args.out_dir, "OUT_DIR")
    config = load_config_argument(args.config)
    source = resolve_checkpoint_file(args.checkpoint, args.filename, args.revision)
    causal, reason = causal_choice(args.causal, source)
    model = convert_official_checkpoint(
        source, config=config, causal=causal, save_directory=out_dir, max_shard_size=args.max_shard_size
    )
    num_parameters = sum(p.numel() for p in model.parameters())
    mode = "frame-causal (StreamVGGT)" if causal else "bidirectional (VGGT)"
    print(f"wrote {out_dir} ({num_parameters:,} parameters)")
    print(f"attention: {mode}, causal={causal}: {reason}")
    return 0
