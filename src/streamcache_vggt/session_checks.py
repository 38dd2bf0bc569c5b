"""Checks of a saved session file before any of it is restored: format, checksum, and every number it claims.

A session file (`StreamVGGTSession.save`) is JSON metadata beside tensors. Its format version is checked first (a
file of another format is refused in one line naming both formats), then a CRC-32 over the tensors *and* the
metadata (`session_checksum`: an edited budget, capacity or counter is detected as an edit). A file that passes the
checksum is still data, never trusted: every field that steers the restored stream or sizes a buffer is checked here
against the model, the cache settings saved with it and the tensors actually in the file — the frame counter against
what the layers stored, the tokens per frame against the frame size, each layer's length against its tensors and its
budget, every capacity and reservation against what the sizing rules (`cache_sizing`) could ever have reserved for
that budget, the pool's layout against its capacity. A field that does not fit is a ``ValueError`` naming the file and
the field, before any buffer is made (`tests/test_session_sizes.py` runs crafted files under a capped address space).
"""

from __future__ import annotations

import json
import math
import zlib
from typing import TYPE_CHECKING, Any

import torch

from .cache_budget import BUDGET_ALLOCATORS
from .cache_policies import compressor_bounds_the_cache
from .cache_sizing import grown_capacity, pool_capacity_bound, reservation
from .configuration_streamvggt import DEFAULT_CAMERA_FRAMES, StreamCacheConfig

if TYPE_CHECKING:
    from .configuration_streamvggt import StreamVGGTConfig

#: The session file format this version writes (2: the checksum covers the metadata; the shared pool's layout is part
#: of every eager bounded session. 3: a per-head layer, ``head_selection="per_head"``, also stores its heads' token
#: identities, `HEAD_IDENTITY`).
SESSION_FORMAT_VERSION = 3
#: The formats this version reads: a format-2 file is a format-3 file without per-head layers (format 2 could not
#: save them), every other tensor and field is the same, so it loads as it is. A reader of format 2 refuses a format-3
#: file by its version, before it meets a tensor it does not know.
READABLE_SESSION_FORMATS = (2, 3)
#: The tensor beside a per-head layer's keys: ``[B, H, length]`` int64 ``frame * tokens_per_frame + token`` of what
#: each head's slots hold (the layer's `TokenMeta` rows are head 0's).
HEAD_IDENTITY = "head_identity"


def inconsistent(path: str, error: BaseException) -> ValueError:
    """The error for a file whose parts do not fit together (chained to ``error``, the first misfit found)."""
    return ValueError(
        f"{path}: the session file is inconsistent ({type(error).__name__}: {error}); expected a file written by "
        "StreamVGGTSession.save for this model"
    )


def check_format_version(path: str, metadata: dict[str, Any]) -> None:
    """Refuse a file of another format, naming the format it has and the one this version reads."""
    found = metadata.get("format_version")
    if isinstance(found, bool) or found not in READABLE_SESSION_FORMATS:
        has = "has no format version" if found is None else f"has format {found!r}"
        readable = " and ".join(str(version) for version in READABLE_SESSION_FORMATS)
        raise ValueError(
            f"{path}: the session file {has}; this version of streamcache-vggt reads session formats {readable} "
            "(re-create the session by streaming again)"
        )


def session_checksum(metadata: dict[str, Any], tensors: dict[str, torch.Tensor]) -> int:
    """CRC-32 of the metadata (every field but the checksum itself, as canonical JSON) and of the tensor names and
    bytes in name order (any dtype, bf16 included)."""
    fields = {name: value for name, value in metadata.items() if name != "checksum"}
    checksum = zlib.crc32(json.dumps(fields, sort_keys=True, separators=(",", ":")).encode("utf-8"))
    for key in sorted(tensors):
        data = tensors[key].detach().contiguous().cpu().reshape(-1).view(torch.uint8).numpy()
        checksum = zlib.crc32(data.data, zlib.crc32(key.encode("utf-8"), checksum))
    return checksum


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


def _at_most(value: int, bound: int, name: str, why: str) -> None:
    if value > bound:
        raise ValueError(f"{name} is {value}, more than the {bound} {why}")


def check_cache_metadata(
    path: str, metadata: dict[str, Any], tensors: dict[str, torch.Tensor], config: StreamVGGTConfig
) -> None:
    """Every field of ``metadata["cache"]`` against the tensors, the saved cache settings and ``config``.

    Raises
    ------
    ValueError
        ``"<path>: the session file is inconsistent (...)"`` naming the field (a missing field: chained to its
        ``KeyError``).
    """
    try:
        cache_config = StreamCacheConfig.from_options(metadata["cache_config"])
        _check_cache(metadata["cache"], tensors, config, cache_config)
        _check_sizes(metadata["cache"], cache_config, config)
    except (KeyError, IndexError, TypeError, ValueError) as error:
        raise inconsistent(path, error) from error


def _check_cache(
    cache: dict[str, Any], tensors: dict[str, torch.Tensor], config: StreamVGGTConfig, cache_config: StreamCacheConfig
) -> None:
    frames_seen = _count(cache["frames_seen"], "cache frames_seen")
    frame_size, tokens_per_frame, num_streams = cache["frame_size"], cache["tokens_per_frame"], cache["num_streams"]
    layers = cache["layers"]
    if not isinstance(layers, list) or len(layers) != config.depth:
        raise ValueError(f"cache layers holds {len(layers) if isinstance(layers, list) else layers!r}, expected "
                         f"{config.depth} (the model's global layers)")
    if frames_seen == 0:
        if frame_size is not None or tokens_per_frame is not None or num_streams is not None:
            raise ValueError("cache frames_seen is 0 but the cache has a frame size, tokens per frame or streams")
        if any(name.startswith(("global.", "camera.")) for name in tensors):
            raise ValueError("cache frames_seen is 0 but the file holds cached tokens")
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
        _check_stored(layer, f"global.{index}", tensors, name, frames_seen, (num_streams, config.num_heads))
        _check_head_identity(f"global.{index}", tensors, name, cache_config.head_selection == "per_head",
                             frames_seen * tokens_per_frame, tokens_per_frame)
    if cache.get("pool") is not None:
        lengths = [_count(layer["length"], "cache layer length") for layer in layers]
        pool = cache["pool"]
        members = pool.get("members") if isinstance(pool, dict) else None
        if not isinstance(members, list) or not members or not all(m in range(len(layers)) for m in members):
            raise ValueError(f"cache pool members are {members!r}, expected a list of global layer indices")
        _check_pool_layout(pool, [length if i in members else 0 for i, length in enumerate(lengths)])
    if cache_config.camera_budget_allocation == "softmax":  # OVGGT's per-block camera caches, per head
        for index, block in enumerate(_camera_blocks(cache["camera"], config)):
            name, prefix = f"cache camera block {index}", f"camera.{index}"
            _check_stored(block, prefix, tensors, name, frames_seen, (num_streams, config.camera_num_heads))
            _check_head_identity(prefix, tensors, name, True, frames_seen * config.camera_iterations,
                                 config.camera_iterations)
        return
    caches, _ = _camera_caches(config, cache_config.camera_cache_mode)  # one row per camera cache and stream
    rows_and_heads = (caches * num_streams, config.camera_num_heads)
    _check_stored(cache["camera"], "camera", tensors, "cache camera layer", frames_seen, rows_and_heads)


def _camera_blocks(camera: Any, config: StreamVGGTConfig) -> list[dict[str, Any]]:
    """The per-block camera metadata (``camera_budget_allocation="softmax"``): one entry per trunk block."""
    blocks = camera.get("blocks") if isinstance(camera, dict) else None
    if not isinstance(blocks, list) or len(blocks) != config.camera_trunk_depth:
        found = len(blocks) if isinstance(blocks, list) else blocks
        raise ValueError(f"cache camera blocks holds {found!r}, expected {config.camera_trunk_depth} (the camera "
                         "trunk's blocks, camera_budget_allocation='softmax')")
    return blocks


def _check_camera_block_sizes(camera: dict[str, Any], cache_config: StreamCacheConfig,
                              config: StreamVGGTConfig) -> None:
    """Every block's reservation is the one a stream's first frame makes for this camera budget
    (`PerLayerCameraCache.block_reservation`), its length and capacity within it, its budgets' state one per block."""
    from .cache_camera_per_layer import PerLayerCameraCache

    reserve = PerLayerCameraCache(config.camera_trunk_depth, config.camera_iterations,
                                  cache_config).block_reservation()
    for index, block in enumerate(_camera_blocks(camera, config)):
        name = f"cache camera block {index}"
        if block["reserve_tokens"] != reserve or block["min_budget"] != 0:
            raise ValueError(f"{name} reserve_tokens {block['reserve_tokens']} and min_budget {block['min_budget']!r} "
                             f"do not fit camera budget {cache_config.camera_budget} (expected {reserve} and 0)")
        _at_most(block["length"], reserve, f"{name} length", "entries the block reserves")
        _at_most(block["capacity"], reserve, f"{name} capacity", "entries the block reserves")
    state = camera.get("budgets")
    scores, budgets = (state.get("mean_scores"), state.get("budgets")) if isinstance(state, dict) else (None, None)
    depth = config.camera_trunk_depth
    if not (isinstance(scores, list) and len(scores) == depth and all(
            score is None or (isinstance(score, float) and math.isfinite(score)) for score in scores)
            and isinstance(budgets, list) and len(budgets) == depth and all(
            isinstance(b, int) and not isinstance(b, bool) and 0 <= b <= reserve for b in budgets)):
        raise ValueError(f"cache camera budgets is {state!r}, expected {depth} finite mean scores (or null) and "
                         f"{depth} budgets in [0, {reserve}]")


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
    rows_and_heads: tuple[int, int] | None,
) -> None:
    """A layer's length and capacity against its tensors; its stored frames against the frame counter."""
    length = _count(layer["length"], f"{name} length")
    capacity = _count(layer["capacity"], f"{name} capacity")
    _count(layer["reserve_tokens"], f"{name} reserve_tokens")
    _count(layer["min_budget"], f"{name} min_budget")
    if length > capacity:
        raise ValueError(f"{name} length {length} exceeds its capacity {capacity}")
    keys = tensors.get(f"{prefix}.keys")
    if keys is None:
        if length:
            raise ValueError(f"{name} has length {length} but the file holds no {prefix}.keys")
        return
    if keys.dim() != 4 or keys.shape[2] != length:
        raise ValueError(f"{name} length is {length}, but {prefix}.keys has shape {list(keys.shape)}")
    if rows_and_heads is not None and tuple(keys.shape[:2]) != rows_and_heads:
        raise ValueError(
            f"cache num_streams is {rows_and_heads[0]} and the model has {rows_and_heads[1]} heads, but {prefix}.keys "
            f"has shape {list(keys.shape)}"
        )
    for field in ("values", "meta.frame", "meta.token", "meta.mass", "meta.merged", "meta.protected"):
        tensor = tensors.get(f"{prefix}.{field}")
        expected = list(keys.shape) if field == "values" else [keys.shape[0], length]
        if tensor is None or list(tensor.shape) != expected:
            found = "missing" if tensor is None else f"of shape {list(tensor.shape)}"
            raise ValueError(f"{name}: {prefix}.{field} is {found}, expected shape {expected}")
    frames = tensors[f"{prefix}.meta.frame"]
    if frames.numel() and int(frames.max()) >= frames_seen:
        raise ValueError(f"cache frames_seen is {frames_seen}, but {name} stores tokens of frame {int(frames.max())}")


def _check_head_identity(
    prefix: str, tensors: dict[str, torch.Tensor], name: str, per_head: bool, seen: int, tokens_per_frame: int
) -> None:
    """A per-head layer's identities (`HEAD_IDENTITY`): there exactly when the saved policy selects per head and the
    layer stores tokens, ``[B, H, length]`` int64, each a token the stream has seen, head 0 the layer's rows."""
    identity, keys = tensors.get(f"{prefix}.{HEAD_IDENTITY}"), tensors.get(f"{prefix}.keys")
    if not per_head or keys is None:
        if identity is not None:
            raise ValueError(f"{name}: the file holds {prefix}.{HEAD_IDENTITY}, but the saved cache keeps no per-head "
                             "selection (head_selection='shared') or the layer stores no tokens")
        return
    expected = list(keys.shape[:3])
    if identity is None or identity.dtype != torch.int64 or list(identity.shape) != expected:
        found = "missing" if identity is None else f"{identity.dtype} of shape {list(identity.shape)}"
        raise ValueError(f"{name}: {prefix}.{HEAD_IDENTITY} is {found}, expected int64 of shape {expected} "
                         "(head_selection='per_head' saves each head's token identities)")
    if identity.numel() and (int(identity.min()) < 0 or int(identity.max()) >= seen):
        raise ValueError(f"{name}: {prefix}.{HEAD_IDENTITY} holds identities outside [0, {seen}), the tokens the "
                         "stream has seen")
    rows = tensors[f"{prefix}.meta.frame"].long() * tokens_per_frame + tensors[f"{prefix}.meta.token"].long()
    if not torch.equal(identity[:, 0], rows):
        raise ValueError(f"{name}: head 0 of {prefix}.{HEAD_IDENTITY} is not the layer's stored tokens "
                         f"({prefix}.meta.frame / token)")


def _camera_caches(config: StreamVGGTConfig, cache_mode: str | None) -> tuple[int, int]:
    """(camera caches, entries one frame adds to each) for ``cache_mode`` (`cache_camera.StreamCameraCache`)."""
    if cache_mode == "exact":
        return config.camera_trunk_depth * config.camera_iterations, 1
    return config.camera_trunk_depth, config.camera_iterations


def _check_sizes(cache: dict[str, Any], cache_config: StreamCacheConfig, config: StreamVGGTConfig) -> None:
    """Every capacity and reservation against the most the sizing rules could have reserved for this budget, model
    and frame size (so that no restored buffer is larger than the uninterrupted stream's could be)."""
    frames_seen, layers, camera = cache["frames_seen"], cache["layers"], cache["camera"]
    caches, entries = _camera_caches(config, cache_config.camera_cache_mode)
    if frames_seen == 0:
        return
    tokens_per_frame = cache["tokens_per_frame"]
    if not compressor_bounds_the_cache(cache_config.compressor):  # unbounded: growth of what is stored only
        per_block = cache_config.camera_budget_allocation == "softmax"
        for index, layer in enumerate([*layers, *(_camera_blocks(camera, config) if per_block else [camera])]):
            block = index - len(layers)
            name = (f"cache layer {index}" if block < 0 else f"cache camera block {block}" if per_block
                    else "cache camera layer")
            _at_most(layer["reserve_tokens"], 0, f"{name} reserve_tokens", "an unbounded cache reserves")
            _at_most(layer["capacity"], grown_capacity(layer["length"], layer["length"]), f"{name} capacity",
                     f"slots growth gives {layer['length']} stored tokens")
        return
    height, width = cache["frame_size"]
    grid = (height // config.patch_size, width // config.patch_size)
    allocator = BUDGET_ALLOCATORS.from_cache_config(cache_config.budget_allocation, cache_config, config.depth)
    allocator.configure(tokens_per_frame, grid)  # the budget must hold this stream (a configuration error if not)
    largest = allocator.max_layer_budget()
    if layers and cache.get("budgets", {}).get("floor") != allocator.floor:
        raise ValueError(f"cache budgets floor is {cache['budgets'].get('floor')!r}, but budget {allocator.budget} "
                         f"for {tokens_per_frame}-token frames gives {allocator.floor}")
    # A step has at most every frame seen so far: the largest step the stream can have taken.
    most_step = frames_seen * tokens_per_frame
    most_reserved = reservation(largest, most_step)
    pool = cache.get("pool")
    members = pool["members"] if pool is not None else []
    smallest = allocator.min_layer_budget()
    for index, layer in enumerate(layers):
        name = f"cache layer {index}"
        reserved = layer["reserve_tokens"]
        _at_most(layer["length"], largest, f"{name} length", "tokens its largest budget keeps")
        _at_most(reserved, most_reserved, f"{name} reserve_tokens",
                 f"slots a layer reserves (largest budget {largest} + {frames_seen} frames)")
        # The first frame reserved the largest budget plus that step's frames (only a layer with buffers of its
        # own grows its reservation for a longer step): a budget edited after the fact does not give it.
        kept_first = index in members or pool is None
        if reserved < largest + tokens_per_frame or (kept_first and (reserved - largest) % tokens_per_frame):
            raise ValueError(
                f"{name} reserve_tokens is {reserved}, but budget {allocator.budget} reserves its largest layer "
                f"budget {largest} plus whole {tokens_per_frame}-token frames"
            )
        if layer["min_budget"] != smallest:
            raise ValueError(f"{name} min_budget is {layer['min_budget']!r}, but budget {allocator.budget} gives "
                             f"{smallest}")
        if index not in members:  # buffers of its own: never beyond the reservation
            _at_most(layer["capacity"], max(layer["reserve_tokens"], layer["length"]), f"{name} capacity",
                     "slots it reserved")
    if pool is not None:
        bound = pool_capacity_bound(allocator.budget, largest, len(members), most_step, allocator.moving)
        _at_most(pool["capacity"], bound, "cache pool capacity", f"slots the shared pool can hold for budget "
                 f"{allocator.budget}")
        for index in members:
            _at_most(layers[index]["capacity"], pool["capacity"], f"cache layer {index} capacity", "pool slots")
    if cache_config.camera_budget_allocation == "softmax":
        _check_camera_block_sizes(camera, cache_config, config)
        return
    camera_budget = (DEFAULT_CAMERA_FRAMES * entries if cache_config.camera_budget is None
                     else cache_config.camera_budget // caches)
    _at_most(camera["length"], camera_budget, "cache camera layer length", "entries the camera budget keeps")
    if camera["reserve_tokens"] < camera_budget + entries or camera["min_budget"] != camera_budget:
        raise ValueError(
            f"cache camera layer reserve_tokens {camera['reserve_tokens']} and min_budget {camera['min_budget']!r} "
            f"do not fit camera budget {camera_budget} per cache (reserved: it plus one frame of {entries} entries)"
        )
    _at_most(camera["reserve_tokens"], camera_budget + entries * frames_seen, "cache camera layer reserve_tokens",
             f"entries a camera cache reserves (budget {camera_budget} + {frames_seen} frames)")
    _at_most(camera["capacity"], max(camera["reserve_tokens"], camera["length"]), "cache camera layer capacity",
             "entries it reserved")


__all__ = [
    "HEAD_IDENTITY",
    "READABLE_SESSION_FORMATS",
    "SESSION_FORMAT_VERSION",
    "check_cache_metadata",
    "check_format_version",
    "check_metadata_layout",
    "inconsistent",
    "session_checksum",
]
