"""Argument handling shared by the subcommands: argparse types, the ``--config`` JSON, output folders.

Every problem is a ``ValueError`` (or an argparse usage error) whose message names the flag or path and what was
expected; `cli.main` prints it as one ``error:`` line and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import unicodedata
from pathlib import Path
from typing import Any


def positive_int(value: str) -> int:
    """An integer >= 1."""
    try:
        number = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}") from None
    if number < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}")
    return number


def token_count(value: str) -> int:
    """A positive whole number of tokens, written as an integer or as a float that is one (``2e5``)."""
    try:
        number = float(value) if any(char in value for char in ".eE") else int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive whole number of tokens, got {value!r}") from None
    if isinstance(number, float):
        if not number.is_integer():  # NaN and inf included
            raise argparse.ArgumentTypeError(f"expected a whole number of tokens, got {value!r}")
        number = int(number)
    if number < 1:
        raise argparse.ArgumentTypeError(f"expected a positive number of tokens, got {value!r}")
    return number


def add_device_arguments(parser: argparse.ArgumentParser) -> None:
    """``--device`` and ``--dtype`` as the streaming commands (``reconstruct``, ``app``) take them."""
    parser.add_argument(
        "--device", default="auto", help="auto (default: the available accelerator, else cpu), cpu, cuda:0, npu:0, mps"
    )
    parser.add_argument(
        "--dtype",
        default="float32",
        choices=("float32", "bfloat16", "float16", "auto"),
        help="float32 (default); bfloat16 / float16: the weights cast once, the camera (and track) head stay "
        "float32; auto: bfloat16 where the device has fast bf16 (CUDA bf16, NPU, AVX-512 BF16 / AMX CPU), else "
        "float32 (printed)",
    )


def add_threads_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--threads N``: torch's intra-op CPU threads for the commands that run the model (`cli.main` applies it)."""
    parser.add_argument(
        "--threads",
        type=positive_int,
        help="CPU threads for torch's operators (default: torch's, one per core); on a busy machine 1 is often much "
        "faster (docs/performance.md)",
    )


def apply_threads(args: argparse.Namespace) -> None:
    """Set torch's intra-op threads from ``--threads`` (if the command has it and it was given)."""
    threads = getattr(args, "threads", None)
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def load_config_argument(value: str | None, flag: str = "--config") -> dict[str, Any] | None:
    """The `StreamVGGTConfig` fields given as a JSON file or an inline JSON object, checked.

    Parameters
    ----------
    value : str, optional
        A path to a JSON file (a saved ``config.json`` works as is) or a JSON object such as ``'{"depth": 4}'``.
    flag : str
        The option's name, for the messages.

    Raises
    ------
    ValueError
        For an unreadable file, malformed JSON (naming the file and the position), a JSON value that is not an
        object, unknown fields or invalid values (`conversion.check_config_fields`).
    """
    from ..hub.conversion import check_config_fields

    if value is None:
        return None
    if os.path.isfile(value):
        origin = f"{flag} {value}"
        try:
            text = Path(value).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as error:
            raise ValueError(f"Cannot read the {flag} file {value}: {error}") from None
        try:
            values = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(
                f"The {flag} file {value} is not valid JSON: {error.msg} at line {error.lineno}, column {error.colno}."
            ) from None
    else:
        origin = flag
        try:
            values = json.loads(value)
        except json.JSONDecodeError as error:
            raise ValueError(
                f"{flag} must be a JSON file or a JSON object; {value!r} is neither (no such file; as JSON: "
                f"{error.msg} at column {error.colno})."
            ) from None
    if not isinstance(values, dict):
        raise ValueError(f"{origin} must hold a JSON object of StreamVGGTConfig fields, got {type(values).__name__}.")
    return check_config_fields(values, origin)


def check_output_folder(path: str | os.PathLike[str], flag: str) -> Path:
    """``path`` as a folder this process can create or write into, checked before any work is done.

    Raises
    ------
    ValueError
        When ``path`` is an existing file, lies under a file, or its nearest existing folder is not writable.
    """
    folder = Path(path).expanduser()
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{flag} {folder} is an existing file; expected a folder (a new one, or one to write into).")
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"Cannot create {flag} {folder}: {existing} is a file, not a folder.")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"Cannot write {flag} {folder}: the folder {existing} is not writable.")
    return folder


def _shown(char: str) -> str:
    # C*: control, format (U+202E), surrogate, private and unassigned; Zl / Zp break a line like a newline does.
    category = unicodedata.category(char)
    return char.encode("unicode_escape").decode() if category[0] == "C" or category in ("Zl", "Zp") else char


def printable(text: object) -> str:
    """``text`` safe to print on a terminal: control and formatting characters (ESC, a newline, the right-to-left
    override U+202E, ...) are shown as their escapes, so that a file or folder name cannot rewrite the screen."""
    return "".join(_shown(char) for char in str(text))


class LazyHelp(str):
    """A help text rendered only when argparse prints it, by ``render()``.

    argparse expands every help text with ``help % params`` when it prints it, so a help computed from a registry
    (the export formats, plug-ins included) need not import that registry when the parser is built: ``--help`` of
    the top-level command stays light (tests/test_import_hooks.py).
    """

    render: Any

    def __new__(cls, placeholder: str, render: Any) -> "LazyHelp":
        text = super().__new__(cls, placeholder)
        text.render = render
        return text

    def __mod__(self, params: Any) -> str:
        return self.render() % params


__all__ = ["LazyHelp", "check_output_folder", "load_config_argument", "positive_int", "printable", "token_count"]
