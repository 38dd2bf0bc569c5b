"""A tiny name -> class/function registry (compressors, scorers, anchor policies, head activations).

Configs store names, never classes; `Registry.build` turns a name into an instance and an unknown name raises a
`ValueError` that lists the known ones.
"""

from __future__ import annotations

from typing import Any, Callable


class Registry:
    """Maps names to objects. ``@REG.register("name")`` decorates a class or function."""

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

    def build(self, name: str, **kwargs: Any) -> Any:
        return self.get(name)(**kwargs)

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: str) -> bool:
        return name in self._entries


__all__ = ["Registry"]
