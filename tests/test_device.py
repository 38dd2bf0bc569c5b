"""What needs an accelerator: a bounded stream on the device equal to the CPU stream, bf16 / fp16 autocast,
`device_map` placement (whole model and split with the CPU), and `torch.compile` of the streaming step.

Marked ``device``: every test skips, with a reason, when no accelerator is present (`torch.accelerator`), so the
suite stays green on a CPU-only machine; ``benchmarks/accelerator_run.py`` runs this file as its ``device_tests``
stage (``pytest -m device``). ``STREAMCACHE_VGGT_TEST_DEVICE=cpu`` (or any device name) runs them on that device
instead, to check the tests themselves where no accelerator is lent (the compile test needs a non-CPU device: the
CPU's Inductor path is `tests/test_cache_performance.py`'s slow test).

The fixture model (frames 42x56, 17 tokens per frame, 4 global layers), fp32 weights, a hybrid cache of about three
frames per layer so that tokens leave the cache within the 12 frames.
"""

from __future__ import annotations

import os

import pytest
import torch
from conftest import config_from_fixture, load_tiny_model
from default_compressors import NUM_CAMERA_CACHES, NUM_GLOBAL_LAYERS, TOKENS_PER_FRAME, layer_floor, synthetic_stream

from streamcache_vggt import StreamVGGTModel
from streamcache_vggt.modeling_streamvggt import autocast_device_type

pytestmark = pytest.mark.device

FRAMES = 12
OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
# float32 on both sides, but the device sums in other orders (SDPA kernels, cuDNN convolutions): 10x the fixture
# README's 1e-4 bound, relative to max(1, max|reference|).
DEVICE_VS_CPU = 1e-3


def _accelerator() -> torch.device | None:
    forced = os.environ.get("STREAMCACHE_VGGT_TEST_DEVICE")
    if forced:
        return torch.device(forced)
    if not torch.accelerator.is_available():
        return None
    accelerator = torch.accelerator.current_accelerator()
    assert accelerator is not None
    return torch.device(accelerator.type, torch.accelerator.current_device_index())


@pytest.fixture(scope="module")
def device() -> torch.device:
    found = _accelerator()
    if found is None:
        pytest.skip("needs an accelerator (STREAMCACHE_VGGT_TEST_DEVICE=cpu runs these tests on the CPU)")
    return found


@pytest.fixture(autouse=True)
def full_float32_precision():
    """No TF32 in matrix products or convolutions while a device is compared with the CPU."""
    matmul, cudnn = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = matmul, cudnn


@pytest.fixture(scope="module")
def frames() -> list[torch.Tensor]:
    stream = synthetic_stream(FRAMES, seed=4, step=(1, 3))
    return [stream[:, t] for t in range(FRAMES)]


def bounded(**extra) -> dict:
    return dict(compressor="hybrid", budget=NUM_GLOBAL_LAYERS * (layer_floor(2) + TOKENS_PER_FRAME),
                budget_allocation="uniform", anchor_max=2, anchor_min_interval=3,
                camera_budget=NUM_CAMERA_CACHES * 5, **extra)


def run_stream(model, frames, device, **options) -> tuple[list[dict[str, torch.Tensor]], object]:
    session = model.new_session(**options)
    outputs = []
    with torch.inference_mode():
        for output in model.stream([frame.to(device) for frame in frames], session=session):
            outputs.append({name: getattr(output, name).float().cpu() for name in OUTPUTS})
    return outputs, session


def assert_close(mine, reference, tolerance: float, label: str) -> None:
    assert len(mine) == len(reference)
    for t, (a, b) in enumerate(zip(mine, reference)):
        for name in b:
            assert torch.isfinite(a[name]).all(), f"{label}: frame {t} {name} is not finite"
            bound = tolerance * max(1.0, b[name].abs().max().item())
            diff = (a[name] - b[name]).abs().max().item()
            assert diff <= bound, f"{label}: frame {t} {name} differs by {diff:.2e} > {bound:.2e}"


@pytest.fixture(scope="module")
def cpu_reference(tiny_model, frames):
    outputs, session = run_stream(tiny_model, frames, torch.device("cpu"), **bounded())
    assert session.cache.stored_tokens() != [FRAMES * TOKENS_PER_FRAME] * NUM_GLOBAL_LAYERS  # the budget was reached
    return outputs, session.cache.stored_tokens()


def test_bounded_stream_on_the_device_equals_the_cpu_stream(tiny_config, fixture_weights, frames, device,
                                                            cpu_reference):
    model = load_tiny_model(tiny_config, fixture_weights).to(device)
    outputs, session = run_stream(model, frames, device, **bounded())
    reference, stored = cpu_reference
    assert {layer.keys.device.type for layer in session.cache.layers} == {device.type}
    assert session.cache.stored_tokens() == stored
    assert_close(outputs, reference, DEVICE_VS_CPU, f"{device} vs cpu")


@pytest.mark.parametrize("dtype,tolerance", [(torch.bfloat16, 5e-2), (torch.float16, 1e-2)])
def test_autocast_keeps_fp32_heads_and_half_precision_global_keys(tiny_config, fixture_weights, frames, device,
                                                                  cpu_reference, dtype, tolerance):
    """The CLI's ``--dtype``: float32 weights, the aggregator under autocast, the heads in float32. Tolerances:
    8 (bf16) and 11 (fp16) significant bits through four blocks of a random-weight network."""
    model = load_tiny_model(tiny_config, fixture_weights).to(device)
    with torch.autocast(device_type=autocast_device_type(device), dtype=dtype):
        session = model.new_session(**bounded())
        outputs = []
        with torch.inference_mode():
            for output in model.stream([frame.to(device) for frame in frames], session=session):
                assert output.depth.dtype == output.pose_enc.dtype == torch.float32  # the heads ran in fp32
                outputs.append({name: getattr(output, name).float().cpu() for name in OUTPUTS})
    assert {layer.keys.dtype for layer in session.cache.layers} == {dtype}
    assert session.cache.camera.storage.keys.dtype == torch.float32
    assert_close(outputs, cpu_reference[0], tolerance, f"{dtype} autocast on {device} vs fp32 cpu")


def test_device_map_places_the_model_whole_or_split_with_the_cpu(tiny_model, frames, device, cpu_reference,
                                                                 tmp_path):
    tiny_model.save_pretrained(tmp_path / "model")
    target = "cpu" if device.type == "cpu" else f"{device.type}:{device.index or 0}"
    whole = StreamVGGTModel.from_pretrained(tmp_path / "model", device_map={"": target})
    assert {parameter.device for parameter in whole.parameters()} == {torch.device(target)}
    outputs, _ = run_stream(whole, frames, device, **bounded())
    assert_close(outputs, cpu_reference[0], DEVICE_VS_CPU, "device_map whole")
    # The aggregator (and so the cache) on the device, the heads on the CPU: accelerate's hooks move activations.
    split_map = {name: (target if name == "aggregator" else "cpu") for name, _ in tiny_model.named_children()}
    split = StreamVGGTModel.from_pretrained(tmp_path / "model", device_map=split_map)
    if device.type != "cpu":  # an all-CPU map dispatches nothing, so transformers records none
        assert split.hf_device_map == split_map
    assert {p.device for p in split.aggregator.parameters()} == {torch.device(target)}
    assert {p.device.type for p in split.camera_head.parameters()} == {"cpu"}
    outputs, session = run_stream(split, frames, device, **bounded())
    assert {layer.keys.device.type for layer in session.cache.layers} == {device.type}
    assert_close(outputs, cpu_reference[0], DEVICE_VS_CPU, "device_map split")


def test_compiled_streaming_step_matches_eager_on_the_device(fixture_config, fixture_weights, frames, device):
    """``stream(compile=True)`` with Inductor on the device: frame 0 eager, one graph for every later step (no graph
    break: fullgraph; no recompilation), outputs within 1e-4 of the eager stream on the same device. Without the
    point and track heads, to keep the kernel compilation short."""
    if device.type == "cpu":
        pytest.skip("the CPU's Inductor path is tests/test_cache_performance.py::test_inductor_compiled_step_...")
    from torch._dynamo.testing import CompileCounterWithBackend

    config = config_from_fixture(fixture_config, enable_point=False, enable_track=False)
    weights = {k: v for k, v in fixture_weights.items() if not k.startswith(("point_head.", "track_head."))}
    model = load_tiny_model(config, weights).to(device)
    names = ("pose_enc", "depth", "depth_conf")
    eager, _ = run_stream(model, frames, device, **bounded())
    torch._dynamo.reset()
    counter = CompileCounterWithBackend("inductor")
    session = model.new_session(compile={"backend": counter}, **bounded())
    compiled, graphs = [], []
    with torch.inference_mode():
        for output in model.stream([frame.to(device) for frame in frames], session=session):
            compiled.append({name: getattr(output, name).float().cpu() for name in names})
            graphs.append(counter.frame_count)
    assert graphs[0] == 0 and set(graphs[1:]) == {1}, graphs
    assert_close(compiled, [{name: frame[name] for name in names} for frame in eager], 1e-4, "compiled vs eager")
