"""Building a `StreamVGGTModel` from whatever a user names: a converted folder, a Hub repo or an official checkpoint.

Used by the command-line tools (``reconstruct``, ``eval``), the benchmark runner (`streamcache_vggt.eval`) and
scripts. It sits on `conversion` (official checkpoint -> model) and `checkpoints` (whose `resolve_checkpoint_file`
finds official checkpoint files) and, like them, is not part of the hub core. Resolution order for ``spec``:

0. ``"demo"``: the small model trained on synthetic rooms that ships inside the package
   (`streamcache_vggt.DEMO_MODEL`, offline);
1. an existing folder with a ``config.json`` of model type ``streamvggt``: ``StreamVGGTModel.from_pretrained``;
2. an existing folder without one, or a ``.pt`` / ``.pth`` / ``.safetensors`` / ``.bin`` file: an official
   checkpoint, converted with `convert_official_checkpoint`;
3. a Hub repo id of an official checkpoint (``facebook/VGGT-1B``, ``facebook/VGGT-1B-Commercial``,
   ``lch01/StreamVGGT``): downloaded and converted;
4. any other Hub repo id: loaded with ``from_pretrained`` when its ``config.json`` is a ``streamvggt`` config, else
   treated as an official checkpoint (file ``model.safetensors`` unless ``filename`` says otherwise).

Converted official checkpoints are saved once under ``<cache root>/converted/<hash>`` and reused: the cache root is
``$STREAMCACHE_VGGT_CACHE`` when set, else ``~/.cache/streamcache_vggt``. The hash covers the source (path, size and
modification time of a local file; repo id, file and revision on the Hub), the config and the attention mode.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from . import conversion
from .checkpoints import (
    CHECKPOINT_SUFFIXES,
    OFFICIAL_CHECKPOINT_FILES,
    OFFICIAL_FOLDER_FILES,
    CheckpointError,
    HubFileNotFoundError,
    ModelNotFoundError,
    hub_download,
    looks_like_path,
)

logger = logging.getLogger(__name__)

CACHE_ENV_VAR = "STREAMCACHE_VGGT_CACHE"
# `--model demo`: `streamcache_vggt.DEMO_MODEL`, the package's own small model (offline, synthetic scenes).
DEMO_MODEL_NAME = "demo"
# Bump when the converted layout changes, so stale conversions are not reused.
# 2: converted folders carry preprocessor_config.json.
CONVERSION_FORMAT_VERSION = 2
DTYPES = {
    "float32": torch.float32,
    "fp32": torch.float32,
    "bfloat16": torch.bfloat16,
    "bf16": torch.bfloat16,
    "float16": torch.float16,
    "fp16": torch.float16,
}


@dataclass(frozen=True)
class ModelSource:
    """What a model spec resolved to.

    Attributes
    ----------
    kind : {"pretrained", "official"}
        A ``save_pretrained`` folder / Hub repo in this package's format, or an official checkpoint to convert.
    location : str
        The local path or the Hub repo id.
    is_local : bool
        Whether ``location`` is a local path.
    """

    kind: str
    location: str
    is_local: bool


def cache_root() -> Path:
    """Root of this package's on-disk cache (``$STREAMCACHE_VGGT_CACHE`` or ``~/.cache/streamcache_vggt``)."""
    override = os.environ.get(CACHE_ENV_VAR)
    return Path(override).expanduser() if override else Path.home() / ".cache" / "streamcache_vggt"


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """The device to run on, checked to exist on this machine.

    ``None`` / ``"auto"``: the current accelerator (CUDA, NPU, XPU, MPS, ...) when there is one, else the CPU. An
    explicit device must be the CPU or this machine's accelerator, with an index below its device count.

    Raises
    ------
    ValueError
        For a malformed name, or a device this machine does not have (naming the ones it has).
    """
    accelerator = torch.accelerator.current_accelerator() if torch.accelerator.is_available() else None
    if device is None or (isinstance(device, str) and device.strip().lower() == "auto"):
        return torch.device(accelerator.type) if accelerator is not None else torch.device("cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(
            f"Invalid device {device!r}; expected 'auto', 'cpu', 'cuda', 'cuda:1', 'npu:0', 'mps', ..."
        ) from error
    if resolved.type in ("cpu", "meta"):
        return resolved
    if accelerator is None:
        raise ValueError(
            f"Device {str(resolved)!r} is not available: this machine has no accelerator; use 'auto' or 'cpu'."
        )
    if resolved.type != accelerator.type:
        raise ValueError(
            f"Device {str(resolved)!r} is not available: this machine's accelerator is {accelerator.type}; use "
            f"'auto', '{accelerator.type}' or 'cpu'."
        )
    count = torch.accelerator.device_count()
    if resolved.index is not None and resolved.index >= count:
        raise ValueError(
            f"Device {str(resolved)!r} is not available: this machine has {count} {resolved.type} device(s) "
            f"({resolved.type}:0 to {resolved.type}:{count - 1})."
        )
    return resolved


def parse_dtype(dtype: str | torch.dtype | None) -> torch.dtype:
    """``"float32"`` / ``"bfloat16"`` / ``"float16"`` (or ``fp32`` / ``bf16`` / ``fp16``, or a torch dtype).

    ``"auto"`` depends on the device: `resolve_dtype`."""
    if dtype is None:
        return torch.float32
    if isinstance(dtype, str) and dtype.strip().lower() == AUTO_DTYPE:
        raise ValueError("dtype 'auto' depends on the device: resolve it with resolve_dtype(dtype, device).")
    if isinstance(dtype, torch.dtype):
        if dtype not in DTYPES.values():
            raise ValueError(f"Unsupported dtype {dtype}; expected one of float32, bfloat16, float16.")
        return dtype
    key = str(dtype).strip().lower().removeprefix("torch.")
    if key not in DTYPES:
        raise ValueError(f"Unsupported dtype {dtype!r}; expected one of {', '.join(DTYPES)}.")
    return DTYPES[key]


AUTO_DTYPE = "auto"
_announced: set[tuple[str, str]] = set()


def resolve_dtype(dtype: str | torch.dtype | None, device: torch.device, announce: bool = True) -> torch.dtype:
    """`parse_dtype`, and ``"auto"``: bfloat16 where the device computes it fast (`precision.fast_bf16_reason`: CUDA
    with bf16, an NPU / XPU, a CPU with AVX-512 BF16 or AMX), float32 elsewhere. The choice of ``"auto"`` is printed
    once per device type and outcome (``announce=False``: only logged)."""
    from ..precision import fast_bf16_reason

    if not (isinstance(dtype, str) and dtype.strip().lower() == AUTO_DTYPE):
        return parse_dtype(dtype)
    reason = fast_bf16_reason(device)
    chosen = torch.bfloat16 if reason is not None else torch.float32
    why = reason if reason is not None else f"no fast bf16 found on {device.type}"
    message = f"--dtype auto: {str(chosen).removeprefix('torch.')} ({why})"
    key = (device.type, message)
    if announce and key not in _announced:
        _announced.add(key)
        print(message, flush=True)
    logger.info(message)
    return chosen


def autocast_context(device: torch.device, dtype: torch.dtype) -> contextlib.AbstractContextManager:
    """Mixed precision for the aggregator: autocast to ``dtype`` on ``device`` (nothing for float32).

    The model's heads disable autocast themselves and run in fp32, as in the reference implementation. This is the
    float32-weights path (the weights are cast on every step); `load_model(..., dtype=)` casts them once instead.
    """
    if dtype == torch.float32:
        return contextlib.nullcontext()
    from ..modeling_streamvggt import autocast_device_type

    return torch.autocast(device_type=autocast_device_type(device), dtype=dtype)


def _read_model_type(config_file: Path) -> str | None:
    try:
        return json.loads(config_file.read_text()).get("model_type")
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"Cannot read {config_file}: {error}") from error


def resolve_model_source(spec: str | os.PathLike[str], revision: str | None = None) -> ModelSource:
    """Decide how to load ``spec`` (see the module docstring); touches the Hub only for unknown repo ids."""
    text = os.fspath(spec)
    if text == DEMO_MODEL_NAME:  # the small synthetic-scene model shipped inside the package
        from .. import DEMO_MODEL

        return ModelSource("pretrained", DEMO_MODEL, True)
    path = Path(text).expanduser()
    if path.is_dir():
        config_file = path / "config.json"
        model_type = _read_model_type(config_file) if config_file.is_file() else None
        if model_type == "streamvggt":
            return ModelSource("pretrained", str(path), True)
        # A snapshot of an official repo may hold a config.json of its own (PyTorchModelHubMixin), without model_type.
        if any((path / name).is_file() for name in OFFICIAL_FOLDER_FILES):
            return ModelSource("official", str(path), True)
        raise ValueError(
            f"{path} is neither a converted StreamVGGT folder (config.json with model_type='streamvggt'; found "
            f"{model_type!r}) nor a folder with an official checkpoint ({', '.join(OFFICIAL_FOLDER_FILES)})."
        )
    if path.is_file():
        if path.suffix.lower() not in CHECKPOINT_SUFFIXES:
            suffixes = "/".join(CHECKPOINT_SUFFIXES)
            raise ValueError(f"{path} is not a checkpoint; expected a folder or a {suffixes} file.")
        return ModelSource("official", str(path), True)
    if text in OFFICIAL_CHECKPOINT_FILES:
        return ModelSource("official", text, False)
    if looks_like_path(text):
        raise ModelNotFoundError(f"Model {text!r} not found: no such file or folder (and it is not a Hub repo id).")
    try:
        hub_config = hub_download(text, "config.json", revision)
    except HubFileNotFoundError:  # a repo holding only a checkpoint
        return ModelSource("official", text, False)
    if _read_model_type(Path(hub_config)) == "streamvggt":
        return ModelSource("pretrained", text, False)
    return ModelSource("official", text, False)


def _source_fingerprint(source: ModelSource, filename: str | None, revision: str | None) -> dict[str, Any]:
    if source.is_local:
        path = Path(source.location).resolve()
        files = sorted(path.iterdir()) if path.is_dir() else [path]
        return {
            "path": str(path),
            "files": [[file.name, file.stat().st_size, file.stat().st_mtime_ns] for file in files if file.is_file()],
            "filename": filename,
        }
    return {"repo_id": source.location, "filename": filename, "revision": revision}


def converted_cache_dir(
    source: ModelSource,
    config: dict | None = None,
    causal: bool | None = None,
    filename: str | None = None,
    revision: str | None = None,
) -> Path:
    """Where the conversion of ``source`` with these options is cached."""
    key = {
        "format": CONVERSION_FORMAT_VERSION,
        "source": _source_fingerprint(source, filename, revision),
        "config": config,
        "causal": causal,
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:24]
    return cache_root() / "converted" / digest


def _convert_and_cache(
    source: ModelSource, config: dict | None, causal: bool | None, filename: str | None, revision: str | None
) -> Path:
    target = converted_cache_dir(source, config, causal, filename, revision)
    if (target / "config.json").is_file():
        logger.info(f"Using the cached conversion of {source.location} at {target}")
        return target
    logger.info(f"Converting the official checkpoint {source.location} (once; cached at {target})")
    target.parent.mkdir(parents=True, exist_ok=True)
    # Write next to the target and rename, so an interrupted conversion never leaves a half-written cache entry.
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}-", dir=target.parent))
    try:
        conversion.convert_official_checkpoint(
            source.location, config=config, filename=filename, revision=revision, causal=causal, save_directory=staging
        )
        (staging / "conversion.json").write_text(
            json.dumps({"source": source.location, "filename": filename, "revision": revision}, indent=2)
        )
        try:
            os.replace(staging, target)
        except OSError:
            if not (target / "config.json").is_file():  # another process won the race: keep its copy
                raise
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return target


def load_model(
    spec: str | os.PathLike[str],
    device: str | torch.device | None = None,
    dtype: str | torch.dtype | None = None,
    *,
    config: dict | None = None,
    causal: bool | None = None,
    filename: str | None = None,
    revision: str | None = None,
    strict: bool = True,
):
    """Load a `StreamVGGTModel` for inference from a converted folder, a Hub repo or an official checkpoint.

    Parameters
    ----------
    spec : str or Path
        See the module docstring.
    device : str, torch.device or None
        Where to put the model; ``None`` / ``"auto"`` picks the current accelerator or the CPU (`resolve_device`).
    dtype : str, torch.dtype or None
        The compute dtype, the weights cast to it once (default float32; ``"auto"``: `resolve_dtype`). In bf16 /
        fp16 the modules of `precision.FLOAT32_MODULES` stay float32 (the model's
        ``_keep_in_fp32_modules_strict``) and the dense heads get their channels-last layout
        (`precision.prepare_for_inference`); stream without autocast.
    config : dict, optional
        Architecture of an official checkpoint that is not VGGT-1B-sized (e.g. a tiny test model).
    causal : bool, optional
        Default attention mode of a converted official checkpoint (default: StreamVGGT -> causal, VGGT -> not).
    filename, revision : str, optional
        File inside a Hub repo and Hub revision.
    strict : bool, default True
        Refuse weights that do not fill the network the config describes (missing or unexpected names). Only a
        training run started from a partial checkpoint passes ``False``: the missing weights are then initialised
        (and named in a warning). Sizes that the weights contradict are refused either way.

    Returns
    -------
    StreamVGGTModel
        In eval mode, on ``device``.

    Raises
    ------
    ModelNotFoundError
        (a ``FileNotFoundError``) when the model is neither local nor reachable on the Hub, e.g. offline.
    ValueError
        When the files exist but do not describe a StreamVGGT model, are damaged (`CheckpointError`), the config
        and the weights do not belong together (`model_folder_checks`, checked before anything is allocated), or
        the device is not there (with the reason).
    """
    from safetensors import SafetensorError

    from ..modeling_streamvggt import StreamVGGTModel
    from ..precision import prepare_for_inference

    target_device = resolve_device(device)
    weights_dtype = resolve_dtype(dtype, target_device)
    if config is not None:  # checked before anything is downloaded; a saved config.json's bookkeeping keys drop out
        config = conversion.check_config_fields(config, "`config`")
    source = resolve_model_source(spec, revision)
    if source.kind == "official":
        location, revision = str(_convert_and_cache(source, config, causal, filename, revision)), None
    else:
        if config is not None:
            raise ValueError(f"`config` applies to official checkpoints only; {source.location} has its own config.")
        location = source.location
    try:
        missing = _check_before_loading(location, revision, strict)
        model = StreamVGGTModel.from_pretrained(location, revision=revision or "main", dtype=weights_dtype)
    except OSError as error:
        raise ModelNotFoundError(f"Cannot load model {os.fspath(spec)!r} from {location}: {error}") from None
    except SafetensorError as error:
        again = "remove it to convert again" if source.kind == "official" else "fetch or convert it again"
        raise CheckpointError(
            f"Cannot load model {os.fspath(spec)!r}: the weights in {location} are not a complete .safetensors file "
            f"({error}); the folder is probably truncated or damaged: {again}."
        ) from None
    if missing:
        logger.warning(f"{len(missing)} weight(s) missing from {location} were initialised: {', '.join(missing[:5])}")
    model.to(target_device)  # type: ignore[arg-type, unused-ignore]  # transformers wraps `to` in an untyped decorator
    return prepare_for_inference(model).eval()


def _check_before_loading(location: str, revision: str | None, strict: bool) -> list[str]:
    """`model_folder_checks` on the files `from_pretrained` is about to read (a Hub repo: its cached copies); returns
    the missing weight names (non-strict only)."""
    from streamcache_vggt.hub.model_folder_checks import WEIGHTS_FILENAME, check_folder_before_loading
    from streamcache_vggt.modeling_streamvggt import StreamVGGTModel

    folder = Path(location)
    if not folder.is_dir():  # a Hub repo in this package's format: the two files from_pretrained reads first
        try:
            hub_download(location, "config.json", revision)
            folder = Path(hub_download(location, WEIGHTS_FILENAME, revision)).parent
        except HubFileNotFoundError:  # sharded or .bin weights: from_pretrained reads and checks them
            return []
    missing, _ = check_folder_before_loading(folder, StreamVGGTModel, strict)
    return missing


__all__ = [
    "CACHE_ENV_VAR",
    "ModelNotFoundError",
    "ModelSource",
    "autocast_context",
    "cache_root",
    "converted_cache_dir",
    "load_model",
    "parse_dtype",
    "resolve_device",
    "resolve_dtype",
    "resolve_model_source",
]
