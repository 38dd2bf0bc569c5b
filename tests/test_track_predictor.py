"""Parity and behaviour tests of the track head's tracker (`track_predictor`, `track_streaming`, `head_track`).

The public fixture provides the output of the track head's DPT feature extractor (`vggt.track_feature_maps`),
so the tracker is checked on its own against `vggt.track_list` (every iteration), `vggt.track`, `vggt.vis` and
`vggt.conf`. The fixture does not hold the causal path's track feature maps (they come from different aggregated
tokens), so `causal.*` tracks are checked only end to end through the full model (last section).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from streamcache_vggt.head_track import TrackHead
from streamcache_vggt.track_predictor import TrackerSettings, TrackPredictor
from streamcache_vggt.track_streaming import StreamingTracker

FIXTURES = Path(__file__).resolve().parent / "fixtures"
PARITY_TINY = FIXTURES / "parity_tiny"
PREFIX = "track_head.tracker."


def tolerance(reference: torch.Tensor) -> float:
    """The fixture tolerance: ``max|mine - ref| <= 1e-4 * max(1, max|ref|)``."""
    return 1e-4 * max(1.0, reference.abs().max().item())


def max_abs(mine: torch.Tensor, reference: torch.Tensor) -> float:
    return (mine - reference).abs().max().item()


# ---------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def fixture_files() -> dict:
    required = ["config.json", "weights.safetensors", "inputs.safetensors", "expected.safetensors"]
    missing = [name for name in required if not (PARITY_TINY / name).is_file()]
    if missing:
        pytest.fail(f"parity fixtures missing in {PARITY_TINY}: {missing}")
    return {
        "config": json.loads((PARITY_TINY / "config.json").read_text()),
        "weights": load_file(PARITY_TINY / "weights.safetensors"),
        "inputs": load_file(PARITY_TINY / "inputs.safetensors"),
        "expected": load_file(PARITY_TINY / "expected.safetensors"),
    }


@pytest.fixture(scope="module")
def settings(fixture_files) -> TrackerSettings:
    head = fixture_files["config"]["track_head"]
    tracker = head["tracker"]
    return TrackerSettings(
        latent_dim=tracker["latent_dim"],
        hidden_size=tracker["hidden_size"],
        corr_levels=head["corr_levels"],
        corr_radius=head["corr_radius"],
        stride=head["stride"],
        iters=head["iters"],
        time_depth=tracker["time_depth"],
        space_depth=tracker["space_depth"],
        num_heads=tracker["num_heads"],
        num_virtual_tracks=tracker["num_virtual_tracks"],
        mlp_ratio=tracker["mlp_ratio"],
        max_scale=tracker["max_scale"],
        predict_conf=head["predict_conf"],
        flow_freq_scale=tracker["flow_embedding_freq_scale"],
        layer_norm_eps=tracker["layernorm_eps"],
        group_norm_eps=tracker["groupnorm_eps"],
    )


@pytest.fixture(scope="module")
def tracker_state(fixture_files) -> dict[str, torch.Tensor]:
    return {k[len(PREFIX) :]: v for k, v in fixture_files["weights"].items() if k.startswith(PREFIX)}


@pytest.fixture(scope="module")
def tracker(settings, tracker_state) -> TrackPredictor:
    model = TrackPredictor(settings).eval()
    model.load_state_dict(tracker_state, strict=True)
    return model


@pytest.fixture(scope="module")
def feature_maps(fixture_files) -> torch.Tensor:
    return fixture_files["expected"]["vggt.track_feature_maps"]


@pytest.fixture(scope="module")
def query_points(fixture_files) -> torch.Tensor:
    return fixture_files["inputs"]["query_points"]


# ---------------------------------------------------------------------------------------------- layout


def test_settings_derived_sizes_match_fixture_config(settings, fixture_files):
    tracker = fixture_files["config"]["track_head"]["tracker"]
    assert settings.transformer_dim == tracker["transformer_dim"]
    assert settings.flow_embed_dim == tracker["flows_emb_dim"]
    assert settings.corr_dim == tracker["corr_input_dim"]


def test_state_dict_keys_equal_official(settings, tracker_state):
    model_state = TrackPredictor(settings).state_dict()
    assert sorted(model_state) == sorted(tracker_state)
    assert {k: tuple(v.shape) for k, v in model_state.items()} == {k: tuple(v.shape) for k, v in tracker_state.items()}


def test_default_settings_have_vggt_1b_shapes():
    state = TrackPredictor(TrackerSettings()).state_dict()
    expected_shapes = {  # design/architecture.md Appendix A, without the "track_head.tracker." prefix
        "query_ref_token": (1, 2, 388),
        "corr_mlp.fc1.weight": (384, 567),
        "corr_mlp.fc2.weight": (128, 384),
        "updateformer.virual_tracks": (1, 64, 1, 384),
        "updateformer.input_transform.weight": (384, 388),
        "updateformer.flow_head.weight": (130, 384),
        "updateformer.time_blocks.5.attn.in_proj_weight": (1152, 384),
        "updateformer.space_point2virtual_blocks.5.norm_context.weight": (384,),
        "updateformer.space_virtual2point_blocks.5.cross_attn.out_proj.weight": (384, 384),
        "updateformer.space_virtual_blocks.5.mlp.fc1.weight": (1536, 384),
        "ffeat_norm.weight": (128,),
        "ffeat_updater.0.weight": (128, 128),
        "vis_predictor.0.weight": (1, 128),
        "conf_predictor.0.weight": (1, 128),
    }
    assert {k: tuple(state[k].shape) for k in expected_shapes} == expected_shapes
    assert len(state) == 336  # the number of track_head.tracker.* keys in Appendix A


# ---------------------------------------------------------------------------------------------- parity


@pytest.fixture(scope="module")
def batch_output(tracker, feature_maps, query_points):
    with torch.no_grad():
        return tracker(query_points, feature_maps)


@pytest.mark.parametrize("iteration", range(4))
def test_track_list_parity_per_iteration(batch_output, fixture_files, iteration):
    reference = fixture_files["expected"]["vggt.track_list"][iteration]
    assert len(batch_output.coords_list) == fixture_files["expected"]["vggt.track_list"].shape[0]
    assert max_abs(batch_output.coords_list[iteration], reference) <= tolerance(reference)


@pytest.mark.parametrize("name", ["track", "vis", "conf"])
def test_final_outputs_parity(batch_output, fixture_files, name):
    reference = fixture_files["expected"][f"vggt.{name}"]
    mine = {"track": batch_output.coords, "vis": batch_output.vis, "conf": batch_output.conf}[name]
    assert mine.shape == reference.shape
    assert max_abs(mine, reference) <= tolerance(reference)


def test_query_frame_is_pinned(batch_output, query_points):
    for coords in batch_output.coords_list:
        torch.testing.assert_close(coords[:, 0], query_points, rtol=0, atol=0)


def test_frames_are_permutation_equivariant(tracker, feature_maps, query_points):
    """No temporal position in the update former: permuting frames 1.. permutes the outputs (the ring buffer
    of the streaming tracker relies on this)."""
    order = [0, 2, 1]
    with torch.no_grad():
        reference = tracker(query_points, feature_maps)
        permuted = tracker(query_points, feature_maps[:, order])
    assert max_abs(permuted.coords, reference.coords[:, order]) <= tolerance(reference.coords)
    assert max_abs(permuted.vis, reference.vis[:, order]) <= tolerance(reference.vis)


def test_track_head_with_given_feature_extractor(tracker_state, settings, feature_maps, query_points, fixture_files):
    class FixedFeatures(nn.Module):
        def forward(self, aggregated_tokens, image_size, patch_start_idx):
            assert tuple(image_size) == (42, 56)
            return feature_maps

    head = TrackHead(settings, feature_extractor=FixedFeatures()).eval()
    head.tracker.load_state_dict(tracker_state, strict=True)
    assert all(key.startswith("tracker.") for key in head.state_dict())
    images = fixture_files["inputs"]["images"]
    with torch.no_grad():
        output = head([], images, 5, query_points)
    reference = fixture_files["expected"]["vggt.track"]
    assert max_abs(output.coords, reference) <= tolerance(reference)
    with pytest.raises(ValueError, match="outside"):
        head([], images, 5, query_points + 100)


def test_track_head_needs_an_extractor(settings):
    with pytest.raises(ValueError, match="feature_extractor"):
        TrackHead(settings)


# ---------------------------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("make_points", "message"),
    [
        (lambda q: q[0], r"shape \[B, N, 2\]"),
        (lambda q: torch.cat([q, q[..., :1]], dim=-1), r"shape \[B, N, 2\]"),
        (lambda q: q.repeat(2, 1, 1), "batch size"),
        (lambda q: q[:, :0], "at least one point"),
        (lambda q: q.long(), "floating point"),
        (lambda q: torch.where(torch.arange(3).view(1, 3, 1) == 1, float("nan"), q), "NaN or infinite"),
        (lambda q: torch.where(torch.arange(3).view(1, 3, 1) == 2, float("inf"), q), "NaN or infinite"),
        (lambda q: q - torch.tensor([30.0, 0.0]), "outside the 42x56 image"),
        (lambda q: q + torch.tensor([20.0, 0.0]), r"x <= 55"),
        (lambda q: q + torch.tensor([0.0, 13.0]), r"y <= 41"),
    ],
)
def test_bad_query_points_raise(tracker, feature_maps, query_points, make_points, message):
    with pytest.raises(ValueError, match=message):
        tracker(make_points(query_points), feature_maps)


def test_non_tensor_query_points_raise_type_error(tracker, feature_maps, query_points):
    with pytest.raises(TypeError, match="torch.Tensor"):
        tracker(query_points.tolist(), feature_maps)


def test_pyramid_too_deep_raises_with_sizes(tracker_state, settings, feature_maps, query_points):
    deep = TrackPredictor(dataclasses.replace(settings, corr_levels=6)).eval()
    with pytest.raises(ValueError, match=r"at least 32x32 .* got 21x28"):
        deep(query_points, feature_maps)


def test_feature_map_shape_errors(tracker, feature_maps, query_points):
    with pytest.raises(ValueError, match=r"\[B, S, C, h, w\]"):
        tracker(query_points, feature_maps[0])
    with pytest.raises(ValueError, match="channels"):
        tracker(query_points, feature_maps[:, :, :8])
    with pytest.raises(ValueError, match="iters"):
        tracker(query_points, feature_maps, iters=0)


@pytest.mark.parametrize(
    "overrides",
    [
        {"latent_dim": 18},
        {"latent_dim": 0},
        {"hidden_size": 30, "num_heads": 8},
        {"space_depth": 4},
        {"corr_radius": -1},
        {"max_scale": 0.0},
        {"space_depth": 6, "num_virtual_tracks": 0},
    ],
)
def test_impossible_settings_raise(overrides):
    with pytest.raises(ValueError, match="TrackerSettings"):
        TrackerSettings(**overrides)


def test_settings_from_config_reads_track_fields():
    class Config:
        track_features, track_hidden_size, track_corr_levels, track_corr_radius, track_iters = 16, 32, 4, 3, 2

    settings = TrackerSettings.from_config(Config(), stride=4)
    assert (settings.latent_dim, settings.hidden_size, settings.corr_levels, settings.corr_radius) == (16, 32, 4, 3)
    assert (settings.iters, settings.stride, settings.num_virtual_tracks) == (2, 4, 64)


# ---------------------------------------------------------------------------------------------- streaming


@pytest.mark.parametrize("window_size", [None, 3])
def test_streaming_equals_batch_on_prefix(tracker, feature_maps, query_points, window_size):
    """With a window covering the sequence, frame t's streamed output = batch tracker on frames 0..t, read at t."""
    streamer = StreamingTracker(tracker, window_size=window_size)
    with torch.no_grad():
        for t in range(feature_maps.shape[1]):
            if t == 0:
                streamed = streamer.set_queries(feature_maps[:, 0], query_points)
            else:
                streamed = streamer.step(feature_maps[:, t])
            batch = tracker(query_points, feature_maps[:, : t + 1])
            assert streamed.frame_index == t
            for streamed_coords, batch_coords in zip(streamed.coords_list, batch.coords_list, strict=True):
                assert max_abs(streamed_coords, batch_coords[:, t]) <= tolerance(batch_coords[:, t])
            assert max_abs(streamed.vis, batch.vis[:, t]) <= tolerance(batch.vis[:, t])
            assert max_abs(streamed.conf, batch.conf[:, t]) <= tolerance(batch.conf[:, t])


@pytest.mark.slow
def test_streaming_memory_is_bounded_and_window_is_exact(tracker, feature_maps, query_points):
    """A long stream with a 3-frame window: constant cached bytes, and every output equals the batch tracker on
    [query frame, last 2 frames]."""
    generator = torch.Generator().manual_seed(0)
    noise_shape = feature_maps[:, 0].shape
    frames = [feature_maps[:, t % 3] + 0.1 * torch.randn(noise_shape, generator=generator) for t in range(12)]
    streamer = StreamingTracker(tracker, window_size=3)
    with torch.no_grad():
        streamer.set_queries(frames[0], query_points)
        initial_bytes = streamer.cached_bytes
        for t in range(1, len(frames)):
            streamed = streamer.step(frames[t])
            assert streamer.num_cached_frames <= 3
            assert streamer.cached_bytes == initial_bytes
            window = torch.stack([frames[0], *frames[max(1, t - 1) : t + 1]], dim=1)
            batch = tracker(query_points, window)
            assert max_abs(streamed.coords, batch.coords[:, -1]) <= tolerance(batch.coords[:, -1])
            assert max_abs(streamed.vis, batch.vis[:, -1]) <= tolerance(batch.vis[:, -1])


def test_unbounded_streaming_grows_and_warm_start_runs(tracker, feature_maps, query_points):
    streamer = StreamingTracker(tracker, window_size=None, warm_start=True)
    with torch.no_grad():
        first = streamer.set_queries(feature_maps[:, 0], query_points)
        torch.testing.assert_close(first.coords, query_points, rtol=0, atol=0)
        for t in range(1, 10):
            output = streamer.step(feature_maps[:, t % 3])
            assert torch.isfinite(output.coords).all()
    assert streamer.num_cached_frames == 10


def test_streaming_errors(tracker, feature_maps, query_points):
    with pytest.raises(ValueError, match="window_size"):
        StreamingTracker(tracker, window_size=1)
    streamer = StreamingTracker(tracker, window_size=4)
    with pytest.raises(RuntimeError, match="set_queries"):
        streamer.step(feature_maps[:, 0])
    with pytest.raises(ValueError, match="outside"):
        streamer.set_queries(feature_maps[:, 0], query_points * 10)
    with torch.no_grad():
        streamer.set_queries(feature_maps[:, 0], query_points)
    with pytest.raises(ValueError, match="does not match"):
        streamer.step(feature_maps[:, 1, :, :20])


# ---------------------------------------------------------------------------------------------- full model


@pytest.fixture(scope="module")
def track_model(fixture_config, fixture_weights):
    """The whole fixture model with the track head (needs the lead's aggregator / DPT / conversion)."""
    from conftest import config_from_fixture

    from streamcache_vggt import convert_official_checkpoint

    return convert_official_checkpoint(fixture_weights, config=config_from_fixture(fixture_config, enable_track=True))


@pytest.mark.parametrize("mode", ["vggt", "causal"])
def test_full_model_track_parity(track_model, fixture_files, mode):
    """End to end, including the causal path (whose track feature maps the fixture does not hold)."""
    inputs, expected = fixture_files["inputs"], fixture_files["expected"]
    with torch.no_grad():
        output = track_model(inputs["images"], query_points=inputs["query_points"], causal=(mode == "causal"))
    for iteration, coords in enumerate(output.track_list):
        reference = expected[f"{mode}.track_list"][iteration]
        assert max_abs(coords, reference) <= tolerance(reference), f"{mode}.track_list[{iteration}]"
    for name, mine in [("track", output.track), ("vis", output.vis), ("conf", output.track_conf)]:
        reference = expected[f"{mode}.{name}"]
        assert max_abs(mine, reference) <= tolerance(reference), f"{mode}.{name}"
