"""The import layering of the package: the library never imports its command-line tools, the hub core stays flat.

Layers, bottom to top: the flat hub core (the top level: what the registered classes import, copied to the Hub by
``trust_remote_code`` export) < the tools on it in `hub/` (`checkpoints` < `conversion` < `loading`, `export`,
`import_hooks`) and the live frame sources in `live/` < `exports/`, `eval/`, `training/`, `app/` < `cli/`. Nothing
imports `cli/`; the top level holds the hub core and nothing else (besides the package's ``__init__.py``).
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import streamcache_vggt
from streamcache_vggt.hub.export import hub_code_files

PACKAGE_DIR = Path(streamcache_vggt.__file__).resolve().parent
PACKAGE = "streamcache_vggt"
SUBPACKAGES = ("app", "cli", "eval", "exports", "hub", "live", "training")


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


def test_the_tools_live_in_hub_and_their_documented_old_names_still_import():
    hub_tools = {path.stem for path in (PACKAGE_DIR / "hub").glob("*.py")} - {"__init__"}
    assert {"checkpoints", "conversion", "loading", "export", "import_hooks"} <= hub_tools
    from streamcache_vggt.hub import conversion, export, loading
    from streamcache_vggt.hub.import_hooks import MOVED_MODULES

    old_loading = importlib.import_module("streamcache_vggt.loading")  # docs/api.md's import path
    assert old_loading is loading and loading.__spec__.name == "streamcache_vggt.hub.loading"
    assert importlib.import_module("streamcache_vggt.hub_export") is export
    assert importlib.import_module("streamcache_vggt.conversion") is conversion
    assert set(MOVED_MODULES.values()) <= {f"{PACKAGE}.hub.{name}" for name in hub_tools}
    assert not any((PACKAGE_DIR / f"{old.split('.')[-1]}.py").exists() for old in MOVED_MODULES)  # no shim files


def test_no_module_is_over_600_lines():
    files = sorted(PACKAGE_DIR.rglob("*.py"))
    lengths = {str(path.relative_to(PACKAGE_DIR)): len(path.read_text().splitlines()) for path in files}
    assert len(lengths) > 40 and "cli/main.py" in lengths
    assert {name: count for name, count in lengths.items() if count > 600} == {}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_the_frame_sources_and_the_live_sources_form_no_import_circle():
    # Type-only imports count too (the scan reads every import statement): one factory, the live code on top of it.
    modules = {_module_name(path): path for path in sorted(PACKAGE_DIR.rglob("*.py"))}
    graph = {
        name: {found for found in imported_modules(path) if found in modules} - {name} for name, path in modules.items()
    }
    watched = [name for name in modules if name.startswith(f"{PACKAGE}.frame_") or ".live" in name]
    assert f"{PACKAGE}.live.stream_source" in watched and f"{PACKAGE}.frame_sources" in watched
    core = {f"{PACKAGE}.{name}" for name in ("frame_sources", "frame_source_base", "frame_video", "frame_globs")}
    assert core <= set(watched)
    for name in core:  # the hub core's factory and sources know no live code (and nothing outside themselves)
        assert graph[name] <= core, name

    def reaches(start: str, goal: str) -> bool:
        seen, todo = set(), [start]
        while todo:
            current = todo.pop()
            for nxt in graph[current]:
                if nxt == goal:
                    return True
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return False

    circles = sorted(f"{name} -> {other}" for name in watched for other in graph[name] if reaches(other, name))
    assert circles == []
