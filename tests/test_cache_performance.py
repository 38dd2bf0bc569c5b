"""The cache side of performance (issues 14 and 21): buffers that hold what is stored (eager growth, static
reservation), a sync-free streaming step, static shapes under `torch.compile`, and reduced-precision K/V under
autocast — on the fixture model.

Numbers: frames 42x56, P = 17 tokens per frame, 4 global layers of width 64 (fp32 K + V: 512 bytes per token),
16 camera caches of width 128 (1024 bytes per token), 17 bytes of metadata per stored token (`TokenMeta`).
"""

from __future__ import annotations

import collections
import math
import traceback

import pytest
import torch
from conftest import config_from_fixture, load_tiny_model
from default_compressors import (
    NUM_CAMERA_CACHES,
    NUM_GLOBAL_LAYERS,
    TOKENS_PER_FRAME,
    layer_floor,
    synthetic_stream,
)
from float_budget import FLOAT32_ACCURACY, assert_float32_accurate, camera_bounds

from streamcache_vggt.cache_token_meta import TokenMeta
from streamcache_vggt.model_blocks import Block
from streamcache_vggt.score_ranking import TokenRanker

P = TOKENS_PER_FRAME
L = NUM_GLOBAL_LAYERS
FRAMES = 12
GLOBAL_KV_BYTES = 2 * 64 * 4  # key + value of one token of one global layer, fp32
CAMERA_KV_BYTES = 2 * 128 * 4
OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


pytestmark = pytest.mark.usefixtures("single_thread")  # conftest: one intra-op thread


@pytest.fixture(scope="module")
def stream() -> torch.Tensor:
    return synthetic_stream(FRAMES, seed=4, step=(1, 3))


@pytest.fixture
def fresh_model(tiny_config, fixture_weights):
    """A private copy of the fixture model (compiled steps are cached on the model object)."""
    return load_tiny_model(tiny_config, fixture_weights)


def options(compressor: str, allocation: str = "uniform", **extra) -> dict:
    # about three frames per layer (uniform B_l = 55), two anchors, 5 entries per camera cache
    return dict(
        compressor=compressor,
        budget=L * (layer_floor(2) + P),
        budget_allocation=allocation,
        anchor_max=2,
        anchor_min_interval=3,
        camera_budget=NUM_CAMERA_CACHES * 5,
        **extra,
    )


def largest_dynamic_share(budget: int, floor: int, beta: float = 0.5, temperature: float = 0.5) -> int:
    """``floor + floor(spare * w_max)`` with ``w_max = 1 / (1 + (L - 1) exp(-max(beta, 1 - beta) / T))`` (+1)."""
    spare = budget - L * floor
    share = 1.0 / (1.0 + (L - 1) * math.exp(-max(beta, 1 - beta) / temperature))
    return floor + math.floor(spare * share) + 1


# ------------------------------------------------------------------------------------------------------------------
# 1. buffer sizes: exact numbers for every compressor x allocation x eager / static (compiled)
# ------------------------------------------------------------------------------------------------------------------


def _capacity_records(model, stream, static: bool = False, **opts) -> list[tuple]:
    """Per frame: (global capacities, camera capacity, bytes, stored tokens, budgets, buffer addresses)."""
    session = model.new_session(**opts)
    session.cache.static_shapes = static  # what compile=True selects, here without compiling
    seen = []
    for output in model.stream([stream[:, t] for t in range(FRAMES)], session=session):
        cache = output.cache
        own = [cache.camera.storage] + ([] if cache.pool is not None else cache.layers)
        buffers = [(layer.keys.data_ptr(), layer.values.data_ptr(), layer.meta.frame.data_ptr()) for layer in own]
        if cache.pool is not None:  # eager: the global layers' shared pool (its segments move, the buffers do not)
            buffers.append((cache.pool.keys.data_ptr(), cache.pool.values.data_ptr(), cache.pool.meta.frame.data_ptr()))
        budgets = [s.budget for s in cache.last_stats]
        seen.append((cache.capacity_tokens(), cache.camera.storage.capacity, cache.memory_bytes(),
                     cache.stored_tokens(), budgets, buffers))
    assert cache.stored_tokens() != [FRAMES * P] * L  # not vacuous: the budget was reached
    return seen


def _exact_bytes(capacities: list[int], camera_capacity: int) -> int:
    """Keys, values and metadata of every slot (global layers, then the camera caches)."""
    meta = TokenMeta.bytes_per_slot()
    return sum(capacities) * (GLOBAL_KV_BYTES + meta) + NUM_CAMERA_CACHES * camera_capacity * (CAMERA_KV_BYTES + meta)


@pytest.mark.parametrize("allocation", ["uniform", "dynamic"])
@pytest.mark.parametrize("compressor", ["evict", "merge", "hybrid"])
def test_static_buffers_are_allocated_once_at_their_final_capacity(tiny_model, stream, compressor, allocation):
    """Compiled mode (static shapes): every buffer is allocated on the first frame at its largest size and never
    changes, since no shape may depend on the frame index."""
    opts = options(compressor, allocation)
    seen = _capacity_records(tiny_model, stream, static=True, **opts)
    frozen = [(capacities, camera, memory, buffers) for capacities, camera, memory, _, _, buffers in seen]
    assert all(record == frozen[0] for record in frozen), "a buffer changed after the first frame"
    if allocation == "uniform":
        expected_layer = opts["budget"] // L + P  # its budget plus one step of tokens: 72
    else:
        expected_layer = largest_dynamic_share(opts["budget"], layer_floor(2)) + P  # the largest possible share
    assert expected_layer == {"uniform": 72, "dynamic": 88}[allocation]
    capacities, camera_capacity, memory, _ = frozen[0]
    assert capacities == [expected_layer] * L and camera_capacity == 6  # 5 entries per camera cache + one step
    assert memory == _exact_bytes(capacities, camera_capacity)


@pytest.mark.parametrize("compressor", ["evict", "merge", "hybrid"])
def test_eager_uniform_pool_grows_to_exactly_budget_plus_one_step(tiny_model, stream, compressor):
    """Eager mode reserves what is used, in one pool for the global layers (issue 21): on the first frame each
    layer gets growth room for 17 + 1 + 17 = 35 tokens (`grown_capacity`) and the pool one flowing frame more,
    4 x 35 + 17 = 157 slots; on the third frame the layers would outgrow it and it is repacked to its cap,
    budget + P = 220 + 17 = 237 slots (uniform budgets move nothing: no slack) — one frame of room for all layers,
    not one per layer (220 + 4 x 17 = 288 with buffers of their own). Camera caches 1 + 16 capped at 5 + 1 = 6."""
    opts = options(compressor, "uniform")
    seen = _capacity_records(tiny_model, stream, **opts)
    assert [sum(capacities) for capacities, *_ in seen] == [157] * 2 + [237] * (FRAMES - 2)
    assert {camera for _, camera, *_ in seen} == {6}
    for capacities, camera, memory, stored, *_ in seen:
        assert memory == _exact_bytes(capacities, camera)
        assert all(tokens <= slots for tokens, slots in zip(stored, capacities))
    assert sum(seen[-1][0]) == opts["budget"] + P
    # two allocations of the pool (frames 1 and 3), never again: the addresses stay from frame 3 on
    assert len({tuple(buffers) for *_, buffers in seen[2:]}) == 1


@pytest.mark.parametrize("compressor", ["evict", "merge", "hybrid"])
def test_eager_dynamic_pool_holds_budget_plus_one_step_plus_slack(tiny_model, stream, compressor):
    """Eager mode, dynamic budgets: the flowing frame carries a slack for budgets that move between layers (a layer
    whose budget rose takes it), (stored + P) // 40 slots at a repack, at most (budget + P) // 40 = 5. The pool holds
    4 x 35 + 17 = 157 slots on the first frame (nothing stored: no slack) and is repacked on the third, when layer
    1 outgrows its room (layers hold 51, 34, 34, 34 tokens): 153 stored + growth room up to each budget
    (4 + 3 x 21) + the flowing frame 17 + (153 + 17) // 40 = 4 = 241 slots, below the cap budget + P + 5 = 242 —
    within issue 21's bound of 1.05 x (budget + L * P) = 302 at every step, and not the largest share the softmax
    could give each layer (88 slots each, 352 in all here)."""
    opts = options(compressor, "dynamic")
    seen = _capacity_records(tiny_model, stream, **opts)
    assert [sum(capacities) for capacities, *_ in seen] == [157] * 2 + [241] * (FRAMES - 2)
    total = opts["budget"] + L * P
    for frame, (capacities, camera, memory, stored, budgets, _) in enumerate(seen):
        assert memory == _exact_bytes(capacities, camera) and camera == 6
        assert all(tokens <= capacity for tokens, capacity in zip(stored, capacities)), frame
        assert sum(capacities) <= total + total // 20 == 302, (frame, capacities, budgets)
    assert len({tuple(budgets) for *_, budgets, _ in seen}) > 2  # not vacuous: the budgets moved


def test_exact_capacities_by_hand(tiny_model, stream):
    """B_l = 55 per layer plus one 17-token frame for all of them: a pool of 4 x 55 + 17 = 237 slots once three
    frames arrived (each layer's share is its 55 tokens plus the free room after it: the flowing frame sits after
    one of them), and 5 + 1 entries per camera cache from the first frame on."""
    output = None
    for output in tiny_model.stream([stream[:, t] for t in range(FRAMES)], **options("hybrid")):
        pass
    assert output is not None
    cache = output.cache
    assert cache.pool is not None and cache.pool.capacity == sum(cache.capacity_tokens()) == 4 * 55 + P
    assert sorted(cache.capacity_tokens()) == [55, 55, 55, 55 + P] and cache.stored_tokens() == [55] * L
    assert cache.camera.storage.capacity == 6


def test_unbounded_cache_grows_within_10_percent_of_its_tokens(tiny_model, stream):
    """``compressor="none"``: a full buffer grows to needed + needed // 10 + P (17 -> 35, 51 -> 73, 85 -> 110, ...),
    so the K/V bytes stay within 1.10 x the stored tokens' plus one frame, with a copy every few frames only."""
    capacities, camera = [], []
    frames = [stream[:, t % FRAMES] for t in range(30)]
    for output in tiny_model.stream(frames, compressor="none"):
        cache = output.cache
        capacities.append(cache.capacity_tokens()[0])
        camera.append(cache.camera.storage.capacity)
        stored = len(capacities) * P
        assert cache.stored_tokens() == [stored] * L
        assert capacities[-1] <= 1.10 * stored + P
    assert capacities[:6] == [35, 35, 73, 73, 110, 110]
    # 30 frames: 11 allocations of each global layer (the first + 10 growth steps, every 2-4 frames), not 30
    assert len(set(capacities)) == 11 and cache.layers[0].reallocations == 10
    assert capacities[-4:] == [465, 540, 540, 540]  # frame 28 needs 476: 476 + 47 + 17
    # camera caches: one entry per frame, grown by at least 16 entries (1 + 16 = 17, then 18 + 1 + 16 = 35)
    assert camera[:18] == [17] * 17 + [35]


def test_reset_sizes_the_next_stream_for_its_own_frames(tiny_model, stream):
    session = tiny_model.new_session(**options("evict"))
    with torch.no_grad():
        tiny_model(stream[:, :1], session=session)
        first = [layer.reserve_tokens for layer in session.cache.layers]
        session.reset()
        tiny_model(stream[:, :2], session=session)  # a step of two frames: one more frame of room
    assert [layer.reserve_tokens for layer in session.cache.layers] == [c + P for c in first] == [55 + 2 * P] * L
    # the first pool of a two-frame step: growth room min(B_l = 55, 34 + 3 + 34) per layer, plus the flowing step
    assert session.cache.pool.capacity == sum(session.cache.capacity_tokens()) == 4 * 55 + 2 * P


# ------------------------------------------------------------------------------------------------------------------
# 2. no work that is not needed: no host conversions on the streaming path; `none` computes no scores
# ------------------------------------------------------------------------------------------------------------------

CONVERSIONS = ("item", "tolist", "cpu", "numpy", "__bool__", "__int__", "__float__", "__index__")
# Listed exceptions (issue 14): (method, calling function) -> reason.
ALLOWED = {
    ("tolist", "check_pixel_values"): "a frame with NaN/Inf or values outside [0, 1] must be rejected before the cache "
    "changes: one read of its (min, max) per step, before the network runs",
}
DYNAMIC_ALLOWED = {
    ("tolist", "budgets"): "the dynamic split is read once per step to give the layers Python budgets (eager)",
}


class ConversionCounter:
    """Counts tensor-to-host conversions by (method, calling function) while active (patched on `torch.Tensor`)."""

    def __init__(self, monkeypatch):
        self.active = False
        self.sites: collections.Counter = collections.Counter()
        for name in CONVERSIONS:
            monkeypatch.setattr(torch.Tensor, name, self._wrap(name, getattr(torch.Tensor, name)))

    def _wrap(self, name, original):
        def counted(tensor, *args, **kwargs):
            if self.active:
                caller = traceback.extract_stack(limit=2)[0]
                self.sites[(name, caller.name)] += 1
            return original(tensor, *args, **kwargs)

        return counted


@pytest.mark.parametrize(
    "compressor,allocation",
    [("none", "uniform"), ("evict", "uniform"), ("merge", "uniform"), ("hybrid", "uniform"), ("hybrid", "dynamic")],
)
def test_streamed_steps_make_no_host_conversions(tiny_model, stream, monkeypatch, compressor, allocation):
    counter = ConversionCounter(monkeypatch)
    steps = tiny_model.stream([stream[:, t] for t in range(8)], **options(compressor, allocation))
    next(steps)  # the first frame configures and allocates the cache
    counter.active = True
    for _ in steps:  # streamed steps after the first: forward, compression, anchors, camera caches
        pass
    counter.active = False
    allowed = {**ALLOWED, **(DYNAMIC_ALLOWED if allocation == "dynamic" else {})}
    unexpected = {site: count for site, count in counter.sites.items() if site not in allowed}
    assert unexpected == {}, f"host conversions on the streaming path: {unexpected}"
    assert counter.sites[("tolist", "check_pixel_values")] == 7  # one per step, the listed exception
    if allocation == "dynamic":
        assert 0 < counter.sites[("tolist", "budgets")] <= 7  # at most once per step


def test_none_computes_no_scores(tiny_model, stream, monkeypatch):
    calls = collections.Counter()
    original_forward = Block.forward

    def forward(block, *args, return_ffn_score=False, **kwargs):
        calls["scored blocks" if return_ffn_score else "unscored blocks"] += 1
        return original_forward(block, *args, return_ffn_score=return_ffn_score, **kwargs)

    monkeypatch.setattr(Block, "forward", forward)
    for name in ("new_token_scores", "rank"):
        original = getattr(TokenRanker, name)
        monkeypatch.setattr(TokenRanker, name, lambda self, *a, _o=original, _n=name, **k: calls.update([_n]) or
                            _o(self, *a, **k))
    for output in tiny_model.stream([stream[:, t] for t in range(3)], compressor="none"):
        pass
    assert calls["scored blocks"] == 0 and calls["new_token_scores"] == 0 and calls["rank"] == 0
    assert all(bool((layer.meta.mass[:, : layer.length] == 1.0).all()) for layer in output.cache.layers)
    calls.clear()
    for output in tiny_model.stream([stream[:, t] for t in range(3)], **options("evict")):
        pass
    assert calls["scored blocks"] == 3 * L and calls["new_token_scores"] == 3 * L  # a bounded cache does score


# ------------------------------------------------------------------------------------------------------------------
# 3. static shapes and torch.compile
# ------------------------------------------------------------------------------------------------------------------


def _run(model, frames, names=OUTPUTS, **kwargs) -> tuple[list[dict[str, torch.Tensor]], object]:
    outputs, session = [], model.new_session(**kwargs)
    for output in model.stream([frames[:, t] for t in range(frames.shape[1])], session=session):
        outputs.append({name: getattr(output, name).clone() for name in names})
    return outputs, session


def _identities(layer) -> list[list[tuple[int, int]]]:
    stored = layer.length
    frames, tokens = layer.meta.frame[:, :stored].tolist(), layer.meta.token[:, :stored].tolist()
    return [sorted(zip(f, t)) for f, t in zip(frames, tokens)]


def _assert_close(mine: list[dict], reference: list[dict], tolerance: float, label: str) -> None:
    assert len(mine) == len(reference)
    for t, (a, b) in enumerate(zip(mine, reference)):
        for name in b:
            bound = tolerance * max(1.0, b[name].abs().max().item())
            diff = (a[name] - b[name]).abs().max().item()
            assert diff <= bound, f"{label}: frame {t} {name} differs by {diff:.2e} > {bound:.2e}"


@pytest.mark.parametrize("allocation", ["uniform", "dynamic"])
def test_static_shapes_keep_the_stream_and_the_triage(tiny_model, stream, allocation):
    """Fixed-capacity buffers with a validity mask attend to the same tokens as the exact prefix: the outputs agree
    to float rounding and the same tokens are kept."""
    def counts(cache) -> list[tuple]:
        # not the bytes: static shapes reserve the largest size at once, eager buffers grow (issue 21)
        return [(s.retained, s.merged, s.evicted, s.stored, s.budget) for s in cache.last_stats]

    prefix, prefix_stats = [], []
    prefix_session = tiny_model.new_session(**options("hybrid", allocation))
    for output in tiny_model.stream([stream[:, t] for t in range(FRAMES)], session=prefix_session):
        prefix.append({name: getattr(output, name).clone() for name in OUTPUTS})
        prefix_stats.append(counts(output.cache))
    session = tiny_model.new_session(**options("hybrid", allocation))
    session.cache.static_shapes = True  # what compile=True selects, here without compiling
    static, static_session = [], session
    for t, output in enumerate(tiny_model.stream([stream[:, t] for t in range(FRAMES)], session=session)):
        static.append({name: getattr(output, name).clone() for name in OUTPUTS})
        assert output.cache.layers[0].count is not None  # the stored count lives on the device
        assert counts(output.cache) == prefix_stats[t], f"frame {t}: the statistics differ"
    assert sum(s[1] + s[2] for frame in prefix_stats for s in frame) > 0  # tokens did leave
    _assert_close(static, prefix, 1e-5, "static shapes vs prefix")
    for a, b in zip(static_session.cache.layers, prefix_session.cache.layers):
        assert _identities(a) == _identities(b)
    assert static_session.cache.stored_tokens() == prefix_session.cache.stored_tokens()


# Which backend the compile tests use. Graph breaks, recompilations and the static-shape cache are Dynamo's and ours,
# not the backend's, so most tests capture with "eager" (Dynamo only: half the time of "aot_eager" on this model);
# one parametrisation keeps "aot_eager" (AOTAutograd's functionalisation of the in-place cache writes), and the
# inductor test covers that and the generated kernels.
CAPTURE = "eager"


def _compile_counter(backend: str):
    from torch._dynamo.testing import CompileCounterWithBackend

    torch._dynamo.reset()
    return CompileCounterWithBackend(backend)


@pytest.mark.slow
@pytest.mark.parametrize(
    "compressor,allocation,backend", [("hybrid", "uniform", "aot_eager"), ("merge", "dynamic", CAPTURE)]
)
def test_compiled_step_has_no_graph_breaks_and_no_recompilation(fresh_model, stream, compressor, allocation, backend):
    """``fullgraph=True`` makes any graph break an error; one graph serves every step after the first."""
    counter = _compile_counter(backend)
    reference, _ = _run(fresh_model, stream, **options(compressor, allocation))
    graphs: list[int] = []
    session = fresh_model.new_session(compile={"backend": counter}, **options(compressor, allocation))
    compiled = []
    for output in fresh_model.stream([stream[:, t] for t in range(FRAMES)], session=session):
        compiled.append({name: getattr(output, name).clone() for name in OUTPUTS})
        graphs.append(counter.frame_count)
    assert graphs[0] == 0 and set(graphs[1:]) == {1}, graphs  # frame 0 eager; one compilation, no recompiles
    assert session.cache.static_shapes
    _assert_close(compiled, reference, 1e-5, f"compiled ({compressor}, {allocation}) vs eager")


@pytest.mark.slow
def test_inductor_compiled_step_matches_eager_within_1e_5(fixture_config, fixture_weights, stream):
    """The default backend (inductor, C++ kernels on the CPU) on the aggregator, its caches and the camera head: the
    part the cache is in. The C++ compilation costs about 1.5 s of a 2-core CPU per kernel, so the DPT heads stay
    out (Dynamo captures them in the other compile tests, the device tests compile them on an accelerator) and the
    kernels are scalar: 130 kernels, about 3 minutes here; with the depth head and vectorised kernels, 5."""
    import torch._inductor.config as inductor_config

    config = config_from_fixture(fixture_config, enable_depth=False, enable_point=False, enable_track=False)
    heads = ("depth_head.", "point_head.", "track_head.")
    model = load_tiny_model(config, {k: v for k, v in fixture_weights.items() if not k.startswith(heads)})
    counter = _compile_counter("inductor")
    frames, names = stream[:, :5], ("pose_enc",)
    reference, _ = _run(model, frames, names, **options("hybrid"))
    with inductor_config.patch({"cpp.vec_isa_ok": False}):
        compiled, _ = _run(model, frames, names, compile={"backend": counter}, **options("hybrid"))
    assert counter.frame_count == 1
    _assert_close(compiled, reference, 1e-5, "inductor vs eager")


def test_compile_needs_a_session_created_with_it(tiny_model, stream):
    session = tiny_model.new_session(**options("evict"))
    with pytest.raises(ValueError, match="compile"):
        next(tiny_model.stream([stream[:, 0]], session=session, compile=True))


def test_compile_refuses_an_unbounded_cache(tiny_model, stream):
    """An unbounded cache grows every frame: every step would compile again (said, not silently slow)."""
    with pytest.raises(ValueError, match="compile=True needs a bounded cache.*'none'"):
        next(tiny_model.stream([stream[:, 0]], compressor="none", compile=True))


@pytest.mark.slow
def test_a_resumed_session_continues_compiled(fresh_model, stream, tmp_path):
    """``model.load_session(..., compile=...)``: the restored cache switches to static shapes (same tokens; the
    eager pool becomes one buffer per layer at its static reservation, the largest budget + one step) and the
    remaining steps run as one compiled graph, matching the uninterrupted eager stream."""
    frames = [stream[:, t] for t in range(FRAMES)]
    reference, _ = _run(fresh_model, stream, **options("hybrid"))
    session = fresh_model.new_session(**options("hybrid"))
    for _ in fresh_model.stream(frames[:5], session=session):
        pass
    reservations = [layer.reserve_tokens for layer in session.cache.layers]
    session.save(tmp_path / "session.safetensors")
    counter = _compile_counter(CAPTURE)
    resumed = fresh_model.load_session(tmp_path / "session.safetensors", compile={"backend": counter})
    assert resumed.compile and resumed.cache.static_shapes and resumed.cache.pool is None
    assert resumed.cache.capacity_tokens() == reservations == [55 + P] * L
    assert resumed.cache.stored_tokens() == session.cache.stored_tokens()
    continued = []
    for output in fresh_model.stream(frames[5:], session=resumed):
        continued.append({name: getattr(output, name).clone() for name in OUTPUTS})
    assert counter.frame_count == 1
    _assert_close(continued, reference[5:], 1e-5, "resumed compiled vs uninterrupted eager")


@pytest.mark.slow
def test_pipeline_compile_gives_the_eager_results(fresh_model, tiny_config, fixture_weights, stream):
    """Eager and compiled (static shapes) are each float32-accurate: within the float32 budget of a float64 run of the
    same pipeline (`float_budget`: the derivation, and why a bound relative to the focal length alone failed on
    AVX-512 kernels). Within it of the exact result, the two are within twice it of each other on any CPU."""
    from streamcache_vggt import StreamingReconstructionPipeline

    names = ("depth", "depth_conf", "world_points", "extrinsics", "intrinsics", "pose_enc")

    def streamed(model, dtype, **extra) -> list[dict]:
        pipe = StreamingReconstructionPipeline(model=model, device=torch.device("cpu"))
        frames = [stream[0, t].to(dtype) for t in range(6)]
        results = list(pipe(frames, return_tensors="pt", **options("hybrid"), **extra))
        return [{name: result[name] for name in names} for result in results], pipe

    eager, _ = streamed(fresh_model, torch.float32)
    counter = _compile_counter(CAPTURE)
    compiled, pipe = streamed(fresh_model, torch.float32, compile={"backend": counter})
    assert counter.frame_count == 1 and pipe.session.compile and pipe.session.cache.static_shapes
    # the model runs in float64; the pipeline hands its results out as float32 (a rounding of u = 6e-8, relative)
    exact, exact_pipe = streamed(load_tiny_model(tiny_config, fixture_weights).double(), torch.float64)
    assert exact_pipe.model.dtype == torch.float64 and exact_pipe.session.cache.layers[0].keys.dtype == torch.float64
    image_size = tuple(stream.shape[-2:])
    assert_float32_accurate(eager, exact, image_size, "pipeline eager vs float64")
    assert_float32_accurate(compiled, exact, image_size, "pipeline compiled vs float64")


def test_the_camera_budget_follows_the_field_of_view():
    """The propagated bound of `float_budget`: a narrow field of view amplifies the focal length's relative error by
    1/sin(fov), a wide one does not; constant entries get only the conversion's rounding."""
    width = height = 56
    narrow, wide = torch.zeros(9, dtype=torch.float64), torch.zeros(9, dtype=torch.float64)
    narrow[6] = wide[6] = 1.0  # identity rotation
    narrow[7:] = 0.2
    wide[7:] = math.pi / 2
    for encoding in (narrow, wide):
        bounds = camera_bounds(encoding, (height, width))
        focal = (width / 2) / math.tan(encoding[8].item() / 2)
        delta = FLOAT32_ACCURACY * max(1.0, encoding.abs().max().item())  # the encoding's budget
        expected = focal * delta / math.sin(encoding[8].item())  # df = f dfov / sin(fov)
        assert bounds["intrinsics"][0, 0].item() == pytest.approx(expected + 16 * 2.0**-24 * focal, rel=1e-9)
        assert bounds["intrinsics"][0, 2].item() == pytest.approx(16 * 2.0**-24 * width / 2, rel=1e-12)
    assert camera_bounds(narrow, (height, width))["intrinsics"][0, 0] / (width / 2 / math.tan(0.1)) > 4.9e-5


# ------------------------------------------------------------------------------------------------------------------
# 4. reduced precision that reduces memory
# ------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("compressor", ["none", "hybrid"])
def test_bf16_autocast_stores_global_keys_and_values_in_half_the_bytes(tiny_model, stream, compressor):
    frames = [stream[:, t] for t in range(4)]
    opts = options(compressor) if compressor != "none" else {"compressor": "none"}
    for output in tiny_model.stream(frames, **opts):
        fp32 = output.cache
    with torch.autocast("cpu", dtype=torch.bfloat16):
        for output in tiny_model.stream(frames, **opts):
            assert torch.isfinite(output.depth).all() and output.depth.dtype == torch.float32  # heads stay fp32
    bf16 = output.cache
    for half, full in zip(bf16.layers, fp32.layers):
        assert half.keys.dtype == half.values.dtype == torch.bfloat16 and full.keys.dtype == torch.float32
        assert half.capacity == full.capacity
        kv = lambda layer: layer.keys.numel() * layer.keys.element_size() + layer.values.numel() * (  # noqa: E731
            layer.values.element_size()
        )
        assert 2 * kv(half) == kv(full)
        assert half.memory_bytes() == kv(full) // 2 + half.meta.nbytes()
    # the camera head runs in fp32 with autocast off: its caches stay fp32
    assert bf16.camera.storage.keys.dtype == torch.float32
    assert bf16.camera.memory_bytes() == fp32.camera.memory_bytes()


def test_pipeline_under_autocast_stores_bf16_global_keys_and_fp32_camera_keys(tiny_model, stream):
    """What the CLI's ``--dtype bfloat16`` does: float32 weights, the pipeline streamed under autocast."""
    from streamcache_vggt import StreamingReconstructionPipeline

    pipe = StreamingReconstructionPipeline(model=tiny_model, device=torch.device("cpu"))
    frames = [stream[0, t] for t in range(4)]
    full = list(pipe(frames, return_tensors="pt", **options("hybrid")))
    fp32_bytes = pipe.session.cache.memory_bytes()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        half = list(pipe(frames, return_tensors="pt", **options("hybrid")))
    cache = pipe.session.cache
    assert {layer.keys.dtype for layer in cache.layers} == {torch.bfloat16}
    assert cache.camera.storage.keys.dtype == torch.float32
    assert all(result["depth"].dtype == torch.float32 for result in half) and len(half) == len(full)
    slots = sum(cache.capacity_tokens())
    assert fp32_bytes - cache.memory_bytes() == slots * GLOBAL_KV_BYTES // 2  # the global K/V bytes halve


def test_compile_with_dynamic_allocation_warns_that_uniform_is_the_tight_step(tiny_model, caplog):
    with caplog.at_level("WARNING", logger="streamcache_vggt.stream_session"):
        tiny_model.new_session(compile=True, **options("hybrid", "uniform"))
        assert caplog.records == []
        tiny_model.new_session(compile=True, **options("hybrid", "dynamic"))
    assert len(caplog.records) == 1 and "budget_allocation='uniform'" in caplog.records[0].getMessage()
