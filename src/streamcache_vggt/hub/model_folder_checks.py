"""Checks of an untrusted model folder (``config.json`` + ``model.safetensors``) before anything is allocated.

A model folder is input like any other: its ``config.json`` sizes the network (widths, depths, position tables,
the input resolution), so a crafted or careless one can make `from_pretrained` allocate without bound (an
``img_size`` of 1,400,000 asks the preprocessing for a 1.4-megapixel-wide frame) or build a network its weights do
not fill (``depth: 5000`` streams 4,996 randomly initialised layers). `check_model_folder` compares the config
with the tensor shapes in the safetensors header, read without loading a single tensor, and `check_weight_names`
compares every weight name and shape the config implies (from a network built on the ``meta`` device, which holds
no memory) with the file's, so that inference loading is strict: missing or unexpected weights are refused, naming
the first few.

Every refusal is a ``ValueError`` naming the file and the field, in one line.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from streamcache_vggt.configuration_streamvggt import StreamVGGTConfig

WEIGHTS_FILENAME = "model.safetensors"
WEIGHTS_INDEX_FILENAME = "model.safetensors.index.json"
#: The largest input side a config may ask for, as a multiple of the side its position table was trained for
#: (DINOv2's table is interpolated to the input; VGGT-1B: 518 px -> at most 4,144 px).
MAX_INPUT_SIDE_FACTOR = 8
#: Weight names listed in a refusal (the rest are counted).
NAMES_SHOWN = 5

Shapes = dict[str, tuple[int, ...]]


def read_weight_shapes(folder: str | os.PathLike[str]) -> tuple[Shapes, list[Path]] | None:
    """``name -> shape`` of every tensor in the folder's safetensors weights (one file or shards), from the headers
    only; ``None`` when the folder holds no safetensors weights (e.g. a ``pytorch_model.bin``).

    Raises `safetensors.SafetensorError` for a truncated or garbled file, as loading it would.
    """
    from safetensors import safe_open

    folder = Path(folder)
    if (folder / WEIGHTS_FILENAME).is_file():
        files = [folder / WEIGHTS_FILENAME]
    elif (folder / WEIGHTS_INDEX_FILENAME).is_file():
        try:
            weight_map = json.loads((folder / WEIGHTS_INDEX_FILENAME).read_text())["weight_map"]
            files = [folder / name for name in sorted(set(weight_map.values()))]
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
            raise ValueError(f"{folder / WEIGHTS_INDEX_FILENAME} is not a readable shard index ({error})") from None
    else:
        return None
    shapes: Shapes = {}
    for file in files:
        with safe_open(os.fspath(file), framework="pt") as handle:  # mmaps the file, reads the header only
            for name in handle.keys():
                shapes[name] = tuple(handle.get_slice(name).get_shape())
    return shapes, files


def _blocks(shapes: Shapes, prefix: str) -> int:
    """Number of ``prefix.<i>.`` blocks among the weight names."""
    pattern = re.compile(re.escape(prefix) + r"\.(\d+)\.")
    return len({match.group(1) for name in shapes if (match := pattern.match(name))})


def check_model_folder(config: StreamVGGTConfig, shapes: Shapes, weights: str, origin: str) -> None:
    """Refuse a config whose sizes its weights do not have, or whose input size is implausible.

    Parameters
    ----------
    config : StreamVGGTConfig
        The folder's config (typed and range-checked by its own validation).
    shapes : dict
        The weights' tensor shapes (`read_weight_shapes`).
    weights, origin : str
        The weights file and the config file, for the messages.

    Raises
    ------
    ValueError
        ``"<origin>: <field> <value> ..."``, naming what the weights have instead.
    """

    def refuse(field: str, detail: str) -> None:
        raise ValueError(f"{origin}: {field} {getattr(config, field)!r} {detail}; the folder is damaged or crafted")

    def width(key: str, dim: int) -> int | None:
        shape = shapes.get(key)
        return shape[dim] if shape is not None and -len(shape) <= dim < len(shape) else None

    expected = {
        "embed_dim": (width("aggregator.camera_token", -1), config.embed_dim, "aggregator.camera_token"),
        "patch_size": (
            width("aggregator.patch_embed.patch_embed.proj.weight", -1),
            config.patch_size,
            "aggregator.patch_embed.patch_embed.proj.weight",
        ),
        "num_register_tokens": (
            width("aggregator.register_token", 2), config.num_register_tokens, "aggregator.register_token"
        ),
        "patch_embed_num_register_tokens": (
            width("aggregator.patch_embed.register_tokens", 1),
            config.patch_embed_num_register_tokens,
            "aggregator.patch_embed.register_tokens",
        ),
    }
    for field, (found, wanted, key) in expected.items():
        if found is not None and found != wanted:
            refuse(field, f"does not match the weights ({weights}: {key} has {found})")
    for field, prefixes in (
        ("depth", ("aggregator.frame_blocks", "aggregator.global_blocks")),
        ("patch_embed_depth", ("aggregator.patch_embed.blocks",)),
        ("camera_trunk_depth", ("camera_head.trunk",)),
    ):
        for prefix in prefixes:
            count = _blocks(shapes, prefix)
            if count and count != getattr(config, field):
                refuse(field, f"does not match the weights ({weights} holds {count} {prefix} blocks)")
    position_table = width("aggregator.patch_embed.pos_embed", 1)
    grid = config.patch_embed_img_size // config.patch_size
    if position_table is not None and position_table != 1 + grid * grid:
        refuse(
            "patch_embed_img_size",
            f"does not match the weights ({weights}: the position table aggregator.patch_embed.pos_embed has "
            f"{position_table} entries, not 1 + {grid}x{grid})",
        )
    hidden = width("aggregator.frame_blocks.0.mlp.fc1.weight", 0)
    if hidden is not None and hidden != int(config.embed_dim * config.mlp_ratio):
        refuse("mlp_ratio", f"does not match the weights ({weights}: aggregator.frame_blocks.0.mlp.fc1 has {hidden})")
    head_dim = width("aggregator.frame_blocks.0.attn.q_norm.weight", 0)
    if head_dim is not None and head_dim != config.embed_dim // config.num_heads:
        refuse("num_heads", f"does not match the weights ({weights}: heads of width {head_dim})")
    largest = MAX_INPUT_SIDE_FACTOR * config.patch_embed_img_size
    if config.img_size > largest:
        refuse(
            "img_size",
            f"is not a plausible input size: the position table covers {config.patch_embed_img_size} px "
            f"(patch_embed_img_size) and at most {MAX_INPUT_SIDE_FACTOR}x that, {largest} px, is accepted",
        )


def check_weight_names(model_class: type, config: StreamVGGTConfig, shapes: Shapes, weights: str, strict: bool):
    """Compare the weights the config implies with the file's: shapes always, names when ``strict``.

    The expected names and shapes come from ``model_class(config)`` built on the ``meta`` device (no memory; run
    `check_model_folder` first, so that the sizes are already known to match). Returns the missing and unexpected
    names (both empty when ``strict``).

    Raises
    ------
    ValueError
        For weights of another shape, or (``strict``) missing / unexpected weights, naming the first few.
    """
    import torch

    with torch.device("meta"):
        model = model_class(config)
    expected = {name: tuple(tensor.shape) for name, tensor in model.state_dict().items()}
    mismatched = [
        f"{name} {list(shapes[name])} (file) vs {list(shape)} (config)"
        for name, shape in expected.items()
        if name in shapes and shapes[name] != shape
    ]
    if mismatched:
        raise ValueError(
            f"{weights}: {len(mismatched)} weight(s) have other shapes than the config gives: "
            f"{_first(mismatched)}; the config and the weights do not belong together"
        )
    missing = [name for name in expected if name not in shapes]
    unexpected = [name for name in shapes if name not in expected]
    if strict and (missing or unexpected):
        parts = []
        if missing:
            parts.append(f"{len(missing)} weight(s) the config needs are missing ({_first(missing)})")
        if unexpected:
            parts.append(f"{len(unexpected)} weight(s) are not part of the model ({_first(unexpected)})")
        raise ValueError(
            f"{weights} does not fit its config: {'; '.join(parts)}; inference needs every weight (a partial "
            "checkpoint can only start a training run: `train --init-from ... --init-partial`)"
        )
    return missing, unexpected


def _first(names: list[str]) -> str:
    shown = ", ".join(names[:NAMES_SHOWN])
    return shown + (f", ... ({len(names) - NAMES_SHOWN} more)" if len(names) > NAMES_SHOWN else "")


def check_folder_before_loading(
    folder: str | os.PathLike[str], model_class: type, strict: bool = True, config_values: Mapping | None = None
) -> tuple[list[str], list[str]]:
    """`check_model_folder` then `check_weight_names` for a ``save_pretrained`` folder; nothing to check (and
    ``([], [])``) when it has no safetensors weights. Returns the missing and unexpected weight names."""
    from streamcache_vggt.configuration_streamvggt import StreamVGGTConfig

    folder = Path(folder)
    config_file = folder / "config.json"
    found = read_weight_shapes(folder)
    if found is None:
        return [], []
    shapes, files = found
    weights = str(files[0]) if len(files) == 1 else f"the weights of {folder}"
    try:
        values = dict(config_values) if config_values is not None else json.loads(config_file.read_text())
        if not isinstance(values, dict):
            raise ValueError(f"expected a JSON object, got {type(values).__name__}")
        config = StreamVGGTConfig.from_dict(values)
    except (OSError, ValueError, TypeError) as error:  # the config's own checks: a value of the wrong type or range
        raise ValueError(f"{config_file}: {' '.join(str(error).split())}") from None
    check_model_folder(config, shapes, weights, str(config_file))
    return check_weight_names(model_class, config, shapes, weights, strict)


__all__ = [
    "MAX_INPUT_SIDE_FACTOR",
    "check_folder_before_loading",
    "check_model_folder",
    "check_weight_names",
    "read_weight_shapes",
]
