"""Protocol resolution: the loader a run uses, every runner option resolved against the dataset's defaults, and
the signature that identifies a run's results (for resuming).

Per-dataset defaults are attributes of the loader classes (``default_metrics``, ``default_crop_size``,
``default_recon_alignment``, ``default_aspect``); the frame options ``stride`` / ``frames`` of the run map onto the
loaders' shared ``stride`` / ``max_frames`` arguments.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, cast

from ..hub.policy_choices import model_budget
from .config import EvaluationConfig
from .datasets.base import BaseSequenceDataset
from .registry import get_dataset_class
from .results import RESULT_FORMAT_VERSION, jsonable

if TYPE_CHECKING:
    from ..modeling_streamvggt import StreamVGGTModel

__all__ = ["build_dataset_for_run", "cache_settings", "evaluation_protocol", "run_signature"]


def build_dataset_for_run(config: EvaluationConfig, model_config: Any) -> BaseSequenceDataset:
    """The loader of a run: ``dataset_options`` plus the run's ``stride`` / ``frames`` and default resolution.

    Parameters
    ----------
    config : EvaluationConfig
        The run.
    model_config : StreamVGGTConfig
        Its ``img_size`` / ``patch_size`` give the default crop-resize of reconstruction datasets.

    Raises
    ------
    ValueError
        For options the loader does not take (named), or one setting given twice.
    """
    cls = get_dataset_class(config.dataset)
    kwargs = dict(config.dataset_options)
    for flag, option, value in (("stride", "stride", config.stride), ("frames", "max_frames", config.frames)):
        if value is None:
            continue
        if option not in cls.frame_options:
            raise ValueError(
                f"Dataset {config.dataset!r} has no frame {flag} option: its protocol fixes the frames it takes "
                f"(frame options: {', '.join(cls.frame_options)})."
            )
        if option in kwargs:
            raise ValueError(f"`{flag}` and dataset option {option!r} set the same thing; pass only one.")
        kwargs[option] = value
    if "resolution" in kwargs and config.resolution is not None:
        raise ValueError("`resolution` was given both as a runner option and as a dataset option; pass only one.")
    resolution = config.resolution or kwargs.pop("resolution", None)
    if resolution is None and cls.default_aspect is not None:
        # Reconstruction needs pixel-aligned predictions: frames are crop-resized to a size the model takes as is.
        patch, width = model_config.patch_size, model_config.img_size
        resolution = (width, max(patch, int(round(width * cls.default_aspect / patch)) * patch))
    kwargs["resolution"] = None if resolution is None else tuple(int(side) for side in resolution)
    try:
        return cls(config.root, **kwargs)
    except TypeError as error:  # an option the loader does not take (the message names it) or of the wrong type
        raise ValueError(f"Invalid option for dataset {config.dataset!r}: {error}.") from None


def evaluation_protocol(config: EvaluationConfig, dataset: BaseSequenceDataset) -> dict[str, Any]:
    """Every runner-side option that affects the numbers, resolved against the dataset's defaults."""
    metrics = config.metrics or dataset.default_metrics
    if not metrics:
        raise ValueError(f"Dataset {config.dataset!r} (task {dataset.task!r}) has no default metrics; pass `metrics`.")
    if config.crop_size is None:
        crop_size = dataset.default_crop_size
    else:
        crop_size = None if config.crop_size == "full" else config.crop_size
    protocol: dict[str, Any] = {"metrics": list(metrics), "input_resize": "long side = img_size, floor to patch"}
    if "recon" in metrics:
        protocol.update(
            {
                "recon_alignment": config.recon_alignment or dataset.default_recon_alignment,
                "recon_frame": config.recon_frame,
                "crop_size": crop_size,
                "icp_threshold": config.icp_threshold,
                "recon_backend": config.recon_backend,
                "confidence_filter": None,  # no standard protocol filters by confidence (evaluation_protocol.md §8.4)
            }
        )
    if "depth" in metrics:
        protocol.update(
            {
                "depth_alignment": config.depth_alignment,
                "max_depth": dataset.max_depth,
                "post_clip_max": dataset.post_clip_max,
                "depth_head": "depth",
            }
        )
    if "pose" in metrics:
        protocol.update({"pose_alignment": "sim3", "rpe_delta": 1})
    return protocol


def cache_settings(model: StreamVGGTModel, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The full resolved cache config of the stream (unknown fields raise ``ValueError``)."""
    from ..configuration_streamvggt import StreamCacheConfig
    from ..stream_loop import resolve_cache_config

    base = cast(StreamCacheConfig, model.config.cache_config)  # a dict only before the config's __post_init__
    try:
        resolved = resolve_cache_config(base, None, **overrides)
    except TypeError as error:  # unknown field names: a user error, reported as such
        raise ValueError(str(error)) from None
    names = StreamCacheConfig.option_names()
    return {key: value for key, value in resolved.to_dict().items() if key in names}


def run_signature(
    config: EvaluationConfig,
    dataset: BaseSequenceDataset,
    protocol: Mapping[str, Any],
    model: StreamVGGTModel,
    model_id: str,
) -> dict[str, Any]:
    """What identifies a run's results: a folder's records are resumed only when their signature is equal."""
    return jsonable(
        {
            "format_version": RESULT_FORMAT_VERSION,
            "dataset": dataset.protocol(),
            "evaluation": protocol,
            "model": model_id,
            "dtype": str(config.torch_dtype).removeprefix("torch."),
            "cache": cache_settings(model, config.cache_overrides(model_budget(model))),
        }
    )
