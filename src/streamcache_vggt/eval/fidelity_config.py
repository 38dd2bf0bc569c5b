"""Settings of the cache-fidelity benchmark: the compared methods and sweeps, the variants, budgets and the config.

Split from `fidelity` (which streams, scores and reports); see its docstring for what the benchmark measures.

Budgets are given in **frames per layer**: a budget of ``f`` frames gives every global layer
``ceil(f * P) + anchor_max * anchor_share`` tokens (``P`` tokens per frame; the second term is the room the
history anchors' protected tokens need, so ``f`` counts frame 0 plus ``f - 1`` frames of free room), and the total
``budget`` is ``L`` times that. Camera caches get ``camera_frames`` entries each when a study row says so, else the
model's ``camera_budget``.

The **policy comparison** (group ``"policies"``) streams memory policies chosen by name (`policy_choices`: the
registered compressors and the upstream presets) at *equal* budgets: every policy's total ``budget`` is computed from
the model's cache settings (its anchor room included), whatever the policy protects, and a preset gets it as its
``total_budget`` through `upstream_cache_config`. The presets keep their camera caches as upstream: InfiniteVGGT's
unbounded, OVGGT's within its own camera budget.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ..cache_budget import anchor_share
from ..configuration_streamvggt import StreamCacheConfig
from ..hub.policy_choices import check_policy, is_preset, preset_options
from .long_sequences import REVISIT_PATHS

#: The compared settings (cache overrides on top of the model's cache config).
MAIN_METHODS: dict[str, dict[str, Any]] = {
    "evict (ffn)": {"compressor": "evict", "scorer": "ffn"},
    "evict (clces)": {"compressor": "evict", "scorer": "clces"},
    "merge": {"compressor": "merge", "scorer": "clces"},
    "hybrid (ffn)": {"compressor": "hybrid", "scorer": "ffn"},
    "hybrid (clces)": {"compressor": "hybrid", "scorer": "clces"},
    # OVGGT: FFN-residual scores, key diversity for old tokens, eviction, the dynamic per-layer split and anchor
    # protection. OVGGT's own DAP constants are not recorded in design/cache.md; the package's (= the seed
    # paper's) are used, so with a default cache config this is the same setting as "evict (ffn)".
    "OVGGT": {
        "compressor": "evict",
        "scorer": "ffn",
        "budget_allocation": "dynamic",
        "anchor_tau": 0.2,
        "anchor_eta": 0.05,
        "anchor_max": 3,
        "anchor_min_interval": 100,
    },
}

#: The paper's sweeps, each on top of ``hybrid (clces)`` at the sweep budget: (group, option, values).
SWEEPS: tuple[tuple[str, str, tuple[Any, ...]], ...] = (
    ("merge_ratio", "merge_ratio", (0.0, 0.05, 0.15, 0.3, 0.5, 1.0)),
    ("clces_lambda", "clces_lambda", (0.0, 0.25, 0.5, 1.0)),
    ("clces_window", "clces_window", (1, 3, 5, 8)),
    ("dap", "anchor_max", (3, 0)),
    ("budget_allocation", "budget_allocation", ("dynamic", "uniform")),
)
CAMERA_GROUP = "camera_budget"
#: The policy comparison: the memory policies compared at equal budgets, by `policy_choices` name (``none``, the
#: full cache, is the shared unbounded row of every table).
POLICY_GROUP = "policies"
DEFAULT_POLICIES = ("none", "window", "infinitevggt", "ovggt", "evict", "merge", "hybrid")
_SWEEP_BASE = "hybrid (clces)"
_METRICS = ("Abs Rel", "δ < 1.25", "ATE", "RPE_trans", "RPE_rot_deg", "acc", "comp", "nc")
_HEADERS = {
    "Abs Rel": "Abs Rel ↓",
    "δ < 1.25": "δ<1.25 ↑",
    "ATE": "ATE ↓",
    "RPE_trans": "RPE-t ↓",
    "RPE_rot_deg": "RPE-r (°) ↓",
    "acc": "Acc ↓",
    "comp": "Comp ↓",
    "nc": "NC ↑",
}
_DRIFT_FIELDS = ("depth", "world_points", "pose_enc")


@dataclass(frozen=True)
class Variant:
    """One row of a table: a cache setting at a budget.

    Attributes
    ----------
    label : str
        Row label (``"hybrid (clces)"``, ``"r_m = 0.15"``, ...).
    group : str
        ``"main"``, a sweep group of :data:`SWEEPS` or :data:`CAMERA_GROUP`.
    budget_frames : float, optional
        Budget in frames per layer (``None`` for ``none``).
    options : tuple
        Sorted ``(name, value)`` cache overrides (budget and camera budget excluded).
    camera_frames : int, optional
        Entries per camera cache (``None``: the model's ``camera_budget``).
    preset : str, optional
        The upstream preset of a policy-comparison row: its options are rebuilt by `upstream_cache_config` at the
        row's budget (``options`` shows them without the budget).
    """

    label: str
    group: str
    budget_frames: float | None
    options: tuple[tuple[str, Any], ...]
    camera_frames: int | None = None
    preset: str | None = None

    @property
    def run_key(self) -> str:
        """Identity of the streamed setting: rows with equal keys share one run."""
        options = ",".join(f"{key}={value}" for key, value in self.options)
        preset = "" if self.preset is None else f"|preset={self.preset}"
        return f"{options}|budget={self.budget_frames}|camera={self.camera_frames}{preset}"

    @property
    def bounded(self) -> bool:
        return dict(self.options).get("compressor") != "none"


def build_variants(
    budgets: Sequence[float],
    sweep_budget: float,
    sweeps: bool | Sequence[str] = True,
    camera_frames: Sequence[int] = (),
    methods: Sequence[str] | None = None,
    policies: Sequence[str] = (),
) -> list[Variant]:
    """Every row: ``none``, :data:`MAIN_METHODS` x ``budgets``, the :data:`SWEEPS` (all, none, or the named
    groups), the camera study and the policy comparison (``policies`` x ``budgets``, :data:`POLICY_GROUP`).
    ``methods`` restricts the main rows to some labels of :data:`MAIN_METHODS`."""
    methods = list(MAIN_METHODS) if methods is None else list(methods)
    unknown_methods = sorted(set(methods) - set(MAIN_METHODS))
    if unknown_methods:
        raise ValueError(f"Unknown methods {unknown_methods}; known: {', '.join(MAIN_METHODS)}.")

    def variant(label: str, group: str, budget: float | None, options: Mapping[str, Any], camera=None) -> Variant:
        return Variant(label, group, budget, tuple(sorted(options.items())), camera)

    rows = [variant("none", "main", None, {"compressor": "none"})]
    rows += [variant(label, "main", budget, MAIN_METHODS[label]) for budget in budgets for label in methods]
    base = MAIN_METHODS[_SWEEP_BASE]
    groups = {group for group, _, _ in SWEEPS} if sweeps is True else set(sweeps or ())
    unknown = sorted(groups - {group for group, _, _ in SWEEPS})
    if unknown:
        raise ValueError(f"Unknown sweeps {unknown}; known: {', '.join(group for group, _, _ in SWEEPS)}.")
    for group, option, values in SWEEPS:
        if group in groups:
            for value in values:
                label = {"dap": "DAP " + ("on" if value else "off")}.get(group, f"{option} = {value}")
                rows.append(variant(label, group, sweep_budget, base | {option: value}))
    rows += [variant(str(frames), CAMERA_GROUP, sweep_budget, base, frames) for frames in camera_frames]
    rows += policy_variants(budgets, policies)
    return rows


def policy_variants(budgets: Sequence[float], policies: Sequence[str]) -> list[Variant]:
    """The policy comparison's rows: each bounded policy at every budget, an unbounded one (``none``,
    ``streamvggt``) once."""
    rows = []
    for name in policies:
        check_policy(name, "policies:")
        if is_preset(name):
            options = {key: value for key, value in preset_options(name, None).items() if key != "budget"}
            preset: str | None = name
        else:
            options, preset = {"compressor": name}, None
        sizes = [None] if options["compressor"] == "none" else list(budgets)
        rows += [Variant(name, POLICY_GROUP, budget, tuple(sorted(options.items())), None, preset) for budget in sizes]
    return rows


def budget_tokens(cache_config: StreamCacheConfig, num_layers: int, frames: float, grid: tuple[int, int],
                  patch_start_idx: int) -> int:
    """Total ``budget`` for ``frames`` frames per layer (see the module docstring)."""
    tokens_per_frame = patch_start_idx + grid[0] * grid[1]
    anchors = cache_config.anchor_max * anchor_share(cache_config.anchor_eta, grid)
    per_layer = math.ceil(frames * tokens_per_frame) + anchors
    return num_layers * per_layer


def _camera_caches(model_config, cache_config: StreamCacheConfig) -> tuple[int, int]:
    """``(number of camera caches, entries per frame)`` of the camera-cache mode."""
    if cache_config.camera_cache_mode == "exact":
        return model_config.camera_trunk_depth * model_config.camera_iterations, 1
    return model_config.camera_trunk_depth, model_config.camera_iterations


@dataclass
class FidelityConfig:
    """One fidelity benchmark run (the flags of ``benchmarks/fidelity.py``).

    Attributes
    ----------
    paths, seeds : sequence
        One long sequence per ``(path, seed)`` pair of the cartesian product.
    num_frames : int
        Frames per sequence.
    image_size : tuple[int, int], optional
        Rendered ``(W, H)``; default ``W = img_size``, ``H`` = 3/4 of it rounded to the patch size.
    yaw_rate_deg : float
        Camera motion per frame.
    revisit_min_gap : int
        Fewest frames between a view and its revisit (see :func:`.long_sequences.revisit_frames`).
    budgets : sequence of float
        Budgets in frames per layer for the main table.
    sweep_budget : float
        Budget of the sweeps and of the camera study.
    methods : sequence of str, optional
        Main-table rows (labels of :data:`MAIN_METHODS`; default all).
    sweeps : bool or sequence of str
        Run the paper's sweeps (``True``: all; or the group names of :data:`SWEEPS`).
    camera_frames : sequence of int
        Entries per camera cache for the camera-budget study (empty: no study).
    policies : sequence of str
        The policy comparison: memory policies by `policy_choices` name (default :data:`DEFAULT_POLICIES`; empty:
        none), each at every budget of ``budgets``, all with the same total budget.
    attention_recall : bool
        Replay bounded settings on the full-cache run and measure attention recall.
    recall_groups : sequence of str
        The row groups replayed for attention recall (``"main"``, sweep groups); each replayed setting costs about
        a quarter of a streamed run's time.
    recon_stride, pixel_stride : int
        Frame and pixel subsampling of the reconstruction metrics.
    recon_backend : {"open3d", "numpy"}
        ICP / normals implementation.
    out_dir : str, optional
        Results folder (nothing is written when ``None``).
    device : str, optional
        Overrides the accelerate device.
    plots : bool
        Write the PNG plots (needs matplotlib).
    """

    paths: Sequence[str] = REVISIT_PATHS
    seeds: Sequence[int] = (0,)
    num_frames: int = 300
    image_size: tuple[int, int] | None = None
    yaw_rate_deg: float = 2.0
    revisit_min_gap: int = 10
    budgets: Sequence[float] = (2, 4, 8, 16)
    sweep_budget: float = 4
    methods: Sequence[str] | None = None
    sweeps: bool | Sequence[str] = True
    camera_frames: Sequence[int] = ()
    policies: Sequence[str] = DEFAULT_POLICIES
    attention_recall: bool = True
    recall_groups: Sequence[str] = ("main", "merge_ratio", POLICY_GROUP)
    recon_stride: int = 5
    pixel_stride: int = 2
    recon_backend: str = "open3d"
    out_dir: str | None = None
    device: str | None = None
    plots: bool = True

    def __post_init__(self) -> None:
        unknown = sorted(set(self.paths) - set(REVISIT_PATHS))
        if unknown or not self.paths:
            raise ValueError(f"Unknown camera paths {unknown or '(none given)'}; known: {', '.join(REVISIT_PATHS)}.")
        if not self.seeds:
            raise ValueError("Give at least one seed.")
        if self.num_frames < 3:
            raise ValueError(f"`num_frames` must be >= 3 (pose metrics), got {self.num_frames}.")
        if not self.budgets or min(self.budgets) < 1:
            raise ValueError(f"`budgets` must be >= 1 frame per layer, got {list(self.budgets)}.")
        if self.sweep_budget < 1:
            raise ValueError(f"`sweep_budget` must be >= 1 frame per layer, got {self.sweep_budget}.")
        if self.camera_frames and min(self.camera_frames) < 1:
            raise ValueError(f"`camera_frames` must be positive, got {list(self.camera_frames)}.")
        if self.recon_stride < 1 or self.pixel_stride < 1:
            raise ValueError("`recon_stride` and `pixel_stride` must be >= 1.")
        for name in self.policies:
            check_policy(name, "`policies`:")

    def sequence_specs(self) -> list[tuple[str, int]]:
        return [(path, int(seed)) for seed in self.seeds for path in self.paths]


@dataclass
class FidelityResult:
    """What :func:`run_fidelity` returns (complete on the main process).

    Attributes
    ----------
    variants : list[Variant]
        Every table row.
    records : list[dict]
        Per-sequence records (``runs``: run key -> metrics; ``recall``: run key -> attention recall).
    mean : dict
        Run key -> metrics averaged over sequences.
    tables : str
        The Markdown tables.
    settings : dict
        What was run (model, sizes, budgets in tokens).
    plots : list[str]
        PNG files written.
    """

    variants: list[Variant]
    records: list[dict[str, Any]]
    mean: dict[str, Any]
    tables: str
    settings: dict[str, Any] = field(default_factory=dict)
    plots: list[str] = field(default_factory=list)


def default_image_size(model_config) -> tuple[int, int]:
    """``(W, H)``: the model's ``img_size`` wide, 3/4 of it high, both multiples of the patch size."""
    patch = model_config.patch_size
    width = model_config.img_size // patch * patch
    return width, max(patch, int(round(width * 0.75 / patch)) * patch)
