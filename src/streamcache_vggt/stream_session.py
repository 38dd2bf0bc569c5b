"""`StreamVGGTSession`: the state of a set of streams between frames (after sam2_video's inference session).

A session holds the cache, the frame counter and the per-stream state that the streaming loop keeps beside the
cache (dynamic anchors, streaming tracks). It can be saved to a single safetensors file (tensors plus JSON
metadata in the header) and resumed later: a resumed stream continues bit-identically to an uninterrupted one.
"""

from __future__ import annotations

import json
import os
from typing import Any

import torch

from .cache_anchors import AnchorPolicy, AnchorState
from .cache_streamvggt import StreamVGGTCache
from .configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig

SESSION_FORMAT_VERSION = 1


class StreamVGGTSession:
    """Streaming state of ``B`` streams for one model.

    Args:
        config: the model config.
        cache_config: per-session cache settings (default ``config.cache_config``).
        cache: an existing cache to continue (its cache config wins).
        device / dtype: where and in which precision frames are fed to the model.
    """

    def __init__(
        self,
        config: StreamVGGTConfig,
        cache_config: StreamCacheConfig | None = None,
        cache: StreamVGGTCache | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ):
        self.config = config
        self.cache = cache if cache is not None else StreamVGGTCache(config, cache_config)
        self.device = torch.device(device) if device is not None else None
        self.dtype = dtype
        # Per-stream state kept by the streaming loop beside the cache (tracks); plain tensors or JSON.
        self.stream_state: dict[str, Any] = {}
        self.anchor_policy = AnchorPolicy.from_cache_config(self.cache.cache_config)
        self.anchor_state: AnchorState | None = None

    @property
    def cache_config(self) -> StreamCacheConfig:
        return self.cache.cache_config

    @property
    def frames_seen(self) -> int:
        return self.cache.frames_seen

    def after_step(self, output) -> None:
        """Bookkeeping after each streamed frame, once the heads have predicted it: dynamic anchors.

        Anchors only matter when the cache is bounded and the model predicts depth and cameras.
        """
        if not self.cache.compressor.bounded or output.depth is None or output.extrinsics is None:
            return
        self.anchor_state = self.anchor_policy.after_frame(self.cache, self.anchor_state, output)

    @property
    def anchors(self) -> torch.Tensor | None:
        """``[B, K_max]`` frame indices of the current history anchors (``-1`` = empty)."""
        return None if self.anchor_state is None else self.anchor_state.anchors

    def reset(self) -> None:
        """Forget everything: the next frame starts new streams."""
        self.cache.reset()
        self.stream_state.clear()
        self.anchor_state = None

    # -- persistence ------------------------------------------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> None:
        """Write the session to one ``.safetensors`` file (tensors + JSON metadata in its header)."""
        from safetensors.torch import save_file

        tensors, cache_meta = self.cache.export_state()
        if self.anchor_state is not None:
            tensors.update({k: v.contiguous().cpu() for k, v in self.anchor_state.to_dict().items()})
        tracker_meta = None
        if self.cache.tracker is not None:
            tracker_tensors, tracker_meta = self.cache.tracker.export_state()
            tensors.update({f"tracker.{k}": v for k, v in tracker_tensors.items()})
        state_meta = {}
        for key, value in self.stream_state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"stream_state.{key}"] = value.detach().contiguous().cpu()
            else:
                state_meta[key] = value
        metadata = {
            "format_version": SESSION_FORMAT_VERSION,
            "cache": cache_meta,
            "cache_config": self.cache_config.to_dict(),
            "stream_state": state_meta,
            "tracker": tracker_meta,
            "model_type": self.config.model_type,
        }
        save_file(tensors, os.fspath(path), metadata={"streamvggt_session": json.dumps(metadata)})

    @classmethod
    def load(cls, path: str | os.PathLike, model, device: torch.device | str | None = None) -> "StreamVGGTSession":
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
        device = torch.device(device) if device is not None else next(model.parameters()).device
        cache = StreamVGGTCache.from_state(model.config, cache_config, tensors, metadata["cache"], device)
        if metadata.get("tracker") is not None:
            if getattr(model, "track_head", None) is None:
                raise ValueError(f"{path} holds streaming tracks but the model has no track head")
            from .track_streaming import StreamingTracker

            tracker_tensors = {k[len("tracker.") :]: v for k, v in tensors.items() if k.startswith("tracker.")}
            cache.tracker = StreamingTracker.from_state(
                model.track_head.tracker, tracker_tensors, metadata["tracker"], device
            )
        session = cls(model.config, cache=cache, device=device)
        session.stream_state.update(metadata["stream_state"])
        anchor_tensors = {k: v.to(device) for k, v in tensors.items() if k.startswith("anchors.")}
        session.anchor_state = AnchorState.from_dict(anchor_tensors)
        for key, tensor in tensors.items():
            if key.startswith("stream_state."):
                session.stream_state[key[len("stream_state.") :]] = tensor.to(device)
        return session


__all__ = ["StreamVGGTSession"]
