"""`StreamVGGTSession`: the state of a set of streams between frames (after sam2_video's inference session).

A session holds the cache (the KV storage), the frame counter and the per-stream state that the streaming loop keeps
beside the cache: the dynamic anchors (`AnchorPolicy`, `AnchorState`) and the streaming point tracker. The model's
forward takes the session explicitly (``model(frames, session=session)``), as sam2_video's forward takes its
inference session. A session can be saved to a single safetensors file (tensors plus JSON metadata in the header)
and resumed later: a resumed stream continues bit-identically to an uninterrupted one.
"""

from __future__ import annotations

import json
import os
from typing import TYPE_CHECKING, Any

import torch

from .cache_anchors import AnchorPolicy, AnchorState
from .cache_streamvggt import StreamVGGTCache
from .configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig

if TYPE_CHECKING:
    from .modeling_streamvggt import StreamVGGTModel
    from .outputs import StreamVGGTOutput
    from .track_streaming import StreamingTracker

SESSION_FORMAT_VERSION = 1


class StreamVGGTSession:
    """Streaming state of ``B`` streams for one model.

    Args:
        config (`StreamVGGTConfig`): the model config.
        cache_config (`StreamCacheConfig`, *optional*): per-session cache settings (default ``config.cache_config``).
        cache (`StreamVGGTCache`, *optional*): an existing cache to continue (its cache config wins).
        device (`torch.device` or `str`, *optional*), dtype (`torch.dtype`, *optional*): where and in which
            precision frames are fed to the model.
        compile (`bool` or `dict`, defaults to `False`): run every step after the first through `torch.compile`
            (a dict: the options for `torch.compile`, e.g. ``{"mode": "max-autotune"}``); the cache then keeps
            static shapes (fixed-capacity buffers with a validity mask), so no step recompiles.

    Attributes:
        cache (`StreamVGGTCache`): the KV storage of the streams.
        tracker (`StreamingTracker`, *optional*): the streaming point tracker, once query points were given.
        anchor_policy (`AnchorPolicy`) and anchor_state (`AnchorState`, *optional*): dynamic anchor protection.
    """

    def __init__(
        self,
        config: StreamVGGTConfig,
        cache_config: StreamCacheConfig | None = None,
        cache: StreamVGGTCache | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        compile: bool | dict[str, Any] = False,
    ):
        self.config = config
        self.compile = bool(compile)
        self.compile_options: dict[str, Any] = dict(compile) if isinstance(compile, dict) else {}
        if cache is None:
            cache = StreamVGGTCache(config, cache_config, static_shapes=self.compile)
        elif self.compile and not cache.static_shapes:
            if cache.frames_seen:
                raise ValueError("compile=True needs a cache with static shapes from its first frame")
            cache.static_shapes = True
        self.cache = cache
        self.device = torch.device(device) if device is not None else None
        self.dtype = dtype
        self.tracker: StreamingTracker | None = None
        self.anchor_policy = AnchorPolicy.from_cache_config(self.cache.cache_config)
        self.anchor_state: AnchorState | None = None

    @property
    def cache_config(self) -> StreamCacheConfig:
        return self.cache.cache_config

    @property
    def frames_seen(self) -> int:
        return self.cache.frames_seen

    def after_step(self, output: StreamVGGTOutput) -> None:
        """Bookkeeping after each streamed frame, once the heads have predicted it: dynamic anchors.

        Anchors only matter when the cache is bounded and the model predicts depth and cameras.
        """
        if not self.cache.compressor.bounded or output.depth is None or output.extrinsics is None:
            return
        frames = output.frame_indices.shape[0] if output.frame_indices is not None else 1
        first_frame = self.cache.frames_seen - frames  # known on the host: no read of output.frame_indices
        self.anchor_state = self.anchor_policy.after_frame(self.cache, self.anchor_state, output, first_frame)

    @property
    def anchors(self) -> torch.Tensor | None:
        """``[B, K_max]`` frame indices of the current history anchors (``-1`` = empty)."""
        return None if self.anchor_state is None else self.anchor_state.anchors

    def reset(self) -> None:
        """Forget everything: the next frame starts new streams."""
        self.cache.reset()
        self.tracker = None
        self.anchor_state = None

    # -- persistence ------------------------------------------------------------------------------------------------

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the session to one ``.safetensors`` file (tensors + JSON metadata in its header)."""
        from safetensors.torch import save_file

        tensors, cache_meta = self.cache.export_state()
        if self.anchor_state is not None:
            tensors.update({k: v.contiguous().cpu() for k, v in self.anchor_state.to_dict().items()})
        tracker_meta = None
        if self.tracker is not None:
            tracker_tensors, tracker_meta = self.tracker.export_state()
            tensors.update({f"tracker.{k}": v for k, v in tracker_tensors.items()})
        metadata = {
            "format_version": SESSION_FORMAT_VERSION,
            "cache": cache_meta,
            "cache_config": self.cache_config.to_dict(),
            "tracker": tracker_meta,
            "model_type": self.config.model_type,
        }
        save_file(tensors, os.fspath(path), metadata={"streamvggt_session": json.dumps(metadata)})

    @classmethod
    def load(
        cls, path: str | os.PathLike[str], model: StreamVGGTModel, device: torch.device | str | None = None
    ) -> "StreamVGGTSession":
        """Resume a session saved with `save` for ``model`` (a `StreamVGGTModel`)."""
        from safetensors import safe_open

        path = os.fspath(path)
        with safe_open(path, framework="pt") as handle:
            header = handle.metadata() or {}
            if "streamvggt_session" not in header:
                raise ValueError(f"{path} is not a StreamVGGT session file (no 'streamvggt_session' metadata)")
            metadata = json.loads(header["streamvggt_session"])
            tensors = {key: handle.get_tensor(key) for key in handle.keys()}
        if metadata.get("format_version") != SESSION_FORMAT_VERSION:
            raise ValueError(f"{path}: unsupported session format {metadata.get('format_version')}")
        cache_config = StreamCacheConfig.from_options(metadata["cache_config"])
        target = torch.device(device) if device is not None else next(model.parameters()).device
        cache = StreamVGGTCache.from_state(model.config, cache_config, tensors, metadata["cache"], target)
        session = cls(model.config, cache=cache, device=target)
        if metadata.get("tracker") is not None:
            if model.track_head is None:
                raise ValueError(f"{path} holds streaming tracks but the model has no track head")
            from .track_streaming import StreamingTracker

            tracker_tensors = {k[len("tracker.") :]: v for k, v in tensors.items() if k.startswith("tracker.")}
            session.tracker = StreamingTracker.from_state(
                model.track_head.tracker, tracker_tensors, metadata["tracker"], target
            )
        anchor_tensors = {k: v.to(target) for k, v in tensors.items() if k.startswith("anchors.")}
        session.anchor_state = AnchorState.from_dict(anchor_tensors)
        return session


__all__ = ["SESSION_FORMAT_VERSION", "StreamVGGTSession"]
