"""StreamVGGT / VGGT as a transformers `PreTrainedModel`.

``StreamVGGTModel`` wires the aggregator and the heads like VGGT's top model: one call per head, heads behind the
``enable_*`` flags. ``forward`` runs offline VGGT (bidirectional), the StreamVGGT frame-causal batch forward, or a
streaming step of a `StreamVGGTSession` (``session=``, the one way to stream, as sam2_video's inference session);
``stream`` is the generate-like frame loop. The model builds its sessions (``new_session``) and loads saved ones
(``load_session``), handing the session module what it needs of the model.
"""

from __future__ import annotations

import logging
import math
import os
from typing import TYPE_CHECKING, Any

import torch
from torch import nn
from transformers import PreTrainedModel
from transformers import initialization as init

from .cache_streamvggt import StreamVGGTCache
from .configuration_streamvggt import StreamCacheConfig, StreamVGGTConfig
from .geometry import pose_encoding_to_extrinsics_intrinsics
from .head_camera import CameraHead
from .head_dpt import DPTHead
from .input_checks import check_pixel_values
from .loss_vggt import vggt_loss
from .model_aggregator import Aggregator, imagenet_normalisation
from .model_backbone_dinov2 import DinoV2Backbone
from .model_blocks import LayerScale
from .outputs import StreamVGGTOutput
from .precision import FLOAT32_MODULES
from .stream_loop import StreamVGGTStreamingMixin, refuse_cache_arguments, resolve_cache_config
from .stream_session import StreamVGGTSession, restore_session

if TYPE_CHECKING:
    from .head_track import TrackHead

logger = logging.getLogger(__name__)


class StreamVGGTPreTrainedModel(PreTrainedModel):
    config_class = StreamVGGTConfig
    config: StreamVGGTConfig
    base_model_prefix = "streamvggt"
    main_input_name = "pixel_values"
    input_modalities = "video"
    supports_gradient_checkpointing = True
    _supports_sdpa = True
    # Residual blocks and multi-layer-reading heads must stay whole on one device (accelerate device_map).
    _no_split_modules = ["Block", "CameraHead", "DPTHead", "TrackHead"]
    # Modules that stay float32 in a bf16 / fp16 model, each for a measured reason (`precision.FLOAT32_MODULES`,
    # docs/performance.md); `_strict` also covers bf16 (design/hf_conventions.md trap #14).
    _keep_in_fp32_modules_strict = list(FLOAT32_MODULES)
    _skip_keys_device_placement = ["session"]

    @torch.no_grad()
    def _init_weights(self, module: nn.Module) -> None:
        """Initialisation for training from scratch (loading a checkpoint overwrites all of it).

        Linear layers: truncated normal (``initializer_range``), zero bias. Convolutions (patch embedding, DPT):
        PyTorch's default (Kaiming-uniform, a = sqrt(5)), so the dense heads' outputs vary at init. Special tokens:
        normal (``special_token_init_std``); LayerScale: the value its block was built with.
        """
        std = self.config.initializer_range
        token_std = self.config.special_token_init_std
        if isinstance(module, Aggregator):
            init.normal_(module.camera_token, std=token_std)
            init.normal_(module.register_token, std=token_std)
            mean, image_std = imagenet_normalisation()
            init.copy_(module.image_mean, mean)
            init.copy_(module.image_std, image_std)
        elif isinstance(module, DinoV2Backbone):
            init.trunc_normal_(module.pos_embed, std=std)
            init.normal_(module.cls_token, std=1e-6)
            init.normal_(module.register_tokens, std=1e-6)
            init.zeros_(module.mask_token)
        elif isinstance(module, CameraHead):
            init.zeros_(module.empty_pose_tokens)
        elif isinstance(module, LayerScale):
            # DINOv2 blocks start at 1.0, aggregator and camera-trunk blocks at `config.layer_scale_init`.
            init.constant_(module.gamma, module.init_value)
        elif isinstance(module, nn.Linear):
            init.trunc_normal_(module.weight, std=std)
            if module.bias is not None:
                init.zeros_(module.bias)
        elif isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
            init.kaiming_uniform_(module.weight, a=math.sqrt(5))
            if module.bias is not None:
                fan_in, _ = nn.init._calculate_fan_in_and_fan_out(module.weight)
                bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
                init.uniform_(module.bias, -bound, bound)
        else:
            super()._init_weights(module)


class StreamVGGTModel(StreamVGGTStreamingMixin, StreamVGGTPreTrainedModel):
    """VGGT / StreamVGGT: images ``[B, S, 3, H, W]`` in [0, 1] -> cameras, depth and world points per frame."""

    def __init__(self, config: StreamVGGTConfig):
        super().__init__(config)
        self.aggregator = Aggregator(config.aggregator_settings)
        self.camera_head = CameraHead(config.camera_head_settings) if config.enable_camera else None
        self.point_head = DPTHead(config.dpt_head_settings("point")) if config.enable_point else None
        self.depth_head = DPTHead(config.dpt_head_settings("depth")) if config.enable_depth else None
        self.track_head: TrackHead | None = None
        if config.enable_track:
            from .head_track import TrackHead

            self.track_head = TrackHead.from_config(config)
        self._compiled_steps: dict[str, Any] = {}  # torch.compile'd `_predict`, by compile options (not weights)
        self.post_init()

    # -- sessions: the model builds and loads them ----------------------------------------------------------------

    def new_session(
        self,
        cache_config: StreamCacheConfig | dict | None = None,
        compile: bool | dict[str, Any] = False,
        **options: Any,
    ) -> StreamVGGTSession:
        """A fresh `StreamVGGTSession` with the model's cache config updated by ``cache_config`` / ``options``;
        ``compile=True`` (or a dict of `torch.compile` options) compiles every streaming step after the first."""
        resolved = resolve_cache_config(self.config.cache_config, cache_config, **options)
        return StreamVGGTSession(
            self.config, cache_config=resolved, device=self.device, dtype=self.dtype, compile=compile
        )

    def load_session(
        self,
        path: str | os.PathLike[str],
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        compile: bool | dict[str, Any] = False,
    ) -> StreamVGGTSession:
        """Resume a session saved with `StreamVGGTSession.save` (`stream_session.restore_session`).

        Args:
            path: the session file; its saved `model_signature` must be this model's.
            device: where to put the cache (default: the model's device).
            dtype: the dtype the stream runs in, which the cached keys must have (default ``self.dtype``; pass the
                autocast dtype when streaming a float32 model under bf16 / fp16 autocast).
            compile: continue the stream with compiled steps (as for a new session); the restored cache switches to
                static shapes, keeping its tokens and capacities.

        Raises:
            FileNotFoundError: the file does not exist.
            ValueError: the file is not a readable session, its metadata does not fit its tensors or this model, or
                it was saved for a model with another signature (the message names the file and the fields).
        """
        return restore_session(
            path,
            self.config,
            device=torch.device(device) if device is not None else self.device,
            dtype=dtype if dtype is not None else self.dtype,
            tracker_network=self.track_head.tracker if self.track_head is not None else None,
            compile=compile,
        )

    # ------------------------------------------------------------------------------------------------------------

    def _layers_read_by_heads(self) -> set[int]:
        layers = {self.config.depth - 1}  # the camera head reads the last layer
        for head in (self.depth_head, self.point_head, self.track_head):
            if head is not None:
                layers.update(head.layers_read)
        return layers

    def forward(
        self,
        pixel_values: torch.Tensor,
        query_points: torch.Tensor | None = None,
        session: StreamVGGTSession | None = None,
        causal: bool | None = None,
        return_dict: bool = True,
        output_aggregated_tokens: bool = False,
        output_ffn_scores: bool = False,
        labels: dict[str, torch.Tensor] | None = None,
        **kwargs: Any,
    ) -> StreamVGGTOutput | tuple:
        """Run the network on ``pixel_values`` ``[B, S, 3, H, W]`` (or ``[S, 3, H, W]`` for B = 1) in [0, 1].

        Args:
            query_points (`torch.Tensor`, *optional*): ``[B, N, 2]`` (or ``[N, 2]``) pixel (x, y) of points to track
                (needs the track head). In a streaming step they start streaming tracks on the step's first frame,
                kept by the ``session``.
            session (`StreamVGGTSession`, *optional*): the streaming state of the streams (the cache, the streaming
                tracker, the dynamic anchors), like sam2_video's inference session: the S frames are the next frames
                of its B streams. A call with a session is one whole streaming step (cache update, tracks and the
                session's anchors), the same step ``model.stream`` takes per frame; ``model.new_session(...)`` makes
                one. This is the only way to stream: ``cache=`` / ``use_cache=`` raise a `TypeError` naming it.
            causal (`bool`, *optional*): `False` = offline VGGT, `True` = StreamVGGT frame-causal batch forward;
                default ``config.causal``. Streaming (with a session) is always frame-causal.
            output_aggregated_tokens (`bool`, defaults to `False`): also return every aggregator layer (memory heavy).
            output_ffn_scores (`bool`, defaults to `False`): also return the global blocks' FFN-residual token scores
                ``[L, B, S, P]``.
            labels (`dict[str, torch.Tensor]`, *optional*): ground truth for training (VGGT's objective,
                `loss_vggt.py`): ``depth [B, S, H, W]``, ``extrinsics [B, S, 3, 4]`` (camera-from-world, OpenCV),
                ``intrinsics [B, S, 3, 3]``, optional ``world_points [B, S, H, W, 3]``, ``valid_mask [B, S, H, W]``
                and ``weights [B, S, H, W]`` (per-pixel loss weights, e.g. a distillation teacher's confidence). The
                output then carries ``loss`` and ``loss_dict``.
        """
        refuse_cache_arguments(kwargs, "StreamVGGTModel.forward()")
        if kwargs:
            raise TypeError(f"StreamVGGTModel.forward() got unexpected arguments: {sorted(kwargs)}")
        pixel_values = check_pixel_values(pixel_values, self.config.patch_size)
        causal = self.config.causal if causal is None else causal
        cache = session.cache if session is not None else None
        if query_points is not None and self.track_head is None:
            raise ValueError("query_points were given but the model has no track head (config.enable_track=False)")
        if cache is not None:
            # Validate against the stream before any state changes, so a rejected frame leaves the cache intact.
            cache.check_step(pixel_values)

        batch, frames, _, height, width = pixel_values.shape
        if cache is not None:
            patch = self.config.patch_size
            cache.begin_step(frames, height // patch, width // patch, self.config.patch_start_idx, pixel_values.device)
            frame_indices = cache.step_frame_indices
        else:
            frame_indices = torch.arange(frames, device=pixel_values.device)
        keep_layers = None if output_aggregated_tokens else self._layers_read_by_heads()
        predict = self._predict
        if session is not None and session.compile and session.frames_seen > 0:
            # The first frame allocates the cache and runs eagerly; every later step has the same shapes.
            predict = self._compiled_predict(session.compile_options)
        predictions = predict(pixel_values, causal, cache, frozenset(keep_layers or ()), keep_layers is None,
                              output_ffn_scores)
        tokens = predictions.pop("tokens")
        patch_start_idx = self.config.patch_start_idx
        output = StreamVGGTOutput(
            aggregated_tokens=tokens if output_aggregated_tokens else None,
            frame_indices=frame_indices,
            **predictions,
        )
        if self.track_head is not None:
            if session is not None and (query_points is not None or session.tracker is not None):
                self._track_streaming(output, tokens, (height, width), patch_start_idx, query_points, session)
            elif query_points is not None:
                track_list, output.vis, output.track_conf = self.track_head(
                    _cast_tokens(tokens, _weights_dtype(self.track_head)), pixel_values, patch_start_idx, query_points
                )
                output.track_list = tuple(track_list)
                output.track = track_list[-1]

        if labels is not None:
            if cache is not None:
                raise ValueError("labels cannot be combined with a streaming session; train on whole clips")
            losses = vggt_loss(output, labels, self.config.loss_settings)
            output.loss = losses.pop("loss")
            output.loss_dict = {key: value.detach() for key, value in losses.items()}
        if session is not None and cache is not None:
            cache.end_step(frames)
            output.cache = cache
            # The session's own bookkeeping (dynamic anchors) belongs to the step: a caller looping over
            # ``model(x, session=session)`` streams exactly like ``model.stream``.
            session.after_step(output)
        return output if return_dict else output.to_tuple()

    def _predict(
        self,
        pixel_values: torch.Tensor,
        causal: bool,
        cache: StreamVGGTCache | None,
        keep_layers: frozenset[int],
        keep_all: bool,
        output_ffn_scores: bool,
    ) -> dict[str, Any]:
        """The network: aggregator, camera head, DPT heads (the part `torch.compile` compiles when streaming).

        Returns the predictions as a dict of `StreamVGGTOutput` fields plus ``"tokens"`` (the aggregated layers).
        """
        height, width = pixel_values.shape[-2:]
        aggregated = self.aggregator(
            pixel_values,
            causal=causal,
            cache=cache,
            keep_layers=None if keep_all else set(keep_layers),
            return_ffn_scores=output_ffn_scores,
        )
        tokens = aggregated.aggregated_tokens
        patch_start_idx = self.config.patch_start_idx
        predictions: dict[str, Any] = {"tokens": tokens, "ffn_scores": aggregated.ffn_scores}
        # The heads run in their weights' dtype with autocast disabled, whatever the caller's autocast: float32 in a
        # float32 model (as the reference), the `precision.FLOAT32_MODULES` float32 and the others in the compute
        # dtype in a bf16 / fp16 one.
        with torch.autocast(device_type=autocast_device_type(pixel_values.device), enabled=False):
            if self.camera_head is not None:
                head_dtype = self.camera_head.embed_pose.weight.dtype
                pose_enc_list = self.camera_head(
                    _required(tokens[-1])[:, :, 0].to(head_dtype),
                    causal=causal or cache is not None,
                    camera_cache=cache.camera if cache is not None else None,
                )
                predictions["pose_enc_list"] = pose_enc_list
                predictions["pose_enc"] = pose_enc_list[-1]
                predictions["extrinsics"], predictions["intrinsics"] = pose_encoding_to_extrinsics_intrinsics(
                    pose_enc_list[-1], (height, width)
                )
            if self.depth_head is not None:
                head_tokens = _cast_tokens(tokens, self.depth_head.norm.weight.dtype)
                predictions["depth"], predictions["depth_conf"] = self.depth_head(
                    head_tokens, (height, width), patch_start_idx
                )
            if self.point_head is not None:
                head_tokens = _cast_tokens(tokens, self.point_head.norm.weight.dtype)
                predictions["world_points"], predictions["world_points_conf"] = self.point_head(
                    head_tokens, (height, width), patch_start_idx
                )
        return predictions

    def _compiled_predict(self, options: dict[str, Any]) -> Any:
        """`_predict` under `torch.compile` (``fullgraph=True``: a graph break is an error), built once per options."""
        key = repr(sorted(options.items()))
        compiled = self._compiled_steps.get(key)
        if compiled is None:
            compiled = torch.compile(self._predict, fullgraph=True, **options)
            self._compiled_steps[key] = compiled
        return compiled

    def _track_streaming(
        self,
        output: StreamVGGTOutput,
        tokens: tuple[torch.Tensor | None, ...],
        image_size: tuple[int, int],
        patch_start_idx: int,
        query_points: torch.Tensor | None,
        session: StreamVGGTSession,
    ) -> None:
        """Streaming tracks: the query frame plus a bounded window of recent frames (`track_streaming.py`).

        Queries given with a step start new tracks on that step's first frame (the tracker lives on the session);
        later steps continue them.
        """
        from .track_streaming import StreamingTracker

        track_head = self.track_head
        if track_head is None:
            raise ValueError("streaming tracks need the track head (config.enable_track=True)")
        feature_maps = track_head.extract_feature_maps(  # [B, S, C, h, w]
            _cast_tokens(tokens, _weights_dtype(track_head)), image_size, patch_start_idx
        )
        results = []
        for position in range(feature_maps.shape[1]):
            if position == 0 and query_points is not None:
                tracker = StreamingTracker(track_head.tracker, window_size=session.cache_config.track_window)
                session.tracker = tracker
                results.append(tracker.set_queries(feature_maps[:, 0], query_points, image_size))
            elif session.tracker is not None:
                results.append(session.tracker.step(feature_maps[:, position]))
        iterations = len(results[0].coords_list)
        output.track_list = tuple(
            torch.stack([r.coords_list[i] for r in results], dim=1) for i in range(iterations)
        )
        output.track = output.track_list[-1]
        output.vis = torch.stack([r.vis for r in results], dim=1)
        first_conf = results[0].conf
        if first_conf is not None:
            output.track_conf = torch.stack([r.conf for r in results if r.conf is not None], dim=1)


def _required(tokens: torch.Tensor | None) -> torch.Tensor:
    if tokens is None:
        raise RuntimeError("the aggregator did not keep a layer a head reads (keep_layers is out of sync)")
    return tokens

def _weights_dtype(module: nn.Module) -> torch.dtype:
    return next(module.parameters()).dtype



def _cast_tokens(tokens: tuple[torch.Tensor | None, ...], dtype: torch.dtype) -> tuple[torch.Tensor | None, ...]:
    return tuple(t.to(dtype) if t is not None else None for t in tokens)


def autocast_device_type(device: torch.device) -> str:
    # torch.autocast knows "cuda", "cpu", "xpu", "hpu", "mps", "npu" (with torch_npu) ...; fall back to cpu.
    return device.type if device.type in ("cuda", "cpu", "xpu", "hpu", "mps", "npu", "mtia") else "cpu"


__all__ = ["StreamVGGTModel", "StreamVGGTPreTrainedModel", "autocast_device_type"]
