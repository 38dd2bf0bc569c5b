"""``streamcache-vggt``: one subcommand per module (``convert``, ...), each parsing and calling the library."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# subcommand -> module in this package exposing ``add_arguments(parser)`` and ``run(args) -> int``.
SUBCOMMANDS = {
    "convert": "convert",
    "reconstruct": "reconstruct",
    "eval": "evaluate",
    "train": "train",
    "demo": "demo",
    "app": "app",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="streamcache-vggt", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name, module_name in SUBCOMMANDS.items():
        module = importlib.import_module(f"{__package__}.{module_name}")
        subparser = subparsers.add_parser(name, help=module.HELP, description=module.__doc__)
        module.add_arguments(subparser)
        subparser.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    try:
        return int(args._run(args) or 0)
    except (ValueError, FileNotFoundError, OSError) as error:
        # User errors (bad paths, mismatched configs, offline Hub) are reported, not dumped as tracebacks.
        print(f"streamcache-vggt {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
