"""StreamVGGTConfig / StreamCacheConfig: defaults, validation, round trips, parameter count and key layout."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import REPO_ROOT, require_fixture

import streamcache_vggt.configuration_streamvggt
from streamcache_vggt import StreamCacheConfig, StreamVGGTCache, StreamVGGTConfig, StreamVGGTModel
from streamcache_vggt.cache_policies import COMPRESSORS
from streamcache_vggt.compress_evict import EvictCompressor

SPEC_ARCHITECTURE = REPO_ROOT / "docs" / "design" / "architecture.md"

REQUIRED_FIELDS = (
    "img_size patch_size embed_dim depth num_heads mlp_ratio num_register_tokens qkv_bias proj_bias ffn_bias qk_norm "
    "rope_freq layer_norm_eps patch_embed_depth patch_embed_num_heads patch_embed_mlp_ratio "
    "patch_embed_num_register_tokens patch_embed_img_size patch_embed_layer_norm_eps camera_trunk_depth "
    "camera_num_heads camera_iterations dpt_features dpt_out_channels dpt_intermediate_layer_idx track_features "
    "track_hidden_size track_corr_levels track_corr_radius track_iters enable_camera enable_depth enable_point "
    "enable_track causal cache_config"
).split()

CACHE_DEFAULTS = dict(
    compressor="hybrid", scorer="clces", budget=200000, budget_allocation="dynamic", budget_temperature=0.5,
    clces_window=5, clces_lambda=0.5, spatial_alpha=0.5, hybrid_beta=0.5, merge_ratio=0.15,
    merge_into_protected=False, anchor_tau=0.2, anchor_eta=0.05, anchor_max=3, anchor_min_interval=100,
    camera_budget=384,
)


def test_required_fields_exist_with_vggt_1b_defaults():
    config = StreamVGGTConfig()
    for field in REQUIRED_FIELDS:
        assert hasattr(config, field), field
    assert (config.embed_dim, config.depth, config.num_heads, config.img_size) == (1024, 24, 16, 518)
    assert config.dpt_intermediate_layer_idx == [4, 11, 17, 23]
    assert config.dpt_out_channels == [256, 512, 1024, 1024]
    assert config.model_type == "streamvggt"
    assert isinstance(config.cache_config, StreamCacheConfig)


def test_cache_config_defaults_are_the_papers():
    cache_config = StreamCacheConfig()
    for name, value in CACHE_DEFAULTS.items():
        assert getattr(cache_config, name) == value, name


def test_round_trip_through_save_pretrained(tmp_path):
    config = StreamVGGTConfig(embed_dim=64, num_heads=2, cache_config={"compressor": "evict", "budget": 1234})
    config.save_pretrained(tmp_path)
    loaded = StreamVGGTConfig.from_pretrained(tmp_path)
    assert loaded.to_dict() == config.to_dict()
    assert isinstance(loaded.cache_config, StreamCacheConfig)
    assert (loaded.cache_config.compressor, loaded.cache_config.budget) == ("evict", 1234)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(embed_dim=64, num_heads=32), "num_heads"),  # head_dim 2 is not divisible by 4 (2D RoPE)
        (dict(embed_dim=64, num_heads=2, patch_embed_num_heads=5), "patch_embed_num_heads"),
        (dict(depth=4), "dpt_intermediate_layer_idx"),  # default indices 4..23 are outside 4 layers
        (dict(dpt_out_channels=[1, 2, 3]), "dpt_out_channels"),
        (dict(patch_embed_img_size=100), "patch_embed_img_size"),
        (dict(img_size=520), "img_size"),  # not a multiple of the 14-pixel patch
        (dict(depth=0), "depth"),
    ],
)
def test_invalid_network_values_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"`{field}`"):
        StreamVGGTConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(budget=0), "budget"),
        (dict(merge_ratio=1.5), "merge_ratio"),
        (dict(anchor_max=-1), "anchor_max"),
        (dict(camera_cache_mode="shared"), "camera_cache_mode"),
        (dict(compressor=""), "compressor"),
    ],
)
def test_invalid_cache_values_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"`{field}`"):
        StreamCacheConfig(**kwargs)
    with pytest.raises(ValueError, match=f"`{field}`"):
        StreamVGGTConfig(cache_config=kwargs)


@pytest.mark.parametrize(
    "kwargs, field",
    [(dict(compressor="lru"), "compressor"), (dict(scorer="attention"), "scorer"),
     (dict(budget_allocation="greedy"), "budget_allocation")],
)
def test_unknown_policy_names_are_refused_when_a_cache_is_built(tiny_model, kwargs, field):
    # The config stores names (a plugin may register its policy after the config is loaded); the registries check
    # them when the cache is built, listing the known names.
    config = StreamCacheConfig(**kwargs)
    with pytest.raises(ValueError, match=f"Invalid value for `{field}`: .*; known: \\[") as error:
        StreamVGGTCache(tiny_model.config, config)
    assert "'hybrid'" in str(error.value) or "'clces'" in str(error.value) or "'dynamic'" in str(error.value)
    with pytest.raises(ValueError, match=f"`{field}`"):
        tiny_model.new_session(**kwargs)


# The configuration leaves: the config modules and the transformers compatibility module they share.
CONFIG_LEAVES = ("configuration_streamvggt", "configuration_stream_cache", "transformers_compat")


def test_the_configuration_modules_import_nothing_else_of_the_package(tmp_path):
    # transformers' configuration_*.py files are leaves; so are ours: loaded alone (as trust_remote_code loads them,
    # with only each other beside them), they add no module beyond what transformers' PreTrainedConfig imports.
    package = tmp_path / "leaf_package"
    package.mkdir()
    package_dir = Path(streamcache_vggt.configuration_streamvggt.__file__).parent
    for name in CONFIG_LEAVES:
        shutil.copy(package_dir / f"{name}.py", package / f"{name}.py")
    script = f"""
import importlib, sys, types
import huggingface_hub.dataclasses, transformers.configuration_utils
before = set(sys.modules)
package = types.ModuleType("leaf_package"); package.__path__ = [{str(package)!r}]; sys.modules["leaf_package"] = package
module = importlib.import_module("leaf_package.configuration_streamvggt")
config = module.StreamVGGTConfig(cache_config={{"compressor": "registered_later", "budget": 5000}})
print(config.cache_config.compressor, type(config.cache_config).__module__)
print(sorted(set(sys.modules) - before))
print(sorted(name for name in sys.modules if name.startswith("streamcache_vggt")))
"""
    completed = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
    compressor, added, package_modules = completed.stdout.strip().splitlines()
    assert compressor == "registered_later leaf_package.configuration_stream_cache"
    assert added == str(sorted(["leaf_package"] + [f"leaf_package.{name}" for name in CONFIG_LEAVES]))
    assert package_modules == "[]"


def test_the_cache_config_is_importable_from_both_modules():
    # The split keeps the public import path: `configuration_streamvggt` re-exports what moved.
    from streamcache_vggt.configuration_stream_cache import DEFAULT_CAMERA_FRAMES, StreamCacheConfig
    from streamcache_vggt.configuration_streamvggt import DEFAULT_CAMERA_FRAMES as reexported_frames
    from streamcache_vggt.configuration_streamvggt import StreamCacheConfig as reexported

    assert reexported is StreamCacheConfig and reexported_frames == DEFAULT_CAMERA_FRAMES == 256
    assert streamcache_vggt.StreamCacheConfig is StreamCacheConfig


def test_a_sub_config_of_the_wrong_type_is_a_one_line_error():
    with pytest.raises(TypeError, match="Invalid value for `cache_config`: a list; expected a StreamCacheConfig"):
        StreamVGGTConfig(cache_config=[1, 2])


def test_a_saved_config_naming_a_later_registered_policy_loads(tiny_model, tmp_path):
    config = StreamVGGTConfig(**{**tiny_model.config.to_dict(), "cache_config": {"compressor": "test_plugin_later"}})
    config.save_pretrained(tmp_path)
    loaded = StreamVGGTConfig.from_pretrained(tmp_path)
    assert loaded.cache_config.compressor == "test_plugin_later"
    with pytest.raises(ValueError, match="`compressor`: 'test_plugin_later'; known: "):
        StreamVGGTCache(loaded)
    if "test_plugin_later" not in COMPRESSORS:  # the plugin registers its policy after the config was loaded
        COMPRESSORS.register("test_plugin_later")(EvictCompressor)
    cache = StreamVGGTCache(loaded)
    assert isinstance(cache.compressor, EvictCompressor) and cache.compressor.bounded


def _official_keys(include_track: bool) -> dict[str, tuple[int, ...]]:
    """Expand Appendix A of docs/design/architecture.md into {key: shape}."""
    text = require_fixture(SPEC_ARCHITECTURE).read_text()
    block = text.split("## Appendix A")[1].split("```")[1]
    keys = {}
    for line in block.strip().splitlines():
        parts = line.split("\t")
        pattern, shape = parts[0], tuple(int(x) for x in re.findall(r"\d+", parts[1]))
        if len(parts) == 2:
            keys[pattern] = shape
            continue
        index_set = parts[2].split("(")[0].strip().removeprefix("{i} in ").strip()
        if ".." in index_set:
            low, high = index_set.split("..")
            indices = range(int(low), int(high) + 1)
        else:
            indices = [int(i) for i in index_set.split(",")]
        for index in indices:
            keys[pattern.replace("{i}", str(index))] = shape
    if not include_track:
        keys = {k: v for k, v in keys.items() if not k.startswith("track_head.")}
    return keys


@pytest.mark.parametrize("enable_track, num_parameters", [(False, 1_190_596_120), (True, 1_256_537_516)])
def test_default_model_matches_official_layout_on_meta_device(enable_track, num_parameters):
    with torch.device("meta"):
        model = StreamVGGTModel(StreamVGGTConfig(enable_track=enable_track))
    assert sum(p.numel() for p in model.parameters()) == num_parameters
    official = _official_keys(include_track=enable_track)
    state = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert len(_official_keys(include_track=True)) == 1797
    assert set(state) == set(official)
    assert state == official
