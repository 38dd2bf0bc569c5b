"""Argument types shared by the subcommands (argparse ``type=`` callables: a bad value is a usage error, exit 2)."""

from __future__ import annotations

import argparse


def positive_int(value: str) -> int:
    """An integer >= 1."""
    try:
        number = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}") from None
    if number < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}")
    return number


__all__ = ["positive_int"]
