"""Export a model as a self-contained Hugging Face Hub folder (`hub.export.export_for_hub`).

The folder holds the weights, ``config.json``, ``preprocessor_config.json``, the model, processor and pipeline code
and a model card: it loads with ``trust_remote_code=True`` where the package is not installed. ``--license`` names
the weights' licence in the card's metadata, and the card's text says the same (docs/exports.md, "Hub export").
"""

from __future__ import annotations

import argparse
import re

from .arguments import check_output_folder

HELP = "write a self-contained Hub folder (weights, code, processor, pipeline, model card) for a model"

# A Hub licence identifier ("apache-2.0", "cc-by-nc-sa-4.0", "other"): it goes into the card's YAML as one token.
_LICENSE = re.compile(r"[a-z0-9][a-z0-9.+-]*")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", help="'demo', a converted folder, a Hub repo id or an official checkpoint")
    parser.add_argument("out_dir", help="output folder (new or existing, not a file)")
    parser.add_argument(
        "--license",
        help="the weights' licence as a Hub identifier (e.g. apache-2.0, cc-by-nc-sa-4.0); written into the card's "
        "metadata and text. Default: the card says the weights keep their checkpoint's licence",
    )
    parser.add_argument("--base-model", help="the Hub repo the weights come from (the card's base_model)")
    parser.add_argument("--revision", help="Hub revision of MODEL")
    parser.add_argument("--max-shard-size", default="5GB", help="shard size for save_pretrained")


def check_license(value: str | None) -> str | None:
    if value is not None and not _LICENSE.fullmatch(value):
        raise ValueError(
            f"--license {value!r} is not a Hub licence identifier; expected lowercase letters, digits, '.', '-' or "
            "'+', such as apache-2.0 or cc-by-nc-sa-4.0"
        )
    return value


def run(args: argparse.Namespace) -> int:
    from ..hub.export import export_for_hub
    from ..hub.loading import load_model

    # Checked before the model loads, so nothing is written on a bad option.
    license = check_license(args.license)
    out_dir = check_output_folder(args.out_dir, "OUT_DIR")
    model = load_model(args.model, "cpu", revision=args.revision)
    files = export_for_hub(
        model, out_dir, license=license, base_model=args.base_model, max_shard_size=args.max_shard_size
    )
    code = sorted(path.name for path in files if path.suffix == ".py")
    licence = license or "not given (the card says the weights keep their checkpoint's licence)"
    print(f"wrote {out_dir}: {len(files)} files ({len(code)} code files); licence: {licence}")
    print(f"load it without the package: AutoModel.from_pretrained({str(out_dir)!r}, trust_remote_code=True)")
    return 0
