"""Convert an official VGGT-1B / StreamVGGT checkpoint into a `save_pretrained` directory (safetensors)."""

from __future__ import annotations

import argparse
import json
import os

HELP = "convert an official checkpoint (.pt/.pth/.safetensors or Hub repo id) to a transformers directory"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="official checkpoint file, a folder holding one, or a Hub repo id")
    parser.add_argument(
        "out_dir", help="output directory: safetensors weights, config.json and preprocessor_config.json"
    )
    parser.add_argument(
        "--config",
        help="StreamVGGTConfig as a JSON file or an inline JSON object (default: VGGT-1B)",
    )
    parser.add_argument("--filename", help="file inside the Hub repo (default: the repo's official file)")
    parser.add_argument("--revision", help="Hub revision")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--causal", dest="causal", action="store_true", default=None, help="default to frame-causal")
    mode.add_argument("--bidirectional", dest="causal", action="store_false", help="default to offline VGGT")
    parser.add_argument("--max-shard-size", default="5GB", help="shard size for save_pretrained")


def load_config_argument(value: str | None) -> dict | None:
    if value is None:
        return None
    if os.path.isfile(value):
        with open(value) as handle:
            return json.load(handle)
    try:
        return json.loads(value)
    except json.JSONDecodeError as error:
        raise ValueError(f"--config must be a JSON file or a JSON object, got {value!r} ({error})") from None


def run(args: argparse.Namespace) -> int:
    from streamcache_vggt import convert_official_checkpoint

    config = load_config_argument(args.config)
    if config is not None:
        config.pop("model_type", None)
        config.pop("transformers_version", None)
    model = convert_official_checkpoint(
        args.checkpoint,
        config=config,
        filename=args.filename,
        revision=args.revision,
        causal=args.causal,
        save_directory=args.out_dir,
        max_shard_size=args.max_shard_size,
    )
    num_parameters = sum(p.numel() for p in model.parameters())
    print(f"wrote {args.out_dir} ({num_parameters:,} parameters, causal={model.config.causal})")
    return 0
