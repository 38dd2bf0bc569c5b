"""Official VGGT-1B / StreamVGGT checkpoints: where they are, reading them, converting them.

The port's parameter names equal the official ones (Appendix A of `docs/design/architecture.md`), so conversion is a
strict, checked load: no renaming table is needed and a converted model re-saves under the official names. All
official checkpoints (VGGT-1B ``model.pt`` / ``model.safetensors``, VGGT-1B-Commercial, StreamVGGT
``checkpoints.pth``) share one layout; they differ only in whether the network was trained frame-causal.

Where a checkpoint is and reading it live in `checkpoints` (`resolve_checkpoint_file`, the one resolution that
`convert_official_checkpoint` and `streamcache_vggt.hub.loading.load_model` share). This module is not part of the hub
core: nothing the registered classes import imports it.
"""

from __future__ import annotations

import difflib
import logging
import os
from collections.abc import Mapping
from typing import Any

import torch
from transformers.configuration_utils import PreTrainedConfig

from ..configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig
from ..modeling_streamvggt import StreamVGGTModel
from .checkpoints import load_state_dict_file, resolve_checkpoint_file, unwrap_state_dict

logger = logging.getLogger(__name__)

TRACK_HEAD_PREFIX = "track_head."
_MAX_LISTED_KEYS = 20


def _resolve_checkpoint(
    checkpoint, filename: str | None, revision: str | None
) -> tuple[dict[str, torch.Tensor], str]:
    if isinstance(checkpoint, Mapping):
        return unwrap_state_dict(checkpoint, "the given state dict"), "state dict"
    path = resolve_checkpoint_file(checkpoint, filename, revision)
    return load_state_dict_file(path), path


def save_converted(
    model: StreamVGGTModel, directory: str | os.PathLike[str], max_shard_size: str | int = "5GB"
) -> None:
    """Write a converted model as a folder the Auto classes load as is.

    ``save_pretrained`` writes the weights (safetensors) and ``config.json``; the image processor matching the
    model config (`StreamVGGTImageProcessor.from_model_config`) writes ``preprocessor_config.json``, so that
    ``AutoImageProcessor.from_pretrained(directory)`` works too.
    """
    from ..image_processing_streamvggt import StreamVGGTImageProcessor

    model.save_pretrained(directory, max_shard_size=max_shard_size)
    StreamVGGTImageProcessor.from_model_config(model.config).save_pretrained(directory)


def default_causal(source: str) -> tuple[bool, str]:
    """The default attention mode of a checkpoint, by its name, and why.

    StreamVGGT checkpoints were trained frame-causal (its file is ``checkpoints.pth``, its repo ``lch01/StreamVGGT``);
    VGGT-1B is bidirectional. Nothing else in a checkpoint tells them apart: both have the same keys.

    Returns
    -------
    tuple[bool, str]
        ``(causal, reason)``, the reason a short phrase naming what decided.
    """
    name = os.path.basename(source)
    if name.lower() == "checkpoints.pth":
        return True, f"the file is {name}, StreamVGGT's checkpoint"
    if "streamvggt" in source.lower():
        return True, f"'streamvggt' is in {source!r}"
    return False, f"nothing in {source!r} says StreamVGGT ('streamvggt' in the name, or checkpoints.pth)"


#: Keys a saved ``config.json`` carries that are not `StreamVGGTConfig` fields.
_CONFIG_BOOKKEEPING = frozenset(StreamVGGTConfig().to_dict()) | {"auto_map", "custom_pipelines", "torch_dtype"}


def check_config_fields(values: Mapping[str, Any], origin: str = "config") -> dict[str, Any]:
    """The `StreamVGGTConfig` fields of ``values`` (a JSON object), checked: no unknown field, every value valid.

    Bookkeeping keys of a saved ``config.json`` (``model_type``, ``transformers_version``, ``architectures``, ...)
    are dropped, so a ``config.json`` can be passed as it is.

    Parameters
    ----------
    values : dict
        Field values; ``cache_config`` may be a dict of `StreamCacheConfig` fields.
    origin : str
        What ``values`` came from, for the messages (e.g. ``"--config model.json"``).

    Raises
    ------
    ValueError
        Naming ``origin`` and the offending field (with the closest field name for a typo).
    """
    fields = check_config_field_names(values, origin)
    options = {key: value for key, value in values.items() if key in fields or key == "cache_config"}
    try:
        StreamVGGTConfig(**options)
    except ValueError as error:  # an invalid value, named by the config
        raise ValueError(f"{origin}: {error}") from None
    except TypeError as error:  # a value of the wrong type (a string for a number, ...)
        raise ValueError(f"{origin}: a field has a value of the wrong type ({error}).") from None
    return options


def check_config_field_names(values: Mapping[str, Any], origin: str = "config") -> set[str]:
    """Refuse names in ``values`` that are no `StreamVGGTConfig` field (nor, inside ``cache_config``, a
    `StreamCacheConfig` field), naming the closest field; the values themselves are not checked (`check_config_fields`
    does both). Returns the `StreamVGGTConfig` field names."""
    fields = set(StreamVGGTConfig.__dataclass_fields__) - set(PreTrainedConfig.__dataclass_fields__)
    _reject_unknown(values, fields | {"cache_config"}, _CONFIG_BOOKKEEPING, "StreamVGGTConfig", origin)
    cache = values.get("cache_config")
    if isinstance(cache, Mapping):
        cache_fields = StreamCacheConfig.option_names()
        _reject_unknown(cache, cache_fields, _CONFIG_BOOKKEEPING, "StreamCacheConfig", f"{origin} (cache_config)")
    elif cache is not None:
        raise ValueError(f"{origin}: `cache_config` must be a JSON object of StreamCacheConfig fields, got {cache!r}.")
    return fields


def _reject_unknown(
    values: Mapping[str, Any], fields: set[str] | frozenset[str], ignored: frozenset[str], kind: str, origin: str
) -> None:
    unknown = sorted(set(values) - set(fields) - ignored)
    if not unknown:
        return
    hints = []
    for name in unknown:
        close = difflib.get_close_matches(name, sorted(fields), n=1)
        hints.append(f"{name!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    plural = "s" if len(unknown) > 1 else ""
    raise ValueError(
        f"{origin}: unknown {kind} field{plural} {', '.join(hints)}; the fields are listed in docs/api.md."
    )


def _format_keys(keys: list[str]) -> str:
    shown = ", ".join(keys[:_MAX_LISTED_KEYS])
    more = f", ... ({len(keys) - _MAX_LISTED_KEYS} more)" if len(keys) > _MAX_LISTED_KEYS else ""
    return f"[{shown}{more}]"


def convert_official_checkpoint(
    checkpoint,
    config: StreamVGGTConfig | dict | None = None,
    *,
    filename: str | None = None,
    revision: str | None = None,
    causal: bool | None = None,
    dtype: torch.dtype | None = None,
    save_directory: str | os.PathLike[str] | None = None,
    max_shard_size: str | int = "5GB",
) -> StreamVGGTModel:
    """Build a `StreamVGGTModel` from an official VGGT / StreamVGGT checkpoint.

    Parameters
    ----------
    checkpoint : str, Path or dict
        An official ``.pt`` / ``.pth`` / ``.safetensors`` state dict file (or a folder holding one), a state dict, or
        a Hub repo id (``facebook/VGGT-1B``, ``lch01/StreamVGGT``, ...); see `resolve_checkpoint_file`.
    config : StreamVGGTConfig or dict, optional
        The architecture (default: VGGT-1B). A tiny or custom model needs its own config.
    filename, revision : str, optional
        File inside the folder / Hub repo (default: the repo's official file) and Hub revision.
    causal : bool, optional
        The model's default attention mode; default: ``True`` for StreamVGGT checkpoints (recognised by name),
        ``False`` otherwise.
    dtype : torch.dtype, optional
        Cast the weights (e.g. ``torch.bfloat16``); the heads stay fp32.
    save_directory : str or Path, optional
        Also write the converted model there (`save_converted`: weights, ``config.json`` and
        ``preprocessor_config.json``), sharded at ``max_shard_size``.

    Returns
    -------
    StreamVGGTModel
        In eval mode, on the CPU.

    Raises
    ------
    ValueError
        If keys are missing or unexpected, or shapes differ (listing them; the usual cause is a config that does not
        match the checkpoint).
    ModelNotFoundError
        If ``checkpoint`` names no local file and no reachable Hub file.
    """
    state_dict, source = _resolve_checkpoint(checkpoint, filename, revision)
    if config is None:
        config = StreamVGGTConfig()
    elif isinstance(config, Mapping):
        config = StreamVGGTConfig(**check_config_fields(config))
    else:
        config = StreamVGGTConfig(**config.to_dict())
    if causal is None:
        causal, reason = default_causal(source)
        logger.info("Converting %s as %s: %s", source, "frame-causal" if causal else "bidirectional", reason)
    config.causal = causal

    has_track_keys = any(k.startswith(TRACK_HEAD_PREFIX) for k in state_dict)
    if has_track_keys and not config.enable_track:
        track_keys = [k for k in state_dict if k.startswith(TRACK_HEAD_PREFIX)]
        logger.info("Ignoring %d track_head.* keys of %s (config.enable_track=False)", len(track_keys), source)
        state_dict = {k: v for k, v in state_dict.items() if not k.startswith(TRACK_HEAD_PREFIX)}

    # Build without allocating: parameters are created on the meta device and replaced by the checkpoint's.
    with torch.device("meta"):
        model = StreamVGGTModel(config)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    mismatched = sorted(
        f"{k}: checkpoint {tuple(state_dict[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in set(expected) & set(state_dict)
        if state_dict[k].shape != expected[k].shape
    )
    if missing or unexpected or mismatched:
        problems = []
        if missing:
            problems.append(f"{len(missing)} missing keys {_format_keys(missing)}")
        if unexpected:
            problems.append(f"{len(unexpected)} unexpected keys {_format_keys(unexpected)}")
        if mismatched:
            problems.append(f"{len(mismatched)} shape mismatches {_format_keys(mismatched)}")
        raise ValueError(
            f"Checkpoint {source} does not match the model: " + "; ".join(problems) + ". The usual cause is a config "
            "that does not describe this checkpoint (depth, widths, heads, enable_* flags)."
        )
    if dtype is not None:
        keep_fp32 = tuple(f"{name}." for name in model._keep_in_fp32_modules_strict)
        state_dict = {
            k: v if k.startswith(keep_fp32) or not v.is_floating_point() else v.to(dtype)
            for k, v in state_dict.items()
        }
    model.load_state_dict(state_dict, strict=True, assign=True)
    _materialize_buffers(model)
    # `assign=True` keeps the checkpoint tensors' requires_grad=False; restore trainable parameters.
    for name, parameter in model.named_parameters():
        parameter.requires_grad_(not name.endswith("mask_token"))
    model.eval()
    if save_directory is not None:
        save_converted(model, save_directory, max_shard_size)
    return model


def _materialize_buffers(model: StreamVGGTModel) -> None:
    """Non-persistent buffers are not in checkpoints: recreate them after a meta-device build."""
    from ..model_aggregator import imagenet_normalisation

    aggregator = model.aggregator
    aggregator.image_mean, aggregator.image_std = imagenet_normalisation()
    for name, buffer in model.named_buffers():
        if buffer.is_meta:
            raise RuntimeError(f"buffer {name} was not materialised after loading")


__all__ = [
    "check_config_field_names",
    "check_config_fields",
    "convert_official_checkpoint",
    "default_causal",
    "save_converted",
]
