"""The generate-like streaming loop: ``model.stream(frames)`` yields one `StreamVGGTOutput` per frame.

The loop follows `GenerationMixin`'s skeleton: prepare (options -> cache config, session), run one
``model(frame, session=session)`` step per frame, hand every output to an optional streamer (``put`` / ``end``, like
transformers' `BaseStreamer`) and stop at ``max_frames``. It runs under `torch.inference_mode()`. A session
(`StreamVGGTSession`) is the one way to stream, as in sam2_video: ``cache=`` and ``use_cache=`` (what a transformers
user reaches for) are refused with an error naming ``session=`` (`refuse_cache_arguments`).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterable, Iterator
from typing import Any, Protocol

import numpy as np
import torch

from .configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig
from .input_checks import scale_integer_pixels
from .outputs import StreamVGGTOutput
from .stream_session import StreamVGGTSession

logger = logging.getLogger(__name__)

NON_CAUSAL_STREAM_WARNING = (
    "model.stream on a non-causal (VGGT) config: streaming uses the frame-causal attention pattern, which these "
    "weights were not trained for; use a StreamVGGT checkpoint (or convert with --causal if this is one)."
)


@functools.cache
def _warn_once(message: str) -> None:
    logger.warning(message)


def warn_if_not_causal(config: StreamVGGTConfig) -> None:
    """Warn once per process that streaming a non-causal (VGGT) config uses an attention it was not trained for."""
    if not config.causal:
        _warn_once(NON_CAUSAL_STREAM_WARNING)


class _StreamingModel(Protocol):
    """What the mixin needs from the model it is mixed into (`StreamVGGTModel`)."""

    @property
    def config(self) -> StreamVGGTConfig: ...

    @property
    def device(self) -> torch.device: ...

    @property
    def dtype(self) -> torch.dtype: ...

    def __call__(self, *args: Any, **kwargs: Any) -> Any: ...

    def new_session(
        self, cache_config: StreamCacheConfig | dict | None = None, compile: bool | dict[str, Any] = False,
        **options: Any,
    ) -> StreamVGGTSession: ...


#: The cache arguments a transformers user reaches for (``use_cache=True``, ``past_key_values``-style ``cache=``), and
#: why this model does not stream with them: the session holds the cache *and* the per-stream state beside it (dynamic
#: anchors, streaming tracks), which a bare cache would silently stream without.
REFUSED_CACHE_ARGUMENTS = {
    "cache": "a bare cache keeps no dynamic anchors or tracks",
    "use_cache": "the session makes and keeps the cache",
}


def refuse_cache_arguments(arguments: dict[str, Any], where: str) -> None:
    """A one-line `TypeError` naming ``session=`` for ``cache=`` / ``use_cache=`` (streaming is ``session=`` only)."""
    refused = sorted(set(arguments) & set(REFUSED_CACHE_ARGUMENTS))
    if refused:
        reasons = "; ".join(REFUSED_CACHE_ARGUMENTS[name] for name in refused)
        raise TypeError(
            f"{where} got {', '.join(f'{name}=' for name in refused)}, which this model does not stream with "
            f"({reasons}); stream with session=model.new_session(...) (or model.load_session(path)) instead: a "
            "session holds the cache and the per-stream state"
        )


def resolve_cache_config(
    base: StreamCacheConfig | dict | None, cache_config: StreamCacheConfig | dict | None = None, **overrides: Any
) -> StreamCacheConfig:
    """A per-stream cache config: ``base`` updated by a `StreamCacheConfig`/dict and by field overrides."""
    # Duck-typed: with remote code the config's sub-config may come from another copy of this module.
    values = dict(base or {}) if isinstance(base, dict) or base is None else base.to_dict()
    if cache_config is not None:
        values.update(cache_config.to_dict() if isinstance(cache_config, StreamCacheConfig) else dict(cache_config))
    unknown = sorted(set(overrides) - StreamCacheConfig.option_names())
    if unknown:
        raise TypeError(f"unknown streaming options {unknown}; cache options are the fields of StreamCacheConfig")
    values.update(overrides)
    return StreamCacheConfig.from_options(values)


class FrameConverter:
    """Turns one user frame into ``[B, 3, H, W]`` float pixels in [0, 1].

    Tensors (``[3, H, W]`` or ``[B, 3, H, W]``, already preprocessed) pass through, ``uint8`` / ``uint16`` ones scaled
    to [0, 1] first (`input_checks`); PIL images and numpy arrays go through the model's `StreamVGGTImageProcessor`
    (official VGGT preprocessing).
    """

    def __init__(self, config: StreamVGGTConfig, processor: Any = None):
        self.config = config
        self.processor = processor

    def _processor(self) -> Any:
        if self.processor is None:
            from .image_processing_streamvggt import StreamVGGTImageProcessor

            self.processor = StreamVGGTImageProcessor.from_model_config(self.config)
        return self.processor

    def __call__(self, frame: Any) -> torch.Tensor:
        if isinstance(frame, torch.Tensor):
            # Scale integer frames before the cast to the model dtype (which would keep 0..255 values raw).
            pixels = scale_integer_pixels(frame, "a streamed frame")
        elif isinstance(frame, np.ndarray) or hasattr(frame, "convert"):  # numpy array or PIL image
            pixels = self._processor()(images=[frame], return_tensors="pt")["pixel_values"]
        else:
            raise ValueError(
                f"unsupported frame type {type(frame).__name__}; expected a torch.Tensor [3,H,W] / [B,3,H,W], "
                "a PIL image or a numpy array"
            )
        if pixels.dim() == 3:
            pixels = pixels.unsqueeze(0)
        if pixels.dim() != 4:
            raise ValueError(f"a streamed frame must be [3, H, W] or [B, 3, H, W], got shape {tuple(pixels.shape)}")
        return pixels


class StreamVGGTStreamingMixin:
    """Adds ``stream`` to `StreamVGGTModel` (which builds the sessions it streams: ``new_session``)."""

    @torch.inference_mode()
    def stream(
        self: _StreamingModel,
        frames: Iterable[Any],
        query_points: torch.Tensor | None = None,
        *,
        session: StreamVGGTSession | None = None,
        cache_config: StreamCacheConfig | dict | None = None,
        streamer: Any = None,
        max_frames: int | None = None,
        progress: bool = False,
        processor: Any = None,
        compile: bool | dict[str, Any] = False,
        **options: Any,
    ) -> Iterator[StreamVGGTOutput]:
        """Stream ``frames`` one at a time; yields a `StreamVGGTOutput` (S = 1) per frame.

        Args:
            frames: an iterable of frames: ``[B, 3, H, W]`` / ``[3, H, W]`` tensors in [0, 1], PIL images or numpy
                arrays (those are preprocessed with the model's image processor).
            query_points: ``[B, N, 2]`` pixel (x, y) in the first streamed frame, to track (needs the track head).
            session: a `StreamVGGTSession` to continue (holds the cache and per-stream state); otherwise a new one
                is made from ``cache_config`` / ``options`` (``model.new_session``).
            cache_config / **options: per-stream cache settings, e.g. ``compressor="evict", budget=20000``.
            streamer: an object with ``put(output)`` and ``end()``.
            max_frames: stop after this many frames.
            progress: show a tqdm progress bar (frames, FPS, cache size).
            processor: the image processor for PIL/numpy frames (default: built from the config).
            compile: run every step after the first through `torch.compile` (``True`` or a dict of its options);
                the cache keeps static shapes, so the compiled step never recompiles (see `docs/devices.md`).
        """
        # 1. prepare: resolve the per-stream cache config and the session holding the cache
        refuse_cache_arguments(options, "model.stream()")
        warn_if_not_causal(self.config)
        if session is None:
            session = self.new_session(cache_config, compile=compile, **options)
        elif cache_config is not None or options:
            raise ValueError("pass either a session or cache options, not both (the session holds its cache config)")
        elif compile and not session.compile:
            raise ValueError("this session was created without compile: pass compile=True to new_session instead")
        convert = FrameConverter(self.config, processor)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=max_frames, unit="frame", desc="streaming")
        # 2. the per-frame loop
        try:
            for step, frame in enumerate(frames):
                if max_frames is not None and step >= max_frames:
                    break
                pixels = convert(frame).to(device=self.device, dtype=self.dtype)
                # Queries start tracks on the first streamed frame; later frames continue them.
                queries = query_points if step == 0 else None
                output = self(pixels.unsqueeze(1), query_points=queries, session=session)  # the whole step
                if streamer is not None:
                    streamer.put(output)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(cache_mb=f"{session.cache.memory_bytes() / 2**20:.1f}")
                yield output
        finally:
            if bar is not None:
                bar.close()
        if streamer is not None:
            streamer.end()


__all__ = [
    "FrameConverter",
    "REFUSED_CACHE_ARGUMENTS",
    "StreamVGGTStreamingMixin",
    "refuse_cache_arguments",
    "resolve_cache_config",
    "warn_if_not_causal",
]
