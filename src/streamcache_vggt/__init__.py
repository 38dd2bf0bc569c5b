"""StreamCacheVGGT: streaming 3D reconstruction with VGGT / StreamVGGT under a constant-memory KV cache.

Importing the package registers the config and model with transformers' Auto classes.
"""

from transformers import AutoConfig, AutoModel

from .configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig
from .conversion import convert_official_checkpoint, load_state_dict_file
from .geometry import (
    depth_to_world_points,
    extrinsics_intrinsics_to_pose_encoding,
    pose_encoding_to_extrinsics_intrinsics,
)
from .modeling_streamvggt import StreamVGGTModel, StreamVGGTPreTrainedModel
from .outputs import StreamVGGTOutput

__version__ = "0.1.0"

AutoConfig.register(StreamVGGTConfig.model_type, StreamVGGTConfig, exist_ok=True)
AutoConfig.register(StreamCacheConfig.model_type, StreamCacheConfig, exist_ok=True)
AutoModel.register(StreamVGGTConfig, StreamVGGTModel, exist_ok=True)

__all__ = [
    "StreamCacheConfig",
    "StreamVGGTConfig",
    "StreamVGGTModel",
    "StreamVGGTOutput",
    "StreamVGGTPreTrainedModel",
    "convert_official_checkpoint",
    "depth_to_world_points",
    "extrinsics_intrinsics_to_pose_encoding",
    "load_state_dict_file",
    "pose_encoding_to_extrinsics_intrinsics",
]
