"""One input rule for `forward`, `stream`, the pipeline and the image processor (`input_checks.py`).

Integer images are scaled by their full range (uint8 / 255, uint16 / 65535) or rejected; float images outside
[0, 1] are rejected with the observed range; 16-bit image files are read at their real depth.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from streamcache_vggt import StreamingReconstructionPipeline, StreamVGGTImageProcessor
from streamcache_vggt.cache_streamvggt import StreamVGGTCache
from streamcache_vggt.configuration_streamvggt import StreamCacheConfig
from streamcache_vggt.input_checks import UNIT_RANGE_TOLERANCE, check_pixel_values

OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


@pytest.fixture(scope="module")
def frames_uint8(fixture_inputs) -> torch.Tensor:
    """The fixture frames quantised to 8 bits: ``[1, S, 3, H, W]`` uint8."""
    return (fixture_inputs["images"] * 255).round().to(torch.uint8)


def _cache_state(cache: StreamVGGTCache) -> tuple:
    return cache.frames_seen, cache.memory_bytes(), [layer.length for layer in cache.layers]


@pytest.mark.parametrize("dtype, full_scale", [(torch.uint8, 255), (torch.uint16, 65535)])
def test_forward_scales_uint8_and_uint16_like_floats(tiny_model, frames_uint8, dtype, full_scale):
    integers = frames_uint8[:, :2].to(torch.int32) * (full_scale // 255)  # 8-bit content at the type's full scale
    pixels = integers.to(dtype)
    floats = integers.float() / full_scale
    with torch.no_grad():
        scaled, reference = tiny_model(pixels), tiny_model(floats)
    for name in OUTPUTS:
        assert torch.equal(getattr(scaled, name), getattr(reference, name)), name
    assert torch.equal(check_pixel_values(pixels, 14), floats)


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64, torch.int16, torch.bool])
def test_other_integer_types_are_rejected_and_the_cache_is_untouched(tiny_model, frames_uint8, dtype):
    session = tiny_model.new_session(StreamCacheConfig(compressor="none"))
    cache = session.cache
    with torch.no_grad():
        tiny_model(frames_uint8[:, :1], session=session)
        before = _cache_state(cache)
        with pytest.raises(ValueError) as error:
            tiny_model(frames_uint8[:, 1:2].to(dtype), session=session)
    message = str(error.value)
    assert "uint8 (0..255) or uint16 (0..65535)" in message and str(dtype).removeprefix("torch.") in message
    assert _cache_state(cache) == before


@pytest.mark.parametrize(
    "scale, offset, observed, hint",
    [(255.0, 0.0, "[0, 255]", "uint8 / uint16"), (2.0, -1.0, "[-1, 1]", "normalised")],
)
def test_floats_outside_unit_range_are_rejected_with_the_range(tiny_model, scale, offset, observed, hint):
    pixels = torch.zeros(1, 1, 3, 42, 56)
    pixels[..., 0, 0] = 1.0  # the range of the frame is exactly [0, 1] before the affine map
    session = tiny_model.new_session(StreamCacheConfig(compressor="none"))
    cache = session.cache
    with torch.no_grad(), pytest.raises(ValueError) as error:
        tiny_model(pixels * scale + offset, session=session)
    assert f"got values in {observed}" in str(error.value) and hint in str(error.value)
    assert cache.frames_seen == 0 and cache.memory_bytes() == 0


def test_the_tolerance_accepts_a_small_overshoot_only():
    pixels = torch.full((1, 1, 3, 14, 14), 0.5)
    pixels[..., 0, 0], pixels[..., 0, 1] = -0.9 * UNIT_RANGE_TOLERANCE, 1 + 0.9 * UNIT_RANGE_TOLERANCE
    assert check_pixel_values(pixels, 14) is not None
    pixels[..., 0, 1] = 1 + 2 * UNIT_RANGE_TOLERANCE
    with pytest.raises(ValueError, match=r"got values in \[-0.009, 1.02\]"):
        check_pixel_values(pixels, 14)
    pixels[..., 0, 1] = float("inf")
    with pytest.raises(ValueError, match="non-finite"):
        check_pixel_values(pixels, 14)


def test_stream_scales_integer_frames_before_the_cast(tiny_model, frames_uint8):
    uint8_frames = [frames_uint8[:, index] for index in range(2)]
    float_frames = [frame.float() / 255 for frame in uint8_frames]
    from_uint8 = list(tiny_model.stream(uint8_frames, compressor="none"))
    from_float = list(tiny_model.stream(float_frames, compressor="none"))
    for first, second in zip(from_uint8, from_float):
        for name in OUTPUTS:
            assert torch.equal(getattr(first, name), getattr(second, name)), name
    # 0..255 data as floats is not silently taken as bright pixels.
    with pytest.raises(ValueError, match=r"got values in \[13, 255\]"):
        next(tiny_model.stream([uint8_frames[0].float()], compressor="none"))
    with pytest.raises(ValueError, match="got dtype int64"):
        next(tiny_model.stream([uint8_frames[0].long()], compressor="none"))


def test_pipeline_scales_integer_tensor_frames(tiny_model, frames_uint8):
    pipe = StreamingReconstructionPipeline(model=tiny_model, device=torch.device("cpu"))
    frames = frames_uint8[0, :2]  # [S, 3, H, W] uint8
    from_uint8 = pipe(list(frames), compressor="none")
    from_float = pipe(list(frames.float() / 255), compressor="none")
    for first, second in zip(from_uint8, from_float):
        np.testing.assert_array_equal(first["depth"], second["depth"])
        np.testing.assert_array_equal(first["image"], second["image"])
    with pytest.raises(ValueError, match="got dtype int32"):
        pipe([frames[0].int()], compressor="none")


def test_processor_reads_uint16_arrays_at_their_depth_and_rejects_other_integers():
    processor = StreamVGGTImageProcessor(target_size=56, patch_size=14)
    rng = np.random.default_rng(0)
    eight_bit = rng.integers(0, 256, (42, 56, 3), dtype=np.uint8)
    sixteen_bit = eight_bit.astype(np.uint16) * 257  # the same image at 16 bits (255 -> 65535)
    expected = processor(images=eight_bit, return_tensors="pt")["pixel_values"]
    assert torch.equal(processor(images=sixteen_bit, return_tensors="pt")["pixel_values"], expected)
    with pytest.raises(ValueError, match="got dtype int64"):
        processor(images=eight_bit.astype(np.int64))
    with pytest.raises(ValueError, match=r"got values in \[0, 255\]"):
        processor(images=eight_bit.astype(np.float32))


def _sixteen_bit_gradient() -> np.ndarray:
    """A dark-to-bright 16-bit gradient (most values far above 255), [42, 56] uint16."""
    return np.tile(np.linspace(0, 65535, 56), (42, 1)).round().astype(np.uint16)


def test_16_bit_png_files_are_not_saturated(tmp_path):
    values = _sixteen_bit_gradient()
    path = tmp_path / "gray16.png"
    Image.fromarray(values).save(path)
    assert Image.open(path).mode == "I;16"
    processor = StreamVGGTImageProcessor(target_size=56, patch_size=14)
    pixels = processor(images=str(path), return_tensors="pt")["pixel_values"][0]
    eight_bit = np.round(values.astype(np.float32) / 65535 * 255).astype(np.uint8)
    expected = processor(images=np.repeat(eight_bit[..., None], 3, axis=-1), return_tensors="pt")["pixel_values"][0]
    assert torch.equal(pixels, expected)
    assert float((pixels == 1.0).float().mean()) < 0.05  # PIL's convert("RGB") would make ~99 % of them 1.0
    np.testing.assert_allclose(pixels[0, 0].numpy(), values[0] / 65535, atol=1 / 255)


def test_32_bit_pil_modes_follow_the_same_rule():
    processor = StreamVGGTImageProcessor(target_size=56, patch_size=14)
    values = _sixteen_bit_gradient()
    as_i = Image.fromarray(values.astype(np.int32))  # mode "I": read as 16-bit data
    assert as_i.mode == "I"
    from_i = processor(images=as_i, return_tensors="pt")["pixel_values"]
    assert torch.equal(from_i, processor(images=values, return_tensors="pt")["pixel_values"])
    with pytest.raises(ValueError, match=r"0\.\.65535, got \[0, 70000\]"):
        processor(images=Image.fromarray(np.full((42, 56), 70000, dtype=np.int32)))
    floats = Image.fromarray((values / 65535).astype(np.float32))  # mode "F" in [0, 1]
    assert floats.mode == "F"
    assert float(processor(images=floats, return_tensors="pt")["pixel_values"].max()) == 1.0
    with pytest.raises(ValueError, match=r"got values in \[0, 2\]"):
        processor(images=Image.fromarray((values / 65535 * 2).astype(np.float32)))
