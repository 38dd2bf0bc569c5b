"""Print the one-line shell command of the README block marked ``<!-- ci:NAME ... -->``.

`.ci/run` executes the README's set-up, test and main-job commands through this script, so the commands a user
reads are the commands CI proves: they cannot drift apart.
"""

import re
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_command(name: str, text: str) -> str:
    pattern = re.compile(r"<!-- ci:" + re.escape(name) + r"\b[^>]*-->\s*```(?:bash|sh)\n(.*?)```", re.S)
    found = pattern.findall(text)
    if len(found) != 1:
        raise SystemExit(f"README.md must have exactly one block marked <!-- ci:{name} -->, found {len(found)}")
    lines = [line for line in found[0].splitlines() if line.strip()]
    if len(lines) != 1:
        raise SystemExit(f"the README block ci:{name} must hold exactly one command line, found {len(lines)}")
    return lines[0]


if __name__ == "__main__":
    print(readme_command(sys.argv[1], README.read_text(encoding="utf-8")))
