"""Tests of `StreamVGGTImageProcessor`: parity with the official VGGT preprocessing fixtures, API and round trips."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file
from transformers import PreTrainedConfig

from streamcache_vggt.image_processing_streamvggt import StreamVGGTImageProcessor
from streamcache_vggt.transformers_compat import auto_image_processor_class

# transformers' AutoImageProcessor itself: 5.17 without torchvision exports a placeholder under the top-level name
# (README, supported versions); on every release it is the same class.
AutoImageProcessor = auto_image_processor_class()

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "preprocess"
TOLERANCE = 1 / 255  # fixture README: exact, or at most 1/255


def _load_cases() -> list[dict]:
    cases_file = FIXTURES / "cases.json"
    if not cases_file.is_file():
        # Deliberately an error at collection, not a skip: the parity check must not silently vanish.
        raise FileNotFoundError(f"Preprocessing fixtures missing: {cases_file}")
    return json.loads(cases_file.read_text())


CASES = _load_cases()


@pytest.fixture(scope="module")
def expected() -> dict[str, torch.Tensor]:
    return load_file(FIXTURES / "expected.safetensors")


def _case_images(case: dict) -> list[Path]:
    return [FIXTURES / name for name in case.get("images", [case.get("image")])]


@pytest.mark.parametrize("case", CASES, ids=[case["tensor"] for case in CASES])
def test_parity_with_official_preprocessing(case: dict, expected: dict[str, torch.Tensor]) -> None:
    processor = StreamVGGTImageProcessor(mode=case["mode"])
    images = [Image.open(path) for path in _case_images(case)]
    pixel_values = processor(images=images, return_tensors="pt")["pixel_values"]

    reference = expected[case["tensor"]].float() / 255
    if reference.dim() == 3:
        reference = reference[None]
    shape = case["shape"] if len(case["shape"]) == 4 else [1, *case["shape"]]
    assert list(pixel_values.shape) == shape
    assert pixel_values.dtype == torch.float32
    max_diff = (pixel_values - reference).abs().max().item()
    assert max_diff <= TOLERANCE
    # The implementation is bit-exact (uint8 / 255); keep that from regressing silently.
    assert max_diff == 0.0


@pytest.mark.parametrize("case", [c for c in CASES if "image" in c][:4], ids=lambda c: c["tensor"])
def test_paths_and_arrays_match_pil_inputs(case: dict, expected: dict[str, torch.Tensor]) -> None:
    processor = StreamVGGTImageProcessor(mode=case["mode"])
    path = _case_images(case)[0]
    reference = expected[case["tensor"]].float()[None] / 255
    array_hwc = np.array(Image.open(path).convert("RGB"))
    inputs = {
        "path": str(path),
        "hwc_uint8": array_hwc,
        "chw_tensor": torch.from_numpy(array_hwc).permute(2, 0, 1),
        "float01": array_hwc.astype(np.float32) / 255,
    }
    for name, image in inputs.items():
        pixel_values = processor(images=image, return_tensors="pt")["pixel_values"]
        assert torch.equal(pixel_values, reference), name


def test_rgba_array_is_composited_on_white() -> None:
    rgba = np.zeros((30, 40, 4), dtype=np.uint8)
    rgba[..., 0] = 200
    rgba[:, 20:, 3] = 255  # left half fully transparent
    pixel_values = StreamVGGTImageProcessor(mode="crop")(images=rgba, return_tensors="np")["pixel_values"]
    assert pixel_values.shape == (1, 3, 392, 518)
    # Fully transparent left part -> white; opaque right part -> (200, 0, 0).
    np.testing.assert_array_equal(pixel_values[0, :, 200, 10], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(pixel_values[0, :, 200, 500], [200 / 255, 0.0, 0.0], atol=1e-7)


def test_grayscale_and_palette_expand_to_three_equal_channels() -> None:
    gray = Image.fromarray(np.tile(np.arange(0, 250, 5, dtype=np.uint8), (40, 1)))  # 50x40 "L"
    palette = gray.convert("P")
    for image in (gray, palette):
        pixel_values = StreamVGGTImageProcessor()(images=image, return_tensors="np")["pixel_values"]
        assert pixel_values.shape == (1, 3, 420, 518)  # round(40 * 518 / 50 / 14) * 14 = 420
        np.testing.assert_array_equal(pixel_values[0, 0], pixel_values[0, 1])
        np.testing.assert_array_equal(pixel_values[0, 0], pixel_values[0, 2])


def test_output_size_rules() -> None:
    processor = StreamVGGTImageProcessor()
    # crop: width 518, height round(h * 518 / w / 14) * 14, then capped at 518
    assert processor.get_output_size(480, 640) == (392, 518)
    assert processor.get_output_size(300, 1000) == (154, 518)
    assert processor.get_output_size(640, 480) == (518, 518)
    assert processor.get_resized_size(640, 480) == (686, 518)
    # pad: always square
    assert processor.get_output_size(300, 1000, mode="pad") == (518, 518)
    assert processor.get_resized_size(640, 480, mode="pad") == (518, 392)
    # a smaller model input size
    small = StreamVGGTImageProcessor(target_size=224, patch_size=14)
    assert small.get_output_size(480, 640) == (168, 224)
    pixel_values = small(images=np.zeros((480, 640, 3), np.uint8), return_tensors="pt")["pixel_values"]
    assert tuple(pixel_values.shape) == (1, 3, 168, 224)


def test_pad_mode_pads_with_white_and_centres() -> None:
    black = np.zeros((100, 200, 3), dtype=np.uint8)  # resized to 518 x 252 (W x H), 266 rows of padding
    pixel_values = StreamVGGTImageProcessor(mode="pad")(images=black, return_tensors="np")["pixel_values"][0]
    column = pixel_values[0, :, 259]
    assert column[:133].min() == 1.0 and column[133 + 252 :].min() == 1.0
    assert column[133 : 133 + 252].max() == 0.0


def test_mixed_sizes_are_padded_to_one_size_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    images = [np.zeros((480, 640, 3), np.uint8), np.zeros((300, 1000, 3), np.uint8)]
    with caplog.at_level(logging.WARNING):
        pixel_values = StreamVGGTImageProcessor()(images=images, return_tensors="pt")["pixel_values"]
    assert tuple(pixel_values.shape) == (2, 3, 392, 518)
    assert "different sizes" in caplog.text
    # 154-row panorama centred in 392 rows: (392 - 154) // 2 = 119 white rows on top
    assert pixel_values[1, :, :119].min().item() == 1.0
    assert pixel_values[1, :, 119 : 119 + 154].max().item() == 0.0
    assert pixel_values[1, :, 119 + 154 :].min().item() == 1.0


def test_call_level_overrides_and_batched_array() -> None:
    processor = StreamVGGTImageProcessor(mode="crop")
    batch = np.zeros((3, 480, 640, 3), dtype=np.uint8)
    assert tuple(processor(images=batch, return_tensors="pt")["pixel_values"].shape) == (3, 3, 392, 518)
    assert tuple(processor(images=batch, mode="pad", return_tensors="pt")["pixel_values"].shape) == (3, 3, 518, 518)
    assert processor.mode == "crop"  # per-call options do not stick


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"mode": "square"}, "mode"),
        ({"target_size": 500}, "multiple of `patch_size`"),
        ({"patch_size": 0}, "patch_size"),
    ],
)
def test_invalid_options_raise_value_error(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        StreamVGGTImageProcessor(**kwargs)


def test_invalid_inputs_raise_value_error(tmp_path: Path) -> None:
    processor = StreamVGGTImageProcessor()
    with pytest.raises(ValueError, match="not an existing file"):
        processor(images=str(tmp_path / "missing.png"))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        processor(images=np.full((10, 10, 3), 2.0, dtype=np.float32))
    with pytest.raises(ValueError, match="No images"):
        processor(images=[])
    with pytest.raises(ValueError, match="too elongated"):
        processor(images=np.zeros((2, 1000, 3), np.uint8))


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    processor = StreamVGGTImageProcessor(mode="pad", target_size=280)
    processor.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "preprocessor_config.json").read_text())
    assert saved["mode"] == "pad" and saved["target_size"] == 280 and saved["patch_size"] == 14
    assert saved["do_normalize"] is False
    assert saved["image_processor_type"] == "StreamVGGTImageProcessor"

    reloaded = StreamVGGTImageProcessor.from_pretrained(tmp_path)
    assert (reloaded.mode, reloaded.target_size, reloaded.patch_size) == ("pad", 280, 14)
    image = np.random.default_rng(0).integers(0, 256, (60, 90, 3), dtype=np.uint8)
    torch.testing.assert_close(
        reloaded(images=image, return_tensors="pt")["pixel_values"],
        processor(images=image, return_tensors="pt")["pixel_values"],
        rtol=0,
        atol=0,
    )


class _ProcessorTestConfig(PreTrainedConfig):
    model_type = "streamvggt_image_processor_test"

    def __init__(self, img_size: int = 518, patch_size: int = 14, **kwargs) -> None:
        self.img_size = img_size
        self.patch_size = patch_size
        super().__init__(**kwargs)


def test_auto_image_processor_registration(tmp_path: Path) -> None:
    # The lead registers the real StreamVGGTConfig the same way in the package __init__.
    AutoImageProcessor.register(
        _ProcessorTestConfig, image_processor_classes={"pil": StreamVGGTImageProcessor}, exist_ok=True
    )
    StreamVGGTImageProcessor.from_model_config(_ProcessorTestConfig(img_size=336)).save_pretrained(tmp_path)
    loaded = AutoImageProcessor.from_pretrained(tmp_path)
    assert type(loaded) is StreamVGGTImageProcessor
    assert loaded.target_size == 336
    pixel_values = loaded(images=np.zeros((480, 640, 3), np.uint8), return_tensors="pt")["pixel_values"]
    assert tuple(pixel_values.shape) == (1, 3, 252, 336)
