"""A tiny name -> class/function registry (compressors, scorers, budget allocators, head activations).

Configs store names, never classes. `Registry.get` turns a name into the registered object, and an unknown name
raises a `ValueError` that lists the known ones. Cache policies build themselves from the cache config
(`Registry.from_cache_config`), so a new policy is one registered class and nothing else to edit.
"""

from __future__ import annotations

from typing import Any, Callable


class Registry:
    """Maps names to objects; ``@REGISTRY.register("name")`` decorates a class or function.

    Parameters
    ----------
    kind : str
        What the registry holds (``"compressor"``, ``"scorer"``, ...), used in error messages.
    """

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, Any] = {}

    def register(self, name: str) -> Callable[[Any], Any]:
        def decorator(obj: Any) -> Any:
            if name in self._entries and self._entries[name] is not obj:
                raise ValueError(f"{self.kind} {name!r} is already registered to {self._entries[name]!r}")
            self._entries[name] = obj
            return obj

        return decorator

    def get(self, name: str) -> Any:
        if name not in self._entries:
            raise ValueError(f"Unknown {self.kind} {name!r}; known {self.kind}s: {sorted(self._entries)}")
        return self._entries[name]

    def check(self, name: str, field: str) -> None:
        """Raise a `ValueError` naming the config ``field`` and the known names when ``name`` is not registered."""
        if name not in self._entries:
            raise ValueError(f"Invalid value for `{field}`: {name!r}; known: {self.names()}")

    def from_cache_config(self, name: str, cache_config: Any, *args: Any) -> Any:
        """The policy registered as ``name``, built by its own ``from_cache_config(cache_config, *args)``."""
        return self.get(name).from_cache_config(cache_config, *args)

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries


__all__ = ["Registry"]
