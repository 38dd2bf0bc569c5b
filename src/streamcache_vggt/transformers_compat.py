"""What differs between the transformers releases the package supports, in one place (README: supported versions).

The package runs on transformers 5.17 to the newest 5.x. Where an API it uses is newer than 5.17, this module uses
it where present and the older way where not; no other module tests for a transformers feature.

- **Sub-configs.** transformers 5.20 and newer declare a composite config's sub-configs as
  ``sub_configs_defaults = {key: SubConfigSpec(...)}`` and build them in `PreTrainedConfig.__post_init__`; 5.17 to
  5.19 read the older ``sub_configs = {key: ConfigClass}`` and leave building them to the composite config.
  `declare_sub_configs` writes whichever the installed release reads, and `build_sub_config` builds the sub-config
  itself on every release (a newer base class then finds an instance and keeps it), so a config behaves the same
  on both.
- **AutoImageProcessor.** transformers 5.17 without torchvision exports a placeholder under the top-level name
  ``transformers.AutoImageProcessor`` that raises "requires the Torchvision library" on first use, although the
  class itself (in ``transformers.models.auto.image_processing_auto``) needs only PIL, like this package's PIL
  processor. `auto_image_processor_class` returns the class from its own module on every release.

Like the ``configuration_*.py`` modules it serves, this module is a leaf (it imports nothing of its package) and is
part of the hub core: an exported Hub folder carries it, so remote code loads on the same range of releases.
"""

from __future__ import annotations

from typing import Any, TypeVar

from transformers.configuration_utils import PreTrainedConfig

try:  # transformers 5.20 and newer
    from transformers.configuration_utils import SubConfigSpec

    HAS_SUB_CONFIG_SPEC = True
except ImportError:  # transformers 5.17-5.19: composite configs declare `sub_configs` and build them themselves
    HAS_SUB_CONFIG_SPEC = False

ConfigType = TypeVar("ConfigType", bound=type)


def declare_sub_configs(**config_classes: type[PreTrainedConfig]):
    """Class decorator: declare the composite config's sub-configs the way the installed transformers reads them.

    Applied outermost (after `@strict`), so the dataclass fields are final when the declaration is written.
    """

    def declare(cls: ConfigType) -> ConfigType:
        if HAS_SUB_CONFIG_SPEC:
            specs = {key: SubConfigSpec(config_class=config_class) for key, config_class in config_classes.items()}
            setattr(cls, "sub_configs_defaults", specs)
        else:
            setattr(cls, "sub_configs", dict(config_classes))
        return cls

    return declare


def build_sub_config(config_class: type[PreTrainedConfig], value: Any, field: str) -> PreTrainedConfig:
    """The sub-config instance for a field given as an instance, a dict (``config.json``) or None (the defaults)."""
    if isinstance(value, config_class):
        return value
    if value is None:
        return config_class()
    if isinstance(value, dict):
        return config_class(**value)
    raise TypeError(
        f"Invalid value for `{field}`: a {type(value).__name__}; expected a {config_class.__name__}, a dict of its "
        "fields or None (the defaults)"
    )


def auto_image_processor_class() -> Any:
    """transformers' ``AutoImageProcessor`` itself, never 5.17's torchvision placeholder (imported when called: the
    package registers its processor only once transformers' image-processing modules are imported)."""
    from transformers.models.auto.image_processing_auto import AutoImageProcessor

    return AutoImageProcessor


__all__ = ["HAS_SUB_CONFIG_SPEC", "auto_image_processor_class", "build_sub_config", "declare_sub_configs"]
