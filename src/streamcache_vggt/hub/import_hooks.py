"""Registrations that run once the modules they need are imported (post-import hooks), so that they cost nothing
until then.

`import streamcache_vggt` registers the ``streaming-3d-reconstruction`` pipeline task and the image processor with
transformers, but the registries live in `transformers.pipelines` and `transformers.models.auto.image_processing_auto`,
whose imports (and this package's pipeline and image-processing modules) cost more than the rest of the package.
`POST_IMPORT_HOOKS.when_imported(target, provider, register)` calls ``register(provider_module)`` as soon as both
the *target* (the transformers module holding the registry) and the *provider* (this package's module holding the
class) have finished importing, in whichever order that happens:

- the target is imported first (``pipeline("streaming-3d-reconstruction", ...)`` imports `transformers.pipelines`):
  the provider is imported right after it, and the registration runs before the target's importer continues;
- the provider is imported first and imports the target itself (the pipeline module imports `transformers.pipelines`
  at its top): the registration waits until the provider has finished;
- either was already imported when the hook was added: it counts as imported.

The hook is a `sys.meta_path` finder that wraps the loader of the watched modules only; every other import passes
through untouched.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any


class _NotifyingLoader(importlib.abc.Loader):
    """Delegates to the real loader and reports when the module has finished executing."""

    def __init__(self, loader: Any, on_loaded: Callable[[str], None]):
        self._loader = loader
        self._on_loaded = on_loaded

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self._loader.exec_module(module)
        self._on_loaded(module.__name__)

    def __getattr__(self, name: str) -> Any:  # get_source, get_resource_reader, is_package, ...
        return getattr(self._loader, name)


@dataclass(eq=False)
class _Registration:
    target: str
    provider: str
    register: Callable[[ModuleType], None]


class PostImportHooks(importlib.abc.MetaPathFinder):
    """Runs registrations once their target and provider modules are imported (see the module docstring)."""

    def __init__(self) -> None:
        self._pending: list[_Registration] = []
        self._loaded: set[str] = set()
        self._finding: set[str] = set()
        self._lock = threading.RLock()

    def when_imported(self, target: str, provider: str, register: Callable[[ModuleType], None]) -> None:
        """Call ``register(sys.modules[provider])`` once ``target`` and ``provider`` have both been imported."""
        with self._lock:
            self._pending.append(_Registration(target, provider, register))
            self._loaded.update(name for name in (target, provider) if name in sys.modules)
            if self not in sys.meta_path:
                sys.meta_path.insert(0, self)
        self._run_ready()

    @property
    def pending(self) -> Sequence[tuple[str, str]]:
        """``(target, provider)`` of the registrations still waiting."""
        return [(registration.target, registration.provider) for registration in self._pending]

    def find_spec(self, fullname: str, path: Sequence[str] | None = None, target: ModuleType | None = None):
        if fullname in self._finding or not any(fullname in (r.target, r.provider) for r in self._pending):
            return None
        self._finding.add(fullname)  # the other finders may ask the meta path again
        try:
            for finder in list(sys.meta_path):
                if finder is self or not hasattr(finder, "find_spec"):
                    continue
                spec = finder.find_spec(fullname, path, target)
                if spec is not None:
                    break
            else:
                return None
        finally:
            self._finding.discard(fullname)
        if spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = _NotifyingLoader(spec.loader, self._module_loaded)
        return spec

    def _module_loaded(self, name: str) -> None:
        with self._lock:
            self._loaded.add(name)
        self._run_ready()

    def _run_ready(self) -> None:
        for registration in list(self._pending):
            with self._lock:
                if registration not in self._pending or registration.target not in self._loaded:
                    continue
                if registration.provider not in self._loaded:
                    if registration.provider in sys.modules:
                        continue  # the provider is importing right now: its completion runs the registration
                    ready = False
                else:
                    self._pending.remove(registration)
                    ready = True
            if ready:
                registration.register(sys.modules[registration.provider])
            else:
                importlib.import_module(registration.provider)  # its completion runs the registration


POST_IMPORT_HOOKS = PostImportHooks()

__all__ = ["POST_IMPORT_HOOKS", "PostImportHooks"]
