"""StreamCacheVGGT: streaming 3D reconstruction with VGGT / StreamVGGT under a constant-memory KV cache.

Importing the package registers the config with `AutoConfig`, and arranges for the model (`AutoModel`), the image
processor (`AutoImageProcessor`) and the ``"streaming-3d-reconstruction"`` pipeline task (`pipeline(...)`) to be
registered as soon as transformers' auto-modeling / image-processing / pipeline modules are imported (see
`import_hooks`), and for the live frame sources of `live` to join `open_frame_source` once `frame_sources` is
imported. The import costs about what ``import torch, transformers`` costs (transformers' modeling code,
which loads scipy through its losses, is imported when a model is first used), and ``AutoModel.from_pretrained``
and ``pipeline("streaming-3d-reconstruction", ...)`` work after ``import streamcache_vggt``. Every other public name
(`StreamVGGTModel` included) is imported on first use, from the module listed in `_LAZY_EXPORTS`.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from transformers import AutoConfig

from .configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig
from .hub.import_hooks import POST_IMPORT_HOOKS

__version__ = "0.1.0"

# A small causal StreamVGGT trained on the package's synthetic rooms (offline demo; see model_cards/demo.md):
# `StreamVGGTModel.from_pretrained(streamcache_vggt.DEMO_MODEL)`, or `--model demo` on the command line.
DEMO_MODEL = str(Path(__file__).resolve().parent / "demo_model")

# Public name -> module of this package that defines it, imported on first access (PEP 562 `__getattr__`).
_LAZY_EXPORTS = {
    "STREAMING_RECONSTRUCTION_TASK": "pipeline_streamvggt",
    "StreamVGGTCache": "cache_streamvggt",
    "StreamVGGTImageProcessor": "image_processing_streamvggt",
    "StreamVGGTModel": "modeling_streamvggt",
    "StreamVGGTOutput": "outputs",
    "StreamVGGTPreTrainedModel": "modeling_streamvggt",
    "StreamVGGTSession": "stream_session",
    "StreamingReconstructionPipeline": "pipeline_streamvggt",
    "convert_official_checkpoint": "hub.conversion",
    "depth_to_world_points": "geometry",
    "extrinsics_intrinsics_to_pose_encoding": "geometry",
    "load_state_dict_file": "hub.checkpoints",
    "open_frame_source": "frame_sources",
    "pose_encoding_to_extrinsics_intrinsics": "geometry",
    "upstream_cache_config": "upstream_presets",
}

if TYPE_CHECKING:
    from .cache_streamvggt import StreamVGGTCache
    from .frame_sources import open_frame_source
    from .geometry import (
        depth_to_world_points,
        extrinsics_intrinsics_to_pose_encoding,
        pose_encoding_to_extrinsics_intrinsics,
    )
    from .hub.checkpoints import load_state_dict_file
    from .hub.conversion import convert_official_checkpoint
    from .image_processing_streamvggt import StreamVGGTImageProcessor
    from .modeling_streamvggt import StreamVGGTModel, StreamVGGTPreTrainedModel
    from .outputs import StreamVGGTOutput
    from .pipeline_streamvggt import STREAMING_RECONSTRUCTION_TASK, StreamingReconstructionPipeline
    from .stream_session import StreamVGGTSession
    from .upstream_presets import upstream_cache_config


def __getattr__(name: str) -> Any:
    module_name = _LAZY_EXPORTS.get(name)
    if module_name is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module_name}", __name__), name)
    globals()[name] = value  # later lookups skip `__getattr__`
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY_EXPORTS))


def _register_model(module: ModuleType) -> None:
    from transformers import AutoModel

    AutoModel.register(StreamVGGTConfig, module.StreamVGGTModel, exist_ok=True)


def _register_image_processor(module: ModuleType) -> None:
    from .transformers_compat import auto_image_processor_class

    auto_image_processor_class().register(
        StreamVGGTConfig, image_processor_classes={"pil": module.StreamVGGTImageProcessor}, exist_ok=True
    )


def _register_pipeline(module: ModuleType) -> None:
    # Import-time registration needs the package imported; `hub_export.export_for_hub` also writes
    # `custom_pipelines` into the saved config so that `pipeline(..., trust_remote_code=True)` works without it.
    from transformers import AutoModel
    from transformers.pipelines import PIPELINE_REGISTRY

    PIPELINE_REGISTRY.register_pipeline(
        module.STREAMING_RECONSTRUCTION_TASK,
        pipeline_class=module.StreamingReconstructionPipeline,
        pt_model=AutoModel,
    )


def _register_live_sources(module: ModuleType) -> None:
    # The hub core's `open_frame_source` opens files, folders and globs; the installed package adds live sources (a
    # model folder exported for the Hub carries no capture code: see `live`).
    from .frame_sources import register_source_opener

    register_source_opener(module.is_live_source, module.open_live_source)


AutoConfig.register(StreamVGGTConfig.model_type, StreamVGGTConfig, exist_ok=True)
AutoConfig.register(StreamCacheConfig.model_type, StreamCacheConfig, exist_ok=True)
POST_IMPORT_HOOKS.when_imported(
    "transformers.models.auto.modeling_auto", f"{__name__}.modeling_streamvggt", _register_model
)
POST_IMPORT_HOOKS.when_imported(
    "transformers.models.auto.image_processing_auto",
    f"{__name__}.image_processing_streamvggt",
    _register_image_processor,
)
POST_IMPORT_HOOKS.when_imported("transformers.pipelines", f"{__name__}.pipeline_streamvggt", _register_pipeline)
POST_IMPORT_HOOKS.when_imported(f"{__name__}.frame_sources", f"{__name__}.live", _register_live_sources)

__all__ = [
    "DEMO_MODEL",
    "STREAMING_RECONSTRUCTION_TASK",
    "StreamCacheConfig",
    "StreamVGGTCache",
    "StreamVGGTConfig",
    "StreamVGGTImageProcessor",
    "StreamVGGTModel",
    "StreamVGGTOutput",
    "StreamVGGTPreTrainedModel",
    "StreamVGGTSession",
    "StreamingReconstructionPipeline",
    "convert_official_checkpoint",
    "depth_to_world_points",
    "extrinsics_intrinsics_to_pose_encoding",
    "load_state_dict_file",
    "open_frame_source",
    "pose_encoding_to_extrinsics_intrinsics",
    "upstream_cache_config",
]
