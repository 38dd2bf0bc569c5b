"""Inference precision: which modules run in the compute dtype, which stay float32, and what ``dtype="auto"`` picks.

A bf16 / fp16 model is cast once (`from_pretrained(..., dtype=torch.bfloat16)`, `load_model(..., dtype=...)` or
`cast_for_inference`), so no step re-casts weights, as an autocast region does with float32 weights. The modules in
`FLOAT32_MODULES` keep float32 weights and run in float32 whatever the model's dtype (the model casts their input
tokens; `StreamVGGTPreTrainedModel._keep_in_fp32_modules_strict` is this list). Each entry says why; the error budget
and the measurements behind the list are in docs/performance.md ("Reduced precision").

The DPT heads' convolutions run in channels-last layout in reduced precision: oneDNN's bf16 convolutions are 1.4-2x
faster on it than on NCHW on the CPU (measured at the VGGT-1B head's shapes, docs/performance.md); float32 keeps its
NCHW path, so float32 results are what they were.
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from torch import nn

from .model_aggregator import imagenet_normalisation

logger = logging.getLogger(__name__)

REDUCED_PRECISION = (torch.bfloat16, torch.float16)

#: Modules kept in float32 in a bf16 / fp16 model, with the reason (measured: docs/performance.md).
FLOAT32_MODULES: dict[str, str] = {
    "camera_head": "one token per frame, so bf16 saves no measurable time; in bf16 the demo model's ATE grows 3 % "
    "(its 4 refinement iterations carry the rounding into the pose)",
    "track_head": "not measured against the error budget yet: its correlation sampling and iterative refinement "
    "stay float32 until they are",
}

#: The dense heads whose channels-last layout pays in reduced precision.
DENSE_HEADS = ("depth_head", "point_head")


def is_reduced(dtype: torch.dtype) -> bool:
    return dtype in REDUCED_PRECISION


def cast_for_inference(model: nn.Module, dtype: torch.dtype) -> nn.Module:
    """Cast ``model`` once to ``dtype``, `FLOAT32_MODULES` kept float32, then `prepare_for_inference`; in place."""
    if dtype not in (torch.float32, *REDUCED_PRECISION):
        raise ValueError(f"Unsupported inference dtype {dtype}; expected float32, bfloat16 or float16.")
    kept = FLOAT32_MODULES if is_reduced(dtype) else {}
    for name, child in model.named_children():
        # The kept modules are never cast down and back: a float32 -> bf16 -> float32 trip would round their weights.
        child.to(torch.float32 if name in kept else dtype)
    for tensor in (*model.parameters(recurse=False), *model.buffers(recurse=False)):
        if tensor.is_floating_point():
            tensor.data = tensor.data.to(dtype)
    return prepare_for_inference(model)


def prepare_for_inference(model: nn.Module) -> nn.Module:
    """What the model's dtype calls for: channels-last convolution weights in the reduced-precision dense heads (their
    feature maps follow), NCHW in float32; and the image normalisation statistics in float32 (a bf16 0.485 is
    0.486: every pixel would shift). Idempotent; in place."""
    aggregator = getattr(model, "aggregator", None)
    if aggregator is not None and aggregator.image_mean.dtype != torch.float32:
        mean, std = imagenet_normalisation(aggregator.image_mean.device)
        aggregator.image_mean, aggregator.image_std = mean, std  # the registered (non-persistent) buffers
    for name in DENSE_HEADS:
        head = getattr(model, name, None)
        if head is None:
            continue
        reduced = is_reduced(head.norm.weight.dtype)
        head.to(memory_format=torch.channels_last if reduced else torch.contiguous_format)
    return model


def module_precisions(model: nn.Module) -> dict[str, str]:
    """The dtype of each top-level module's weights (``aggregator``, ``camera_head``, ...), e.g. for a report."""
    precisions = {}
    for name, module in model.named_children():
        dtypes = sorted({str(parameter.dtype).removeprefix("torch.") for parameter in module.parameters()})
        if dtypes:
            precisions[name] = "/".join(dtypes)
    return precisions


def describe_precisions(model: nn.Module) -> str:
    """One line: ``aggregator bfloat16, camera_head float32 (reason), ...``."""
    parts = []
    for name, dtype in module_precisions(model).items():
        reason = FLOAT32_MODULES.get(name) if dtype == "float32" and _model_is_reduced(model) else None
        parts.append(f"{name} {dtype}" + (f" ({reason})" if reason else ""))
    return ", ".join(parts)


def _model_is_reduced(model: nn.Module) -> bool:
    aggregator = getattr(model, "aggregator", None)
    parameter = next((aggregator or model).parameters(), None)
    return parameter is not None and is_reduced(parameter.dtype)


# --- dtype="auto" ------------------------------------------------------------------------------------------------


def fast_bf16_reason(device: torch.device) -> str | None:
    """Why ``device`` computes bf16 at a higher rate than float32 (``None`` when it does not, or it is unknown).

    CUDA with bf16 support (compute capability 8.0+), an Ascend NPU, an XPU, or a CPU with AVX-512 BF16 or AMX.
    """
    kind = device.type
    if kind == "cuda":
        if torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False):
            return f"CUDA {torch.cuda.get_device_name(device)} has native bf16"
        return None
    if kind in ("npu", "xpu"):
        return f"{kind} computes bf16 natively"
    if kind == "cpu":
        cpu: Any = torch.cpu
        for check, name in (("_is_amx_tile_supported", "AMX"), ("_is_avx512_bf16_supported", "AVX-512 BF16")):
            probe = getattr(cpu, check, None)
            if probe is not None and probe():
                return f"the CPU has {name}"
    return None


__all__ = [
    "DENSE_HEADS",
    "FLOAT32_MODULES",
    "cast_for_inference",
    "describe_precisions",
    "fast_bf16_reason",
    "is_reduced",
    "module_precisions",
    "prepare_for_inference",
]
