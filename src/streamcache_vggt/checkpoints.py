"""Official VGGT-1B / StreamVGGT checkpoints: where one is (a file, a folder holding one, a Hub repo) and reading it.

`resolve_checkpoint_file` is the one place that turns a checkpoint spec into a local file; `conversion` and
`loading` both go through it. `hub_download` is the Hub access of the loading tools. Not part of the hub core.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import torch

# Default file of each official Hub repository.
OFFICIAL_CHECKPOINT_FILES = {
    "facebook/VGGT-1B": "model.pt",
    "facebook/VGGT-1B-Commercial": "model.pt",
    "lch01/StreamVGGT": "checkpoints.pth",
}
# The files looked for in a folder holding an official checkpoint, in this order.
OFFICIAL_FOLDER_FILES = ("model.safetensors", "model.pt", "checkpoints.pth")
CHECKPOINT_SUFFIXES = (".pt", ".pth", ".safetensors", ".bin")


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
    return unwrap_state_dict(state_dict, path)


def unwrap_state_dict(state_dict, source: str) -> dict[str, torch.Tensor]:
    """The flat ``name -> tensor`` dict of a loaded checkpoint (training checkpoints nest it; DDP adds ``module.``)."""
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


__all__ = [
    "CHECKPOINT_SUFFIXES",
    "OFFICIAL_CHECKPOINT_FILES",
    "OFFICIAL_FOLDER_FILES",
    "HubFileNotFoundError",
    "ModelNotFoundError",
    "hub_download",
    "load_state_dict_file",
    "looks_like_path",
    "resolve_checkpoint_file",
    "unwrap_state_dict",
]
