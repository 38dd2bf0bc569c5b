"""The supported dependency ranges: pyproject's floors are what the floor leg installs, the README states them, the
transformers compatibility module takes the path the installed release needs (issue 31)."""

from __future__ import annotations

import importlib.util
import re

import pytest
from conftest import REPO_ROOT
from packaging.requirements import Requirement

from streamcache_vggt import StreamCacheConfig, StreamVGGTConfig
from streamcache_vggt import transformers_compat as compat


def _floor_pins_module():
    spec = importlib.util.spec_from_file_location("floor_pins", REPO_ROOT / ".ci" / "floor_pins.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


floor_pins = _floor_pins_module()
PYPROJECT = (REPO_ROOT / "pyproject.toml").read_text(encoding="utf-8")
DEPENDENCIES = {Requirement(text).name: Requirement(text) for text in floor_pins.declared_dependencies(PYPROJECT)}


def test_the_pins_read_what_the_installed_package_declares():
    # the installed metadata is pyproject's dependencies, parsed by setuptools: an independent reading
    from importlib.metadata import requires

    installed = sorted(str(Requirement(text)) for text in requires("streamcache-vggt") if "extra ==" not in text)
    assert sorted(str(requirement) for requirement in DEPENDENCIES.values()) == installed


def test_every_core_dependency_has_a_floor_and_the_pins_are_those_floors():
    pins = floor_pins.floor_pins(floor_pins.declared_dependencies(PYPROJECT))
    assert len(pins) == len(DEPENDENCIES)
    for pin in pins:
        name, version = pin.split("==")
        assert DEPENDENCIES[name].specifier.contains(version), pin  # the floor is inside the declared range


def test_the_ranges_reach_where_users_are():
    # The accelerator image of 2026-11 (transformers 5.17.0, huggingface_hub 1.33.0, torch 2.11), the newest 5.x, 2.x.
    assert DEPENDENCIES["transformers"].specifier.contains("5.17.0")
    assert DEPENDENCIES["transformers"].specifier.contains("5.27.1")
    assert not DEPENDENCIES["transformers"].specifier.contains("6.0.0")
    for hub in ("1.33.0", "2.8.0"):
        assert DEPENDENCIES["huggingface-hub"].specifier.contains(hub)
    assert DEPENDENCIES["torch"].specifier.contains("2.11.0")


def test_a_dependency_without_a_floor_is_refused():
    with pytest.raises(SystemExit, match="dependency 'numpy' has no plain '>=' floor; declare one"):
        floor_pins.floor_pins(["torch>=2.6", "numpy"])
    assert floor_pins.floor_pins(["huggingface-hub>=1.5,<3"]) == ["huggingface-hub==1.5"]


def test_the_readme_states_the_floors_pyproject_declares():
    readme = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    table = readme[readme.index("### Supported versions"):]
    stated = dict(re.findall(r"^\| (\w+) \| [^|]+ \| (\d+\.\d+)\.0\b", table, re.MULTILINE))
    declared = {name.replace("-", "_"): pin.split("==")[1] for name, pin in (
        (p.split("==")[0], p) for p in floor_pins.floor_pins(floor_pins.declared_dependencies(PYPROJECT)))}
    for name in ("transformers", "huggingface_hub", "torch", "accelerate", "safetensors", "numpy"):
        assert stated.get(name) == declared[name], name


def test_the_sub_config_is_declared_the_way_the_installed_transformers_reads_it():
    assert StreamVGGTConfig.sub_configs == {"cache_config": StreamCacheConfig}
    if compat.HAS_SUB_CONFIG_SPEC:
        from transformers.configuration_utils import SubConfigSpec

        spec = StreamVGGTConfig.sub_configs_defaults["cache_config"]
        assert isinstance(spec, SubConfigSpec) and spec.config_class is StreamCacheConfig
    # either way the config builds its sub-config from a dict, None or an instance, and saves it as a dict
    assert StreamVGGTConfig(cache_config={"budget": 7}).cache_config.budget == 7
    assert StreamVGGTConfig().cache_config.budget == StreamCacheConfig().budget
    given = StreamCacheConfig(budget=9)
    assert StreamVGGTConfig(cache_config=given).cache_config is given
    assert StreamVGGTConfig(cache_config=given).to_dict()["cache_config"]["budget"] == 9


def test_the_auto_image_processor_is_the_real_class():
    from transformers.models.auto.image_processing_auto import AutoImageProcessor

    assert compat.auto_image_processor_class() is AutoImageProcessor
