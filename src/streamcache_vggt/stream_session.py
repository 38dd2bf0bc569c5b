"""`StreamVGGTSession`: the state of a set of streams between frames (after sam2_video's inference session).

A session holds the cache (the KV storage), the frame counter and the per-stream state that the streaming loop keeps
beside the cache: the dynamic anchors (`AnchorPolicy`, `AnchorState`) and the streaming point tracker. The model's
forward takes the session explicitly (``model(frames, session=session)``), as sam2_video's forward takes its
inference session. The model builds its sessions (``model.new_session(...)``) and loads them
(``model.load_session(path)``, which hands `restore_session` what it needs of the model: this module never reads the
model's modules). A session can be saved to a single safetensors file (tensors plus JSON metadata in the header) and
resumed later: a resumed stream continues bit-identically to an uninterrupted one.

A saved session carries the signature of the model that filled its cache (`model_signature`: the config fields
that shape cached keys and values, and their dtype), a format version and a checksum of its tensors and metadata
(`session_checks`). Loading it for a model with
another signature, or loading a truncated, garbled or corrupt file, raises a `ValueError` naming the file (and the
differing fields), instead of streaming on with a cache that does not fit.
"""

from __future__ import annotations

import json
import logging
import os
from typing import TYPE_CHECKING, Any

import torch

from .cache_anchors import AnchorPolicy, AnchorState
from .cache_persistence import export_cache_state, restore_cache_state
from .cache_streamvggt import StreamVGGTCache
from .configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig
from .session_checks import (
    SESSION_FORMAT_VERSION,
    check_cache_metadata,
    check_format_version,
    check_metadata_layout,
    inconsistent,
    session_checksum,
)

if TYPE_CHECKING:
    from .outputs import StreamVGGTOutput
    from .track_predictor import TrackPredictor
    from .track_streaming import StreamingTracker

logger = logging.getLogger(__name__)

DYNAMIC_COMPILE_WARNING = (
    "compile=True with budget_allocation='dynamic': static shapes size every layer for its largest possible share of "
    "the budget (about twice the uniform share) and compact over a window of that size, so the compiled step does "
    "more work than the eager one; budget_allocation='uniform' (CLI: --budget-allocation uniform) gives the tight "
    "compiled step (docs/devices.md)"
)

#: Config fields (and derived numbers) that shape a session's cached keys and values, checked when loading.
SIGNATURE_FIELDS = (
    "depth",
    "num_heads",
    "head_dim",
    "patch_size",
    "patch_start_idx",
    "tokens_per_frame",
    "camera_trunk_depth",
    "camera_iterations",
    "camera_num_heads",
    "camera_cache_mode",
    "dtype",
)


def model_signature(
    config: StreamVGGTConfig,
    camera_cache_mode: str,
    frame_size: tuple[int, int] | None = None,
    dtype: torch.dtype | str | None = None,
) -> dict[str, Any]:
    """What a session's cache depends on: global layers, heads, head dim, tokens per frame, camera caches, dtype.

    ``tokens_per_frame`` needs the stream's frame size ``(H, W)`` and ``dtype`` is the dtype of the cached keys; both
    are ``None`` for a session that has seen no frame.
    """
    tokens_per_frame = None
    if frame_size is not None:
        height, width = frame_size
        tokens_per_frame = config.patch_start_idx + (height // config.patch_size) * (width // config.patch_size)
    return {
        "depth": config.depth,
        "num_heads": config.num_heads,
        "head_dim": config.head_dim,
        "patch_size": config.patch_size,
        "patch_start_idx": config.patch_start_idx,
        "tokens_per_frame": tokens_per_frame,
        "camera_trunk_depth": config.camera_trunk_depth,
        "camera_iterations": config.camera_iterations,
        "camera_num_heads": config.camera_num_heads,
        "camera_cache_mode": camera_cache_mode,
        "dtype": None if dtype is None else str(dtype).removeprefix("torch."),
    }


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
        self.compile = False
        self.compile_options: dict[str, Any] = {}
        self.cache = cache if cache is not None else StreamVGGTCache(config, cache_config, static_shapes=bool(compile))
        self.enable_compile(compile)  # also for a given cache that holds frames: it switches to static shapes
        self.device = torch.device(device) if device is not None else None
        self.dtype = dtype
        self.tracker: StreamingTracker | None = None
        self.anchor_policy = AnchorPolicy.from_cache_config(self.cache.cache_config)
        self.anchor_state: AnchorState | None = None

    def enable_compile(self, compile: bool | dict[str, Any] = True) -> None:
        """Run the remaining steps through `torch.compile` (``True`` or a dict of its options), as if the session had
        been created with ``compile``; the cache switches to static shapes (keeping its tokens)."""
        if not compile:
            return
        if not self.cache.compressor.bounded:
            raise ValueError(
                f"compile=True needs a bounded cache, got compressor={self.cache_config.compressor!r}: an unbounded "
                "cache grows every frame, so every step would be compiled again; use compressor='evict', 'merge' or "
                "'hybrid' with a budget, or stream without compile"
            )
        self.cache.enable_static_shapes()
        if self.cache_config.budget_allocation == "dynamic":
            logger.warning(DYNAMIC_COMPILE_WARNING)
        self.compile = True
        self.compile_options = dict(compile) if isinstance(compile, dict) else {}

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
        self._register_coverage_anchor(output)
        if not self.cache.compressor.bounded or output.depth is None or output.extrinsics is None:
            return
        frames = output.frame_indices.shape[0] if output.frame_indices is not None else 1
        first_frame = self.cache.frames_seen - frames  # known on the host: no read of output.frame_indices
        self.anchor_state = self.anchor_policy.after_frame(self.cache, self.anchor_state, output, first_frame)

    def _register_coverage_anchor(self, output: StreamVGGTOutput) -> None:
        """``prefix_anchor_coverage``: the frame's depth and pose decide whether it registers a history anchor
        (`cache_prefix_anchors.py`); a registration moves its entries into the camera caches' prefix at once."""
        anchors = self.cache.prefix_anchors
        if anchors is None:
            return
        if output.depth is None or output.pose_enc is None:
            raise ValueError("prefix_anchor_coverage reads each frame's predicted depth and pose; expected a model "
                             "with its depth and camera heads")
        fifo = anchors.after_frame(self.cache.frames_seen - 1, output.depth[0, -1, ..., 0], output.pose_enc[0, -1])
        register = getattr(self.cache.camera, "register_prefix_anchor", None)
        if fifo is not None and register is not None:  # the uniform camera split has no prefix to grow
            register(fifo)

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

    def cache_dtype(self) -> torch.dtype | None:
        """The dtype of the cached keys and values (``None`` before the first frame)."""
        layer: Any = self.cache.layers[0] if len(self.cache.layers) else None
        return layer.keys.dtype if layer is not None and layer.is_initialized else None

    def signature(self) -> dict[str, Any]:
        """`model_signature` of this session's cache (saved with it, checked by `restore_session`)."""
        return model_signature(
            self.config, self.cache_config.camera_cache_mode, self.cache.frame_size, self.cache_dtype()
        )

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the session to one ``.safetensors`` file (tensors + JSON metadata in its header).

        The metadata holds the session's `signature` and a CRC-32 of the tensors and the rest of the metadata, both
        checked when it is loaded (``model.load_session``, `restore_session`).
        """
        from safetensors.torch import save_file

        if self.cache.prefix_anchors is not None:
            raise ValueError(
                "a session with prefix_anchor_coverage cannot be saved: the session format holds neither the coverage "
                "reference (the latest anchor's depth and pose) nor torch's generator state; expected "
                "prefix_anchor_coverage=0"
            )
        tensors, cache_meta = export_cache_state(self.cache)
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
            "model_signature": self.signature(),
        }
        metadata["checksum"] = {"crc32": session_checksum(metadata, tensors)}
        save_file(tensors, os.fspath(path), metadata={"streamvggt_session": json.dumps(metadata)})

    @staticmethod
    def saved_signature(path: str | os.PathLike) -> dict[str, Any] | None:
        """The `model_signature` stored in a session file; reads the header only. Raises a `ValueError` naming
        the file when it is not a readable session."""
        metadata, _ = _read_session_file(os.fspath(path), with_tensors=False)
        return metadata.get("model_signature")

    @staticmethod
    def saved_cache_config(path: str | os.PathLike) -> dict[str, Any]:
        """The cache settings (`StreamCacheConfig` fields) stored in a session file, as saved; reads the header
        only, so a caller can compare them with what it expects before anything is restored. Raises a `ValueError`
        naming the file when it is not a readable session."""
        path = os.fspath(path)
        metadata, _ = _read_session_file(path, with_tensors=False)
        check_metadata_layout(path, metadata)
        return dict(metadata["cache_config"])


def restore_session(
    path: str | os.PathLike[str],
    config: StreamVGGTConfig,
    device: torch.device,
    dtype: torch.dtype | None,
    tracker_network: TrackPredictor | None = None,
    compile: bool | dict[str, Any] = False,
) -> StreamVGGTSession:
    """Resume a session saved with `StreamVGGTSession.save`; what ``model.load_session(path)`` calls.

    The model hands over what the session needs of it, so this module does not reach into the model: its
    ``config`` (checked against the saved `model_signature`), the ``device`` for the cache, the ``dtype`` the cached
    keys must have, and the ``tracker_network`` (its track head's predictor, ``None`` without a track head) that
    the saved streaming tracks continue with.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a readable session (truncated, garbled, corrupt: the message names it), its
            metadata does not fit its tensors or the model (`session_checks`: frame counter, tokens per frame,
            streams, layer lengths; the message names the field), or it was saved for a model with another
            signature (the message names the differing fields).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Session file {path!r} does not exist.")
    metadata, tensors = _read_session_file(path)
    check_metadata_layout(path, metadata)
    _check_signature(path, metadata, config, dtype)
    check_cache_metadata(path, metadata, tensors, config)  # hand-edited fields: before anything is restored
    try:
        session = _from_saved(path, metadata, tensors, config, device, tracker_network)
    except (KeyError, IndexError, TypeError, RuntimeError, ValueError) as error:
        raise inconsistent(path, error) from error
    if compile:
        session.enable_compile(compile)
    return session


def _from_saved(
    path: str,
    metadata: dict,
    tensors: dict[str, torch.Tensor],
    config: StreamVGGTConfig,
    device: torch.device,
    tracker_network: TrackPredictor | None,
) -> StreamVGGTSession:
    cache_config = StreamCacheConfig.from_options(metadata["cache_config"])
    cache = restore_cache_state(config, cache_config, tensors, metadata["cache"], device)
    session = StreamVGGTSession(config, cache=cache, device=device)
    if metadata.get("tracker") is not None:
        if tracker_network is None:
            raise ValueError(f"{path} holds streaming tracks but the model has no track head")
        from .track_streaming import StreamingTracker

        tracker_tensors = {k[len("tracker.") :]: v for k, v in tensors.items() if k.startswith("tracker.")}
        session.tracker = StreamingTracker.from_state(tracker_network, tracker_tensors, metadata["tracker"], device)
    anchor_tensors = {k: v.to(device) for k, v in tensors.items() if k.startswith("anchors.")}
    session.anchor_state = AnchorState.from_dict(anchor_tensors)
    return session


def _read_session_file(path: str, with_tensors: bool = True) -> tuple[dict, dict[str, torch.Tensor]]:
    """The session metadata and tensors of ``path``; any unreadable file is a `ValueError` naming it."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(path, framework="pt") as handle:
            header = handle.metadata() or {}
            if "streamvggt_session" not in header:
                raise ValueError(f"{path} is not a StreamVGGT session file (no 'streamvggt_session' metadata)")
            metadata = json.loads(header["streamvggt_session"])
            tensors = {key: handle.get_tensor(key) for key in handle.keys()} if with_tensors else {}
    except (SafetensorError, OSError, UnicodeDecodeError, json.JSONDecodeError, RuntimeError) as error:
        raise ValueError(
            f"{path} is not a readable StreamVGGT session file: it is truncated, garbled or not a safetensors file "
            f"({type(error).__name__}: {error}); expected a file written by StreamVGGTSession.save"
        ) from error
    if not isinstance(metadata, dict):
        raise ValueError(f"{path}: the session metadata is not a JSON object; the file is garbled")
    check_format_version(path, metadata)
    checksum = metadata.get("checksum")
    valid = isinstance(checksum, dict) and checksum.get("crc32") == session_checksum(metadata, tensors)
    if with_tensors and not valid:
        raise ValueError(
            f"{path}: the tensor data or metadata does not match the checksum saved with it; the file is corrupt or "
            "was edited (re-save the session)"
        )
    return metadata, tensors


def _check_signature(path: str, metadata: dict, config: StreamVGGTConfig, dtype: torch.dtype | None) -> None:
    """Refuse a session saved for another model, naming every differing field (session value vs model value)."""
    saved = metadata.get("model_signature")
    if not isinstance(saved, dict):
        what = "is missing" if saved is None else "is garbled (not a JSON object)"
        raise ValueError(f"{path}: the session's model signature {what}; expected a file written by "
                         "StreamVGGTSession.save")
    cache_meta = metadata.get("cache") or {}
    frame_size = cache_meta.get("frame_size")
    camera_mode = str((metadata.get("cache_config") or {}).get("camera_cache_mode", saved.get("camera_cache_mode")))
    expected = model_signature(
        config, camera_mode, tuple(frame_size) if frame_size else None, dtype if saved.get("dtype") else None
    )
    differing = [
        f"{name} {saved.get(name)!r} (session) vs {expected[name]!r} (model)"
        for name in SIGNATURE_FIELDS
        if saved.get(name) is not None and expected[name] is not None and saved.get(name) != expected[name]
    ]
    if differing:
        hint = ""
        if any(item.startswith("dtype ") for item in differing):
            hint = " (a session recorded under autocast needs model.load_session(path, dtype=<autocast dtype>))"
        raise ValueError(
            f"{path} was saved for a different model: {'; '.join(differing)}; expected a session saved with a model "
            f"of this configuration{hint}"
        )


__all__ = ["SESSION_FORMAT_VERSION", "SIGNATURE_FIELDS", "StreamVGGTSession", "model_signature", "restore_session"]
