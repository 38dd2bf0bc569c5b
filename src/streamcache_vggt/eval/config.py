"""The definition of one benchmark run: :class:`EvaluationConfig` (the flags of ``streamcache-vggt eval``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from ..hub.loading import AUTO_DTYPE, parse_dtype, resolve_device, resolve_dtype
from ..hub.policy_choices import check_policy, is_preset, policy_options
from .registry import METRIC_GROUPS, get_dataset_class

__all__ = ["EvaluationConfig"]


@dataclass
class EvaluationConfig:
    """Everything that defines one benchmark run (the CLI flags of ``streamcache-vggt eval``).

    Options left at ``None`` take the dataset's protocol default (the ``default_*`` attributes of its loader class,
    the loader's own defaults); the resolved values are written into every result file.

    Attributes
    ----------
    dataset : str
        Registry name (``7scenes``, ``nrgbd``, ``eth3d``, ``bonn``, ``kitti``, ``tum``, ``synthetic``).
    root : str, optional
        Dataset root folder (not needed for ``synthetic``).
    model : str, optional
        ``save_pretrained`` folder, Hub repo id or official checkpoint (``.pt`` / ``.pth`` / ``.safetensors``);
        may be omitted when a model object is passed to :func:`run_evaluation`.
    out_dir : str
        Output folder (``sequences/*.json``, ``results.json``, ``results.md``).
    compressor, budget : optional
        The memory policy (a registered compressor, or an upstream preset: ``infinitevggt``, ``ovggt``,
        ``streamvggt``, `policy_choices`) and the token budget (a preset's ``total_budget``); ``None`` keeps the
        model's setting.
    cache_options : dict
        Further ``StreamCacheConfig`` fields (``camera_cache_mode``, ``scorer``, ...), over the policy's.
    frames : int, optional
        Frame cap per sequence: the loader's ``max_frames``.
    stride : int, optional
        Frame stride: the loader's ``stride`` (the protocols' ``kf_every``).
    dataset_options : dict
        Further loader arguments (``depth_file="raw"``, ``split="all"``, ``start=30``, ...).
    metrics : tuple[str, ...], optional
        Metric groups among ``registry.METRIC_GROUPS``; default: the dataset's ``default_metrics``.
    resolution : tuple[int, int], optional
        ``(W, H)`` crop-resize of the loader. Reconstruction needs a model-sized resolution (the predicted points
        must be pixel-aligned with the GT); the default is derived from the model's ``img_size``.
    crop_size : int or "full", optional
        Central crop entering ICP and the reconstruction metrics (224 in the CUT3R family); ``"full"`` = all
        pixels.
    recon_alignment : {"median", "umeyama"}, optional
        Coarse reconstruction alignment (CUT3R family / Pi3).
    recon_frame : {"first_camera", "world"}
        Frame of the median alignment (StreamVGGT / OVGGT keep the first camera).
    recon_backend : {"open3d", "numpy"}
        ICP and normals implementation (Open3D is the reference protocol).
    icp_threshold : float
        ICP max correspondence distance in metres.
    depth_alignment : {"scale", "scale&shift", "metric"}
        Video-depth alignment (every published run uses ``"scale"``).
    dtype : str
        Model weights dtype (``float32``, ``bfloat16``, ``float16``).
    device : str, optional
        Overrides the ``accelerate`` state's device (single-process runs).
    overwrite : bool
        Re-evaluate sequences whose results exist instead of skipping them.
    """

    dataset: str
    root: str | None = None
    model: str | None = None
    out_dir: str = "eval-results"
    compressor: str | None = None
    budget: int | None = None
    cache_options: dict[str, Any] = field(default_factory=dict)
    frames: int | None = None
    stride: int | None = None
    dataset_options: dict[str, Any] = field(default_factory=dict)
    metrics: tuple[str, ...] | None = None
    resolution: tuple[int, int] | None = None
    crop_size: int | Literal["full"] | None = None
    recon_alignment: Literal["median", "umeyama"] | None = None
    recon_frame: Literal["first_camera", "world"] = "first_camera"
    recon_backend: Literal["open3d", "numpy"] = "open3d"
    icp_threshold: float = 0.1
    depth_alignment: Literal["scale", "scale&shift", "metric"] = "scale"
    dtype: str = "float32"
    device: str | None = None
    overwrite: bool = False

    def __post_init__(self) -> None:
        self.dataset = self.dataset.lower()
        get_dataset_class(self.dataset)  # unknown names fail here, listing the known ones
        if self.metrics is not None:
            self.metrics = tuple(self.metrics)
            unknown = sorted(set(self.metrics) - set(METRIC_GROUPS))
            if unknown or not self.metrics:
                given = unknown or "(none given)"
                raise ValueError(f"Unknown metric groups {given}; known: {', '.join(METRIC_GROUPS)}.")
        for name in ("frames", "stride", "budget"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"`{name}` must be a positive integer or None, got {value!r}.")
        if self.resolution is not None:
            if len(self.resolution) != 2 or min(self.resolution) < 1:
                raise ValueError(f"`resolution` must be (W, H) with positive sides, got {self.resolution!r}.")
            self.resolution = (int(self.resolution[0]), int(self.resolution[1]))
        if self.crop_size is not None and self.crop_size != "full":
            if not isinstance(self.crop_size, int) or self.crop_size < 1:
                raise ValueError(f"`crop_size` must be a positive integer, 'full' or None, got {self.crop_size!r}.")
        if self.recon_alignment not in (None, "median", "umeyama"):
            raise ValueError(f"`recon_alignment` must be 'median' or 'umeyama', got {self.recon_alignment!r}.")
        if self.recon_frame not in ("first_camera", "world"):
            raise ValueError(f"`recon_frame` must be 'first_camera' or 'world', got {self.recon_frame!r}.")
        if self.recon_backend not in ("open3d", "numpy"):
            raise ValueError(f"`recon_backend` must be 'open3d' or 'numpy', got {self.recon_backend!r}.")
        if self.depth_alignment not in ("scale", "scale&shift", "metric"):
            raise ValueError(
                f"`depth_alignment` must be 'scale', 'scale&shift' or 'metric', got {self.depth_alignment!r}."
            )
        if not self.icp_threshold > 0:
            raise ValueError(f"`icp_threshold` must be > 0, got {self.icp_threshold}.")
        if str(self.dtype).strip().lower() != AUTO_DTYPE:
            parse_dtype(self.dtype)  # unknown names raise ValueError listing the known ones
        if self.dataset != "synthetic" and self.root is None:
            raise ValueError(f"Dataset {self.dataset!r} needs `root` (the folder holding its files).")
        for key in ("compressor", "budget"):
            if key in self.cache_options:
                raise ValueError(f"Pass `{key}` as its own option, not inside `cache_options`.")
        if self.compressor is not None:
            check_policy(self.compressor, "`compressor`")  # an unknown name fails here, naming every choice

    @property
    def torch_dtype(self) -> torch.dtype:
        """The ``torch.dtype`` of :attr:`dtype` (``"auto"``: `hub.loading.resolve_dtype` on :attr:`device`)."""
        return resolve_dtype(self.dtype, resolve_device(self.device), announce=False)

    def cache_overrides(self, model_budget: int | None = None) -> dict[str, Any]:
        """``StreamCacheConfig`` fields set by this run (``None`` values keep the model's setting); a preset sets
        all of its options, with ``budget`` (else ``model_budget``, the model's) as its total, under
        ``cache_options``."""
        if self.compressor is not None and is_preset(self.compressor):
            return {**policy_options(self.compressor, self.budget, model_budget), **self.cache_options}
        overrides = dict(self.cache_options)
        if self.compressor is not None:
            overrides["compressor"] = self.compressor
        if self.budget is not None:
            overrides["budget"] = self.budget
        return overrides

