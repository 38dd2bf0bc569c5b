"""The import layering of the package: the library never imports its command-line tools, the hub core stays flat.

Layers, bottom to top: the flat hub core (the top level: what the registered classes import, copied to the Hub by
``trust_remote_code`` export) < the tools on it in `hub/` (`checkpoints` < `conversion` < `loading`, `export`,
`import_hooks`) < `exports/`, `eval/`, `training/`, `app/` < `cli/`. Nothing imports `cli/`; the top level holds the
hub core and nothing else (besides the package's ``__init__.py``).
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import streamcache_vggt
from streamcache_vggt.hub.export import hub_code_files

PACKAGE_DIR = Path(streamcache_vggt.__file__).resolve().parent
PACKAGE = "streamcache_vggt"
SUBPACKAGES = ("app", "cli", "eval", "exports", "hub", "training")


def imported_modules(path: Path, package_dir: Path = PACKAGE_DIR) -> set[str]:
    """Absolute names of the package modules that ``path`` imports (relative imports resolved)."""
    package_parts = list(path.relative_to(package_dir.parent).parts[:-1])  # the package holding the module
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package_parts[: len(package_parts) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)  # `from . import cli`
    return {name for name in names if name == PACKAGE or name.startswith(PACKAGE + ".")}


def library_files() -> list[Path]:
    return [path for path in sorted(PACKAGE_DIR.rglob("*.py")) if "cli" not in path.relative_to(PACKAGE_DIR).parts]


def test_no_library_module_imports_the_cli():
    offenders = {
        str(path.relative_to(PACKAGE_DIR)): sorted(name for name in imported_modules(path) if "cli" in name.split("."))
        for path in library_files()
    }
    assert {name: found for name, found in offenders.items() if found} == {}
    assert len(offenders) > 40  # the scan really read the package


def test_the_scan_sees_relative_and_absolute_cli_imports(tmp_path):
    # The checker itself: a module importing the CLI in each spelling is caught.
    fake_package = tmp_path / PACKAGE
    (fake_package / "eval").mkdir(parents=True)
    module = fake_package / "eval" / "runner.py"
    module.write_text("from ..cli.main import main\nfrom .. import cli\nimport streamcache_vggt.cli.convert\n")
    assert imported_modules(module, fake_package) >= {
        "streamcache_vggt.cli.main",
        "streamcache_vggt.cli",
        "streamcache_vggt.cli.convert",
    }


def test_the_top_level_is_exactly_the_hub_core():
    files = hub_code_files()
    assert "modeling_streamvggt.py" in files and "configuration_streamvggt.py" in files
    top_level = {path.name for path in PACKAGE_DIR.glob("*.py")} - {"__init__.py"}
    # Literal: every top-level module ships with an exported model, and every shipped module is at the top level.
    assert top_level == set(files), {"not hub code": sorted(top_level - set(files))}
    assert set(SUBPACKAGES) == {path.parent.name for path in PACKAGE_DIR.glob("*/__init__.py")}
    for name in files:  # and nothing the hub core imports reaches a tool or a sub-package
        imports = imported_modules(PACKAGE_DIR / name)
        assert not any(part in module.split(".") for module in imports for part in SUBPACKAGES), name


def test_the_tools_live_in_hub_and_no_old_module_name_imports():
    hub_tools = {path.stem for path in (PACKAGE_DIR / "hub").glob("*.py")} - {"__init__"}
    assert {"checkpoints", "conversion", "loading", "export", "import_hooks"} <= hub_tools
    # The package was never released under the old top-level names: no alias finder keeps them importing.
    for old in ("loading", "hub_export", "conversion", "checkpoints"):
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module(f"{PACKAGE}.{old}")


def test_no_module_is_over_600_lines():
    files = sorted(PACKAGE_DIR.rglob("*.py"))
    lengths = {str(path.relative_to(PACKAGE_DIR)): len(path.read_text().splitlines()) for path in files}
    assert len(lengths) > 40 and "cli/main.py" in lengths
    assert {name: count for name, count in lengths.items() if count > 600} == {}
