"""StreamCacheVGGT: streaming 3D reconstruction with VGGT / StreamVGGT under a constant-memory KV cache.

Importing the package registers the config, model and image processor with transformers' Auto classes and the
``"streaming-3d-reconstruction"`` pipeline task with the pipeline registry.
"""

from pathlib import Path

from transformers import AutoConfig, AutoImageProcessor, AutoModel
from transformers.pipelines import PIPELINE_REGISTRY

from .cache_streamvggt import StreamVGGTCache
from .checkpoints import load_state_dict_file
from .configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig
from .conversion import convert_official_checkpoint
from .frame_sources import open_frame_source
from .geometry import (
    depth_to_world_points,
    extrinsics_intrinsics_to_pose_encoding,
    pose_encoding_to_extrinsics_intrinsics,
)
from .image_processing_streamvggt import StreamVGGTImageProcessor
from .modeling_streamvggt import StreamVGGTModel, StreamVGGTPreTrainedModel
from .outputs import StreamVGGTOutput
from .pipeline_streamvggt import STREAMING_RECONSTRUCTION_TASK, StreamingReconstructionPipeline
from .stream_session import StreamVGGTSession

__version__ = "0.1.0"

# A small causal StreamVGGT trained on the package's synthetic rooms (offline demo; see model_cards/demo.md):
# `StreamVGGTModel.from_pretrained(streamcache_vggt.DEMO_MODEL)`, or `--model demo` on the command line.
DEMO_MODEL = str(Path(__file__).resolve().parent / "demo_model")

AutoConfig.register(StreamVGGTConfig.model_type, StreamVGGTConfig, exist_ok=True)
AutoConfig.register(StreamCacheConfig.model_type, StreamCacheConfig, exist_ok=True)
AutoModel.register(StreamVGGTConfig, StreamVGGTModel, exist_ok=True)
AutoImageProcessor.register(StreamVGGTConfig, image_processor_classes={"pil": StreamVGGTImageProcessor}, exist_ok=True)
# Import-time registration needs the package imported; `hub_export.export_for_hub` also writes `custom_pipelines`
# into the saved config so that `pipeline(..., trust_remote_code=True)` works without it.
PIPELINE_REGISTRY.register_pipeline(
    STREAMING_RECONSTRUCTION_TASK, pipeline_class=StreamingReconstructionPipeline, pt_model=AutoModel
)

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
]
