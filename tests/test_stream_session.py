"""Saved sessions carry the model signature and a checksum; mismatched or damaged files are clear errors."""

from __future__ import annotations

import json
import struct

import pytest
import torch
from conftest import config_from_fixture
from default_compressors import synthetic_stream

from streamcache_vggt import StreamVGGTModel
from streamcache_vggt.session_checks import session_checksum
from streamcache_vggt.stream_session import SIGNATURE_FIELDS, StreamVGGTSession, model_signature

OUTPUTS = ("pose_enc", "depth", "world_points")


@pytest.fixture(scope="module")
def images(fixture_inputs):
    return fixture_inputs["images"]


@pytest.fixture(scope="module")
def saved(tiny_model, images, tmp_path_factory):
    """A session of two streamed frames, saved: ``(path, the next frame's output of the uninterrupted stream)``."""
    path = tmp_path_factory.mktemp("session") / "session.safetensors"
    session = tiny_model.new_session(compressor="none")
    uninterrupted = list(tiny_model.stream([images[:, i] for i in range(3)], compressor="none"))
    list(tiny_model.stream([images[:, 0], images[:, 1]], session=session))
    session.save(path)
    return path, uninterrupted[2]


def random_model(fixture_config, **overrides) -> StreamVGGTModel:
    torch.manual_seed(0)
    return StreamVGGTModel(config_from_fixture(fixture_config, **overrides)).eval()


def test_signature_is_saved_and_a_matching_model_resumes_bit_identically(tiny_model, images, saved):
    path, expected = saved
    signature = StreamVGGTSession.saved_signature(path)
    assert set(signature) == set(SIGNATURE_FIELDS)
    config = tiny_model.config
    assert signature["tokens_per_frame"] == config.patch_start_idx + (42 // 14) * (56 // 14)
    assert signature["dtype"] == "float32" and signature["camera_cache_mode"] == "exact"
    assert signature == model_signature(config, "exact", (42, 56), torch.float32)
    resumed = tiny_model.load_session(path)
    output = next(tiny_model.stream([images[:, 2]], session=resumed))
    for name in OUTPUTS:
        assert torch.equal(getattr(output, name), getattr(expected, name)), name


@pytest.mark.parametrize(
    "overrides, fields",
    [
        ({"num_register_tokens": 2}, ["patch_start_idx 5 (session) vs 3", "tokens_per_frame 17 (session) vs 15"]),
        ({"depth": 2, "dpt_intermediate_layer_idx": [0, 1, 1, 1]}, ["depth 4 (session) vs 2 (model)"]),
        ({"num_heads": 4}, ["num_heads 2 (session) vs 4 (model)", "head_dim 32 (session) vs 16 (model)"]),
        ({"camera_iterations": 2}, ["camera_iterations 4 (session) vs 2 (model)"]),
    ],
)
def test_a_session_of_another_model_is_refused_naming_the_fields(fixture_config, saved, overrides, fields):
    path, _ = saved
    other = random_model(fixture_config, **overrides)
    with pytest.raises(ValueError) as error:
        other.load_session(path)
    message = str(error.value)
    assert str(path) in message and "was saved for a different model" in message
    for field in fields:
        assert field in message


def test_a_session_of_another_dtype_is_refused(tiny_model, saved):
    path, _ = saved
    with pytest.raises(ValueError, match=r"dtype 'float32' \(session\) vs 'bfloat16' \(model\)") as error:
        tiny_model.load_session(path, dtype=torch.bfloat16)
    assert "autocast" in str(error.value)


def test_the_model_hands_its_tracker_to_a_resumed_session(fixture_config, fixture_inputs, images, tmp_path):
    # model.load_session gives stream_session the track head's predictor (the session module never reads the model):
    # a session with streaming tracks resumes on a model with a track head and is refused by one without.
    tracking = random_model(fixture_config)
    session = tracking.new_session(compressor="none", track_window=3)
    list(tracking.stream([images[:, 0], images[:, 1]], query_points=fixture_inputs["query_points"], session=session))
    path = tmp_path / "tracks.safetensors"
    session.save(path)
    resumed = tracking.load_session(path)
    assert resumed.tracker is not None and resumed.tracker.tracker is tracking.track_head.tracker
    without_tracks = random_model(fixture_config, enable_track=False)
    with pytest.raises(ValueError, match="holds streaming tracks but the model has no track head") as error:
        without_tracks.load_session(path)
    assert str(path) in str(error.value)


def _header(path) -> tuple[int, dict]:
    data = path.read_bytes()
    (length,) = struct.unpack("<Q", data[:8])
    return length, json.loads(data[8 : 8 + length])


def _write_with_header(source, target, header: dict) -> None:
    """A copy of a safetensors file with another JSON header (same tensor data)."""
    data = source.read_bytes()
    length, _ = _header(source)
    encoded = json.dumps(header).encode()
    encoded += b" " * (-len(encoded) % 8)
    target.write_bytes(struct.pack("<Q", len(encoded)) + encoded + data[8 + length :])


@pytest.mark.parametrize("case", ["truncated", "zero bytes", "not safetensors", "garbled metadata", "flipped byte"])
def test_damaged_session_files_raise_a_value_error_naming_the_file(tiny_model, saved, tmp_path, case):
    path, _ = saved
    broken = tmp_path / f"{case.replace(' ', '_')}.safetensors"
    data = path.read_bytes()
    if case == "truncated":
        broken.write_bytes(data[: len(data) // 2])
    elif case == "zero bytes":
        broken.write_bytes(b"")
    elif case == "not safetensors":
        broken.write_text("this is a text file, not a session")
    elif case == "garbled metadata":
        _, header = _header(path)
        header["__metadata__"]["streamvggt_session"] = header["__metadata__"]["streamvggt_session"][:-7] + "{]"
        _write_with_header(path, broken, header)
    else:
        flipped = bytearray(data)
        flipped[-5] ^= 0xFF  # inside the tensor data, which safetensors itself does not check
        broken.write_bytes(bytes(flipped))
    with pytest.raises(ValueError) as error:
        tiny_model.load_session(broken)
    assert str(broken) in str(error.value)
    if case == "flipped byte":
        assert "does not match the checksum" in str(error.value)
    else:
        assert "truncated, garbled" in str(error.value)


def test_a_missing_session_file_is_a_file_not_found_error(tiny_model, tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.safetensors"):
        tiny_model.load_session(tmp_path / "missing.safetensors")


def test_an_inconsistent_file_is_a_value_error_not_a_key_error(tiny_model, saved, tmp_path):
    """Valid header and checksum, but a cache layer's tensors are missing: named, never a raw KeyError."""
    path, _ = saved
    _, header = _header(path)
    metadata = json.loads(header["__metadata__"]["streamvggt_session"])
    metadata["cache"]["layers"] = metadata["cache"]["layers"][:-1] + [{"length": 3}]  # no cumulative_length
    _sign(metadata, path)
    header["__metadata__"]["streamvggt_session"] = json.dumps(metadata)
    broken = tmp_path / "inconsistent.safetensors"
    _write_with_header(path, broken, header)
    with pytest.raises(ValueError, match="the session file is inconsistent") as error:
        tiny_model.load_session(broken)
    assert str(broken) in str(error.value) and isinstance(error.value.__cause__, KeyError)


def _sign(metadata: dict, path) -> None:
    """Give ``metadata`` the checksum of itself and the tensors of the file at ``path`` (a consistent edit: what a
    crafted file would carry, so that the checks behind the checksum are what refuses it)."""
    from safetensors.torch import load_file

    metadata["checksum"] = {"crc32": session_checksum(metadata, load_file(path))}


def _edited_session(path, target, edit) -> None:
    """A copy of the session file at ``path`` with its metadata changed by ``edit`` and signed again (a hand edit
    that kept the checksum is refused by it, `tests/test_session_sizes.py`)."""
    _, header = _header(path)
    metadata = json.loads(header["__metadata__"]["streamvggt_session"])
    edit(metadata)
    _sign(metadata, path)
    header["__metadata__"]["streamvggt_session"] = json.dumps(metadata)
    _write_with_header(path, target, header)


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (lambda m: m["cache"].update(frames_seen=10**12), "cache frames_seen is 1000000000000, but cache layer 0"),
        (lambda m: m["cache"].update(frames_seen=-5), "cache frames_seen is -5, expected an integer >= 0"),
        (lambda m: m["cache"].update(frames_seen=1), "cache frames_seen is 1, but cache layer 0 was given 34 tokens"),
        (lambda m: m["cache"].update(tokens_per_frame=16), "cache tokens_per_frame is 16, but 42x56 frames give 17"),
        (lambda m: m["cache"].update(num_streams=2), "cache num_streams is 2 and the model has 2 heads"),
        (lambda m: m["cache"]["layers"][1].update(length=5), "cache layer 1 length is 5, but global.1.keys has shape"),
        (lambda m: m.update(cache="x"), "the session's 'cache' metadata is str, expected a JSON object"),
        (lambda m: m.update(cache_config=[1]), "the session's 'cache_config' metadata is list"),
    ],
    ids=["frames_seen 1e12", "frames_seen -5", "frames_seen 1", "tokens_per_frame", "num_streams", "layer length",
         "cache not an object", "cache_config not an object"],
)
def test_edited_session_metadata_is_refused_naming_the_file_and_field(tiny_model, saved, tmp_path, edit, fragment):
    path, _ = saved
    edited = tmp_path / "edited.safetensors"
    _edited_session(path, edited, edit)
    with pytest.raises(ValueError) as error:
        tiny_model.load_session(edited)
    assert str(edited) in str(error.value) and fragment in str(error.value)


# A bounded cache whose anchors are placed within ten frames of the synthetic stream: a coverage threshold close to
# one makes every frame past the minimum interval an anchor candidate (placed at frames 6 and 8 of the fixture model).
ANCHORED = dict(compressor="evict", budget=4 * (4 * 17 + 8), anchor_max=2, anchor_min_interval=2, anchor_tau=0.95)
STEP_OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def test_a_forward_with_a_session_is_the_step_model_stream_takes(tiny_model, single_thread):
    # docs/api.md: ``model(x, session=session)`` is a streaming step. It must do the session's bookkeeping (dynamic
    # anchors) itself, or a loop over it drifts from ``model.stream`` as soon as a bounded cache places an anchor.
    images = synthetic_stream(10, seed=0)
    frames = [images[:, t] for t in range(images.shape[1])]
    streamed = tiny_model.new_session(**ANCHORED)
    expected = list(tiny_model.stream(frames, session=streamed))
    assert streamed.anchors is not None and streamed.anchors.tolist() == [[6, 8]]  # anchors were placed
    stepped = tiny_model.new_session(**ANCHORED)
    with torch.inference_mode():
        outputs = [tiny_model(frame.unsqueeze(1), session=stepped) for frame in frames]
    assert stepped.anchors is not None and torch.equal(stepped.anchors, streamed.anchors)
    assert stepped.frames_seen == streamed.frames_seen == len(frames)
    for t, (output, reference) in enumerate(zip(outputs, expected)):
        for name in STEP_OUTPUTS:
            assert torch.equal(getattr(output, name), getattr(reference, name)), f"frame {t}: {name}"
