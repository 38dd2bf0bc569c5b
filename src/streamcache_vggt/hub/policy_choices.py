"""A memory policy chosen by one name: every registered compressor, and every upstream preset.

Wherever a user picks a policy (``reconstruct --compressor``, the web demo, ``eval --compressor``, the fidelity and
throughput benchmarks) the choices are the same: the compressors of the registry (``none``, ``evict``, ``merge``,
``hybrid``, ``window`` and any plug-in) and the presets of `upstream_cache_config` (``streamvggt``,
``infinitevggt``, ``ovggt``). A compressor name sets ``compressor`` (and ``budget`` when one is given) on top of the
model's cache settings; a preset name replaces every cache setting by the preset's, built by `upstream_cache_config`
with ``total_budget`` = the budget and `PRESET_ARGUMENTS`, so whatever the preset learns (OVGGT's camera policy) is
picked up here. The choices are read from the registries when asked for (a compressor registered later is listed).
"""

from __future__ import annotations

import inspect
from typing import Any

from ..cache_policies import COMPRESSORS, upstream_cache_config
from ..configuration_streamvggt import StreamCacheConfig
from ..upstream_presets import PRESETS

#: The upstream arguments a preset chosen by name gets besides its budget. OVGGT's default anchors (``coverage``)
#: decide from the predicted pose and draw pixels from torch's global generator: one stream per session, reproducible
#: only under the same seed and not saved with a session (``--resume``), so the preset chosen by name registers its
#: history anchors at fixed intervals (upstream's ``anchor_interval``, 250 frames); everything else, the camera
#: trunk's budget of 384 entries included, is upstream's default.
PRESET_ARGUMENTS: dict[str, dict[str, Any]] = {
    "streamvggt": {},
    "infinitevggt": {},
    "ovggt": {"history_anchor_strategy": "fixed_interval"},
}


def cache_option_names() -> frozenset[str]:
    """The fields `StreamCacheConfig` declares itself (`StreamCacheConfig.option_names` also holds the dataclass
    fields of transformers' `PreTrainedConfig`, such as ``id2label``, which are no cache setting)."""
    return StreamCacheConfig.option_names() & frozenset(inspect.get_annotations(StreamCacheConfig))


def compressor_names() -> list[str]:
    """The registered compressors (plug-ins included)."""
    return COMPRESSORS.names()


def preset_names() -> list[str]:
    """The upstream presets (`upstream_cache_config` names)."""
    return sorted(PRESETS)


def policy_names() -> list[str]:
    """Every name a policy can be chosen by: the registered compressors, then the upstream presets."""
    return [*compressor_names(), *preset_names()]


def policy_help() -> str:
    """The choices in words, for a command's help and an error message."""
    return f"a compressor ({', '.join(compressor_names())}) or an upstream preset ({', '.join(preset_names())})"


def is_preset(name: str) -> bool:
    return name in PRESETS


def check_policy(name: str, flag: str = "--compressor") -> None:
    """Refuse an unknown policy name in one line naming ``flag`` and every choice."""
    if name not in COMPRESSORS and name not in PRESETS:
        raise ValueError(f"{flag} {name!r} is not a known memory policy; expected {policy_help()}")


def policy_bounds_the_cache(name: str) -> bool:
    """Whether policy ``name`` bounds the global cache (``none`` and the ``streamvggt`` preset do not)."""
    check_policy(name)
    if is_preset(name):
        return preset_options(name, None)["compressor"] != "none"
    return bool(COMPRESSORS.get(name).bounded)


def preset_options(name: str, budget: int | None) -> dict[str, Any]:
    """Every cache option (`StreamCacheConfig.option_names`) of preset ``name`` at ``budget`` tokens
    (``total_budget``; `None`: the upstream default)."""
    arguments = dict(PRESET_ARGUMENTS.get(name, {}))
    if budget is not None and "total_budget" in PRESETS[name][1]:
        arguments["total_budget"] = budget
    config = upstream_cache_config(name, **arguments)
    # The tracker's window is no memory policy: the model's stays.
    names = cache_option_names() - {"track_window"}
    return {key: value for key, value in config.to_dict().items() if key in names}


def model_budget(model: Any) -> int | None:
    """The token budget of ``model``'s own cache settings (what a preset chosen without a budget gets)."""
    return getattr(model.config.cache_config, "budget", None)


def policy_options(name: str, budget: int | None = None, model_budget: int | None = None) -> dict[str, Any]:
    """The `new_session` / `model.stream` cache options that choose policy ``name`` at ``budget`` tokens.

    A compressor: ``{"compressor": name, "budget": budget}`` (no budget: the model's), over the model's other cache
    settings. A preset: all of the preset's memory options, its ``total_budget`` = ``budget``, else
    ``model_budget`` (what the commands pass: the model's budget, so that no budget means the model's budget for
    every policy), else the upstream default.

    Raises
    ------
    ValueError
        An unknown name (naming every choice), or a budget the preset refuses.
    """
    check_policy(name)
    if is_preset(name):
        return preset_options(name, budget if budget is not None else model_budget)
    return {"compressor": name} if budget is None else {"compressor": name, "budget": budget}


__all__ = [
    "PRESET_ARGUMENTS",
    "cache_option_names",
    "check_policy",
    "compressor_names",
    "is_preset",
    "model_budget",
    "policy_bounds_the_cache",
    "policy_help",
    "policy_names",
    "policy_options",
    "preset_names",
    "preset_options",
]
