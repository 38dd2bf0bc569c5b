"""``streamcache-vggt``: one subcommand per module (``convert``, ...), each parsing and calling the library.

User errors (a missing or damaged file, a device that is not there, an offline Hub, a bad option) are one
``error:`` line on stderr and exit status 2; ``--debug`` also prints the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import traceback

from .arguments import apply_threads, printable

# subcommand -> module in this package exposing ``add_arguments(parser)`` and ``run(args) -> int``.
SUBCOMMANDS = {
    "convert": "convert",
    "export-hub": "export_hub",
    "reconstruct": "reconstruct",
    "eval": "evaluate",
    "train": "train",
    "demo": "demo",
    "app": "app",
}
# The errors a user causes and can fix; anything else is a bug and keeps its traceback.
USER_ERRORS = (ValueError, OSError)


def _common_options(in_subcommand: bool) -> argparse.ArgumentParser:
    """``-v`` and ``--debug``, accepted before and after the subcommand (a subcommand's copy sets only what it sees)."""
    options = argparse.ArgumentParser(add_help=False)
    default = argparse.SUPPRESS if in_subcommand else False
    options.add_argument("-v", "--verbose", action="store_true", default=default, help="log at INFO level")
    options.add_argument("--debug", action="store_true", default=default, help="print the traceback of an error too")
    return options


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="streamcache-vggt", description=__doc__, parents=[_common_options(False)])
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name, module_name in SUBCOMMANDS.items():
        module = importlib.import_module(f"{__package__}.{module_name}")
        subparser = subparsers.add_parser(
            name, help=module.HELP, description=module.__doc__, parents=[_common_options(True)]
        )
        module.add_arguments(subparser)
        subparser.set_defaults(_run=module.run)
    return parser


def _configure_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(message)s")
    # huggingface_hub prints through its own handler; propagating to the root handler too would print twice.
    from huggingface_hub.utils import logging as hub_logging

    hub_logging.disable_propagation()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _configure_logging(args.verbose)
    try:
        apply_threads(args)
        return int(args._run(args) or 0)
    except USER_ERRORS as error:
        if args.debug:
            traceback.print_exc()
        # One line, whatever the library wrote, and no raw control character of a user's path on the terminal.
        message = printable(" ".join(str(error).split()) or type(error).__name__)
        print(f"streamcache-vggt {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
