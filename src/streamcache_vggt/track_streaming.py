"""Streaming point tracking with bounded memory.

The reference StreamVGGT streaming path runs the track head on one frame at a time, where the tracker pins
frame 0 to the query, so every "track" equals the query points (docs/design/architecture.md §11.7). `StreamingTracker`
replaces it with a real tracker that sees the query frame and a bounded window of recent frames.

Design
------
* **What is kept.** When queries are given (`StreamingTracker.set_queries`), that frame becomes the *query
  frame*: its LayerNorm-ed correlation pyramid and the query features sampled from it are kept for the life
  of the queries. Every later frame's pyramid (LayerNorm + average pooling, computed once per frame) goes into a
  ring buffer of ``window_size - 1`` slots. Nothing else is stored: no images, no aggregated tokens.
* **What runs per frame.** `StreamingTracker.step` writes the new frame's pyramid into the ring and runs the
  batch tracker's refinement (`TrackPredictor.refine`) on ``[query frame, ring frames]``; the output for the new
  frame is read from its slot. The tracker's time attention is what lets the window frames inform each other,
  exactly as in the batch head.
* **Why a ring needs no reordering.** The update former has no temporal position: the only per-frame
  distinction is ``query_ref_token`` row 0 (query frame) vs row 1 (every other frame), and attention is
  permutation-equivariant over the frames. So frames 1.. may sit in any slot order; only the query frame has to
  be slot 0 (tests check this equivariance on the batch tracker).
* **Exactness.** Every cached quantity is per frame, so with ``window_size=None`` (unbounded) or a window
  covering the whole stream the output for frame t equals the batch tracker run on frames 0..t, read at frame t
  (up to fp32 rounding). With a smaller window, frame t's output equals the batch tracker run on the query frame
  plus the last ``window_size - 1`` frames.
* **Memory.** Buffers are preallocated at `set_queries`: ``window_size`` pyramids of ``C x h x w x ~4/3``
  values, plus ``N`` query features. They never grow (`cached_bytes` is constant over the stream). Compute per
  frame is that of the batch tracker on ``window_size`` frames.
* **Warm start (optional).** ``warm_start=True`` starts every window frame from its last estimate and the new
  frame from the previous frame's estimate instead of from the query. This helps long, fast motion but breaks the
  batch equality above, so it is off by default.

Shape symbols: ``B`` batch, ``N`` query points, ``C`` track feature channels, ``h, w`` feature-map size.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .track_predictor import TrackPredictor, check_query_points


class StreamingTrackOutput(NamedTuple):
    """Tracker output for one streamed frame.

    Attributes
    ----------
    coords
        ``[B, N, 2]`` input-image pixels ``(x, y)`` of the last iteration.
    coords_list
        one ``[B, N, 2]`` tensor per iteration.
    vis
        ``[B, N]`` visibility probability.
    conf
        ``[B, N]`` confidence probability (``None`` without ``predict_conf``).
    frame_index
        frames since the query frame (0 = the query frame itself).
    """

    coords: torch.Tensor
    coords_list: list[torch.Tensor]
    vis: torch.Tensor
    conf: torch.Tensor | None
    frame_index: int


class StreamingTracker:
    """Frame-by-frame tracker over the query frame and a bounded window of recent frames (see module docstring).

    Parameters
    ----------
    tracker : TrackPredictor
        The (batch) tracker whose weights and refinement are used.
    window_size : int or None, default None
        Frames the tracker sees per step, the query frame included (>= 2). ``None`` keeps every frame (exact batch
        equality for the whole stream, memory grows linearly).
    iters : int or None, default None
        Refinement iterations (default: the tracker's ``settings.iters``).
    warm_start : bool, default False
        Start from the previous estimates instead of the query (not batch-equivalent).

    Example::

        streamer = StreamingTracker(head.tracker, window_size=16)
        first = streamer.set_queries(feature_map_0, query_points)   # feature maps [B, C, h, w]
        for feature_map in later_feature_maps:
            out = streamer.step(feature_map)                        # out.coords [B, N, 2]
    """

    _initial_unbounded_capacity = 8

    def __init__(
        self,
        tracker: TrackPredictor,
        window_size: int | None = None,
        iters: int | None = None,
        warm_start: bool = False,
    ) -> None:
        if window_size is not None and window_size < 2:
            raise ValueError(f"window_size must be >= 2 (query frame + at least one recent frame), got {window_size}")
        if iters is not None and iters < 1:
            raise ValueError(f"iters must be >= 1, got {iters}")
        self.tracker = tracker
        self.window_size = window_size
        self.iters = tracker.settings.iters if iters is None else iters
        self.warm_start = warm_start
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Drop the queries and every cached frame."""
        self._levels: list[torch.Tensor] = []  # per pyramid level: [B, capacity, C, h_i, w_i]; slot 0 = query frame
        self._estimates: torch.Tensor | None = None  # [B, capacity, N, 2] feature-map pixels (warm start only)
        self._query_coords: torch.Tensor | None = None  # [B, N, 2] feature-map pixels
        self._query_features: torch.Tensor | None = None  # [B, N, C]
        self._frame_shape: tuple[int, ...] | None = None  # (B, C, h, w)
        self._num_filled = 0
        self._newest_slot = 0
        self._frame_index = -1

    @property
    def has_queries(self) -> bool:
        return self._query_features is not None

    @property
    def num_cached_frames(self) -> int:
        """Frames currently held (query frame included); at most ``window_size``."""
        return self._num_filled

    @property
    def cached_bytes(self) -> int:
        """Bytes held by the cached pyramids, query features and estimates."""
        tensors = [*self._levels, self._estimates, self._query_coords, self._query_features]
        return sum(tensor.numel() * tensor.element_size() for tensor in tensors if tensor is not None)

    # ------------------------------------------------------------------ frames

    def _frame_pyramid(self, feature_map: torch.Tensor) -> list[torch.Tensor]:
        """``[B, C, h, w]`` (or ``[B, 1, C, h, w]``) raw map -> pyramid levels ``[B, C, h_i, w_i]``."""
        if feature_map.ndim == 4:
            feature_map = feature_map.unsqueeze(1)
        if feature_map.ndim != 5 or feature_map.shape[1] != 1:
            raise ValueError(
                f"a streamed feature map must have shape [B, C, h, w] or [B, 1, C, h, w], got {list(feature_map.shape)}"
            )
        if self._frame_shape is not None and (feature_map.shape[0], *feature_map.shape[2:]) != self._frame_shape:
            raise ValueError(
                f"feature map of shape {list(feature_map.shape)} does not match the query frame's "
                f"[B, C, h, w] = {list(self._frame_shape)}"
            )
        # Streaming is an inference path: cached frames carry no autograd history.
        return [level[:, 0].detach() for level in self.tracker.prepare_feature_maps(feature_map)]

    def _capacity(self) -> int:
        return self._levels[0].shape[1]

    def _grow(self) -> None:
        """Double the capacity (unbounded window only)."""
        self._levels = [torch.cat([level, torch.empty_like(level)], dim=1) for level in self._levels]
        if self._estimates is not None:
            self._estimates = torch.cat([self._estimates, torch.empty_like(self._estimates)], dim=1)

    def set_queries(
        self, feature_map: torch.Tensor, query_points: torch.Tensor, image_size: tuple[int, int] | None = None
    ) -> StreamingTrackOutput:
        """Start tracking ``query_points`` given on this frame (drops any previous state).

        Parameters
        ----------
        feature_map
            ``[B, C, h, w]`` track feature map of the query frame (before ``fmap_norm``).
        query_points
            ``[B, N, 2]`` input-image pixels ``(x, y)``.
        image_size
            ``(H, W)`` of the input image for the range check (default ``stride * (h, w)``).

        Returns
        -------
        The output for the query frame (the batch tracker on this frame alone).
        """
        self.reset()
        pyramid = self._frame_pyramid(feature_map)
        batch, channels, height, width = pyramid[0].shape
        stride = self.tracker.settings.stride
        check_query_points(query_points, batch, image_size or (height * stride, width * stride))

        capacity = self.window_size or self._initial_unbounded_capacity
        self._frame_shape = (batch, channels, height, width)
        self._levels = [level.new_empty(batch, capacity, *level.shape[1:]) for level in pyramid]
        for buffer, level in zip(self._levels, pyramid):
            buffer[:, 0] = level
        self._query_coords = query_points.to(pyramid[0].dtype) / float(stride)
        self._query_features = self.tracker.sample_query_features(pyramid[0], self._query_coords)
        if self.warm_start:
            self._estimates = self._query_coords.unsqueeze(1).repeat(1, capacity, 1, 1)
        self._num_filled = 1
        self._newest_slot = 0
        self._frame_index = 0
        return self._track()

    def step(self, feature_map: torch.Tensor) -> StreamingTrackOutput:
        """Track the queries into a new frame.

        Parameters
        ----------
        feature_map
            ``[B, C, h, w]`` track feature map of the new frame (before ``fmap_norm``).

        Returns
        -------
        `StreamingTrackOutput` for the new frame.
        """
        if not self.has_queries:
            raise RuntimeError("StreamingTracker.step() called before set_queries()")
        pyramid = self._frame_pyramid(feature_map)
        self._frame_index += 1
        if self.window_size is None:
            slot = self._frame_index
            if slot >= self._capacity():
                self._grow()
        else:
            # Slots 1..window_size-1 form a ring; the oldest recent frame is overwritten.
            slot = 1 + (self._frame_index - 1) % (self.window_size - 1)
        for buffer, level in zip(self._levels, pyramid):
            buffer[:, slot] = level
        if self._estimates is not None:
            self._estimates[:, slot] = self._estimates[:, self._newest_slot]
        self._newest_slot = slot
        self._num_filled = max(self._num_filled, slot + 1)
        return self._track()

    # ------------------------------------------------------------------ persistence (sessions)

    def export_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        """Tensors and JSON metadata of the tracker (saved with a `StreamVGGTSession`)."""
        tensors = {f"level.{i}": level.contiguous().cpu() for i, level in enumerate(self._levels)}
        for name in ("estimates", "query_coords", "query_features"):
            value = getattr(self, f"_{name}")
            if value is not None:
                tensors[name] = value.contiguous().cpu()
        metadata = {
            "window_size": self.window_size,
            "iters": self.iters,
            "warm_start": self.warm_start,
            "frame_shape": list(self._frame_shape) if self._frame_shape is not None else None,
            "num_filled": self._num_filled,
            "newest_slot": self._newest_slot,
            "frame_index": self._frame_index,
            "num_levels": len(self._levels),
        }
        return tensors, metadata

    @classmethod
    def from_state(
        cls, tracker: TrackPredictor, tensors: dict, metadata: dict, device: torch.device
    ) -> "StreamingTracker":
        streaming = cls(tracker, metadata["window_size"], metadata["iters"], metadata["warm_start"])
        streaming._levels = [tensors[f"level.{i}"].to(device) for i in range(metadata["num_levels"])]
        for name in ("estimates", "query_coords", "query_features"):
            setattr(streaming, f"_{name}", tensors[name].to(device) if name in tensors else None)
        shape = metadata["frame_shape"]
        streaming._frame_shape = tuple(shape) if shape is not None else None
        streaming._num_filled = metadata["num_filled"]
        streaming._newest_slot = metadata["newest_slot"]
        streaming._frame_index = metadata["frame_index"]
        return streaming

    def _track(self) -> StreamingTrackOutput:
        filled, slot = self._num_filled, self._newest_slot
        window = [level[:, :filled] for level in self._levels]
        init_coords = self._estimates[:, :filled] if self._estimates is not None else None
        if self._query_features is None or self._query_coords is None:
            raise RuntimeError("StreamingTracker.step called before set_queries")
        output = self.tracker.refine(window, self._query_features, self._query_coords, self.iters, init_coords)
        if self._estimates is not None:
            self._estimates[:, :filled] = output.coords.detach() / float(self.tracker.settings.stride)
        return StreamingTrackOutput(
            coords=output.coords[:, slot],
            coords_list=[coords[:, slot] for coords in output.coords_list],
            vis=output.vis[:, slot],
            conf=output.conf[:, slot] if output.conf is not None else None,
            frame_index=self._frame_index,
        )


__all__ = ["StreamingTrackOutput", "StreamingTracker"]
