"""Print the floor leg's pins: every core dependency of pyproject.toml at the lowest version it declares.

`.ci/run`'s floor leg installs exactly these (from the package registry) into a second environment and runs the core
subset there, so the floors the package declares are the versions it tests: they cannot drift apart. A core
dependency without a ``>=`` floor is an error (an undeclared floor is one nobody tests).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"
# name, then ">=floor", then optionally ",<cap"; no markers or extras (core dependencies have none).
_REQUIREMENT = re.compile(r"(?P<name>[A-Za-z0-9][A-Za-z0-9._-]*)\s*>=\s*(?P<floor>[0-9][0-9.]*)\s*(?:,\s*<\s*[0-9.]+)?")


def floor_pins(dependencies: list[str]) -> list[str]:
    """``name==floor`` for every ``name>=floor`` (optionally ``,<cap``) requirement."""
    pins = []
    for requirement in dependencies:
        match = _REQUIREMENT.fullmatch(requirement.strip())
        if match is None:
            raise SystemExit(f"pyproject.toml: dependency {requirement!r} has no plain '>=' floor; declare one")
        pins.append(f"{match['name']}=={match['floor']}")
    return pins


def declared_dependencies(text: str) -> list[str]:
    """The quoted entries of pyproject's ``dependencies = [...]`` (read without a TOML parser: Python 3.10 has none,
    and the array is one requirement string per line)."""
    block = re.search(r"^dependencies = \[(.*?)^\]", text, re.MULTILINE | re.DOTALL)
    if block is None:
        raise SystemExit("pyproject.toml has no `dependencies = [` ... `]` block")
    lines = (line.split("#", 1)[0] for line in block.group(1).splitlines())
    return [found.group(1) for line in lines if (found := re.search(r'"([^"]+)"', line))]


if __name__ == "__main__":
    sys.stdout.write("".join(pin + "\n" for pin in floor_pins(declared_dependencies(PYPROJECT.read_text()))))
