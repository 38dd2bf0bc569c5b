"""Official VGGT-1B / StreamVGGT checkpoints: where one is (a file, a folder holding one, a Hub repo) and reading it.

`resolve_checkpoint_file` is the one place that turns a checkpoint spec into a local file; `conversion` and
`loading` both go through it. `hub_download` is the Hub access of the loading tools. Not part of the hub core.
"""

from __future__ import annotations

import logging
import os
import pickle
import re
import warnings
from collections.abc import Mapping
from pathlib import Path

import torch

logger = logging.getLogger(__name__)

#: Seconds the one metadata request of `hub_download` waits for the Hub before it counts as unreachable.
PROBE_TIMEOUT_S = 10.0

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


class CheckpointError(ValueError):
    """A checkpoint file exists but cannot be used: empty, truncated, damaged, unreadable or not a state dict."""


class UnsafeCheckpointError(CheckpointError, pickle.UnpicklingError):
    """A pickle holding more than tensors and plain containers, refused by the weights-only unpickler.

    Nothing of it was executed. Also a `pickle.UnpicklingError`, the type ``torch.load(weights_only=True)`` raises.
    """


def hub_download(repo_id: str, filename: str, revision: str | None = None) -> str:
    """The local path of ``filename`` in a Hub repo: downloaded, or from the Hugging Face cache; one clear error else.

    Offline mode (``HF_HUB_OFFLINE=1``) uses the cache only. Online, one metadata request (no retries,
    ``PROBE_TIMEOUT_S``) tells whether the Hub answers: when it cannot be reached, the cached copy is used (with
    one warning) or the call fails at once, instead of retrying for half a minute.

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
        When the repo or revision does not exist, or the Hub cannot be reached and the file is not cached.
    """
    from huggingface_hub import constants, get_hf_file_metadata, hf_hub_download, hf_hub_url
    from huggingface_hub.errors import (
        EntryNotFoundError,
        GatedRepoError,
        HfHubHTTPError,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    where = f"{filename!r} of the Hub repo {repo_id!r}" + (f" (revision {revision})" if revision else "")
    if constants.is_offline_mode():
        return _cached_hub_file(
            repo_id,
            filename,
            revision,
            f"{repo_id!r} is not a local file or folder, and {where} is not in the Hugging Face cache while offline "
            "mode is on (HF_HUB_OFFLINE=1): unset it to download, or pass a local converted folder or checkpoint "
            "file.",
        )
    try:
        get_hf_file_metadata(hf_hub_url(repo_id, filename, revision=revision), timeout=PROBE_TIMEOUT_S)
    except EntryNotFoundError:
        raise HubFileNotFoundError(f"Hub repo {repo_id!r} has no file {filename!r}.") from None
    except GatedRepoError:
        raise ModelNotFoundError(
            f"Hub repo {repo_id!r} is gated: accept its conditions on the Hub and log in (`hf auth login`)."
        ) from None
    except RepositoryNotFoundError:
        raise ModelNotFoundError(
            f"Model {repo_id!r} is not a local file or folder, and the Hugging Face Hub has no such repo (or it is "
            "private: log in with `hf auth login`)."
        ) from None
    except RevisionNotFoundError:
        raise ModelNotFoundError(f"Hub repo {repo_id!r} has no revision {revision!r}.") from None
    except ValueError as error:  # an invalid repo id or revision (HFValidationError)
        raise ModelNotFoundError(f"{repo_id!r} is neither a local file or folder nor a Hub repo id: {error}") from None
    except HfHubHTTPError as error:  # the Hub answered with a server error
        unreachable = f"HTTP {error.response.status_code}" if error.response is not None else str(error)
    except Exception as error:  # noqa: BLE001 -- any transport failure: DNS, refused connection, timeout, TLS, proxy
        unreachable = f"{type(error).__name__}: {error}"
    else:
        try:
            return hf_hub_download(repo_id=repo_id, filename=filename, revision=revision)
        except (OSError, ValueError) as error:  # the download itself failed (disk full, connection lost, ...)
            raise ModelNotFoundError(f"Downloading {where} failed: {type(error).__name__}: {error}") from None
    endpoint = constants.ENDPOINT
    cached = _cached_hub_file(
        repo_id,
        filename,
        revision,
        f"{repo_id!r} is not a local file or folder, the Hugging Face Hub ({endpoint}) cannot be reached "
        f"({unreachable}), and {where} is not in its local cache: check the network, or pass a local converted folder "
        "or checkpoint file.",
    )
    logger.warning("The Hub (%s) cannot be reached (%s); using the cached %s.", endpoint, unreachable, where)
    return cached


def _cached_hub_file(repo_id: str, filename: str, revision: str | None, missing: str) -> str:
    """The cached copy of a Hub file, or `ModelNotFoundError` with the message ``missing``."""
    from huggingface_hub import try_to_load_from_cache
    from huggingface_hub.file_download import _CACHED_NO_EXIST

    cached = try_to_load_from_cache(repo_id, filename, revision=revision)
    if isinstance(cached, str):
        return cached
    if cached is _CACHED_NO_EXIST:  # an earlier online call learnt that the repo has no such file
        raise HubFileNotFoundError(f"Hub repo {repo_id!r} has no file {filename!r}.")
    raise ModelNotFoundError(missing)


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
    """Read a ``.safetensors`` file or a ``.pt`` / ``.pth`` / ``.bin`` pickle into a state dict.

    Pickles are read with ``torch.load(weights_only=True)``: only tensors and plain containers are unpickled, so a
    checkpoint cannot run code.

    Raises
    ------
    FileNotFoundError
        When there is no such file.
    UnsafeCheckpointError
        (a `CheckpointError` and a `pickle.UnpicklingError`) for a pickle holding other Python objects: refused.
    CheckpointError
        (a ``ValueError``) for an empty, truncated, damaged or unreadable file, or one without a state dict.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Checkpoint file not found: {path}")
    try:
        size = os.path.getsize(path)
    except OSError as error:
        raise CheckpointError(f"Cannot read checkpoint {path}: {error.strerror or error}.") from None
    if size == 0:
        raise CheckpointError(
            f"Checkpoint {path} is empty (0 bytes), the trace of an interrupted download or copy: fetch it again."
        )
    if path.endswith(".safetensors"):
        return _read_safetensors(path)
    return unwrap_state_dict(_read_pickle(path), path)


def _read_safetensors(path: str) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(path)
    except SafetensorError as error:
        raise CheckpointError(
            f"Cannot read checkpoint {path}: it is not a complete .safetensors file ({error}); it is probably "
            "truncated or damaged: fetch it again."
        ) from None
    except OSError as error:
        raise CheckpointError(f"Cannot read checkpoint {path}: {error.strerror or error}.") from None


_UNSAFE_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")


def _read_pickle(path: str) -> object:
    try:
        with warnings.catch_warnings():
            # torch warns about any pickle protocol above 2 before it knows whether the file loads; for a refused
            # file that would be two lines of noise above the one-line refusal, for a good one a false alarm.
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        if "Weights only load failed" not in str(error):
            raise _damaged(path, error) from None
        found = _UNSAFE_GLOBAL.search(str(error))
        content = f"the Python object {found.group(1)}" if found else "Python objects other than tensors"
        raise UnsafeCheckpointError(
            f"Refused to load {path} for safety: it pickles {content}, and unpickling that could run code; only "
            "tensors and plain containers are loaded. Re-save the weights as a plain state dict or as .safetensors, "
            "with code you trust."
        ) from None
    except OSError as error:
        raise CheckpointError(f"Cannot read checkpoint {path}: {error.strerror or error}.") from None
    except Exception as error:  # noqa: BLE001 -- torch reports truncated / foreign files as RuntimeError, EOFError, ...
        raise _damaged(path, error) from None


def _damaged(path: str, error: BaseException) -> CheckpointError:
    detail = str(error).split(". ")[0].strip().rstrip(".")[:160]
    return CheckpointError(
        f"Cannot read checkpoint {path}: it is not a complete PyTorch checkpoint ({type(error).__name__}: {detail}); "
        "it is probably truncated or damaged: fetch it again."
    )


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
    "PROBE_TIMEOUT_S",
    "CheckpointError",
    "HubFileNotFoundError",
    "ModelNotFoundError",
    "hub_download",
    "load_state_dict_file",
    "looks_like_path",
    "resolve_checkpoint_file",
    "unwrap_state_dict",
    "UnsafeCheckpointError",
]
