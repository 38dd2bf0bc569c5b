"""Checks of a new stream's settings that need the model, run before a command replaces or writes anything.

``reconstruct --overwrite`` deletes the previous run's outputs before streaming; a cache setting that cannot work
(a ``--budget`` below the floor the protected tokens need, an unknown ``--compressor``) used to surface only at the
first frame, after the deletion. `check_new_stream` builds the session the stream would start with and runs its
first-frame check on the size the first frame will have once preprocessed, without running the model. With
``--compile`` it also sizes the static-shape buffers the first step would allocate at once (`static_cache_bytes`) and
refuses a budget whose buffers the device cannot hold (a ``--budget 1e12`` asked for 64 TB before this check).
"""

from __future__ import annotations

import os
from typing import Any

import torch


def check_new_stream(
    model: Any,
    processor: Any,
    source: Any,
    cache_options: dict[str, Any],
    compile: bool = False,
    dtype: torch.dtype | None = None,
) -> None:
    """Raise the `ValueError` the first streamed frame would raise for these cache options (nothing is computed).

    Parameters
    ----------
    model : StreamVGGTModel
        The model that will stream.
    processor : StreamVGGTImageProcessor
        Its preprocessing: gives the first frame's model input size.
    source : FrameSource
        The input; its first frame is decoded (nothing else; a live source is not read: the largest frame the
        processor can give stands for it).
    cache_options : dict
        ``compressor`` / ``budget`` / ``budget_allocation`` as the command passes them to the pipeline.
    compile : bool
        Whether the stream runs with static shapes (``--compile``): its buffers are allocated at the first step.
    dtype : torch.dtype, optional
        The autocast dtype (the buffers' dtype); default float32.
    """
    session = model.new_session(**cache_options)  # resolves (and checks) the cache options
    if not session.cache.compressor.bounded:
        return
    from ..live import LiveFrameSource, PushedFrameSource

    live = isinstance(source, (LiveFrameSource, PushedFrameSource))
    if live:  # read once only (a peek would take a pipe's bytes or a stream's connection): its first step checks
        height = width = processor.target_size
    else:
        first = next(iter(source.iter_frames()), None)
        if first is None:
            return
        height, width = processor.get_output_size(first.image.height, first.image.width)
    try:
        # The cache's first-frame check reads only the shape: a meta tensor holds no memory.
        session.cache.check_step(torch.empty((1, 1, 3, height, width), device="meta"))
    except ValueError:
        if not live:
            raise
        return  # the largest frame does not fit the budget; the stream's real frames are checked at its first step
    if compile:
        needed = static_cache_bytes(session.cache, height, width, dtype or torch.float32)
        available, where = device_memory(model.device)
        if available is not None and needed > available:
            budget = session.cache_config.budget
            raise ValueError(
                f"--budget {budget:,} with --compile ({session.cache_config.budget_allocation} allocation) would "
                f"reserve {needed:,} bytes of static cache buffers at the first frame, more than the {available:,} "
                f"bytes of {where}; lower --budget, or stream without --compile (its buffers grow with the stream)"
            )


def static_cache_bytes(cache: Any, height: int, width: int, dtype: torch.dtype) -> int:
    """Bytes of the keys and values a static-shape cache allocates at its first step, for frames of ``height`` x
    ``width``: every global layer holds its largest budget plus one frame (`StreamVGGTCache._reserve`)."""
    config = cache.config
    tokens_per_frame = config.patch_start_idx + (height // config.patch_size) * (width // config.patch_size)
    capacity = cache.budgets.max_layer_budget() + tokens_per_frame
    element = torch.empty((), dtype=dtype).element_size()
    return len(cache.layers) * 2 * capacity * config.embed_dim * element  # keys and values, one stream


def device_memory(device: torch.device) -> tuple[int | None, str]:
    """The memory a stream's buffers can take on ``device``: free accelerator memory, or the host's RAM."""
    if device.type == "cuda" and torch.cuda.is_available():
        free, _ = torch.cuda.mem_get_info(device)
        return int(free), f"free memory on {device}"
    if device.type == "cpu":
        try:
            return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "host memory (RAM)"
        except (AttributeError, ValueError, OSError):  # not on this platform
            return None, "host memory"
    return None, str(device)


__all__ = ["check_new_stream", "device_memory", "static_cache_bytes"]
