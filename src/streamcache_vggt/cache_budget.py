"""Per-layer token budgets of the streaming cache (`docs/cache.md`, "Budgets"), one registered policy per split.

``uniform``: ``B_l = floor(B / L)``. ``dynamic`` (OVGGT): every layer first gets its *floor* — the most tokens
protection can ever hold (frame 0 plus ``K_max`` anchors' shares) plus one frame — and the rest of ``B`` is split by
``softmax_l((1 - s_l) / T)`` where ``s_l`` is the mean ranking score of layer ``l`` at its last compression (a layer
whose stored tokens rank low keeps more of them). ``sum_l B_l <= B`` always; the statistics reset with the cache.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, TypeVar

import torch

from .registry import Registry

if TYPE_CHECKING:
    from .configuration_streamvggt import StreamCacheConfig

BUDGET_ALLOCATORS = Registry("budget allocation")

AllocatorT = TypeVar("AllocatorT", bound="BudgetAllocator")


def anchor_share(anchor_eta: float, grid_size: tuple[int, int]) -> int:
    """Tokens one history anchor protects: the top ``eta`` fraction of its patches plus its camera token."""
    return math.ceil(anchor_eta * grid_size[0] * grid_size[1]) + 1


class BudgetAllocator:
    """Computes ``B_l`` for the ``L`` global layers; validated once the frame size is known.

    Subclasses implement `split` (the budgets once the floor is known). Use `from_cache_config` (or
    ``BUDGET_ALLOCATORS.from_cache_config(name, cache_config, num_layers)``) to build one.

    Parameters
    ----------
    budget : int
        ``B``, stored tokens summed over the layers.
    num_layers : int
        ``L``, the global layers.
    anchor_max : int, default 3
        ``K_max``, history anchors whose protected tokens every layer must be able to hold.
    anchor_eta : float, default 0.05
        Fraction of an anchor's patches it protects.
    """

    def __init__(self, budget: int, num_layers: int, anchor_max: int = 3, anchor_eta: float = 0.05):
        self.budget = budget
        self.num_layers = num_layers
        self.anchor_max = anchor_max
        self.anchor_eta = anchor_eta
        self.floor: int | None = None
        self.mean_scores: list[float | None] = [None] * num_layers
        self.budgets: list[int] = []

    @classmethod
    def from_cache_config(cls: type[AllocatorT], cache_config: StreamCacheConfig, num_layers: int) -> AllocatorT:
        return cls(cache_config.budget, num_layers, cache_config.anchor_max, cache_config.anchor_eta)

    def configure(self, tokens_per_frame: int, grid_size: tuple[int, int]) -> None:
        """Check that the budget can hold the protected set plus one frame; raise a configuration error if not."""
        share = anchor_share(self.anchor_eta, grid_size)
        floor = tokens_per_frame + self.anchor_max * share + tokens_per_frame
        per_layer = self.budget // self.num_layers
        if per_layer < floor:
            raise ValueError(
                f"cache budget {self.budget} is too small for this stream: {self.num_layers} global layers x "
                f"{floor} tokens are needed ({tokens_per_frame} tokens of frame 0 + {self.anchor_max} anchors x "
                f"{share} protected tokens + one {tokens_per_frame}-token frame), i.e. "
                f"budget >= {self.num_layers * floor}; got {per_layer} per layer. Raise `budget`, lower "
                "`anchor_max`/`anchor_eta`, or use smaller frames"
            )
        self.floor = floor  # only once valid: a rejected stream leaves the allocator as it was
        self.reallocate()

    def reallocate(self) -> None:
        """Recompute the budgets (at the start of every step) from the last observed layer scores."""
        if self.floor is None:
            raise RuntimeError("the budget allocator is not configured yet (configure() runs on the first frame)")
        self.budgets = self.split(self.floor)

    def split(self, floor: int) -> list[int]:
        raise NotImplementedError

    def layer_budget(self, layer_idx: int) -> int:
        return self.budgets[layer_idx]

    def observe(self, layer_idx: int, mean_score: float) -> None:
        self.mean_scores[layer_idx] = mean_score

    def reset(self) -> None:
        self.floor = None
        self.mean_scores = [None] * self.num_layers
        self.budgets = []

    def state(self) -> dict[str, Any]:
        return {"floor": self.floor, "mean_scores": self.mean_scores, "budgets": self.budgets}

    def load_state(self, state: dict[str, Any]) -> None:
        self.floor, self.mean_scores, self.budgets = state["floor"], list(state["mean_scores"]), list(state["budgets"])


@BUDGET_ALLOCATORS.register("uniform")
class UniformBudgetAllocator(BudgetAllocator):
    """``B_l = floor(B / L)`` for every layer; observations do not move it."""

    def split(self, floor: int) -> list[int]:
        return [self.budget // self.num_layers] * self.num_layers


@BUDGET_ALLOCATORS.register("dynamic")
class DynamicBudgetAllocator(BudgetAllocator):
    """Floors first, the spare split by ``softmax_l((1 - s_l) / T)``; uniform until every layer was compressed.

    Parameters
    ----------
    budget, num_layers, anchor_max, anchor_eta
        As for `BudgetAllocator`.
    temperature : float, default 0.5
        ``T`` (``budget_temperature``).
    """

    def __init__(
        self, budget: int, num_layers: int, anchor_max: int = 3, anchor_eta: float = 0.05, temperature: float = 0.5
    ):
        super().__init__(budget, num_layers, anchor_max, anchor_eta)
        self.temperature = temperature

    @classmethod
    def from_cache_config(cls, cache_config: StreamCacheConfig, num_layers: int) -> "DynamicBudgetAllocator":
        return cls(
            cache_config.budget,
            num_layers,
            cache_config.anchor_max,
            cache_config.anchor_eta,
            temperature=cache_config.budget_temperature,
        )

    def split(self, floor: int) -> list[int]:
        spare = self.budget - self.num_layers * floor
        observed = [score for score in self.mean_scores if score is not None]
        if len(observed) < self.num_layers:  # the dynamic split starts uniform
            return [floor + spare // self.num_layers] * self.num_layers
        scores = torch.tensor(observed, dtype=torch.float64)
        weights = torch.softmax((1.0 - scores) / self.temperature, dim=0)
        return [floor + int(math.floor(spare * w)) for w in weights.tolist()]


__all__ = [
    "BUDGET_ALLOCATORS",
    "BudgetAllocator",
    "DynamicBudgetAllocator",
    "UniformBudgetAllocator",
    "anchor_share",
]
