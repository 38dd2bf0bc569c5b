"""Hugging Face integration: Auto classes, save/load round trips, a fresh process, accelerate device_map."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
import torch
from safetensors.torch import load_file, save_file
from transformers import AutoConfig, AutoModel

import streamcache_vggt
from streamcache_vggt import StreamVGGTConfig, StreamVGGTModel


@pytest.fixture(scope="module")
def images(fixture_inputs):
    return fixture_inputs["images"]


@pytest.fixture(scope="module")
def reference_depth(tiny_model, images):
    with torch.no_grad():
        return tiny_model(images).depth


def test_auto_classes_are_registered(tiny_config):
    assert isinstance(AutoConfig.for_model("streamvggt"), StreamVGGTConfig)
    model = AutoModel.from_config(StreamVGGTConfig(**{**tiny_config.to_dict(), "enable_point": False}))
    assert isinstance(model, StreamVGGTModel)
    assert model.point_head is None


@pytest.mark.parametrize("max_shard_size", [None, "2MB"])
def test_save_and_reload_bit_identical(tiny_model, images, reference_depth, tmp_path, max_shard_size):
    kwargs = {"max_shard_size": max_shard_size} if max_shard_size else {}
    tiny_model.save_pretrained(tmp_path, **kwargs)
    if max_shard_size:
        assert (tmp_path / "model.safetensors.index.json").exists()
    reloaded = AutoModel.from_pretrained(tmp_path)
    original_state, reloaded_state = tiny_model.state_dict(), reloaded.state_dict()
    assert set(original_state) == set(reloaded_state)
    for key, value in original_state.items():
        assert torch.equal(value, reloaded_state[key]), key
    with torch.no_grad():
        assert torch.equal(reloaded(images).depth, reference_depth)


def test_saved_keys_are_the_official_names(tiny_model, fixture_weights, tmp_path):
    tiny_model.save_pretrained(tmp_path)
    saved = load_file(tmp_path / "model.safetensors")
    assert set(saved) == set(fixture_weights)


def test_fresh_process_loads_and_reproduces(tiny_model, images, reference_depth, tmp_path):
    tiny_model.save_pretrained(tmp_path / "model")
    save_file({"images": images.contiguous()}, tmp_path / "images.safetensors")
    script = textwrap.dedent(
        f"""
        import torch
        from safetensors.torch import load_file, save_file
        import streamcache_vggt  # registers the Auto classes
        torch.set_num_threads({torch.get_num_threads()})  # same reduction order as the parent process
        from transformers import AutoModel
        model = AutoModel.from_pretrained({str(tmp_path / "model")!r})
        images = load_file({str(tmp_path / "images.safetensors")!r})["images"]
        with torch.no_grad():
            save_file({{"depth": model(images).depth.contiguous()}}, {str(tmp_path / "out.safetensors")!r})
        """
    )
    subprocess.run([sys.executable, "-c", script], check=True, timeout=300)
    assert torch.equal(load_file(tmp_path / "out.safetensors")["depth"], reference_depth)


def test_device_map_auto_offloads_between_blocks(tiny_model, images, reference_depth, tmp_path):
    tiny_model.save_pretrained(tmp_path / "model")
    model = AutoModel.from_pretrained(
        tmp_path / "model", device_map="auto", max_memory={"cpu": "4MB"}, offload_folder=str(tmp_path / "offload")
    )
    device_map = model.hf_device_map
    assert {"cpu", "disk"} <= set(device_map.values()), device_map
    # No residual block or head is split: every mapped module is a block, a block list, a head or a leaf.
    for name in device_map:
        assert not name.startswith(("aggregator.global_blocks.0.", "camera_head.trunk.0.")), name
    with torch.no_grad():
        torch.testing.assert_close(model(images).depth, reference_depth, rtol=0, atol=0)


def test_half_precision_load_keeps_the_float32_modules(tiny_model, images, tmp_path):
    # precision.FLOAT32_MODULES (the camera head) stays float32; the aggregator and the DPT heads run in bf16, their
    # outputs float32 (the dense activations run in float32).
    tiny_model.save_pretrained(tmp_path)
    model = AutoModel.from_pretrained(tmp_path, dtype=torch.bfloat16)
    assert model.aggregator.global_blocks[0].attn.qkv.weight.dtype == torch.bfloat16
    assert all(p.dtype == torch.float32 for p in model.camera_head.parameters())
    for head in (model.depth_head, model.point_head):
        assert all(p.dtype == torch.bfloat16 for p in head.parameters())
    with torch.no_grad():
        output = model(images)
    assert output.depth.dtype == torch.float32 and output.pose_enc.dtype == torch.float32
    with torch.no_grad():
        reference = tiny_model(images)
    # bf16 aggregator: a loose sanity bound (fixtures cover fp32 only).
    assert (output.depth - reference.depth).abs().max() < 0.5 * reference.depth.abs().max()


def test_package_exposes_version():
    assert streamcache_vggt.__version__
