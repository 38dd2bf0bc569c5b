"""Per-layer token budgets of the streaming cache (`docs/cache.md` §7).

``uniform``: ``B_l = floor(B / L)``. ``dynamic`` (OVGGT): every layer first gets its *floor* — the most tokens
protection can ever hold (frame 0 plus ``K_max`` anchors' shares) plus one frame — and the rest of ``B`` is split by
``softmax_l((1 - s_l) / T)`` where ``s_l`` is the mean ranking score of layer ``l`` at its last compression (a layer
whose stored tokens rank low keeps more of them). ``sum_l B_l <= B`` always; the statistics reset with the cache.
"""

from __future__ import annotations

import math

import torch

from .configuration_streamvggt import StreamCacheConfig


def anchor_share(cache_config: StreamCacheConfig, grid_size: tuple[int, int]) -> int:
    """Tokens one history anchor protects: the top ``eta`` fraction of its patches plus its camera token."""
    return math.ceil(cache_config.anchor_eta * grid_size[0] * grid_size[1]) + 1


class BudgetAllocator:
    """Computes ``B_l`` for the ``L`` global layers; validated once the frame size is known."""

    def __init__(self, cache_config: StreamCacheConfig, num_layers: int):
        self.cache_config = cache_config
        self.num_layers = num_layers
        self.floor: int | None = None
        self.mean_scores: list[float | None] = [None] * num_layers
        self.budgets: list[int] = []

    def configure(self, tokens_per_frame: int, grid_size: tuple[int, int]) -> None:
        """Check that the budget can hold the protected set plus one frame; raise a configuration error if not."""
        config = self.cache_config
        protected_max = tokens_per_frame + config.anchor_max * anchor_share(config, grid_size)
        floor = protected_max + tokens_per_frame
        per_layer = config.budget // self.num_layers
        if per_layer < floor:
            raise ValueError(
                f"cache budget {config.budget} is too small for this stream: {self.num_layers} global layers x "
                f"{floor} tokens are needed ({tokens_per_frame} tokens of frame 0 + {config.anchor_max} anchors x "
                f"{anchor_share(config, grid_size)} protected tokens + one {tokens_per_frame}-token frame), i.e. "
                f"budget >= {self.num_layers * floor}; got {per_layer} per layer. Raise `budget`, lower "
                "`anchor_max`/`anchor_eta`, or use smaller frames"
            )
        self.floor = floor  # only once valid: a rejected stream leaves the allocator as it was
        self.reallocate()

    def reallocate(self) -> None:
        """Recompute the budgets (at the start of every step) from the last observed layer scores."""
        config = self.cache_config
        if config.budget_allocation == "uniform" or any(s is None for s in self.mean_scores):
            # Uniform until every layer has been compressed once (the dynamic split starts uniform).
            if config.budget_allocation == "uniform":
                self.budgets = [config.budget // self.num_layers] * self.num_layers
                return
            spare = config.budget - self.num_layers * self.floor
            self.budgets = [self.floor + spare // self.num_layers] * self.num_layers
            return
        scores = torch.tensor(self.mean_scores, dtype=torch.float64)
        weights = torch.softmax((1.0 - scores) / config.budget_temperature, dim=0)
        spare = config.budget - self.num_layers * self.floor
        self.budgets = [self.floor + int(math.floor(spare * w)) for w in weights.tolist()]

    def layer_budget(self, layer_idx: int) -> int:
        return self.budgets[layer_idx]

    def observe(self, layer_idx: int, mean_score: float) -> None:
        self.mean_scores[layer_idx] = mean_score

    def reset(self) -> None:
        self.floor = None
        self.mean_scores = [None] * self.num_layers
        self.budgets = []

    def state(self) -> dict:
        return {"floor": self.floor, "mean_scores": self.mean_scores, "budgets": self.budgets}

    def load_state(self, state: dict) -> None:
        self.floor, self.mean_scores, self.budgets = state["floor"], list(state["mean_scores"]), list(state["budgets"])


__all__ = ["BudgetAllocator", "anchor_share"]
