"""A small cache of per-size constant tensors (DPT position tables, RoPE cos/sin tables) reused across frames.

Streaming runs the same image size frame after frame; the tables that depend only on sizes, dtype and device are
computed on the first frame and looked up afterwards, instead of redoing the trigonometry in every forward.
"""

from __future__ import annotations

from typing import Any, Callable

import torch


class ConstantTableCache:
    """``get(key, build)``: the tables ``build()`` returns, built once per ``key`` and reused afterwards.

    The key must hold every input the tables depend on (sizes, dtype, device); whether inference mode is on is
    added to it, so that inference tensors never enter an autograd graph. At most ``max_entries`` keys are kept
    (the cache is emptied when full: streams change image size rarely). Under `torch.compile` the tables are
    built inside the graph instead, so that no Python state is traced. Callers must not modify the tables.
    """

    def __init__(self, max_entries: int = 32):
        self.max_entries = max_entries
        self._tables: dict[tuple, Any] = {}

    def get(self, key: tuple, build: Callable[[], Any]) -> Any:
        if torch.compiler.is_compiling():
            return build()
        key = (*key, torch.is_inference_mode_enabled())
        tables = self._tables.get(key)
        if tables is None:
            if len(self._tables) >= self.max_entries:
                self._tables.clear()
            tables = self._tables[key] = build()
        return tables

    def clear(self) -> None:
        self._tables.clear()

    def __len__(self) -> int:
        return len(self._tables)


__all__ = ["ConstantTableCache"]
