"""Reduced precision (issue 32): weights cast once with the float32 modules kept, no weight cast in a step, the fused
CPU attention kernel in bf16, the cache's selection in bf16, and ``dtype="auto"`` — on the fixture model."""

from __future__ import annotations

import pytest
import torch
from conftest import load_tiny_model
from default_compressors import NUM_GLOBAL_LAYERS, TOKENS_PER_FRAME, layer_floor, synthetic_stream
from torch.profiler import ProfilerActivity, profile
from torch.utils._python_dispatch import TorchDispatchMode

from streamcache_vggt import precision
from streamcache_vggt.compress_base import Compressor
from streamcache_vggt.hub import loading
from streamcache_vggt.precision import FLOAT32_MODULES, cast_for_inference, describe_precisions, module_precisions

FRAMES = 6
CASTS = ("aten::to.dtype", "aten::to.dtype_layout", "aten::to.other", "aten::_to_copy")


@pytest.fixture(scope="module")
def frames() -> list[torch.Tensor]:
    stream = synthetic_stream(FRAMES, seed=4, step=(1, 3))
    return [stream[:, t] for t in range(FRAMES)]


@pytest.fixture
def bf16_model(tiny_config, fixture_weights):
    return cast_for_inference(load_tiny_model(tiny_config, fixture_weights), torch.bfloat16)


class OpRecorder(TorchDispatchMode):
    """Every aten op of a region, with the data pointers of its tensor inputs and their dtypes."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple[str, list[int], list[torch.dtype]]] = []
        self.copies: list[int] = []  # the inputs of casts that made a new tensor (a no-op ``.to`` returns its input)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        tensors = [arg for arg in args if isinstance(arg, torch.Tensor)]
        self.calls.append((func.name(), [t.data_ptr() for t in tensors], [t.dtype for t in tensors]))
        result = func(*args, **(kwargs or {}))
        if func.name() in CASTS and tensors and isinstance(result, torch.Tensor) and result is not tensors[0]:
            self.copies.append(tensors[0].data_ptr())
        return result


def test_cast_for_inference_keeps_the_float32_modules_bit_exact(tiny_model, bf16_model):
    # The kept modules are never cast down and back (a bf16 round trip would round their weights).
    reference = dict(tiny_model.named_parameters())
    for name, parameter in bf16_model.named_parameters():
        kept = name.split(".")[0] in FLOAT32_MODULES
        assert parameter.dtype == (torch.float32 if kept else torch.bfloat16), name
        expected = reference[name] if kept else reference[name].to(torch.bfloat16)
        assert torch.equal(parameter, expected), name
    for name, buffer in bf16_model.named_buffers():  # the normalisation statistics stay exact
        assert buffer.dtype == torch.float32 and torch.equal(buffer, dict(tiny_model.named_buffers())[name]), name
    convolution = bf16_model.depth_head.scratch.output_conv1.weight
    assert convolution.is_contiguous(memory_format=torch.channels_last)
    assert tiny_model.depth_head.scratch.output_conv1.weight.is_contiguous()  # float32 keeps NCHW
    assert module_precisions(bf16_model) == {
        "aggregator": "bfloat16", "camera_head": "float32", "point_head": "bfloat16", "depth_head": "bfloat16",
        "track_head": "float32",
    }  # fmt: skip
    assert "camera_head float32 (one token per frame" in describe_precisions(bf16_model)


def test_a_bf16_step_casts_no_weight_and_attends_through_the_fused_kernel(tiny_model, bf16_model, frames):
    """Cast weights: no parameter is read by a cast in a step (autocast, the old path, casts every one it uses), the
    outputs are float32, and every attention of the aggregator is the fused CPU kernel in bf16 (no math fallback,
    which would show as ``_softmax``)."""

    def record(model, context):
        # Each step in its own context, as `ReconstructionRun.stream` enters autocast (whose weight-cast cache lives
        # as long as its region).
        # The DINOv2 position table is resized in float32 on purpose (the reference's bicubic interpolation), then
        # cast: a computation from a weight, not a weight cast.
        parameters = {
            parameter.data_ptr() for name, parameter in model.named_parameters() if not name.endswith(".pos_embed")
        }
        stream = model.stream(frames[:3])
        with torch.inference_mode():
            with context():
                next(stream)  # the first frame allocates the cache
            with OpRecorder() as recorder, context():
                next(stream)
            # The dispatch mode sees SDPA before its backend is chosen; the profiler sees the kernel that ran.
            with profile(activities=[ProfilerActivity.CPU]) as profiler, context():
                output = next(stream)
        casts = [pointer for pointer in recorder.copies if pointer in parameters]
        return recorder.calls, casts, output, profiler.events()

    calls, casts, output, events = record(bf16_model, lambda: torch.autocast("cpu", enabled=False))
    assert casts == []
    assert output.depth.dtype == output.world_points.dtype == output.pose_enc.dtype == torch.float32
    sdpa = [call for call in calls if call[0] == "aten::scaled_dot_product_attention"]
    config = bf16_model.config
    # DINOv2 blocks + frame and global blocks in bf16, the camera trunk (float32) on its own.
    assert sum(dtypes[0] == torch.bfloat16 for _, _, dtypes in sdpa) == config.patch_embed_depth + 2 * config.depth
    assert all(dtypes[:3] == [dtypes[0]] * 3 for _, _, dtypes in sdpa)  # q, k, v in one dtype: no upcast
    fused = [event for event in events if event.name == "aten::_scaled_dot_product_flash_attention_for_cpu"]
    assert len(fused) == len(sdpa)  # every attention took the fused kernel
    assert not any(event.name in ("aten::_softmax", "aten::_safe_softmax", "aten::bmm") for event in events)

    _, autocast_casts, _, _ = record(tiny_model, lambda: torch.autocast("cpu", dtype=torch.bfloat16))
    assert len(autocast_casts) > 0  # the check can fail: autocast re-casts float32 weights every step


def test_bf16_selection_differs_from_float32_only_at_near_ties(tiny_model, bf16_model, frames, monkeypatch):
    """At the first compression (the stored tokens still the same in both runs), a token kept in one precision and
    not the other must be a near-tie: its float32 ranking within the bf16 run's ranking error of the cutoff.
    Later steps compound the swaps (other tokens stored), so they are only reported (docs/performance.md)."""
    budget = NUM_GLOBAL_LAYERS * (layer_floor(2) + TOKENS_PER_FRAME)
    rankings: list[list[tuple[torch.Tensor, int]]] = []
    original = Compressor.compress

    def recording(self, layer, ranking, layer_budget):
        if isinstance(layer.filled, int) and layer.filled > int(layer_budget):
            rankings[-1].append((ranking.detach().float().clone(), int(layer_budget)))
        return original(self, layer, ranking, layer_budget)

    monkeypatch.setattr(Compressor, "compress", recording)
    for model in (tiny_model, bf16_model):
        rankings.append([])
        with torch.inference_mode():
            for _ in model.stream(frames, compressor="evict", budget=budget, budget_allocation="uniform"):
                if rankings[-1]:
                    break  # the first compressing step done
    (full, half) = rankings
    assert len(full) == len(half) == NUM_GLOBAL_LAYERS
    for layer, ((ranking, kept), (ranking_half, kept_half)) in enumerate(zip(full, half)):
        assert kept == kept_half and ranking.shape == ranking_half.shape
        finite = torch.isfinite(ranking) & torch.isfinite(ranking_half)
        error = (ranking_half - ranking)[finite].abs().max()
        top = set(ranking[0].topk(kept).indices.tolist())
        top_half = set(ranking_half[0].topk(kept).indices.tolist())
        cutoff = ranking[0].topk(kept).values[-1]
        # A swap needs the token's ranking and the cutoff to cross: each moves by at most `error`.
        for slot in top ^ top_half:
            margin = (ranking[0, slot] - cutoff).abs()
            assert margin <= 2 * error, (
                f"layer {layer}: slot {slot} swapped {margin:.3g} from the cutoff, > 2 x {error:.3g}"
            )


def test_auto_dtype_is_bf16_only_with_fast_bf16_and_is_printed_once(monkeypatch, capsys):
    cpu = torch.device("cpu")
    for amx, avx512_bf16, expected in ((False, False, torch.float32), (False, True, torch.bfloat16),
                                       (True, False, torch.bfloat16)):  # fmt: skip
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda amx=amx: amx)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda avx=avx512_bf16: avx)
        monkeypatch.setattr(loading, "_announced", set())
        assert loading.resolve_dtype("auto", cpu) == expected
        assert loading.resolve_dtype("auto", cpu) == expected
        printed = capsys.readouterr().out
        assert printed.count("--dtype auto:") == 1 and str(expected).removeprefix("torch.") in printed
    assert precision.fast_bf16_reason(torch.device("meta")) is None
    assert loading.resolve_dtype("bfloat16", cpu) == torch.bfloat16
    with pytest.raises(ValueError, match="resolve_dtype"):
        loading.parse_dtype("auto")
