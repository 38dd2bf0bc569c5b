"""Streaming throughput: frames/s, per-frame latency percentiles, peak memory and cache bytes of `model.stream`.

A model of a named size with random weights (``tiny``: the parity-fixture layout; ``mid``: width 384, 8 + 8 blocks;
``vggt-1b``: the VGGT-1B layout without the track head) is built on the meta device and materialised once on the
target device, then streams a synthetic moving texture. Every variant (``--modes`` eager / static / compiled x
``--compressors``) streams the same frames in lockstep (frame i of every variant in turn), so that machine load hits
them alike; "static" runs the static-shape cache of ``compile=True`` eagerly, which separates what static shapes cost
from what the compiler gains. Percentiles and frames/s are over the frames after ``--warmup``; "frame 10" is the
median of frames 6-10.

Timing: the wall clock on the CPU, plus the process CPU time of each step (it leaves out the time spent waiting for a
core, so it is the steadier number on a shared machine); on an accelerator, device events (CUDA events on CUDA,
`torch.Event` on the others; a synchronised wall clock where a backend has no timing events). Memory: the process's
peak RSS (shared by the variants of one run; run one variant for its own peak) and, on an accelerator, the peak
allocated device memory during each variant's steps (`torch.accelerator.max_memory_allocated`, i.e.
`torch.cuda.max_memory_allocated` on CUDA). ``--dtype bfloat16`` / ``float16`` runs the model like the CLI does:
the weights cast once to that dtype (`precision.cast_for_inference`: `precision.FLOAT32_MODULES` stay float32, the
chosen precision of each module is printed), no autocast; a ``--compare-src`` checkout without `precision.py` runs
as before (float32 weights, the aggregator under autocast).

Roofline (`roofline.py`): the device's GEMM rate in the run's dtype (``F.linear`` of the aggregator's MLP shape,
the fastest call, before and after the stream, the higher kept), each variant's FLOPs (after the timing, the first
step of a fresh stream with its options, counted with `FlopCounterMode`, the CPU's fused attention by formula; a
timed step adds the keys each global layer stored before it), and the achieved FLOP/s over the measured frames with
its fraction of the GEMM rate, by the wall clock and per CPU-second.

"compiled" uses ``model.stream(..., compile=True)`` where `stream` has that option, and otherwise wraps the model's
``forward`` in `torch.compile` here (said in the output); frame compilations, graphs, graph breaks and hits of
Dynamo's recompile limit are counted.

Writes ``throughput_<size>.md`` (the table), ``throughput_<size>.png`` (latency over the stream) and
``throughput_<size>.json`` (every per-frame number) to ``--out-dir``. ``--compare-src DIR`` adds, in the same
lockstep run, the eager variants of another checkout's package (``DIR/streamcache_vggt``, e.g. an older commit
exported with ``git archive``), imported under another name and given the same weights, and prints the frame-10
latency of both ("before" = that checkout, "after" = this one).

    python benchmarks/throughput.py --size tiny --frames 100
    python benchmarks/throughput.py --size vggt-1b --frames 3 --warmup 1 --modes eager --compressors hybrid
    python benchmarks/throughput.py --size vggt-1b --device cuda --dtype bfloat16 --budget 200000 --frames 300

``--time-budget SECONDS`` stops the stream early (all variants after the same frame) and reports the frames done, so
a run with a hard time limit (benchmarks/accelerator_run.py) still writes its table.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import importlib.util
import inspect
import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
import roofline  # noqa: E402  # the sibling benchmark module

# Architectures by name; everything not listed keeps the StreamVGGTConfig default (VGGT-1B).
SIZES: dict[str, dict] = {
    "tiny": dict(
        img_size=56,
        embed_dim=64,
        depth=4,
        num_heads=2,
        patch_embed_depth=2,
        patch_embed_num_heads=2,
        patch_embed_img_size=56,
        camera_num_heads=2,
        dpt_features=16,
        dpt_out_channels=[8, 16, 32, 32],
        dpt_intermediate_layer_idx=[0, 1, 2, 3],
    ),
    "mid": dict(
        embed_dim=384,
        depth=8,
        num_heads=6,
        patch_embed_depth=8,
        patch_embed_num_heads=6,
        camera_num_heads=6,
        dpt_features=128,
        dpt_out_channels=[96, 192, 384, 384],
        dpt_intermediate_layer_idx=[1, 3, 5, 7],
    ),
    "vggt-1b": {},
}
DEFAULT_RESOLUTION = {"tiny": (140, 112), "mid": (252, 196), "vggt-1b": (518, 392)}  # width x height
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
FRAME_10_WINDOW = (6, 10)  # frames (1-based, inclusive) whose median is "frame 10"


# --- model, frames, devices ----------------------------------------------------------------------------------------


def build_model(size: str, device: torch.device, seed: int, package=None, weights: dict | None = None):
    """A random-weight model of ``size``: built on the meta device, materialised once on ``device``, initialised
    (seeded), then given ``weights`` (a state dict) if any. ``package`` is `streamcache_vggt` or another copy."""
    if package is None:
        import streamcache_vggt as package

    config = package.StreamVGGTConfig(**SIZES[size], enable_track=False, causal=True)
    with torch.device("meta"):
        model = package.StreamVGGTModel(config)
    model.to_empty(device=device)
    torch.manual_seed(seed)
    with torch.no_grad():
        model.init_weights()  # also fills the non-persistent buffers (image normalisation)
        if weights is not None:
            model.load_state_dict(weights, strict=True)
    # Inference only; and FlopCounterMode's module tracker hooks the inputs that require grad, which an
    # inference-mode forward cannot give it.
    return model.eval().requires_grad_(False)


def import_package_copy(src: str, alias: str = "streamcache_vggt_before"):
    """Import ``src/streamcache_vggt`` under ``alias`` (its modules import each other relatively), beside this one."""
    package_dir = Path(src) / "streamcache_vggt"
    spec = importlib.util.spec_from_file_location(
        alias, package_dir / "__init__.py", submodule_search_locations=[str(package_dir)]
    )
    if spec is None or spec.loader is None:
        raise ValueError(f"cannot import {package_dir}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[alias] = module
    spec.loader.exec_module(module)
    return module


def moving_texture(num_frames: int, height: int, width: int, seed: int = 0) -> Iterator[torch.Tensor]:
    """Frames ``[1, 3, H, W]`` in [0, 1]: crops of a smooth random canvas sliding along a slow Lissajous path."""
    generator = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, max(1, 3 * height // 8), max(1, 3 * width // 8), generator=generator)
    canvas = F.interpolate(coarse, size=(3 * height, 3 * width), mode="bicubic", align_corners=False).clamp(0, 1)
    for index in range(num_frames):
        phase = index * 2.0 / max(height, width)
        top = int((1 + math.sin(phase * 1.3)) * height)
        left = int((1 + math.cos(phase)) * width)
        yield canvas[:, :, top : top + height, left : left + width].contiguous()


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        accelerator = torch.accelerator.current_accelerator() if torch.accelerator.is_available() else None
        return torch.device(accelerator.type if accelerator is not None else "cpu")
    return torch.device(name)


def synchronize(device: torch.device) -> None:
    if device.type != "cpu":
        torch.accelerator.synchronize(device)


class StepTimer:
    """Milliseconds of one call: device timing events on an accelerator, the wall clock on the CPU."""

    def __init__(self, device: torch.device):
        self.device = device
        self.uses_events = False
        if device.type != "cpu":
            try:
                torch.Event(device=device, enable_timing=True)
                self.uses_events = True
            except (RuntimeError, TypeError, ValueError):  # a backend without timing events
                self.uses_events = False

    def __call__(self, step: Callable[[], object]) -> tuple[object, float, float]:
        """``(result, elapsed ms, process CPU ms)``; the CPU time (all threads of this process) does not count the
        time spent waiting for a core, so on a shared machine it is the steadier measure of the work done."""
        cpu_begin = time.process_time()
        if self.uses_events:
            start = torch.Event(device=self.device, enable_timing=True)
            end = torch.Event(device=self.device, enable_timing=True)
            start.record()
            result = step()
            end.record()
            end.synchronize()
            return result, start.elapsed_time(end), 1000 * (time.process_time() - cpu_begin)
        synchronize(self.device)
        begin = time.perf_counter()
        result = step()
        synchronize(self.device)
        return result, 1000 * (time.perf_counter() - begin), 1000 * (time.process_time() - cpu_begin)


def process_peak_rss_bytes() -> int | None:
    try:
        import resource
    except ImportError:  # not on Unix
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024  # bytes on macOS, KiB on Linux


def reset_device_peak(device: torch.device) -> bool:
    if device.type == "cpu":
        return False
    try:
        torch.accelerator.reset_peak_memory_stats(device)
        return True
    except (RuntimeError, AttributeError, TypeError):
        return False


def device_peak_bytes(device: torch.device) -> int | None:
    try:
        return int(torch.accelerator.max_memory_allocated(device))
    except (RuntimeError, AttributeError, TypeError):
        return None


# --- variants ------------------------------------------------------------------------------------------------------


def stream_has_compile_option(model) -> bool:
    return "compile" in inspect.signature(type(model).stream).parameters


def compiled_twin(model, mode: str):
    """A shallow copy sharing every submodule and weight with ``model``, whose ``forward`` is `torch.compile`-d."""
    twin = copy.copy(model)
    twin.forward = torch.compile(type(model).forward.__get__(twin), mode=mode)
    return twin


@dataclass
class Variant:
    mode: str  # "eager" or "compiled"
    compressor: str
    checkout: str = ""  # "before" / "after" with --compare-src
    latencies_ms: list[float] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)
    cache_bytes: list[int] = field(default_factory=list)
    stored_tokens: list[int] = field(default_factory=list)
    flops: list[int] = field(default_factory=list)
    stored_before: list[int] = field(default_factory=list)  # tokens the global layers stored before each step
    device_peak: int | None = None

    @property
    def name(self) -> str:
        prefix = f"{self.checkout}: " if self.checkout else ""
        return f"{prefix}{self.mode} / {self.compressor}"


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    position = (len(ordered) - 1) * q / 100
    low, high = math.floor(position), math.ceil(position)
    return ordered[low] + (ordered[high] - ordered[low]) * (position - low)


def summarise(variant: Variant, warmup: int, rate: dict | None = None, threads: int = 1) -> dict:
    measured = variant.latencies_ms[warmup:] or variant.latencies_ms
    first, last = FRAME_10_WINDOW

    def frame_10(values: list[float]) -> float | None:
        window = values[first - 1 : last]
        return statistics.median(window) if len(window) == last - first + 1 else None

    cpu_measured = variant.cpu_ms[warmup:] or variant.cpu_ms
    return {
        "variant": variant.name,
        "frames_per_s": 1000 * len(measured) / sum(measured),
        "p50_ms": percentile(measured, 50),
        "p90_ms": percentile(measured, 90),
        "p99_ms": percentile(measured, 99),
        "max_ms": max(measured),
        "first_frame_ms": variant.latencies_ms[0],
        "frame_10_ms": frame_10(variant.latencies_ms),
        "cpu_p50_ms": percentile(cpu_measured, 50),
        "cpu_frame_10_ms": frame_10(variant.cpu_ms),
        "cache_bytes": variant.cache_bytes[-1],
        "stored_tokens": variant.stored_tokens[-1],
        "device_peak_bytes": variant.device_peak,
        **(
            roofline.roofline_summary(variant.flops, variant.latencies_ms, variant.cpu_ms, warmup, rate, threads)
            if rate is not None and variant.flops
            else {}
        ),
    }


def run(args) -> dict:
    device = resolve_device(args.device)
    dtype = DTYPES[args.dtype]
    torch.set_num_threads(args.threads)
    width, height = args.resolution
    model = build_model(args.size, device, args.seed)
    precisions = ""
    if dtype != torch.float32:  # the weights in the compute dtype once, as the CLI's --dtype
        from streamcache_vggt.precision import cast_for_inference, describe_precisions

        precisions = describe_precisions(cast_for_inference(model, dtype))
    tokens_per_frame = model.config.patch_start_idx + (height // model.config.patch_size) * (
        width // model.config.patch_size
    )
    budget = args.budget if args.budget is not None else 8 * model.config.depth * tokens_per_frame
    native_compile = stream_has_compile_option(model)
    checkout = "after" if args.compare_src else ""
    variants, skipped = [], []
    for mode in args.modes:
        for compressor in args.compressors:
            if mode in ("compiled", "static") and compressor == "none":
                # `stream(compile=True)` refuses an unbounded cache: it grows, so every step would compile again.
                skipped.append(f"{mode} / {compressor}: not run ({mode} needs a bounded cache)")
                continue
            if mode in ("compiled", "static") and compressor in PRESET_VARIANTS:
                skipped.append(f"{mode} / {compressor}: not run (per-head selection is eager only)")
                continue
            if mode == "static" and not native_compile:
                skipped.append(f"{mode} / {compressor}: not run (this checkout has no static-shape cache)")
                continue
            variants.append(Variant(mode, compressor, checkout))
    models = {checkout: model}
    if args.compare_src:
        before = import_package_copy(args.compare_src)
        weights = {name: tensor.float() for name, tensor in model.state_dict().items()}
        models["before"] = build_model(args.size, device, args.seed, package=before, weights=weights)
        if dtype != torch.float32 and Path(args.compare_src, "streamcache_vggt", "precision.py").is_file():
            before.precision.cast_for_inference(models["before"], dtype)
        known_before = [compressor for compressor in args.compressors if compressor in BASE_COMPRESSORS]
        variants = [Variant("eager", compressor, "before") for compressor in known_before] + variants
    twins: dict[str, object] = {}
    streams = {}
    for variant in variants:
        options: dict = variant_options(variant.compressor, budget)
        if args.budget_allocation is not None and variant.compressor not in PRESET_VARIANTS:
            options["budget_allocation"] = args.budget_allocation
        target = models[variant.checkout]
        if variant.mode == "compiled":
            if native_compile:
                options["compile"] = True if args.compile_mode == "default" else {"mode": args.compile_mode}
            else:
                target = twins.setdefault("compiled", compiled_twin(model, args.compile_mode))
        frames = moving_texture(args.frames, height, width, seed=args.seed)
        if variant.mode == "static":  # the compiled step's static-shape cache, run eagerly
            session = target.new_session(**options)
            session.cache.enable_static_shapes()
            streams[variant.name] = target.stream(frames, session=session)
        else:
            streams[variant.name] = target.stream(frames, **options)
    if "compiled" in args.modes:
        from torch._dynamo.utils import counters

        counters.clear()
    timer = StepTimer(device)
    # A checkout without cast weights (--compare-src before issue 32) runs its aggregator under autocast, as then.
    autocast_variants = {
        name for name, target in models.items() if dtype != torch.float32 and target.dtype == torch.float32
    }
    autocast = contextlib.nullcontext
    if autocast_variants:
        from streamcache_vggt.modeling_streamvggt import autocast_device_type

        def autocast():  # type: ignore[misc]
            return torch.autocast(device_type=autocast_device_type(device), dtype=dtype)

    gemm_shape = (tokens_per_frame, model.config.embed_dim, 4 * model.config.embed_dim)
    rates = [roofline.gemm_rate(device, dtype, gemm_shape, timer)]
    peaks: dict[str, int | None] = {variant.name: None for variant in variants}
    stored_before: dict[str, int] = {}
    started = time.monotonic()
    frames_done = 0
    with torch.inference_mode():
        for index in range(args.frames):
            if args.time_budget is not None and index > 0 and time.monotonic() - started > args.time_budget:
                break  # every variant has streamed the same `index` frames: the numbers stay comparable
            frames_done = index + 1
            for variant in variants:
                tracked = reset_device_peak(device)
                context = autocast() if variant.checkout in autocast_variants else contextlib.nullcontext()
                with context:
                    output, elapsed, cpu = timer(lambda: next(streams[variant.name]))
                cache = output.cache
                variant.stored_before.append(stored_before.get(variant.name, 0))
                stored_before[variant.name] = int(sum(cache.stored_tokens()))
                variant.latencies_ms.append(elapsed)
                variant.cpu_ms.append(cpu)
                variant.cache_bytes.append(int(cache.memory_bytes()))
                variant.stored_tokens.append(int(sum(cache.stored_tokens())))
                if tracked:
                    peak = device_peak_bytes(device)
                    if peak is not None:
                        peaks[variant.name] = max(peaks[variant.name] or 0, peak)
                del output, cache
                if args.progress:
                    print(f"frame {index + 1}/{args.frames} {variant.name}: {elapsed:.1f} ms", file=sys.stderr)
    for variant in variants:
        variant.device_peak = peaks[variant.name]
    rates.append(roofline.gemm_rate(device, dtype, gemm_shape, timer))
    rate = roofline.best_rate(rates)
    # The FLOPs, counted once per variant after the timing: the first step of a fresh stream with the variant's
    # options (always eager; the counter's per-op dispatch stays out of the timed frames). A timed step adds the
    # keys stored before it (`roofline.step_flops`).
    with torch.inference_mode():
        for variant in variants:
            counted_stream = models[variant.checkout].stream(
                moving_texture(1, height, width, seed=args.seed), **variant_options(variant.compressor, budget)
            )
            context = autocast() if variant.checkout in autocast_variants else contextlib.nullcontext()
            with context:
                _, first_flops = roofline.count_flops(lambda: next(counted_stream))
            variant.flops = [
                roofline.step_flops(first_flops, stored, tokens_per_frame, model.config.embed_dim)
                for stored in variant.stored_before
            ]
    compile_stats = None
    if "compiled" in args.modes:
        from torch._dynamo.utils import counters

        compile_stats = {
            "graphs": int(counters["stats"]["unique_graphs"]),
            "graph_breaks": int(sum(counters["graph_break"].values())),
            # every (re)compilation of a Python frame; with fullgraph=True Dynamo counts no "frames", AOT its graphs
            "frames_compiled": int(max(counters["frames"]["ok"], counters["aot_autograd"]["total"])),
            "recompile_limit_hits": int(
                sum(count for reason, count in counters["unimplemented"].items() if "recompile limit" in reason)
            ),
            "how": "stream(compile=True)" if native_compile else "torch.compile(model.forward) in this benchmark",
        }
    return {
        "size": args.size,
        "parameters": sum(parameter.numel() for parameter in model.parameters()),
        "resolution": f"{width}x{height}",
        "tokens_per_frame": tokens_per_frame,
        "dtype": args.dtype,
        "precisions": precisions or "float32 throughout",
        "gemm_rate": rate,
        "device": str(device),
        "device_name": _device_name(device),
        "threads": torch.get_num_threads(),
        "budget": budget,
        "budget_allocation": args.budget_allocation or "the model's",
        "frames": frames_done,
        "frames_requested": args.frames,
        "time_budget_s": args.time_budget,
        "warmup": args.warmup,
        "torch": torch.__version__,
        "timing": "device events" if timer.uses_events else "wall clock",
        "process_peak_rss_bytes": process_peak_rss_bytes(),
        "compile": compile_stats,
        "skipped": skipped,
        "compare_src": args.compare_src,
        "summary": [summarise(variant, args.warmup, rate, torch.get_num_threads()) for variant in variants],
        "per_frame": {
            variant.name: {
                "latency_ms": variant.latencies_ms,
                "cpu_ms": variant.cpu_ms,
                "cache_bytes": variant.cache_bytes,
                "stored_tokens": variant.stored_tokens,
            }
            for variant in variants
        },
    }


def _device_name(device: torch.device) -> str:
    if device.type == "cpu":
        import platform

        return platform.processor() or platform.machine()
    module = getattr(torch, device.type, None)
    try:
        return module.get_device_name(device)  # type: ignore[union-attr]
    except (AttributeError, RuntimeError, TypeError):
        return device.type


# --- reporting -----------------------------------------------------------------------------------------------------


def _mb(value: int | None) -> str:
    return "n/a" if value is None else f"{value / 2**20:,.1f}"


def _ms(value: float | None) -> str:
    return "n/a" if value is None else f"{value:,.1f}"


def _ratio(numerator: float | None, denominator: float | None) -> str:
    return "n/a" if not numerator or not denominator else f"{numerator / denominator:.3f}"


def markdown(result: dict) -> str:
    lines = [
        f"**{result['size']}** ({result['parameters'] / 1e6:,.1f} M parameters, random weights), "
        f"{result['resolution']} ({result['tokens_per_frame']} tokens/frame), {result['dtype']}, "
        f"{result['device']} ({result['device_name']}, {result['threads']} thread(s)), budget {result['budget']:,} "
        f"tokens ({result.get('budget_allocation', 'the model')} allocation), {result['frames']} frames "
        f"({result['warmup']} warm-up), {result['timing']}, torch {result['torch']}; "
        f"process peak RSS {_mb(result['process_peak_rss_bytes'])} MB (all variants together).",
    ]
    if result["compile"]:
        stats = result["compile"]
        lines.append(
            f"compiled: {stats['how']}; {stats['frames_compiled']} frame compilation(s), {stats['graphs']} graph(s), "
            f"{stats['graph_breaks']} graph break(s), {stats['recompile_limit_hits']} recompile-limit hit(s) (the "
            "frame then runs eagerly)."
        )
    if result.get("frames_requested", result["frames"]) > result["frames"]:
        lines.append(
            f"stopped by --time-budget {result['time_budget_s']:g} s after {result['frames']} of "
            f"{result['frames_requested']} frames."
        )
    for note in result.get("skipped", []):
        lines.append(f"{note}.")
    lines += roofline_lines(result)
    lines += [
        "",
        "| variant | frames/s | p50 ms | p90 ms | p99 ms | max ms | first frame ms | frame 10 ms | CPU p50 ms "
        "| cache MB | stored tokens | peak device MB |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in result["summary"]:
        lines.append(
            f"| {row['variant']} | {row['frames_per_s']:.3g} | {_ms(row['p50_ms'])} | {_ms(row['p90_ms'])} "
            f"| {_ms(row['p99_ms'])} | {_ms(row['max_ms'])} | {_ms(row['first_frame_ms'])} "
            f"| {_ms(row['frame_10_ms'])} | {_ms(row['cpu_p50_ms'])} | {_mb(row['cache_bytes'])} "
            f"| {row['stored_tokens']:,} "
            f"| {_mb(row['device_peak_bytes'])} |"
        )
    rows = {row["variant"]: row for row in result["summary"]}
    pairs = [(name, name.replace("after: ", "before: ", 1)) for name in rows if name.startswith("after: eager")]
    pairs = [(after, before) for after, before in pairs if before in rows]  # a preset has no "before" variant
    if pairs:
        lines += [
            "",
            f"before = `{result['compare_src']}`, after = this checkout; same weights, same frames, lockstep.",
            "",
            "| variant | frame 10 ms before | frame 10 ms after | after / before | frame 10 CPU ms before "
            "| frame 10 CPU ms after | CPU after / before | CPU p50 ms before | CPU p50 ms after "
            "| CPU p50 after / before |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for after_name, before_name in pairs:
            after, before = rows[after_name], rows[before_name]
            lines.append(
                f"| {after_name.removeprefix('after: ')} | {_ms(before['frame_10_ms'])} | {_ms(after['frame_10_ms'])} "
                f"| {_ratio(after['frame_10_ms'], before['frame_10_ms'])} | {_ms(before['cpu_frame_10_ms'])} "
                f"| {_ms(after['cpu_frame_10_ms'])} | {_ratio(after['cpu_frame_10_ms'], before['cpu_frame_10_ms'])} "
                f"| {_ms(before['cpu_p50_ms'])} | {_ms(after['cpu_p50_ms'])} "
                f"| {_ratio(after['cpu_p50_ms'], before['cpu_p50_ms'])} |"
            )
    return "\n".join(lines) + "\n"


def _gflops(value: float | None) -> str:
    return "n/a" if value is None else f"{value / 1e9:,.1f}"


def _percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.0f} %"


def roofline_lines(result: dict) -> list[str]:
    """The per-module precision, the GEMM rate and each variant's achieved FLOP/s against it."""
    rate = result.get("gemm_rate")
    if not rate:
        return []
    measured = ", ".join(_gflops(value) for value in rate.get("measured_flops_per_s", []))
    cpu = f", {_gflops(rate['cpu_flops_per_s'])} per CPU-second" if rate.get("cpu_flops_per_s") else ""
    lines = [
        f"precision: {result.get('precisions', 'float32 throughout')}.",
        f"GEMM rate ({result['dtype']}, F.linear {rate['shape']}): {_gflops(rate['flops_per_s'])} GFLOP/s "
        f"(before / after the stream: {measured}){cpu}.",
        "",
        "| variant | GFLOP / frame | GFLOP/s | of GEMM rate | GFLOP/s per CPU-second | of GEMM rate (CPU time) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for row in result["summary"]:
        if row.get("flops_per_frame") is None:
            continue
        lines.append(
            f"| {row['variant']} | {_gflops(row['flops_per_frame'])} | {_gflops(row['achieved_flops_per_s'])} "
            f"| {_percent(row['gemm_fraction'])} | {_gflops(row.get('achieved_cpu_flops_per_s'))} "
            f"| {_percent(row.get('gemm_fraction_cpu'))} |"
        )
    return lines


PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]


def plot_latency(result: dict, path: Path, size: tuple[int, int] = (960, 540)) -> None:
    """Latency (ms) over the frame index, one line per variant, drawn with Pillow. Frames above the y range (e.g.
    the compiled variants' first frames, which include compilation) are drawn as triangles on the top edge."""
    from PIL import Image, ImageDraw

    width, height = size
    left, right, top, bottom = 70, 20, 40, 50
    image = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(image)
    series = {name: values["latency_ms"] for name, values in result["per_frame"].items()}
    frames = max(len(values) for values in series.values())
    warm = [value for values in series.values() for value in (values[result["warmup"] :] or values)]
    y_max = max(1e-3, 1.15 * max(warm))
    plot_w, plot_h = width - left - right, height - top - bottom

    def to_xy(index: int, value: float) -> tuple[float, float]:
        x = left + (plot_w * index / max(1, frames - 1))
        return x, top + plot_h * (1 - min(value, y_max) / y_max)

    draw.rectangle([left, top, left + plot_w, top + plot_h], outline="black")
    for tick in range(6):
        value = y_max * tick / 5
        y = top + plot_h * (1 - tick / 5)
        draw.line([left - 5, y, left, y], fill="black")
        draw.text((5, y - 6), f"{value:.1f}", fill="black")
    for tick in range(min(frames, 6)):
        index = round((frames - 1) * tick / max(1, min(frames, 6) - 1))
        x, _ = to_xy(index, 0)
        draw.line([x, top + plot_h, x, top + plot_h + 5], fill="black")
        draw.text((x - 8, top + plot_h + 8), str(index + 1), fill="black")
    draw.text((left + plot_w // 2 - 20, height - 20), "frame", fill="black")
    draw.text(
        (5, 10),
        f"latency (ms) - {result['size']} {result['resolution']} {result['dtype']} {result['device']}",
        fill="black",
    )
    for number, (name, values) in enumerate(series.items()):
        colour = PALETTE[number % len(PALETTE)]
        points = [to_xy(index, value) for index, value in enumerate(values)]
        if len(points) > 1:
            draw.line(points, fill=colour, width=2)
        for (x, y), value in zip(points, values):
            if value > y_max:
                draw.polygon([(x - 4, top + 8), (x + 4, top + 8), (x, top)], fill=colour)
            elif len(points) <= 50:
                draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=colour)
        legend_y = top + 8 + 16 * number
        draw.line([left + plot_w - 200, legend_y + 6, left + plot_w - 180, legend_y + 6], fill=colour, width=3)
        draw.text((left + plot_w - 175, legend_y), name, fill="black")
    image.save(path)


def write_outputs(result: dict, out_dir: Path) -> dict[str, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"throughput_{result['size']}"
    paths = {"md": out_dir / f"{stem}.md", "png": out_dir / f"{stem}.png", "json": out_dir / f"{stem}.json"}
    paths["md"].write_text(markdown(result))
    paths["json"].write_text(json.dumps(result, indent=1))
    plot_latency(result, paths["png"])
    return paths


# --- command line --------------------------------------------------------------------------------------------------


def _resolution(value: str) -> tuple[int, int]:
    parts = value.lower().split("x")
    if len(parts) != 2 or not all(part.isdigit() and int(part) >= 14 for part in parts):
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT with sides >= 14, e.g. 518x392, got {value!r}")
    return int(parts[0]), int(parts[1])


#: The compressors every checkout since issue 14 knows (the ``--compare-src`` variants), and the issue-29 presets run
#: as variants at the same budget: their upstream arguments, ``total_budget`` being the run's budget.
BASE_COMPRESSORS = ("none", "evict", "merge", "hybrid")
PRESET_VARIANTS = {
    "infinitevggt": {},
    "ovggt": {"history_anchor_strategy": "fixed_interval", "anchor_interval": 10},  # camera trunk at upstream's 384
}


def variant_options(compressor: str, budget: int) -> dict:
    """The `new_session` options of a ``--compressors`` entry: a compressor name, or an upstream preset's options."""
    if compressor not in PRESET_VARIANTS:
        return {"compressor": compressor, "budget": budget}
    from streamcache_vggt import StreamCacheConfig, upstream_cache_config

    config = upstream_cache_config(compressor, total_budget=budget, **PRESET_VARIANTS[compressor])
    return {key: value for key, value in config.to_dict().items() if key in StreamCacheConfig.option_names()}


def _names(allowed: tuple[str, ...]) -> Callable[[str], list[str]]:
    def parse(value: str) -> list[str]:
        names = [name.strip() for name in value.split(",") if name.strip()]
        unknown = sorted(set(names) - set(allowed))
        if not names or unknown:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of {', '.join(allowed)}, got {value!r}")
        return names

    return parse


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", choices=tuple(SIZES), default="tiny")
    parser.add_argument(
        "--resolution",
        type=_resolution,
        help="WIDTHxHEIGHT (default per size: tiny 140x112, mid 252x196, vggt-1b 518x392)",
    )
    parser.add_argument("--dtype", choices=tuple(DTYPES), default="float32")
    parser.add_argument("--device", default="auto", help="auto (the accelerator if any, else cpu), cpu, cuda, npu, ...")
    parser.add_argument("--compressors", type=_names((*BASE_COMPRESSORS, "window", *PRESET_VARIANTS)),
                        default=["none", "hybrid"])
    parser.add_argument("--budget", type=int, help="cache budget in tokens (default: 8 frames per global layer)")
    parser.add_argument(
        "--budget-allocation",
        choices=("uniform", "dynamic"),
        help="split of the budget over the layers (default: the model's, dynamic)",
    )
    parser.add_argument(
        "--modes",
        type=_names(("eager", "static", "compiled")),
        default=["eager", "compiled"],
        help="eager, static (the static-shape cache of compile=True, run eagerly) and / or compiled",
    )
    parser.add_argument("--compile-mode", default="default", help="torch.compile mode (default, reduce-overhead, ...)")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3, help="frames left out of the percentiles and frames/s")
    parser.add_argument(
        "--time-budget", type=float, metavar="SECONDS", help="stop streaming (every variant at the same frame) once "
        "this many seconds have passed since the first frame, and report the frames done"
    )
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-dir", type=Path, default=Path("outputs/benchmarks"))
    parser.add_argument("--progress", action="store_true", help="print every frame's latency to stderr")
    parser.add_argument("--compare-src", help="another checkout's src folder: its eager variants run alongside")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.warmup < 0 or args.threads < 1:
        parser.error("--frames and --threads must be >= 1 and --warmup >= 0")
    if args.compare_src is not None and not Path(args.compare_src, "streamcache_vggt").is_dir():
        parser.error(f"--compare-src {args.compare_src!r} holds no streamcache_vggt package")
    if args.resolution is None:
        args.resolution = DEFAULT_RESOLUTION[args.size]
    if args.time_budget is not None and not args.time_budget > 0:
        parser.error("--time-budget must be a positive number of seconds")
    if args.budget is not None and args.budget < 1:
        parser.error("--budget must be a positive number of tokens")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        result = run(args)
    except ValueError as error:  # a configuration the model rejects (e.g. a budget too small for the frames)
        print(f"throughput.py: error: {error}", file=sys.stderr)
        sys.exit(2)
    paths = write_outputs(result, args.out_dir)
    print(markdown(result))
    print(f"wrote {paths['md']}, {paths['png']}, {paths['json']}")


if __name__ == "__main__":
    main()
