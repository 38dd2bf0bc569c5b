"""Streaming: frame-by-frame inference with a `StreamVGGTSession` equals the batch frame-causal forward."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import assert_matches_reference
from PIL import Image

from streamcache_vggt import StreamCacheConfig

OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
UNBOUNDED = StreamCacheConfig(compressor="none")


def stream_frames(model, images, session):
    outputs = []
    with torch.no_grad():
        for index in range(images.shape[1]):
            outputs.append(model(images[:, index : index + 1], session=session))
    return outputs


def stacked(outputs, name):
    return torch.cat([getattr(o, name) for o in outputs], dim=1)


@pytest.fixture(scope="module")
def images(fixture_inputs):
    return fixture_inputs["images"]


def test_streaming_reproduces_batch_causal_reference(tiny_model, images, reference):
    outputs = stream_frames(tiny_model, images, tiny_model.new_session(UNBOUNDED))
    for name in OUTPUTS:
        assert_matches_reference(stacked(outputs, name), reference[f"causal.{name}"], f"stream vs causal.{name}")
    pose_list = torch.stack([torch.cat([o.pose_enc_list[j] for o in outputs], 1) for j in range(4)])
    assert_matches_reference(pose_list, reference["causal.pose_enc_list"], "pose_enc_list")
    assert_matches_reference(pose_list, reference["stream_exact.pose_enc_list"], "stream_exact.pose_enc_list")
    assert [int(o.frame_indices) for o in outputs] == [0, 1, 2]


def test_cache_holds_the_reference_keys_and_values(tiny_model, images, reference):
    session = tiny_model.new_session(UNBOUNDED)
    stream_frames(tiny_model, images, session)
    cache = session.cache
    assert cache.frames_seen == 3
    tokens_per_frame = 17
    assert cache.stored_tokens() == [3 * tokens_per_frame] * tiny_model.config.depth
    assert cache.get_seq_length() == 3 * tokens_per_frame
    for layer_idx, layer in enumerate(cache.layers):
        assert_matches_reference(layer.stored_keys(), reference[f"keys.global.{layer_idx}"], f"keys.{layer_idx}")
        assert_matches_reference(layer.stored_values(), reference[f"values.global.{layer_idx}"], f"values.{layer_idx}")
        meta = layer.meta
        assert meta.frame[0, :51].tolist() == [f for f in range(3) for _ in range(tokens_per_frame)]
        assert meta.token[0, :51].tolist() == list(range(tokens_per_frame)) * 3
        assert meta.protected[0, :51].tolist() == [True] * 17 + [False] * 34
    assert cache.camera.stored_tokens() == [3] * (4 * 4)  # one cache per (iteration, trunk block)


def test_reference_camera_mode_reproduces_upstream_streaming(tiny_model, images, reference):
    session = tiny_model.new_session(StreamCacheConfig(compressor="none", camera_cache_mode="reference"))
    outputs = stream_frames(tiny_model, images, session)
    cache = session.cache
    for name in OUTPUTS:
        assert_matches_reference(stacked(outputs, name), reference[f"stream.{name}"], f"stream.{name}")
    pose_list = torch.stack([torch.cat([o.pose_enc_list[j] for o in outputs], 1) for j in range(4)])
    assert_matches_reference(pose_list, reference["stream.pose_enc_list"], "stream.pose_enc_list")
    assert cache.camera.stored_tokens() == [3 * 4] * 4  # one shared cache per trunk block, 4 entries per frame


def test_chunked_streaming_equals_frame_by_frame(tiny_model, images):
    frame_by_frame = stream_frames(tiny_model, images, tiny_model.new_session(UNBOUNDED))
    chunked_session = tiny_model.new_session(UNBOUNDED)
    with torch.no_grad():
        first = tiny_model(images[:, :1], session=chunked_session)
        rest = tiny_model(images[:, 1:], session=chunked_session)
    for name in OUTPUTS:
        chunked = torch.cat([getattr(first, name), getattr(rest, name)], dim=1)
        torch.testing.assert_close(chunked, stacked(frame_by_frame, name), rtol=1e-5, atol=1e-5)
    assert rest.frame_indices.tolist() == [1, 2]


@pytest.mark.parametrize("removed", ["cache", "use_cache"])
def test_the_removed_ways_to_stream_are_refused_naming_session(tiny_model, images, removed):
    """``session=`` is the one way to stream: ``cache=`` and ``use_cache=`` (which streamed without the session's
    anchors and tracks) raise a one-line `TypeError` naming ``session=``, and change no state."""
    session = tiny_model.new_session(UNBOUNDED)
    value = session.cache if removed == "cache" else True
    with torch.no_grad():
        for call in (
            lambda: tiny_model(images[:, :1], **{removed: value}),
            lambda: tiny_model(images[:, :1], session=session, **{removed: value}),
            lambda: next(tiny_model.stream([images[:, 0]], **{removed: value})),
        ):
            with pytest.raises(TypeError, match=f"got {removed}=.*session=model.new_session") as error:
                call()
            assert "\n" not in str(error.value)
    assert session.frames_seen == 0 and session.cache.memory_bytes() == 0


def test_two_streams_in_a_batch_are_independent(tiny_model, images):
    other = images.flip(-1).roll(1, dims=1)  # a different, valid stream
    pair = torch.cat([images, other], dim=0)
    batched = stream_frames(tiny_model, pair, tiny_model.new_session(UNBOUNDED))
    alone = [stream_frames(tiny_model, s, tiny_model.new_session(UNBOUNDED)) for s in (images, other)]
    for name in OUTPUTS:
        for b in range(2):
            torch.testing.assert_close(stacked(batched, name)[b : b + 1], stacked(alone[b], name), rtol=1e-5, atol=1e-5)


def test_stream_generator_accepts_tensors_pil_and_numpy(tiny_model, images, reference):
    frames = [images[0, i] for i in range(3)]
    outputs = list(tiny_model.stream(frames, compressor="none"))
    assert len(outputs) == 3
    assert_matches_reference(stacked(outputs, "depth"), reference["causal.depth"], "stream() depth")

    # PIL / numpy frames are preprocessed to the model's img_size (56 wide for the fixture model).
    array = (images[0, 0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    from_pil = next(tiny_model.stream([Image.fromarray(array)], compressor="none"))
    from_numpy = next(tiny_model.stream([array], compressor="none"))
    assert from_pil.depth.shape[-3:-1] == (42, 56)
    assert torch.equal(from_pil.depth, from_numpy.depth)  # same pixels through both paths


def test_stream_calls_the_streamer_and_respects_max_frames(tiny_model, images):
    class Recorder:
        def __init__(self):
            self.outputs, self.ended = [], False

        def put(self, output):
            self.outputs.append(output)

        def end(self):
            self.ended = True

    recorder = Recorder()
    frames = (images[:, i] for i in range(3))
    outputs = list(tiny_model.stream(frames, streamer=recorder, max_frames=2, compressor="none"))
    assert len(outputs) == 2 and len(recorder.outputs) == 2 and recorder.ended
    assert outputs[1].cache.frames_seen == 2


def test_session_save_and_resume_is_bit_identical(tiny_model, images, tmp_path):
    uninterrupted = list(tiny_model.stream([images[:, i] for i in range(3)], compressor="none"))
    session = tiny_model.new_session(compressor="none")
    list(tiny_model.stream([images[:, 0], images[:, 1]], session=session))
    session.save(tmp_path / "session.safetensors")
    resumed = tiny_model.load_session(tmp_path / "session.safetensors")
    assert resumed.frames_seen == 2 and resumed.cache_config.compressor == "none"
    last = next(tiny_model.stream([images[:, 2]], session=resumed))
    for name in OUTPUTS:
        assert torch.equal(getattr(last, name), getattr(uninterrupted[2], name)), name
    assert last.frame_indices.tolist() == [2]


def _bad_frames(images):
    good = images[:, :1]
    return {
        "different size": torch.rand(1, 1, 3, 28, 56),
        "wrong channels": torch.rand(1, 1, 4, 42, 56),
        "wrong rank": torch.rand(3, 42, 56),
        "not a multiple of 14": torch.rand(1, 1, 3, 40, 56),
        "non-finite": good.clone().index_fill_(-1, torch.tensor([3]), float("nan")),
        "batch changed": torch.cat([good, good]),
    }


@pytest.mark.parametrize(
    "case", ["different size", "wrong channels", "wrong rank", "not a multiple of 14", "non-finite", "batch changed"]
)
def test_bad_frames_are_rejected_and_the_stream_continues(tiny_model, images, case):
    session, reference_session = tiny_model.new_session(UNBOUNDED), tiny_model.new_session(UNBOUNDED)
    cache = session.cache
    with torch.no_grad():
        tiny_model(images[:, :1], session=session)
        tiny_model(images[:, :1], session=reference_session)
        before = ([layer.stored_keys().clone() for layer in cache.layers], cache.frames_seen, cache.memory_bytes())
        with pytest.raises(ValueError) as error:
            tiny_model(_bad_frames(images)[case], session=session)
        assert "expected" in str(error.value)
        after = ([layer.stored_keys() for layer in cache.layers], cache.frames_seen, cache.memory_bytes())
        assert before[1:] == after[1:]
        assert all(torch.equal(a, b) for a, b in zip(before[0], after[0]))
        continued = tiny_model(images[:, 1:2], session=session)
        expected = tiny_model(images[:, 1:2], session=reference_session)
    assert torch.equal(continued.depth, expected.depth) and torch.equal(continued.pose_enc, expected.pose_enc)


def test_stream_rejects_unsupported_frames(tiny_model):
    with pytest.raises(ValueError, match="unsupported frame type"):
        next(tiny_model.stream(["not a frame"], compressor="none"))
    with pytest.raises(TypeError, match="unknown streaming options"):
        next(tiny_model.stream([], compresor="none"))


def test_streaming_tracks_equal_the_batch_track_head_on_the_prefix(tiny_model, images, fixture_inputs):
    """With a window covering the sequence, the streamed track at frame t equals the batch causal track head run
    on frames 0..t, read at frame t."""
    queries = fixture_inputs["query_points"]
    outputs = list(tiny_model.stream([images[:, i] for i in range(3)], query_points=queries, compressor="none",
                                     track_window=4))
    with torch.no_grad():
        for t, output in enumerate(outputs):
            batch = tiny_model(images[:, : t + 1], query_points=queries, causal=True)
            torch.testing.assert_close(output.track[:, 0], batch.track[:, t], rtol=0, atol=1e-3)
            torch.testing.assert_close(output.vis[:, 0], batch.vis[:, t], rtol=0, atol=1e-4)
    torch.testing.assert_close(outputs[0].track[:, 0], queries)  # the query frame returns the queries


def test_streaming_track_memory_is_bounded(tiny_model, images, fixture_inputs):
    frames = [images[:, i % 3].roll(i, -1) for i in range(8)]
    sizes = []
    session = tiny_model.new_session(compressor="none", track_window=3)
    for output in tiny_model.stream(frames, query_points=fixture_inputs["query_points"], session=session):
        sizes.append(session.tracker.cached_bytes)
        assert output.track.shape == (1, 1, 3, 2) and torch.isfinite(output.track).all()
    assert len(set(sizes)) == 1


def test_session_resume_continues_streaming_tracks(tiny_model, images, fixture_inputs, tmp_path):
    queries = fixture_inputs["query_points"]
    frames = [images[:, i % 3].roll(i, -1) for i in range(5)]
    uninterrupted = list(tiny_model.stream(frames, query_points=queries, compressor="none", track_window=3))
    session = tiny_model.new_session(compressor="none", track_window=3)
    list(tiny_model.stream(frames[:3], query_points=queries, session=session))
    session.save(tmp_path / "tracks.safetensors")
    resumed = tiny_model.load_session(tmp_path / "tracks.safetensors")
    continued = list(tiny_model.stream(frames[3:], session=resumed))
    for mine, expected in zip(continued, uninterrupted[3:]):
        assert torch.equal(mine.track, expected.track) and torch.equal(mine.vis, expected.vis)


def test_streaming_tracks_live_on_the_session_not_the_cache(tiny_model, images, fixture_inputs):
    """The forward takes the session explicitly for streaming tracks (as sam2_video's forward takes its session)."""
    queries = fixture_inputs["query_points"]
    session = tiny_model.new_session(compressor="none", track_window=3)
    with torch.no_grad():
        first = tiny_model(images[:, :1], query_points=queries, session=session)
        assert session.tracker is not None and not hasattr(session.cache, "tracker")
        second = tiny_model(images[:, 1:2], session=session)  # later steps continue the session's tracks
    torch.testing.assert_close(first.track[:, 0], queries)
    assert second.track.shape == first.track.shape
