"""Per-step statistics of a `StreamVGGTCache`: what compression did to each global layer, and one layer's triage map.

Introspection only (the cache's state never depends on it): the step records its counts as device tensors
(`StepRecord`) and nobody synchronises with the device until `LayerStats` are read (`last_stats`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from .cache_layers import StreamCacheLayer
from .compress_base import PROTECTED, RETAINED, TriageResult


@dataclass
class LayerStats:
    """What compression did to one global layer in the last step (counts summed over the streams).

    Recorded at compression time, i.e. before the streaming loop's anchor decision for the frame: ``retained`` is
    the number of stored unprotected tokens after the step (``retained + protected = stored``); ``merged`` and
    ``evicted`` count the tokens that left the layer in this step; ``mean_score`` is the mean ranking score of the
    unprotected tokens when the layer was compressed (NaN when it was within its budget).
    """

    layer: int
    retained: int
    merged: int
    evicted: int
    stored: int
    budget: int | None
    mean_score: float
    bytes: int


@dataclass
class StepRecord:
    """One layer's statistics as the step left them: tensors stay on the device until `LayerStats` are read."""

    layer: int
    retained: torch.Tensor
    merged: torch.Tensor | int
    evicted: torch.Tensor | int
    stored: torch.Tensor | int
    budget: torch.Tensor | int | None
    mean_score: torch.Tensor | float
    bytes: int

    def read(self) -> LayerStats:
        def number(value: Any) -> Any:
            return value.item() if isinstance(value, torch.Tensor) else value

        mean = number(self.mean_score)
        return LayerStats(
            self.layer,
            int(number(self.retained)),
            int(number(self.merged)),
            int(number(self.evicted)),
            int(number(self.stored)),
            None if self.budget is None else int(number(self.budget)),
            float(mean),
            self.bytes,
        )


class StepStatistics:
    """The statistics of the cache's last step (`StreamVGGTCache.last_stats`, `StreamVGGTCache.last_triage_map`).

    Attributes:
        triage_layer (`int`, *optional*): a global layer index whose triage map of the current frame's patches is
            recorded at every step.
        last_triage_map (`torch.Tensor`, *optional*): ``[B, S, h, w]`` int8 labels (0 retained, 1 merged,
            2 evicted, 3 protected) of the last step.
    """

    def __init__(self) -> None:
        self.records: list[StepRecord] = []
        self.triage_layer: int | None = None
        self.last_triage_map: torch.Tensor | None = None

    def begin_step(self) -> None:
        self.records = []
        self.last_triage_map = None

    def reset(self) -> None:
        self.begin_step()

    def record(
        self,
        layer_idx: int,
        layer: StreamCacheLayer,
        result: TriageResult | None,
        budget: int | torch.Tensor | None,
        mean_score: torch.Tensor | float,
        tokens_per_frame: int | None,
        patch_start_idx: int,
        grid_size: tuple[int, int],
    ) -> None:
        """Record what compressing global layer ``layer_idx`` did (``result``: ``None`` when nothing left it)."""
        # `retained` counts every stored unprotected token after the step (so retained + protected = stored);
        # `merged` / `evicted` count what left the layer in this step.
        valid = layer.valid_slots()
        pieces = layer.meta_pieces()  # a pooled segment may wrap around the pool's end: read it where it lies
        if valid is None:
            retained = torch.stack([(~piece.protected).sum() for piece in pieces]).sum()
        else:
            retained = (~pieces[0].protected & valid).sum()
        merged: torch.Tensor | int = 0
        evicted: torch.Tensor | int = 0
        if result is not None:
            merged, evicted = result.merged.sum(), result.evicted.sum()
        stored = layer.filled
        if isinstance(stored, torch.Tensor):
            stored = stored.clone()  # the device count changes in place at the next step
        self.records.append(StepRecord(layer_idx, retained, merged, evicted, stored, budget, mean_score,
                                       layer.memory_bytes()))
        if self.triage_layer == layer_idx and tokens_per_frame is not None:
            if result is not None:
                labels = layer.new_token_labels(result.labels)
            else:
                new_protected = layer.new_token_labels(layer.meta.protected[:, : layer.extent])
                labels = torch.where(new_protected, PROTECTED, RETAINED).to(torch.int8)
            batch = labels.shape[0]
            patches = labels.view(batch, -1, tokens_per_frame)[..., patch_start_idx:]
            self.last_triage_map = patches.reshape(batch, -1, *grid_size)

    @property
    def last_stats(self) -> list[LayerStats]:
        """Per-layer `LayerStats` of the last step (reading them synchronises with the device)."""
        return [record.read() for record in self.records]


__all__ = ["LayerStats", "StepRecord", "StepStatistics"]
