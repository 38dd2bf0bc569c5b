"""The ``streaming-3d-reconstruction`` pipeline: registration, inputs, laziness, cache options, sessions."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from default_compressors import synthetic_stream
from PIL import Image
from transformers import pipeline
from transformers.pipelines import PIPELINE_REGISTRY

from streamcache_vggt import (
    STREAMING_RECONSTRUCTION_TASK,
    StreamingReconstructionPipeline,
    StreamVGGTImageProcessor,
    StreamVGGTModel,
)
from streamcache_vggt.transformers_compat import auto_image_processor_class

# transformers' AutoImageProcessor itself: 5.17 without torchvision exports a placeholder under the top-level name
# (README, supported versions); on every release it is the same class.
AutoImageProcessor = auto_image_processor_class()

FIELDS = ("depth", "depth_conf", "world_points", "world_points_conf", "extrinsics", "intrinsics", "pose_enc")
UNBOUNDED = {"compressor": "none"}  # the tiny model's default compressor may not be built yet


@pytest.fixture(scope="module")
def frames(fixture_inputs):
    return fixture_inputs["images"][0]  # [S, 3, H, W] in [0, 1]


@pytest.fixture(scope="module")
def pipe(tiny_model):
    return StreamingReconstructionPipeline(model=tiny_model, device=torch.device("cpu"))


@pytest.fixture(scope="module")
def reference(tiny_model, frames):
    """``model.stream`` on the same frames: what the pipeline must reproduce exactly."""
    return list(tiny_model.stream(frames, **UNBOUNDED))


def assert_matches_stream(results, outputs):
    assert len(results) == len(outputs)
    for result, output in zip(results, outputs):
        assert result["frame_index"] == int(output.frame_indices[0])
        for name in FIELDS:
            expected = getattr(output, name)[0, 0]
            if name == "depth":
                expected = expected[..., 0]
            value = torch.as_tensor(result[name])
            assert value.dtype == torch.float32 and value.shape == expected.shape, name
            assert torch.equal(value, expected.float()), name


def to_pil(frame: torch.Tensor) -> Image.Image:
    return Image.fromarray((frame.permute(1, 2, 0) * 255).round().byte().numpy())


def test_task_is_registered_and_builds_from_a_folder(tiny_model, tmp_path, frames):
    assert PIPELINE_REGISTRY.supported_tasks[STREAMING_RECONSTRUCTION_TASK]["impl"] is StreamingReconstructionPipeline
    tiny_model.save_pretrained(tmp_path)
    pipe = pipeline(STREAMING_RECONSTRUCTION_TASK, model=str(tmp_path), device="cpu")
    assert isinstance(pipe, StreamingReconstructionPipeline)
    assert isinstance(pipe.model, StreamVGGTModel)
    # No preprocessor_config.json in the folder: the processor is built from the model config.
    assert pipe.image_processor.target_size == tiny_model.config.img_size
    assert_matches_stream(pipe(frames, **UNBOUNDED), list(pipe.model.stream(frames, **UNBOUNDED)))


def test_image_processor_is_registered_for_the_config(tiny_model, tmp_path):
    tiny_model.config.save_pretrained(tmp_path)
    StreamVGGTImageProcessor.from_model_config(tiny_model.config, mode="pad").save_pretrained(tmp_path)
    # Without `image_processor_type` the Auto class must find the processor through the config's registration.
    config_file = tmp_path / "preprocessor_config.json"
    values = json.loads(config_file.read_text())
    values.pop("image_processor_type")
    config_file.write_text(json.dumps(values))
    processor = AutoImageProcessor.from_pretrained(tmp_path)
    assert isinstance(processor, StreamVGGTImageProcessor) and processor.mode == "pad"


def test_list_input_returns_one_dict_per_frame_matching_model_stream(pipe, frames, reference):
    results = pipe(list(frames), **UNBOUNDED)
    assert isinstance(results, list)
    assert_matches_stream(results, reference)
    first = results[0]
    height, width = frames.shape[-2:]
    assert isinstance(first["depth"], np.ndarray)
    assert first["image"].shape == (height, width, 3) and first["image"].dtype == np.uint8
    np.testing.assert_array_equal(first["image"], (frames[0].permute(1, 2, 0) * 255).round().byte().numpy())
    assert first["name"] is None and first["timestamp"] is None
    assert "track" not in first  # no points were tracked


def test_generator_input_is_streamed_lazily(pipe, frames, reference):
    pulled = []

    def generate():
        for index, frame in enumerate(frames):
            pulled.append(index)
            yield frame

    results = pipe(generate(), **UNBOUNDED)
    assert not isinstance(results, list)
    assert len(pulled) <= 1  # transformers peeks at the first item; nothing is computed yet
    first = next(iter(results))
    assert first["frame_index"] == 0 and len(pulled) <= 2
    rest = list(results)
    assert_matches_stream([first, *rest], reference)
    assert pulled == [0, 1, 2]


def test_pil_frames_go_through_the_image_processor(pipe, frames, tiny_model):
    images = [to_pil(frame) for frame in frames]
    expected = list(tiny_model.stream(images, **UNBOUNDED))
    assert_matches_stream(pipe(images, **UNBOUNDED), expected)


def test_image_folder_path_is_opened_with_frame_sources(pipe, frames, tiny_model, tmp_path):
    images = [to_pil(frame) for frame in frames]
    for index, image in enumerate(images):
        image.save(tmp_path / f"frame{index + 1}.png")  # natural sort: frame1, frame2, frame3
    results = list(pipe(str(tmp_path), **UNBOUNDED))
    assert [r["name"] for r in results] == ["frame1.png", "frame2.png", "frame3.png"]
    assert_matches_stream(results, list(tiny_model.stream(images, **UNBOUNDED)))
    selected = list(pipe(tmp_path, stride=2, **UNBOUNDED))
    assert [r["name"] for r in selected] == ["frame1.png", "frame3.png"]


def test_cache_options_pass_through_to_the_session(pipe, frames):
    pipe(frames[:2], compressor="none", budget=1234, camera_cache_mode="reference")
    session = pipe.session
    assert session.cache_config.compressor == "none" and session.cache_config.budget == 1234
    assert session.cache_config.camera_cache_mode == "reference"
    assert session.frames_seen == 2
    with pytest.raises(ValueError, match="compressor"):
        pipe(frames, compressor="zip")
    with pytest.raises(ValueError, match="Unknown option"):
        pipe(frames, budgett=5)


@pytest.mark.parametrize("compressor", ["evict", "merge", "hybrid"])
def test_a_budgeted_compressor_bounds_the_cache(pipe, frames, compressor):
    budget = 200  # tokens over the 4 global layers: fewer than 2 frames of 51 tokens each per layer
    results = pipe(torch.cat([frames, frames]), compressor=compressor, budget=budget)
    assert len(results) == 2 * len(frames)
    assert pipe.session.cache_config.compressor == compressor
    assert sum(pipe.session.cache.stored_tokens()) <= budget
    assert all(np.isfinite(r["depth"]).all() for r in results)


def test_return_tensors_pt(pipe, frames, reference):
    results = pipe(frames, return_tensors="pt", **UNBOUNDED)
    assert all(isinstance(r[name], torch.Tensor) for r in results for name in (*FIELDS, "image"))
    assert_matches_stream(results, reference)
    with pytest.raises(ValueError, match="return_tensors"):
        pipe(frames, return_tensors="tf")


def test_a_session_continues_across_calls(pipe, frames, reference):
    head = pipe(frames[:2], **UNBOUNDED)
    session = pipe.session
    tail = pipe(frames[2:], session=session)
    assert pipe.session is session and session.frames_seen == 3
    assert_matches_stream([*head, *tail], reference)
    with pytest.raises(ValueError, match="not both"):
        pipe(frames[2:], session=session, budget=10)


def test_a_rejected_frame_leaves_the_stream_usable(pipe, frames, reference):
    bad = torch.rand(3, frames.shape[-2] + 14, frames.shape[-1])  # a different frame size
    results = pipe(iter([frames[0], frames[1], bad]), **UNBOUNDED)
    iterator = iter(results)
    good = [next(iterator), next(iterator)]
    with pytest.raises(ValueError, match="frame size"):
        next(iterator)
    session = pipe.session
    assert session.frames_seen == 2
    assert_matches_stream([*good, *pipe(frames[2:], session=session)], reference)


def test_a_bounded_stream_places_the_same_anchors_as_model_stream(pipe, tiny_model):
    # The pipeline drives its session one step per frame; the session's anchors must be those of `model.stream`.
    options = dict(compressor="evict", budget=4 * (4 * 17 + 8), anchor_max=2, anchor_min_interval=2, anchor_tau=0.95)
    frames = synthetic_stream(10, seed=0)[0]
    session = tiny_model.new_session(**options)
    outputs = list(tiny_model.stream(frames, session=session))
    assert_matches_stream(pipe(list(frames), **options), outputs)
    assert session.anchors.tolist() == [[6, 8]] and torch.equal(pipe.session.anchors, session.anchors)


def test_single_frame_and_max_frames(pipe, frames, reference):
    single = pipe(frames[0], **UNBOUNDED)
    assert isinstance(single, dict)
    assert_matches_stream([single], reference[:1])
    capped = list(pipe(iter(frames), max_frames=2, **UNBOUNDED))
    assert_matches_stream(capped, reference[:2])


def test_streaming_options_are_validated(pipe, frames):
    with pytest.raises(ValueError, match="batch_size"):
        pipe(frames, batch_size=4)
    with pytest.raises(ValueError, match="path inputs"):
        pipe(list(frames), stride=2)
    with pytest.raises(ValueError, match="Unsupported input"):
        pipe(42)
    with pytest.raises(ValueError, match="mode"):
        StreamingReconstructionPipeline(
            model=pipe.model, image_processor=StreamVGGTImageProcessor(mode="crop"), mode="pad", device="cpu"
        )


def test_the_session_is_not_moved_by_accelerate(tiny_model):
    # accelerate's hooks call .to() on every forward kwarg except these (design/hf_conventions.md trap #11); the
    # session (which holds the cache) is the forward's only streaming kwarg.
    assert "session" in set(tiny_model._skip_keys_device_placement)


def test_an_odd_sized_image_in_a_folder_is_named_or_skipped(pipe, frames, tiny_model, tmp_path, caplog):
    images = [to_pil(frame) for frame in frames]  # 56 x 42: 42 x 56 frames after preprocessing
    for index, image in enumerate(images):
        image.save(tmp_path / f"frame{2 * index + 1}.png")  # frame1, frame3, frame5
    Image.new("RGB", (56, 56), (90, 90, 90)).save(tmp_path / "frame2.png")  # square: 56 x 56 frames

    results = iter(pipe(str(tmp_path), **UNBOUNDED))
    first = next(results)
    with pytest.raises(ValueError) as error:
        next(results)
    message = str(error.value)
    assert "'frame2.png' (index 1 in the source)" in message and "56x56" in message and "42x56" in message
    assert "on_error='skip'" in message
    assert first["name"] == "frame1.png" and pipe.session.frames_seen == 1  # the earlier frame was streamed

    with caplog.at_level("WARNING"):
        skipped = list(pipe(str(tmp_path), on_error="skip", **UNBOUNDED))
    assert [r["name"] for r in skipped] == ["frame1.png", "frame3.png", "frame5.png"]
    assert [r["source_index"] for r in skipped] == [0, 2, 3]
    assert "frame2.png" in caplog.text and "skipping it" in caplog.text
    assert_matches_stream(skipped, list(tiny_model.stream(images, **UNBOUNDED)))


def test_a_continued_session_keeps_its_frame_size(pipe, frames):
    pipe(frames[:1], **UNBOUNDED)
    square = Image.new("RGB", (56, 56))
    with pytest.raises(ValueError, match="set by the continued session's frames"):
        pipe([square], session=pipe.session)
    assert pipe.session.frames_seen == 1
