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

    Subclasses implement `split` (the budgets once the floor is known) and `max_layer_budget` (the largest budget
    a layer can get, which sizes its preallocated buffers). Use `from_cache_config` (or
    ``BUDGET_ALLOCATORS.from_cache_config(name, cache_config, num_layers)``) to build one. The layers' mean ranking
    scores are kept on the device they are observed on, so observing them never synchronises with the host.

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

    #: Whether the per-layer budgets move between steps (the storage then keeps a slack of room for them to move:
    #: `cache_sizing.pool_slack`).
    moving: bool = True

    def __init__(self, budget: int, num_layers: int, anchor_max: int = 3, anchor_eta: float = 0.05):
        self.budget = budget
        self.num_layers = num_layers
        self.anchor_max = anchor_max
        self.anchor_eta = anchor_eta
        self.floor: int | None = None
        self._budgets: list[int] | torch.Tensor = []
        self._scores: torch.Tensor | None = None  # [L] float64, the last observed mean ranking score per layer
        self._observed: torch.Tensor | None = None  # [L] bool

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

    def _configured_floor(self) -> int:
        if self.floor is None:
            raise RuntimeError("the budget allocator is not configured yet (configure() runs on the first frame)")
        return self.floor

    def reallocate(self) -> None:
        """Recompute the budgets (at the start of every step) from the last observed layer scores."""
        self._budgets = self.split(self._configured_floor())

    def split(self, floor: int) -> list[int] | torch.Tensor:
        """The per-layer budgets: a Python list, or an int64 tensor on the scores' device (no host sync)."""
        raise NotImplementedError

    def max_layer_budget(self) -> int:
        """The largest budget any layer can be given (sizes the layers' buffers)."""
        raise NotImplementedError

    def min_layer_budget(self) -> int:
        """The smallest budget any layer can be given."""
        return self._configured_floor()

    @property
    def budgets(self) -> list[int]:
        """The current per-layer budgets as Python ints (reads them from the device if they live there)."""
        budgets = self._budgets
        return budgets.tolist() if isinstance(budgets, torch.Tensor) else list(budgets)

    @property
    def budget_tensor(self) -> torch.Tensor | None:
        """The current budgets when they live on the device (``[L]`` int64), else `None`."""
        return self._budgets if isinstance(self._budgets, torch.Tensor) else None

    def prepare(self, device: torch.device) -> None:
        """Keep the observed scores on ``device`` from now on, creating them (none observed) if needed.

        A static-shape cache calls this before every step, outside the compiled part, so that a compiled step always
        finds the same state (tensors on the model's device), whether the stream is new or resumed.
        """
        if self._scores is None or self._observed is None:
            self._scores = torch.zeros(self.num_layers, dtype=_score_dtype(device), device=device)
            self._observed = torch.zeros(self.num_layers, dtype=torch.bool, device=device)
        elif self._scores.device != device:
            self._scores, self._observed = self._scores.to(device), self._observed.to(device)

    def observe(
        self, layer_idx: int, mean_score: float | torch.Tensor, observed: bool | torch.Tensor = True
    ) -> None:
        """Record layer ``layer_idx``'s mean ranking score at a compression (where ``observed``, a device bool)."""
        device = mean_score.device if isinstance(mean_score, torch.Tensor) else torch.device("cpu")
        if self._scores is None or self._observed is None:
            self._scores = torch.zeros(self.num_layers, dtype=_score_dtype(device), device=device)
            self._observed = torch.zeros(self.num_layers, dtype=torch.bool, device=device)
        elif self._scores.device != device:  # e.g. a resumed session's scores meet the model's device once
            self._scores, self._observed = self._scores.to(device), self._observed.to(device)
        value = torch.as_tensor(mean_score, dtype=self._scores.dtype, device=device)
        if isinstance(observed, bool):
            if observed:
                self._scores[layer_idx] = value
                self._observed[layer_idx] = True
            return
        self._scores[layer_idx] = torch.where(observed, value, self._scores[layer_idx])
        self._observed[layer_idx] = self._observed[layer_idx] | observed

    @property
    def mean_scores(self) -> list[float | None]:
        """The last observed mean ranking score per layer (`None` before a layer's first compression)."""
        if self._scores is None or self._observed is None:
            return [None] * self.num_layers
        return [s if o else None for s, o in zip(self._scores.tolist(), self._observed.tolist())]

    def reset(self) -> None:
        self.floor = None
        self._scores = self._observed = None
        self._budgets = []

    def state(self) -> dict[str, Any]:
        return {"floor": self.floor, "mean_scores": self.mean_scores, "budgets": self.budgets}

    def load_state(self, state: dict[str, Any]) -> None:
        self.floor = state["floor"]
        self._scores = self._observed = None
        for layer_idx, score in enumerate(state["mean_scores"]):
            if score is not None:
                self.observe(layer_idx, float(score))
        self._budgets = list(state["budgets"])


def _score_dtype(device: torch.device) -> torch.dtype:
    return torch.float32 if device.type == "mps" else torch.float64  # MPS has no float64


@BUDGET_ALLOCATORS.register("uniform")
class UniformBudgetAllocator(BudgetAllocator):
    """``B_l = floor(B / L)`` for every layer; observations do not move it."""

    moving = False

    def split(self, floor: int) -> list[int]:
        return [self.budget // self.num_layers] * self.num_layers

    def max_layer_budget(self) -> int:
        return self.budget // self.num_layers

    def min_layer_budget(self) -> int:
        return self.budget // self.num_layers


@BUDGET_ALLOCATORS.register("dynamic")
class DynamicBudgetAllocator(BudgetAllocator):
    """Floors first, the spare split by ``softmax_l((1 - s_l) / T)``; uniform until every layer was compressed.

    The split is computed where the scores live (the model's device), so a step never waits for the host; the
    cache reads the budgets back only where it needs Python ints.

    Parameters
    ----------
    budget, num_layers, anchor_max, anchor_eta
        As for `BudgetAllocator`.
    temperature : float, default 0.5
        ``T`` (``budget_temperature``).
    max_mean_score : float, default 0.5
        The largest mean ranking score a layer can have: ``max(beta, 1 - beta)`` for the hybrid ranking (its
        candidates rank in ``[0, beta]`` and ``[0, 1 - beta]``). It bounds the largest share a layer can get,
        ``1 / (1 + (L - 1) exp(-max_mean_score / T))`` of the spare, which sizes the preallocated buffers.
    """

    def __init__(
        self,
        budget: int,
        num_layers: int,
        anchor_max: int = 3,
        anchor_eta: float = 0.05,
        temperature: float = 0.5,
        max_mean_score: float = 0.5,
    ):
        super().__init__(budget, num_layers, anchor_max, anchor_eta)
        self.temperature = temperature
        self.max_mean_score = max_mean_score

    @classmethod
    def from_cache_config(cls, cache_config: StreamCacheConfig, num_layers: int) -> "DynamicBudgetAllocator":
        return cls(
            cache_config.budget,
            num_layers,
            cache_config.anchor_max,
            cache_config.anchor_eta,
            temperature=cache_config.budget_temperature,
            max_mean_score=max(cache_config.hybrid_beta, 1.0 - cache_config.hybrid_beta),
        )

    def split(self, floor: int) -> list[int] | torch.Tensor:
        spare = self.budget - self.num_layers * floor
        uniform = floor + spare // self.num_layers
        if self._scores is None or self._observed is None:  # the dynamic split starts uniform
            return [uniform] * self.num_layers
        weights = torch.softmax((1.0 - self._scores) / self.temperature, dim=0)
        dynamic = floor + torch.floor(spare * weights).long()
        budgets = torch.where(self._observed.all(), dynamic, torch.full_like(dynamic, uniform))
        # Never above the largest share (reached only by scores outside [0, max_mean_score]: a safety net).
        return budgets.clamp_max(self.max_layer_budget())

    def max_layer_budget(self) -> int:
        floor = self._configured_floor()
        spare = self.budget - self.num_layers * floor
        share = 1.0 / (1.0 + (self.num_layers - 1) * math.exp(-self.max_mean_score / self.temperature))
        return floor + math.floor(spare * share) + 1  # +1: float rounding of the softmax at the boundary


@BUDGET_ALLOCATORS.register("softmax")
class SoftmaxBudgetAllocator(BudgetAllocator):
    """``B_l = int(B * softmax_l((1 - s_l) / T))`` with no floor (the OVGGT and InfiniteVGGT codes).

    ``s_l`` is layer ``l``'s score at its last compression (0 before its first: an equal split), and the budgets
    are computed in float32 and truncated toward zero, as the upstream ``_calculate_dynamic_budgets`` does (so they
    sum to at most ``B``). A budget may fall below what a layer protects; the layer then keeps its protected tokens
    only (`cache_selection.compress_without_ffn_scores`) — where the InfiniteVGGT code crashes (a negative top-k) and
    OVGGT's keeps its prefix.

    The scores are similarities or scores in ``[-1, 1]`` (`score_key_diversity`, `score_repr_shift`), so
    ``(1 - s_l) / T`` lies in ``[0, 2 / T]`` and no layer gets more than ``B / (1 + (L - 1) exp(-2 / T))``, which
    sizes the buffers.
    """

    def __init__(self, budget: int, num_layers: int, anchor_max: int = 3, anchor_eta: float = 0.05,
                 temperature: float = 0.5):
        super().__init__(budget, num_layers, anchor_max, anchor_eta)
        self.temperature = temperature

    @classmethod
    def from_cache_config(cls, cache_config: StreamCacheConfig, num_layers: int) -> "SoftmaxBudgetAllocator":
        return cls(cache_config.budget, num_layers, cache_config.anchor_max, cache_config.anchor_eta,
                   temperature=cache_config.budget_temperature)

    def configure(self, tokens_per_frame: int, grid_size: tuple[int, int]) -> None:
        """No floor to check: any budget runs (a layer below its protected tokens keeps those only)."""
        self.floor = 0
        self.reallocate()

    def split(self, floor: int) -> list[int]:
        scores = torch.zeros(self.num_layers, dtype=torch.float32)
        if self._scores is not None and self._observed is not None:
            scores = torch.where(self._observed.cpu(), self._scores.cpu().float(), scores)
        proportions = torch.softmax((1.0 - scores) / self.temperature, dim=0)
        return (proportions * self.budget).int().tolist()

    def max_layer_budget(self) -> int:
        share = 1.0 / (1.0 + (self.num_layers - 1) * math.exp(-2.0 / self.temperature))
        return math.floor(self.budget * share) + 1  # +1: float32 rounding at the boundary


__all__ = [
    "BUDGET_ALLOCATORS",
    "BudgetAllocator",
    "DynamicBudgetAllocator",
    "SoftmaxBudgetAllocator",
    "UniformBudgetAllocator",
    "anchor_share",
]
