"""Official VGGT-1B / StreamVGGT checkpoints: where they are, reading them, converting them.

The port's parameter names equal the official ones (Appendix A of the architecture spec), so conversion is a
strict, checked load: no renaming table is needed and a converted model re-saves under the official names. All
official checkpoints (VGGT-1B ``model.pt`` / ``model.safetensors``, VGGT-1B-Commercial, StreamVGGT
``checkpoints.pth``) share one layout; they differ only in whether the network was trained frame-causal.

`resolve_checkpoint_file` is the one place that turns a checkpoint spec (a file, a folder holding one, or a Hub repo
id) into a local file; `convert_official_checkpoint` and `streamcache_vggt.loading.load_model` both go through it.
This module is not part of the hub core: nothing the registered classes import imports it.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path

import torch

from .configuration_streamvggt import StreamVGGTConfig
from .modeling_streamvggt import StreamVGGTModel

logger = logging.getLogger(__name__)

# Default file of each official Hub repository.
OFFICIAL_CHECKPOINT_FILES = {
    "facebook/VGGT-1B": "model.pt",
    "facebook/VGGT-1B-Commercial": "model.pt",
    "lch01/StreamVGGT": "checkpoints.pth",
}
# The files looked for in a folder holding an official checkpoint, in this order.
OFFICIAL_FOLDER_FILES = ("model.safetensors", "model.pt", "checkpoints.pth")
CHECKPOINT_SUFFIXES = (".pt", ".pth", ".safetensors", ".bin")
TRACK_HEAD_PREFIX = "track_head."
_MAX_LISTED_KEYS = 20


class ModelNotFoundError(FileNotFoundError):
    """A model or checkpoint spec names nothing that exists locally and could not be fetched from the Hub."""


class HubFileNotFoundError(ModelNotFoundError):
    """The Hub repo exists but has no such file (the Hub said so; not a network problem)."""


def hub_download(repo_id: str, filename: str, revision: str | None = None) -> str:
    """``hf_hub_download`` with user-facing errors (offline, unknown repo, missing file).

    Parameters
    ----------
    repo_id, filename : str
        The Hub repository and the file inside it.
    revision : str, optional
        Branch, tag or commit.

    Returns
    -------
    str
        The local path of the downloaded (or cached) file.

    Raises
    ------
    HubFileNotFoundError
        When the repo has no such file.
    ModelNotFoundError
        When the repo does not exist, or the Hub cannot be reached and the file is not cached.
    """
    from huggingface_hub import constants, hf_hub_download
    from huggingface_hub.errors import LocalEntryNotFoundError, RemoteEntryNotFoundError

    try:
        return hf_hub_download(repo_id=repo_id, filename=filename, revision=revision)
    except RemoteEntryNotFoundError:
        raise HubFileNotFoundError(f"Hub repo {repo_id!r} has no file {filename!r}.") from None
    except LocalEntryNotFoundError:
        # Raised when the file is not in the local Hugging Face cache and the Hub cannot be reached (or is disabled).
        offline = " (offline mode is on: HF_HUB_OFFLINE=1)" if constants.is_offline_mode() else ""
        raise ModelNotFoundError(
            f"Model {repo_id!r} is not a local file or folder, and {filename!r} is neither in the Hugging Face cache "
            f"nor downloadable{offline}. Pass a local converted folder or checkpoint file, or go online once to "
            "download it."
        ) from None
    except (OSError, ValueError) as error:  # unknown repo, bad revision, invalid repo id, network errors
        raise ModelNotFoundError(
            f"Model {repo_id!r} is not a local file or folder and could not be fetched from the Hugging Face Hub: "
            f"{type(error).__name__}: {error}"
        ) from None


def looks_like_path(spec: str) -> bool:
    """Whether ``spec`` (that does not exist locally) is a mistyped path rather than a Hub repo id.

    Hub repo ids are ``name`` or ``owner/name``; anything with a path prefix, more slashes or a checkpoint suffix is
    meant as a path.
    """
    return spec.startswith((".", "/", "~")) or "\\" in spec or spec.count("/") > 1 or spec.endswith(CHECKPOINT_SUFFIXES)


def resolve_checkpoint_file(
    checkpoint: str | os.PathLike[str], filename: str | None = None, revision: str | None = None
) -> str:
    """The local file of an official checkpoint spec.

    Parameters
    ----------
    checkpoint : str or Path
        A ``.pt`` / ``.pth`` / ``.safetensors`` / ``.bin`` file; a folder holding one (``filename``, or the first of
        ``model.safetensors``, ``model.pt``, ``checkpoints.pth``); or a Hub repo id, whose ``filename`` (default:
        the repo's official file, else ``model.safetensors``) is downloaded.
    filename : str, optional
        File inside the folder or the Hub repo.
    revision : str, optional
        Hub revision.

    Returns
    -------
    str
        Path of a local checkpoint file.

    Raises
    ------
    ModelNotFoundError
        When the spec names no local file and no reachable Hub file.
    """
    text = os.fspath(checkpoint)
    path = Path(text).expanduser()
    if path.is_dir():
        for candidate in (filename,) if filename else OFFICIAL_FOLDER_FILES:
            if (path / candidate).is_file():
                return str(path / candidate)
        wanted = filename or ", ".join(OFFICIAL_FOLDER_FILES)
        raise ModelNotFoundError(f"No official checkpoint file ({wanted}) in {path}")
    if path.is_file():
        return str(path)
    if looks_like_path(text):
        raise ModelNotFoundError(f"Checkpoint file not found: {text} (and it is not a Hub repo id).")
    hub_file = filename or OFFICIAL_CHECKPOINT_FILES.get(text, "model.safetensors")
    return hub_download(text, hub_file, revision)


def load_state_dict_file(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a ``.safetensors`` file or a ``.pt``/``.pth`` pickle (with ``weights_only=True``) into a state dict."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Checkpoint file not found: {path}")
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file

        return load_file(path)
    state_dict = torch.load(path, map_location="cpu", weights_only=True)
    return _unwrap_state_dict(state_dict, path)


def _unwrap_state_dict(state_dict, source: str) -> dict[str, torch.Tensor]:
    # Training checkpoints sometimes nest the weights; DDP adds a "module." prefix.
    if isinstance(state_dict, Mapping):
        for key in ("model", "state_dict", "model_state_dict"):
            if key in state_dict and isinstance(state_dict[key], Mapping):
                state_dict = state_dict[key]
                break
    if not isinstance(state_dict, Mapping) or not all(isinstance(v, torch.Tensor) for v in state_dict.values()):
        raise ValueError(f"{source} does not contain a state dict of tensors")
    if state_dict and all(k.startswith("module.") for k in state_dict):
        state_dict = {k[len("module.") :]: v for k, v in state_dict.items()}
    return dict(state_dict)


def _resolve_checkpoint(
    checkpoint, filename: str | None, revision: str | None
) -> tuple[dict[str, torch.Tensor], str]:
    if isinstance(checkpoint, Mapping):
        return _unwrap_state_dict(checkpoint, "the given state dict"), "state dict"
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
    from .image_processing_streamvggt import StreamVGGTImageProcessor

    model.save_pretrained(directory, max_shard_size=max_shard_size)
    StreamVGGTImageProcessor.from_model_config(model.config).save_pretrained(directory)


def _looks_causal(source: str) -> bool:
    """StreamVGGT checkpoints were trained frame-causal; VGGT-1B is bidirectional."""
    lowered = source.lower()
    return "streamvggt" in lowered or os.path.basename(lowered) == "checkpoints.pth"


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
    elif isinstance(config, dict):
        config = StreamVGGTConfig(**config)
    else:
        config = StreamVGGTConfig(**config.to_dict())
    config.causal = _looks_causal(source) if causal is None else causal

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
    from .model_aggregator import imagenet_normalisation

    aggregator = model.aggregator
    aggregator.image_mean, aggregator.image_std = imagenet_normalisation()
    for name, buffer in model.named_buffers():
        if buffer.is_meta:
            raise RuntimeError(f"buffer {name} was not materialised after loading")


__all__ = [
    "CHECKPOINT_SUFFIXES",
    "HubFileNotFoundError",
    "OFFICIAL_CHECKPOINT_FILES",
    "OFFICIAL_FOLDER_FILES",
    "ModelNotFoundError",
    "convert_official_checkpoint",
    "hub_download",
    "load_state_dict_file",
    "looks_like_path",
    "resolve_checkpoint_file",
    "save_converted",
]
