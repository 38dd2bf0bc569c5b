"""The import layering of the package: the library never imports its command-line tools, the hub core stays flat.

Layers, bottom to top: the flat hub core (the top level: what the registered classes import, copied to the Hub by
``trust_remote_code`` export) < the tools on it in `hub/` (`checkpoints` < `conversion` < `loading`, `export`,
`import_hooks`) and the live frame sources in `live/` < `exports/`, `eval/`, `training/`, `app/` < `cli/`. Nothing
imports `cli/`; the top level holds the hub core and nothing else (besides the package's ``__init__.py``). The
package's import graph has no circle, type-only (``if TYPE_CHECKING:``) and function-local imports included: a circle
shows code in the wrong module.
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


def module_name(path: Path, package_dir: Path = PACKAGE_DIR) -> str:
    """The dotted name of the module at ``path`` (a package's ``__init__.py`` is the package)."""
    parts = list(path.relative_to(package_dir.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_edges(path: Path, modules: set[str], package_dir: Path = PACKAGE_DIR) -> set[str]:
    """The package modules that the module at ``path`` imports, anywhere in it (under ``if TYPE_CHECKING:`` and
    inside functions too): ``from a.b import c`` is an edge to ``a.b.c`` when that is a module, else to ``a.b``."""
    edges = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            edges.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            source = _from_module(node, path, package_dir)
            for alias in node.names:
                submodule = f"{source}.{alias.name}"
                edges.add(submodule if submodule in modules else source)
    return (edges & modules) - {module_name(path, package_dir)}


def _from_module(node: ast.ImportFrom, path: Path, package_dir: Path) -> str:
    """The absolute name of the module a ``from ... import`` reads from (relative levels resolved)."""
    if not node.level:
        return node.module or ""
    package_parts = list(path.relative_to(package_dir.parent).parts[:-1])
    base = package_parts[: len(package_parts) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph(package_dir: Path = PACKAGE_DIR) -> dict[str, set[str]]:
    """Every module of the package -> the package modules it imports."""
    paths = {module_name(path, package_dir): path for path in sorted(package_dir.rglob("*.py"))}
    return {name: import_edges(path, set(paths), package_dir) for name, path in paths.items()}


def import_circles(graph: dict[str, set[str]]) -> set[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = set()
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    circles.add(frozenset(component))
    return circles


def _short(circle: frozenset[str]) -> list[str]:
    return sorted(name.removeprefix(PACKAGE + ".") for name in circle)


def test_the_package_import_graph_has_no_circle():
    graph = import_graph()
    assert len(graph) > 40 and f"{PACKAGE}.stream_session" in graph[f"{PACKAGE}.stream_loop"]  # the scan read edges
    assert [_short(circle) for circle in sorted(import_circles(graph), key=sorted)] == []


def test_the_model_and_its_streaming_modules_import_one_way():
    # modeling_streamvggt -> stream_loop -> stream_session, never back (the session does not know the model).
    graph = import_graph()
    names = [f"{PACKAGE}.{name}" for name in ("modeling_streamvggt", "stream_loop", "stream_session")]
    for lower, higher in ((names[1], names[0]), (names[2], names[0]), (names[2], names[1])):
        assert higher not in graph[lower], (lower, higher)
    assert not any(frozenset(names) & circle for circle in import_circles(graph))


def test_the_circle_check_sees_type_only_and_function_local_imports(tmp_path):
    # The checker itself: a circle closed only by an ``if TYPE_CHECKING:`` import, one closed by an import inside a
    # function, and a three-module one are all found; a one-way chain is not a circle.
    package = tmp_path / PACKAGE
    (package / "sub").mkdir(parents=True)
    for name, text in {
        "__init__.py": "",
        "a.py": "from typing import TYPE_CHECKING\nfrom .b import thing\nif TYPE_CHECKING:\n    from .c import C\n",
        "b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .a import A\n",
        "c.py": "def late():\n    from .sub import d\n",
        "sub/__init__.py": "",
        "sub/d.py": "import streamcache_vggt.e\n",
        "e.py": "def later():\n    from streamcache_vggt import c\n",
        "f.py": "from . import a\nfrom .sub.d import x\n",
    }.items():
        (package / name).write_text(text)
    graph = import_graph(package)
    assert graph[f"{PACKAGE}.f"] == {f"{PACKAGE}.a", f"{PACKAGE}.sub.d"}
    assert import_circles(graph) == {
        frozenset({f"{PACKAGE}.a", f"{PACKAGE}.b"}),
        frozenset({f"{PACKAGE}.c", f"{PACKAGE}.sub.d", f"{PACKAGE}.e"}),
    }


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


def _line_counts(folder: Path, root: Path) -> dict[str, int]:
    return {str(path.relative_to(root)): len(path.read_text().splitlines()) for path in sorted(folder.rglob("*.py"))}


def test_no_module_is_over_500_lines_and_no_test_file_over_600():
    # eval/fidelity.py, eval/metrics/recon.py, exports/reconstruction.py, eval/scene_renderer.py and cache_layers.py
    # and configuration_streamvggt.py were split by concept for issues 28 and 31 (their public names still import
    # from where they did); live_sources.py became the live/ subpackage.
    lengths = _line_counts(PACKAGE_DIR, PACKAGE_DIR)
    assert len(lengths) > 40 and "cli/main.py" in lengths
    over = {name: count for name, count in lengths.items() if count > 500}
    assert over == {}
    tests_dir = Path(__file__).resolve().parent
    test_lengths = _line_counts(tests_dir, tests_dir)
    test_lengths = {name: count for name, count in test_lengths.items() if "node_modules" not in name}
    assert len(test_lengths) > 40
    assert {name: count for name, count in test_lengths.items() if count > 600} == {}


def test_the_hub_cores_frame_sources_know_no_live_code():
    # One factory (`open_frame_source`) in the hub core; the live sources of `live/` register with it from above, so
    # the frame modules import only each other (type-only imports included) and an exported model carries no capture
    # code.
    graph = import_graph()
    core = {f"{PACKAGE}.{name}" for name in ("frame_sources", "frame_source_base", "frame_video", "frame_globs")}
    assert core <= set(graph) and f"{PACKAGE}.live.stream_source" in graph
    for name in core:
        assert graph[name] <= core, name
