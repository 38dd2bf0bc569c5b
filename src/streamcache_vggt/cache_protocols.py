"""The typed seams between the model, the cache and the cache policies (`typing.Protocol`s, for type checking only).

A block only needs to hand its keys/values to a cache and get back what to attend to; the aggregator and the camera
head additionally ask the streaming cache a few questions; a compressor may touch the storage of one layer and
nothing else; the anchor policy protects and releases tokens and reads the heads' predictions. Modules import these
names under ``TYPE_CHECKING`` only, so no runtime dependency follows the arrows.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import torch

if TYPE_CHECKING:
    from .cache_token_meta import TokenMeta
    from .configuration_streamvggt import StreamVGGTConfig


class BlockCache(Protocol):
    """What an attention block needs from a cache: store this step's keys/values, return what to attend to."""

    def update(
        self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Append ``[B, H, n, D]`` keys/values to layer ``layer_idx``; return the keys/values to attend to."""
        ...

    def attention_mask(self, layer_idx: int) -> torch.Tensor | None:
        """Boolean mask (True = attend) of the last update's queries over what it returned; `None` = attend all."""
        ...


class AggregatorCache(BlockCache, Protocol):
    """What the aggregator asks the streaming cache around its global blocks (the model starts the step)."""

    @property
    def step_frame_indices(self) -> torch.Tensor | None: ...

    @property
    def needs_scores(self) -> bool: ...

    def compress(self, layer_idx: int, raw_scores: torch.Tensor | None) -> None: ...


class CameraCache(BlockCache, Protocol):
    """What the camera head asks its streaming caches (one per refinement iteration and trunk block)."""

    def layer_index(self, iteration: int, block: int) -> int: ...


class CompressibleLayer(Protocol):
    """What a compressor may touch: the filled slots of one layer's storage, and the compaction it asks for."""

    @property
    def filled(self) -> int | torch.Tensor: ...

    @property
    def extent(self) -> int: ...

    @property
    def keys(self) -> torch.Tensor: ...

    @property
    def values(self) -> torch.Tensor: ...

    @property
    def meta(self) -> TokenMeta: ...

    def valid_slots(self) -> torch.Tensor | None: ...

    def max_out(self, budget: int | torch.Tensor) -> int: ...

    def keep_slots(
        self, keep: torch.Tensor, new_count: int | torch.Tensor | None = None, max_movers: int | None = None
    ) -> None: ...


class ProtectableCache(Protocol):
    """What the anchor policy may do to a cache: protect and release the tokens of given frames."""

    @property
    def config(self) -> StreamVGGTConfig: ...

    def protect(self, frames: torch.Tensor, token_mask: torch.Tensor) -> None: ...

    def release(self, frames: torch.Tensor) -> None: ...


class FramePredictions(Protocol):
    """What the anchor policy reads from a streamed step's output (`StreamVGGTOutput` provides it)."""

    @property
    def depth(self) -> torch.Tensor | None: ...

    @property
    def depth_conf(self) -> torch.Tensor | None: ...

    @property
    def extrinsics(self) -> torch.Tensor | None: ...

    @property
    def intrinsics(self) -> torch.Tensor | None: ...

    @property
    def frame_indices(self) -> torch.Tensor | None: ...


__all__ = [
    "AggregatorCache",
    "BlockCache",
    "CameraCache",
    "CompressibleLayer",
    "FramePredictions",
    "ProtectableCache",
]
