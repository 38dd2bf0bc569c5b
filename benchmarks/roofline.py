"""The roofline of a throughput run: the device's GEMM rate in the run's dtype and each step's FLOPs.

- `gemm_rate`: ``F.linear`` of the aggregator's MLP shape (``tokens_per_frame x C @ C x 4C``, 1041 x 1024 @ 1024 x
  4096 for VGGT-1B at 518x392) in the run's dtype, timed by the wall clock (device events on an accelerator, through
  ``timer``) and, on the CPU, also per CPU-second (the process CPU time divided by the threads: on a shared machine
  it leaves out the time spent waiting for a core, as the benchmark's CPU-time columns do).
- `count_flops`: one step under `torch.utils.flop_counter.FlopCounterMode`, which counts matmuls and convolutions
  but has no formula for the CPU's fused attention (``aten._scaled_dot_product_flash_attention_for_cpu``); it gets
  the one of every SDPA: ``4 * B * H * N_q * N_kv * D`` (``Q K^T`` and ``P V``, a multiply-add = 2 FLOPs; the
  softmax is not counted, as the counter counts no elementwise op).
- `step_flops`: a streamed step's FLOPs from the count of a stream's first step: the same, plus the keys of earlier
  frames each global layer attends to (``4 * P * C`` per stored token; nothing else in a step depends on the
  stream's length; the camera trunk's few cached tokens are left out). The count runs on a fresh stream after the
  timing, so that the counter's per-op dispatch stays out of the timed frames.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F


def _sdpa_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    batch, heads, queries, head_dim = query_shape
    keys = key_shape[-2]
    value_dim = value_shape[-1]
    return 2 * batch * heads * queries * keys * (head_dim + value_dim)


def _cpu_attention_ops() -> dict:
    op = getattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu", None)
    return {} if op is None else {op: _sdpa_flops}


def count_flops(step: Callable[[], Any]) -> tuple[Any, int]:
    """``(step(), FLOPs)``: the FLOPs of one call, the CPU's fused attention included."""
    from torch.utils.flop_counter import FlopCounterMode

    # Local to this counter (which passes the formula the shapes): nothing is registered globally.
    with FlopCounterMode(display=False, custom_mapping=_cpu_attention_ops()) as counter:
        result = step()
    return result, int(counter.get_total_flops())


def step_flops(first_step_flops: int, stored_before: int, tokens_per_frame: int, dim: int) -> int:
    """A later step's FLOPs: the first step's plus ``4 * P * C`` per token the global layers stored before it."""
    return first_step_flops + 4 * tokens_per_frame * dim * stored_before


def gemm_rate(
    device: torch.device, dtype: torch.dtype, shape: tuple[int, int, int], timer, min_seconds: float = 0.5
) -> dict[str, float]:
    """FLOP/s of ``F.linear`` ``[m, k] @ [k, n]`` in ``dtype``: the fastest of at least 5 timed calls (and at least
    ``min_seconds`` of them: a small shape needs many), by the wall clock or device events (`StepTimer`), and on the
    CPU the fastest per CPU-second (``cpu_flops_per_s``). The fastest call is the rate the device reaches; a call
    that a neighbour's load slowed says nothing about it."""
    m, k, n = shape
    generator = torch.Generator(device="cpu").manual_seed(0)
    inputs = torch.randn(m, k, generator=generator).to(device, dtype)
    weight = (torch.randn(n, k, generator=generator) / k**0.5).to(device, dtype)
    flops = 2 * m * k * n
    walls, cpus = [], []
    with torch.inference_mode():
        for _ in range(3):  # warm-up: the kernel's packing / JIT and the caches
            F.linear(inputs, weight)
        while len(walls) < 5 or sum(walls) < 1000 * min_seconds:
            _, elapsed_ms, cpu_ms = timer(lambda: F.linear(inputs, weight))
            walls.append(max(elapsed_ms, 1e-6))
            cpus.append(max(cpu_ms, 1e-6) / max(1, torch.get_num_threads()))
            if len(walls) >= 10_000:
                break
    result = {"flops_per_s": flops / (min(walls) / 1000), "shape": f"{m}x{k} @ {k}x{n}"}
    if device.type == "cpu":
        result["cpu_flops_per_s"] = flops / (min(cpus) / 1000)
    return result


def best_rate(rates: list[dict[str, float]]) -> dict[str, float]:
    """The higher of the rates measured before and after the stream (the machine's rate, less its load)."""
    best = dict(max(rates, key=lambda rate: rate["flops_per_s"]))
    cpu = [rate["cpu_flops_per_s"] for rate in rates if "cpu_flops_per_s" in rate]
    if cpu:
        best["cpu_flops_per_s"] = max(cpu)
    best["measured_flops_per_s"] = [rate["flops_per_s"] for rate in rates]
    return best


def roofline_summary(
    flops: list[int], latencies_ms: list[float], cpu_ms: list[float], warmup: int, rate: dict[str, float], threads: int
) -> dict[str, float | None]:
    """Achieved FLOP/s over the measured frames (wall and per CPU-second) and their fractions of the GEMM rate."""
    measured = slice(warmup, None) if len(flops) > warmup else slice(None)
    total = sum(flops[measured])
    seconds = sum(latencies_ms[measured]) / 1000
    cpu_seconds = sum(cpu_ms[measured]) / 1000 / max(1, threads)
    frames = len(flops[measured])
    achieved = total / seconds if seconds > 0 else None
    achieved_cpu = total / cpu_seconds if cpu_seconds > 0 else None
    cpu_rate = rate.get("cpu_flops_per_s")
    return {
        "flops_per_frame": total / frames if frames else None,
        "achieved_flops_per_s": achieved,
        "gemm_fraction": achieved / rate["flops_per_s"] if achieved else None,
        "achieved_cpu_flops_per_s": achieved_cpu if cpu_rate else None,
        "gemm_fraction_cpu": achieved_cpu / cpu_rate if achieved_cpu and cpu_rate else None,
    }


__all__ = ["best_rate", "count_flops", "gemm_rate", "roofline_summary", "step_flops"]
