"""Checks of a new stream's settings that need the model, run before a command replaces or writes anything.

``reconstruct --overwrite`` deletes the previous run's outputs before streaming; a cache setting that cannot work
(a ``--budget`` below the floor the protected tokens need, an unknown ``--compressor``) used to surface only at the
first frame, after the deletion. `check_new_stream` builds the session the stream would start with and runs its
first-frame check on the size the first frame will have once preprocessed, without running the model.
"""

from __future__ import annotations

from typing import Any

import torch


def check_new_stream(model: Any, processor: Any, source: Any, cache_options: dict[str, Any]) -> None:
    """Raise the `ValueError` the first streamed frame would raise for these cache options (nothing is computed).

    Parameters
    ----------
    model : StreamVGGTModel
        The model that will stream.
    processor : StreamVGGTImageProcessor
        Its preprocessing: gives the first frame's model input size.
    source : FrameSource
        The input; its first frame is decoded (nothing else).
    cache_options : dict
        ``compressor`` / ``budget`` / ``budget_allocation`` as the command passes them to the pipeline.
    """
    session = model.new_session(**cache_options)  # resolves (and checks) the cache options
    if not session.cache.compressor.bounded:
        return
    from ..live import LiveFrameSource, PushedFrameSource

    if isinstance(source, (LiveFrameSource, PushedFrameSource)):
        return  # read once only (a peek would take a pipe's bytes or a stream's connection): its first step checks
    first = next(iter(source.iter_frames()), None)
    if first is None:
        return
    height, width = processor.get_output_size(first.image.height, first.image.width)
    # The cache's first-frame check reads only the shape: a meta tensor holds no memory.
    session.cache.check_step(torch.empty((1, 1, 3, height, width), device="meta"))


__all__ = ["check_new_stream"]
