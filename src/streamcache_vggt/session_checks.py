"""Checks of a saved session's metadata against its tensors and the model, before any of it is restored.

A session file (`StreamVGGTSession.save`) is JSON metadata beside tensors; the checksum covers the tensors only, so
the metadata can be edited by hand and still pass it. Every field that steers the restored stream is checked here:
the frame counter (``frames_seen``: new frames' positions and the anchors' ages) against what the layers have stored,
the tokens per frame against the frame size and the model, the stream count and each layer's length against the
tensors. A field that does not fit is a ``ValueError`` naming the file and the field, as `StreamVGGTSession.load`
documents; nothing of the file is restored before.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

    from .configuration_streamvggt import StreamVGGTConfig


def inconsistent(path: str, error: BaseException) -> ValueError:
    """The error for a file whose parts do not fit together (chained to ``error``, the first misfit found)."""
    return ValueError(
        f"{path}: the session file is inconsistent ({type(error).__name__}: {error}); expected a file written by "
        "StreamVGGTSession.save for this model"
    )


def check_metadata_layout(path: str, metadata: dict[str, Any]) -> None:
    """The metadata sections are JSON objects (checked before anything reads a field of them)."""
    for section in ("cache", "cache_config"):
        if not isinstance(metadata.get(section), dict):
            raise ValueError(
                f"{path}: the session's {section!r} metadata is {type(metadata.get(section)).__name__}, expected a "
                "JSON object; the file is garbled"
            )
    if metadata.get("tracker") is not None and not isinstance(metadata["tracker"], dict):
        raise ValueError(f"{path}: the session's 'tracker' metadata is not a JSON object; the file is garbled")


def _count(value: Any, name: str, lowest: int = 0) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < lowest:
        raise ValueError(f"{name} is {value!r}, expected an integer >= {lowest}")
    return value


def check_cache_metadata(
    path: str, metadata: dict[str, Any], tensors: dict[str, torch.Tensor], config: StreamVGGTConfig
) -> None:
    """Every field of ``metadata["cache"]`` against the tensors and ``config``.

    Raises
    ------
    ValueError
        ``"<path>: the session file is inconsistent (...)"`` naming the field (a missing field: chained to its
        ``KeyError``).
    """
    try:
        _check_cache(metadata["cache"], tensors, config)
    except (KeyError, IndexError, TypeError, ValueError) as error:
        raise inconsistent(path, error) from error


def _check_cache(cache: dict[str, Any], tensors: dict[str, torch.Tensor], config: StreamVGGTConfig) -> None:
    frames_seen = _count(cache["frames_seen"], "cache frames_seen")
    frame_size, tokens_per_frame, num_streams = cache["frame_size"], cache["tokens_per_frame"], cache["num_streams"]
    layers = cache["layers"]
    if not isinstance(layers, list) or len(layers) != config.depth:
        raise ValueError(f"cache layers holds {len(layers) if isinstance(layers, list) else layers!r}, expected "
                         f"{config.depth} (the model's global layers)")
    if frames_seen == 0:
        if frame_size is not None or tokens_per_frame is not None or num_streams is not None:
            raise ValueError("cache frames_seen is 0 but the cache has a frame size, tokens per frame or streams")
        return
    if not (isinstance(frame_size, list) and len(frame_size) == 2):
        raise ValueError(f"cache frame_size is {frame_size!r}, expected [height, width]")
    height, width = (_count(side, "cache frame_size", config.patch_size) for side in frame_size)
    expected_tokens = config.patch_start_idx + (height // config.patch_size) * (width // config.patch_size)
    if tokens_per_frame != expected_tokens:
        raise ValueError(
            f"cache tokens_per_frame is {tokens_per_frame!r}, but {height}x{width} frames give {expected_tokens} "
            "tokens for this model"
        )
    num_streams = _count(num_streams, "cache num_streams", 1)
    for index, layer in enumerate(layers):
        name = f"cache layer {index}"
        cumulative = _count(layer["cumulative_length"], f"{name} cumulative_length")
        if cumulative != frames_seen * tokens_per_frame:
            raise ValueError(
                f"cache frames_seen is {frames_seen}, but {name} was given {cumulative} tokens, i.e. "
                f"{cumulative / tokens_per_frame:g} frames of {tokens_per_frame} tokens"
            )
        _check_stored(layer, f"global.{index}", tensors, name, frames_seen, num_streams, config)
    if cache.get("pool") is not None:
        lengths = [_count(layer["length"], "cache layer length") for layer in layers]
        pool = cache["pool"]
        members = pool.get("members", list(range(len(layers)))) if isinstance(pool, dict) else list(range(len(layers)))
        if not isinstance(members, list) or not members or not all(m in range(len(layers)) for m in members):
            raise ValueError(f"cache pool members are {members!r}, expected a list of global layer indices")
        _check_pool_layout(pool, [length if i in members else 0 for i, length in enumerate(lengths)])
    _check_stored(cache["camera"], "camera", tensors, "cache camera layer", frames_seen, None, config)


def _check_pool_layout(pool: Any, lengths: list[int]) -> None:
    """The shared pool's capacity and segment starts: every layer's segment inside the pool, none overlapping."""
    if not isinstance(pool, dict) or not isinstance(pool.get("starts"), list) or len(pool["starts"]) != len(lengths):
        raise ValueError(f"cache pool is {pool!r}, expected {{'capacity': slots, 'starts': one slot per layer}}")
    capacity = _count(pool.get("capacity"), "cache pool capacity")
    if sum(lengths) > capacity:
        raise ValueError(f"cache pool capacity {capacity} is smaller than the {sum(lengths)} tokens its layers hold")
    pieces = []  # [start, stop) slot ranges; a segment wrapping around the pool's end is two
    for index, (start, length) in enumerate(zip(pool["starts"], lengths)):
        start = _count(start, f"cache pool start of layer {index}")
        if length and start >= capacity:
            raise ValueError(f"cache pool start {start} of layer {index} lies outside its {capacity} slots")
        pieces += [(start, min(start + length, capacity)), (0, max(0, start + length - capacity))]
    pieces = sorted(piece for piece in pieces if piece[1] > piece[0])
    if any(stop > start for (_, stop), (start, _) in zip(pieces, pieces[1:])):
        raise ValueError("cache pool segments overlap: the saved layout is inconsistent")


def _check_stored(
    layer: dict[str, Any],
    prefix: str,
    tensors: dict[str, torch.Tensor],
    name: str,
    frames_seen: int,
    num_streams: int | None,
    config: StreamVGGTConfig,
) -> None:
    """A layer's length and capacity against its tensors; its stored frames against the frame counter."""
    length = _count(layer["length"], f"{name} length")
    capacity = _count(layer["capacity"], f"{name} capacity")
    if length > capacity:
        raise ValueError(f"{name} length {length} exceeds its capacity {capacity}")
    keys = tensors.get(f"{prefix}.keys")
    if keys is None:
        if length:
            raise ValueError(f"{name} has length {length} but the file holds no {prefix}.keys")
        return
    if keys.dim() != 4 or keys.shape[2] != length:
        raise ValueError(f"{name} length is {length}, but {prefix}.keys has shape {list(keys.shape)}")
    if num_streams is not None and tuple(keys.shape[:2]) != (num_streams, config.num_heads):
        raise ValueError(
            f"cache num_streams is {num_streams} and the model has {config.num_heads} heads, but {prefix}.keys has "
            f"shape {list(keys.shape)}"
        )
    frames = tensors.get(f"{prefix}.meta.frame")
    if frames is not None and frames.numel() and int(frames.max()) >= frames_seen:
        raise ValueError(f"cache frames_seen is {frames_seen}, but {name} stores tokens of frame {int(frames.max())}")


__all__ = ["check_cache_metadata", "check_metadata_layout", "inconsistent"]
