"""The surface a transformers user reaches for: top-level imports, Auto classes on a converted folder, `--size`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image
from transformers import AutoImageProcessor, AutoModel

import streamcache_vggt
from streamcache_vggt import StreamVGGTCache, StreamVGGTImageProcessor, StreamVGGTModel
from streamcache_vggt.cli.main import main

NUM_FRAMES, WIDTH, HEIGHT = 3, 56, 42  # the tiny model's img_size is 56


def test_cache_is_importable_from_the_package_top_level(tiny_model):
    from streamcache_vggt.cache_streamvggt import StreamVGGTCache as defined

    assert StreamVGGTCache is defined and "StreamVGGTCache" in streamcache_vggt.__all__
    session = tiny_model.new_session()
    cache = session.cache
    assert isinstance(cache, StreamVGGTCache)
    frames = torch.rand(2, 3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(0))
    outputs = list(tiny_model.stream(frames, session=session))
    assert len(outputs) == 2 and cache.frames_seen == 2 and outputs[-1].cache is cache


@pytest.fixture(scope="module")
def converted_folder(parity_dir, tiny_config, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("convert")
    (tmp / "config.json").write_text(json.dumps(tiny_config.to_dict()))
    out = tmp / "converted"
    argv = ["convert", str(parity_dir / "weights.safetensors"), str(out), "--config", str(tmp / "config.json")]
    assert main(argv) == 0
    return out


def test_converted_folder_loads_with_the_auto_classes(converted_folder, tiny_model, fixture_inputs):
    assert (converted_folder / "preprocessor_config.json").is_file()
    processor = AutoImageProcessor.from_pretrained(converted_folder)
    assert isinstance(processor, StreamVGGTImageProcessor)
    assert (processor.target_size, processor.patch_size) == (tiny_model.config.img_size, tiny_model.config.patch_size)
    model = AutoModel.from_pretrained(converted_folder)
    assert isinstance(model, StreamVGGTModel)
    image = Image.fromarray(np.full((HEIGHT, WIDTH, 3), 128, dtype=np.uint8))
    pixel_values = processor(images=[image], return_tensors="pt")["pixel_values"]
    assert tuple(pixel_values.shape) == (1, 3, HEIGHT, WIDTH)
    with torch.no_grad():
        assert torch.equal(model(fixture_inputs["images"]).depth, tiny_model(fixture_inputs["images"]).depth)


def test_convert_official_checkpoint_save_directory_writes_the_processor(fixture_weights, tiny_config, tmp_path):
    model = streamcache_vggt.convert_official_checkpoint(fixture_weights, config=tiny_config, save_directory=tmp_path)
    assert {"config.json", "model.safetensors", "preprocessor_config.json"} <= {p.name for p in tmp_path.iterdir()}
    assert AutoImageProcessor.from_pretrained(tmp_path).target_size == model.config.img_size


@pytest.fixture(scope="module")
def image_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("frames")
    rows, columns = np.mgrid[0:HEIGHT, 0:WIDTH]
    for index in range(NUM_FRAMES):
        frame = np.stack([(columns * 4 + index * 9) % 256, rows * 5 % 256, (columns + rows) % 256], axis=-1)
        Image.fromarray(frame.astype(np.uint8)).save(folder / f"frame_{index:03d}.png")
    return folder


def _reconstruct(model_dir, frames, out, *options):
    argv = ["reconstruct", str(frames), "--model", str(model_dir), "--out", str(out), "--compressor", "none"]
    return main([*argv, "--no-progress", "--export", "depth", *options])


@pytest.mark.parametrize("size, expected", [(None, (HEIGHT, WIDTH)), (70, (56, 70)), (28, (28, 28))])
def test_reconstruct_size_sets_the_model_input(converted_folder, image_folder, tmp_path, size, expected):
    options = [] if size is None else ["--size", str(size)]
    assert _reconstruct(converted_folder, image_folder, tmp_path / "out", *options) == 0
    depths = sorted(path for path in (tmp_path / "out" / "depth").glob("*.npy") if not path.stem.endswith("_conf"))
    assert len(depths) == NUM_FRAMES
    # crop mode: width = size, height = round(h * size / w / patch) * patch (42 * 70 / 56 = 52.5 -> 56)
    assert {np.load(path).shape for path in depths} == {expected}


def test_reconstruct_size_off_the_patch_grid_is_one_error_line(converted_folder, image_folder, tmp_path, capsys):
    assert _reconstruct(converted_folder, image_folder, tmp_path / "out", "--size", "50") == 2
    error = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert error == [
        "streamcache-vggt reconstruct: error: --size 50 is not a multiple of the model's patch size 14; use e.g. 42 "
        "or 56"
    ]
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_reconstruct_size_must_be_positive(converted_folder, image_folder, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        _reconstruct(converted_folder, image_folder, tmp_path / "out", "--size", "0")
    assert exit_info.value.code == 2
    assert "--size: expected a positive integer, got '0'" in capsys.readouterr().err
