"""`StreamingReconstructionPipeline`: the ``"streaming-3d-reconstruction"`` pipeline (frames in, 3D out, per frame).

The pipeline is thin (sanitize -> preprocess -> session step -> postprocess): frames are preprocessed with the
model's `StreamVGGTImageProcessor`, each pipeline step is one streaming step of the call's `StreamVGGTSession`
(``model(pixels, session=session)``, the very step ``model.stream`` takes per frame), and every frame is
postprocessed into a dict.

>>> from transformers import pipeline
>>> pipe = pipeline("streaming-3d-reconstruction", model="path/to/converted-model")
>>> for result in pipe("scene.mp4", compressor="evict", budget=5000):
...     result["frame_index"], result["depth"].shape, result["extrinsics"].shape

Inputs and return type of ``pipe(inputs, ...)``:

- a video file, an image folder or a glob pattern (`str` / `os.PathLike`): opened lazily with
  `open_frame_source` (``stride``, ``start``, ``max_frames``, ``on_error``); returns a lazy iterator of dicts;
- a generator or any other iterable of frames (PIL images, NumPy arrays, ``[3, H, W]`` tensors in [0, 1], or
  `Frame` objects from `frame_sources`): returns a lazy iterator, one dict per frame, computed on demand;
- a `list` / `tuple` of frames or a ``[S, 3, H, W]`` tensor: returns a list of dicts (eager, transformers' rule for
  lists);
- a single frame (PIL image, ``[H, W, C]`` array, ``[3, H, W]`` tensor): returns one dict.

Each call starts a new stream (a new `StreamVGGTSession`, kept as ``pipe.session`` for introspection) unless a
``session=`` is given to continue. Shape symbols: ``H, W`` the preprocessed frame size.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch
from transformers import Pipeline

from .configuration_streamvggt import StreamCacheConfig
from .frame_sources import Frame, FrameSource, open_frame_source
from .image_processing_streamvggt import StreamVGGTImageProcessor
from .input_checks import scale_integer_pixels
from .stream_loop import warn_if_not_causal
from .stream_session import StreamVGGTSession

if TYPE_CHECKING:
    from .modeling_streamvggt import StreamVGGTModel

logger = logging.getLogger(__name__)

STREAMING_RECONSTRUCTION_TASK = "streaming-3d-reconstruction"

# Options of `open_frame_source`, used only when the input is a path.
SOURCE_OPTIONS = ("stride", "start", "max_frames", "on_error")
RETURN_TENSORS = ("np", "pt")
# Per-frame prediction fields, with the index that drops the batch and frame dimensions (B = S = 1).
PREDICTION_FIELDS = ("depth", "depth_conf", "world_points", "world_points_conf", "extrinsics", "intrinsics", "pose_enc")


class _PipelineStream:
    """One stream of one pipeline call: its session and the query points not yet started.

    Each frame is one ``model(pixels, session=session)`` call: that call is the whole streaming step (cache update,
    streaming tracks, the session's anchors), exactly the step ``model.stream`` takes per frame.
    """

    def __init__(self, session: StreamVGGTSession, query_points: torch.Tensor | None = None) -> None:
        self.session = session
        self.pending_queries = query_points  # start tracks on the first frame the model accepts

    @torch.inference_mode()  # as `model.stream`: the session's cache tensors are inference tensors
    def step(self, model: Any, pixel_values: torch.Tensor) -> Any:
        pixels = pixel_values.to(device=model.device, dtype=model.dtype).unsqueeze(1)  # [1, 1, 3, H, W]
        # A rejected frame raises before the cache changes (the model validates first): the stream stays usable.
        output = model(pixels, query_points=self.pending_queries, session=self.session)
        self.pending_queries = None
        return output


class StreamingReconstructionPipeline(Pipeline):
    """Streaming 3D reconstruction with a (Stream)VGGT model and a bounded KV cache.

    Parameters
    ----------
    model : StreamVGGTModel
        The model (``AutoModel`` for a ``streamvggt`` config).
    image_processor : StreamVGGTImageProcessor, optional
        Preprocessing; by default the one saved with the model, else one built from the model config
        (`StreamVGGTImageProcessor.from_model_config`).
    mode : {"crop", "pad"}, optional
        Shortcut to build the default image processor in this preprocessing mode.

    Call options (also accepted at construction, as defaults)
    ----------------------------------------------------------
    stride, start, max_frames, on_error
        Frame selection when the input is a path (see `open_frame_source`); ``max_frames`` also caps other inputs.
    session : StreamVGGTSession, optional
        Continue this session instead of starting a new stream.
    cache_config : StreamCacheConfig or dict, optional
        Per-stream cache settings.
    **cache_options
        Any field of `StreamCacheConfig`, e.g. ``compressor="evict", budget=5000`` (passed to ``model.stream``).
    query_points : torch.Tensor, optional
        ``[N, 2]`` / ``[1, N, 2]`` pixel (x, y) to track in the first frame (models with a track head).
    return_tensors : {"np", "pt"}, default "np"
        Type of the arrays in the results: NumPy (default) or CPU torch tensors.
    compile : bool or dict, default False
        Compile every streaming step after the first with `torch.compile` (a dict: its options); a new stream's
        cache then keeps static shapes (see ``model.stream``).

    Returns
    -------
    dict per frame
        ``frame_index`` (int, index in the stream), ``name``, ``timestamp`` and ``source_index`` (from a `Frame`: its
        file or video frame name, time and index in the source; else ``None``),
        ``image`` (``[H, W, 3]`` ``uint8``, the frame as the model saw it), ``depth [H, W]``, ``depth_conf [H, W]``,
        ``world_points [H, W, 3]``, ``world_points_conf [H, W]``, ``extrinsics [3, 4]`` (camera-from-world, OpenCV
        axes, world = first camera), ``intrinsics [3, 3]`` (pixels of the preprocessed frame), ``pose_enc [9]``;
        plus ``track [N, 2]``, ``vis [N]``, ``track_conf [N]`` when points are tracked. All float arrays are
        float32 on the CPU. A field whose head is disabled is ``None``.
    """

    _load_processor = False  # type: ignore[assignment]  # the base declares these flags as None ("infer")
    _load_image_processor = None  # load the saved processor when there is one; otherwise build it from the config
    _load_feature_extractor = False  # type: ignore[assignment]
    _load_tokenizer = False  # type: ignore[assignment]

    def __init__(self, model, image_processor=None, mode: str | None = None, **kwargs: Any) -> None:
        if image_processor is None:
            options = {} if mode is None else {"mode": mode}
            image_processor = StreamVGGTImageProcessor.from_model_config(model.config, **options)
        elif mode is not None and image_processor.mode != mode:
            raise ValueError(
                f"mode={mode!r} conflicts with the given image processor (mode={image_processor.mode!r}); pass one "
                "of them."
            )
        super().__init__(model=model, image_processor=image_processor, **kwargs)
        self.session: StreamVGGTSession | None = None

    # -- sanitize -----------------------------------------------------------------------------------------------

    def _sanitize_parameters(
        self,
        stride: int | None = None,
        start: int | None = None,
        max_frames: int | None = None,
        on_error: str | None = None,
        session: StreamVGGTSession | None = None,
        cache_config: StreamCacheConfig | dict | None = None,
        query_points: torch.Tensor | None = None,
        return_tensors: str | None = None,
        compile: bool | dict[str, Any] | None = None,
        **cache_options: Any,
    ) -> tuple[dict, dict, dict]:
        unknown = sorted(set(cache_options) - StreamCacheConfig.option_names())
        if unknown:
            raise ValueError(
                f"Unknown option(s) {unknown} for the streaming-3d-reconstruction pipeline; expected frame selection "
                f"({', '.join(SOURCE_OPTIONS)}), session, cache_config, query_points, return_tensors, compile or a "
                "StreamCacheConfig field (compressor, budget, ...)."
            )
        if return_tensors is not None and return_tensors not in RETURN_TENSORS:
            raise ValueError(f"`return_tensors` must be one of {RETURN_TENSORS}, got {return_tensors!r}.")
        preprocess_params = {
            name: value
            for name, value in zip(SOURCE_OPTIONS, (stride, start, max_frames, on_error))
            if value is not None
        }
        forward_params: dict[str, Any] = dict(cache_options)
        if session is not None:
            forward_params["session"] = session
        if cache_config is not None:
            forward_params["cache_config"] = cache_config
        if query_points is not None:
            forward_params["query_points"] = query_points
        if compile is not None:
            forward_params["compile"] = compile
        postprocess_params = {} if return_tensors is None else {"return_tensors": return_tensors}
        return preprocess_params, forward_params, postprocess_params

    # -- the call: inputs -> frames, one stream per call ----------------------------------------------------------

    def __call__(  # type: ignore[override]  # one input (a stream) per call
        self, inputs: Any, **kwargs: Any
    ) -> dict | list[dict] | Iterator[dict]:
        """Reconstruct ``inputs`` (see the module docstring for the accepted inputs and the return type)."""
        for name in ("batch_size", "num_workers"):
            value = kwargs.pop(name, None)
            if value not in (None, 1, 0):
                # Frames of a stream depend on each other: they are processed in order, one per model call.
                raise ValueError(f"`{name}` must be 1 for a streaming pipeline (frames are sequential), got {value}.")
        preprocess_params, forward_params, postprocess_params = self._sanitize_parameters(**kwargs)
        preprocess_params = {**self._preprocess_params, **preprocess_params}
        forward_params = {**self._forward_params, **forward_params}
        postprocess_params = {**self._postprocess_params, **postprocess_params}

        source_options = {name: preprocess_params.pop(name) for name in SOURCE_OPTIONS if name in preprocess_params}
        frames, kind, on_error = self._as_frames(inputs, source_options)
        stream = self._start_stream(**forward_params)
        forward_params = {"stream": stream}
        frames = self._frames_of_one_size(frames, kind, on_error, stream.session)
        self.call_count += 1

        # batch_size=1 and num_workers=0: frames are decoded, preprocessed and streamed in order, in this thread.
        iterator = self.get_iterator(frames, 0, 1, preprocess_params, forward_params, postprocess_params)
        if kind == "single":
            return next(iter(iterator))
        if kind == "list":
            return list(iterator)
        return iterator

    def _as_frames(self, inputs: Any, source_options: dict) -> tuple[Any, str, str]:
        """Turn the call's input into frames: ``(list or generator, "single" | "list" | "stream", on_error)``."""
        max_frames = source_options.get("max_frames")
        if isinstance(inputs, (str, os.PathLike, FrameSource)):
            source = open_frame_source(inputs, **source_options)
            on_error = source_options.get("on_error", getattr(source, "on_error", "raise"))
            return (frame for frame in source.iter_frames()), "stream", on_error
        extra = sorted(set(source_options) - {"max_frames"})
        if extra:
            raise ValueError(
                f"{extra} apply to path inputs (videos, folders, globs) only, got {type(inputs).__name__}."
            )
        if isinstance(inputs, torch.Tensor) and inputs.dim() == 4:
            inputs = list(inputs)  # [S, 3, H, W] preprocessed frames
        if isinstance(inputs, (list, tuple)):
            if not inputs:
                raise ValueError("No frames were given to the pipeline (empty list).")
            return list(inputs[:max_frames]), "list", "raise"
        if _is_single_frame(inputs):
            return [inputs], "single", "raise"
        if isinstance(inputs, Iterable):
            return _take(inputs, max_frames), "stream", "raise"
        raise ValueError(
            f"Unsupported input of type {type(inputs).__name__}; expected a video / folder / glob path, an iterable "
            "of frames (PIL images, NumPy arrays, [3, H, W] tensors in [0, 1], Frame objects) or one frame."
        )

    def _frames_of_one_size(self, frames: Any, kind: str, on_error: str, session: StreamVGGTSession) -> Any:
        """Check, before the model sees them, that all frames preprocess to the stream's frame size.

        A frame of another size (e.g. an odd-sized image in a folder) is named in a `ValueError`, or skipped with a
        warning naming it when ``on_error="skip"`` (path inputs). The expected size is the continued session's, else
        the first frame's. Lists are checked eagerly (before any frame is streamed), streams lazily.
        """
        checker = _FrameSizeChecker(self._frame_processor(), on_error, session.cache.frame_size)
        if kind == "stream":
            return (frame for position, frame in enumerate(frames) if checker.accepts(frame, position))
        return [frame for position, frame in enumerate(frames) if checker.accepts(frame, position)]

    def _frame_processor(self) -> Any:
        """The image processor, which must tell output sizes (a `StreamVGGTImageProcessor`, possibly remote code)."""
        if not hasattr(self.image_processor, "get_output_size"):
            raise ValueError(
                f"the streaming pipeline needs a StreamVGGTImageProcessor, got {type(self.image_processor).__name__}"
            )
        return self.image_processor

    def _start_stream(
        self,
        session: StreamVGGTSession | None = None,
        cache_config: StreamCacheConfig | dict | None = None,
        query_points: torch.Tensor | None = None,
        compile: bool | dict[str, Any] = False,
        **cache_options: Any,
    ) -> _PipelineStream:
        model = cast("StreamVGGTModel", self.model)
        warn_if_not_causal(model.config)
        if session is None:
            session = model.new_session(cache_config, compile=compile, **cache_options)
        elif cache_config is not None or cache_options:
            raise ValueError("Pass either `session=` (to continue a stream) or cache options, not both.")
        elif compile and not session.compile:
            raise ValueError("This session was created without compile; pass compile=True when it is created.")
        self.session = session
        return _PipelineStream(session, query_points)

    # -- preprocess -> forward -> postprocess -----------------------------------------------------------------------

    def preprocess(self, frame: Any) -> dict[str, Any]:  # type: ignore[override]  # one frame, no parameters
        name = timestamp = source_index = None
        if isinstance(frame, Frame):
            name, timestamp, source_index, frame = frame.name, frame.timestamp, frame.index, frame.image
        if isinstance(frame, torch.Tensor):
            # Tensors are already preprocessed frames in [0, 1] (as in `model.stream`); uint8 / uint16 are scaled.
            if frame.dim() != 3 or frame.shape[0] != 3:
                raise ValueError(f"a tensor frame must be [3, H, W] in [0, 1], got shape {tuple(frame.shape)}")
            pixel_values = scale_integer_pixels(frame, "a tensor frame").unsqueeze(0)
        else:
            processor = cast(Any, self.image_processor)
            pixel_values = processor(images=[frame], return_tensors="pt")["pixel_values"]
        return {"pixel_values": pixel_values, "name": name, "timestamp": timestamp, "source_index": source_index}

    def _forward(  # type: ignore[override]  # the stream replaces the generic forward parameters
        self, model_inputs: dict[str, Any], stream: _PipelineStream
    ) -> dict[str, Any]:
        output = stream.step(self.model, model_inputs["pixel_values"])
        # Keep only this frame's predictions (B = S = 1), not the cache: the session stays with the stream.
        predictions = {
            name: None if getattr(output, name) is None else getattr(output, name)[0, 0]
            for name in (*PREDICTION_FIELDS, "track", "vis", "track_conf")
        }
        if predictions["depth"] is not None:
            predictions["depth"] = predictions["depth"][..., 0]
        predictions["frame_index"] = int(output.frame_indices[0])
        predictions["pixel_values"] = model_inputs["pixel_values"][0]
        for name in ("name", "timestamp", "source_index"):
            predictions[name] = model_inputs[name]
        return predictions

    def postprocess(  # type: ignore[override]  # one frame's predictions
        self, model_outputs: dict[str, Any], return_tensors: str = "np"
    ) -> dict[str, Any]:
        image = (model_outputs.pop("pixel_values").float().clamp(0, 1) * 255).round().to(torch.uint8)
        result: dict[str, Any] = {
            "frame_index": model_outputs.pop("frame_index"),
            "name": model_outputs.pop("name"),
            "timestamp": model_outputs.pop("timestamp"),
            "source_index": model_outputs.pop("source_index"),
            "image": image.permute(1, 2, 0).contiguous(),
        }
        for name, value in model_outputs.items():
            if value is None and name in ("track", "vis", "track_conf"):
                continue
            result[name] = None if value is None else value.detach().float().cpu()
        if return_tensors == "np":
            result = {k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in result.items()}
        return result


class _FrameSizeChecker:
    """Accepts frames whose preprocessed size is the stream's (see `_frames_of_one_size`)."""

    def __init__(self, processor: Any, on_error: str, expected: tuple[int, int] | None) -> None:
        self.processor = processor
        self.on_error = on_error
        self.expected = None if expected is None else tuple(expected)
        self.first: str | None = None if expected is None else "the continued session's frames"

    def output_size(self, frame: Any) -> tuple[int, int] | None:
        """``(H, W)`` the model will see for ``frame``; ``None`` when it cannot be told without preprocessing."""
        image = frame.image if isinstance(frame, Frame) else frame
        if isinstance(image, torch.Tensor):
            return (int(image.shape[-2]), int(image.shape[-1])) if image.dim() == 3 else None
        if hasattr(image, "size") and hasattr(image, "convert"):  # a PIL image: its size is (width, height)
            width, height = image.size
            return self.processor.get_output_size(height, width)
        return None  # NumPy arrays: the channel layout is inferred by the processor; the model checks the size

    def accepts(self, frame: Any, position: int) -> bool:
        size = self.output_size(frame)
        label = (
            f"{frame.name!r} (index {frame.index} in the source)"
            if isinstance(frame, Frame)
            else f"frame {position} of the input"
        )
        if size is None:
            return True
        if self.expected is None:
            self.expected, self.first = size, label
            return True
        if size == self.expected:
            return True
        message = (
            f"{label} has frame size {size[0]}x{size[1]} (H x W) after preprocessing, but the stream's frame size is "
            f"{self.expected[0]}x{self.expected[1]} (set by {self.first}); expected every frame of a stream to have "
            "the same size (same aspect ratio)"
        )
        if self.on_error == "skip":
            logger.warning(f"{message}; skipping it.")
            return False
        raise ValueError(f"{message} (pass on_error='skip' to skip such frames)")


def _is_single_frame(value: Any) -> bool:
    if isinstance(value, torch.Tensor):
        return value.dim() == 3
    if isinstance(value, np.ndarray):
        return value.ndim in (2, 3)
    return isinstance(value, Frame) or hasattr(value, "convert")  # a PIL image


def _take(frames: Iterable[Any], max_frames: int | None) -> Iterator[Any]:
    # A generator (not any iterable) so that the base class machinery treats the input as a lazy stream.
    for index, frame in enumerate(frames):
        if max_frames is not None and index >= max_frames:
            return
        yield frame


__all__ = ["STREAMING_RECONSTRUCTION_TASK", "StreamingReconstructionPipeline"]
