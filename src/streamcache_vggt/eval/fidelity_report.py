"""The report of the cache-fidelity benchmark (`fidelity`): the Markdown tables and the PNG plots.

`format_tables` lays the averaged metrics (`fidelity.aggregate`) out like the seed paper's ablations, one row per
cache setting: the compressor tables (all frames, revisit frames, relative to ``none``), attention recall, the sweeps,
the camera-cache study and the policy comparison at equal budgets. `write_plots` draws the error against the budget,
the per-frame error curves and the policy comparison (error, drift and attention recall against the budget, one line
per policy). Both read the averaged metrics only, so they can be re-run on a saved ``results.json``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .fidelity_config import (
    _DRIFT_FIELDS,
    _HEADERS,
    _METRICS,
    _SWEEP_BASE,
    CAMERA_GROUP,
    MAIN_METHODS,
    POLICY_GROUP,
    Variant,
)

__all__ = ["format_tables", "write_plots"]


def _cell(value: float | None, digits: int = 4) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _percent(value: float | None, reference: float | None) -> str:
    if value is None or reference is None or reference == 0:
        return "–"
    return f"{100.0 * (value - reference) / abs(reference):+.1f} %"


def _budget_cell(variant: Variant) -> str:
    return "∞" if variant.budget_frames is None else f"{variant.budget_frames:g}"


def _metric_table(rows: Sequence[Variant], mean: Mapping[str, Any], part: str, first: str) -> list[str]:
    headers = [first, "Budget", "Method"] if first else ["Budget", "Method"]
    headers += [_HEADERS[metric] for metric in _METRICS]
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join([":--"] * (len(headers) - 8) + ["--:"] * 8) + "|"]
    for variant in rows:
        metrics = mean[variant.run_key][part]
        cells = [_budget_cell(variant), variant.label] + [_cell(metrics[metric]) for metric in _METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _policy_table(rows: Sequence[Variant], mean: Mapping[str, Any], reference: Mapping[str, Any]) -> list[str]:
    headers = ["Budget", "Policy", "Abs Rel ↓", "ATE ↓", "Acc ↓", "Abs Rel (rev) ↓", "ATE (rev) ↓", "Abs Rel vs none",
               "depth drift", "pose drift", "recall", "cache recall", "cache MB", "frames/s"]
    lines = ["| " + " | ".join(headers) + " |", "|:--|:--|" + "--:|" * (len(headers) - 2)]
    for variant in sorted(rows, key=lambda row: (row.budget_frames is not None, row.budget_frames or 0)):
        entry = mean[variant.run_key]
        recall = entry.get("recall") or {}
        cells = [_budget_cell(variant), variant.label]
        cells += [_cell(entry["overall"][metric]) for metric in ("Abs Rel", "ATE", "acc")]
        cells += [_cell(entry["revisit"][metric]) for metric in ("Abs Rel", "ATE")]
        cells += [_percent(entry["overall"]["Abs Rel"], reference["overall"]["Abs Rel"])]
        cells += [_cell(entry["drift"][name]) for name in ("depth", "pose_enc")]
        cells += [_cell(recall.get("recall"), 3), _cell(recall.get("cache_recall"), 3)]
        cells += [f"{entry['peak_cache_bytes'] / 1e6:.2f}", _cell(entry.get("fps"), 1)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def format_tables(variants: Sequence[Variant], mean: Mapping[str, Any], settings: Mapping[str, Any]) -> str:
    """The Markdown report: settings, the compressor tables (all frames, revisits, vs ``none``), attention recall,
    the sweeps and the camera study, laid out like the paper's ablations (one row per setting)."""
    main = [variant for variant in variants if variant.group == "main"]
    none = next(variant for variant in main if not variant.bounded)
    reference = mean[none.run_key]
    lines = ["# Cache fidelity against ground truth", ""]
    lines += [f"- {key}: {value}" for key, value in settings.items()]
    lines += [""]

    def section(title: str, body: list[str], note: str | None = None) -> None:
        lines.extend([f"## {title}", ""] + ([note, ""] if note else []) + body + [""])

    section("Compression strategy, all frames", _metric_table(main, mean, "overall", ""),
            "Budget in frames per layer (∞ = `none`, the full cache). Mean over the sequences.")
    section("Compression strategy, revisit frames", _metric_table(main, mean, "revisit", ""),
            "The same runs scored on the revisit frames only (alignment fitted on the whole sequence).")

    if any(variant.bounded for variant in main):  # the main table has compressor rows (not only `none`)
        body = ["| Budget | Method | Abs Rel | ATE | Acc | Abs Rel (revisit) | ATE (revisit) | depth drift "
                "| points drift | pose drift |", "|:--|:--|--:|--:|--:|--:|--:|--:|--:|--:|"]
        for variant in main:
            if not variant.bounded:
                continue
            entry = mean[variant.run_key]
            cells = [_budget_cell(variant), variant.label]
            cells += [_percent(entry["overall"][m], reference["overall"][m]) for m in ("Abs Rel", "ATE", "acc")]
            cells += [_percent(entry["revisit"][m], reference["revisit"][m]) for m in ("Abs Rel", "ATE")]
            cells += [_cell(entry["drift"][name]) for name in _DRIFT_FIELDS]
            body.append("| " + " | ".join(cells) + " |")
        section("Relative to `none`", body, "Change of the error metrics against the full cache (positive = worse), "
                "and the relative L2 drift ‖x − x_none‖ / ‖x_none‖ of the raw outputs over the whole stream.")

    recall_rows = [variant for variant in main if variant.bounded and "recall" in mean[variant.run_key]]
    if recall_rows:
        budgets = sorted({float(v.budget_frames) for v in main if v.bounded and v.budget_frames is not None})
        body = ["| Method | " + " | ".join(f"{b:g} frames" for b in budgets) + " |",
                "|:--|" + "--:|" * len(budgets)]
        for label in MAIN_METHODS:
            cells = [label]
            for budget in budgets:
                match = [v for v in main if v.label == label and v.budget_frames == budget]
                entry = mean[match[0].run_key].get("recall") if match else None
                cells.append(
                    "–" if entry is None else
                    f"{entry['recall']:.3f} / {entry['cache_recall']:.3f} / {entry['retained_recall']:.3f}"
                )
            body.append("| " + " | ".join(cells) + " |")
        section("Attention recall", body, "recall / cache recall / retained recall (see docs/cache.md): share of the "
                "full-cache attention mass on kept tokens, over all keys / over the cached keys only / over the cached "
                "keys, counting merged tokens as lost. 1 = nothing the model attends to was dropped.")
        sweep_budget = settings.get("sweep budget (frames per layer)")
        per_layer = [v for v in main if v.bounded and v.budget_frames == sweep_budget and "recall" in mean[v.run_key]]
        if per_layer:
            layers = len(mean[per_layer[0].run_key]["recall"]["per_layer_cache"])
            body = ["| Method | " + " | ".join(f"L{index}" for index in range(layers)) + " |",
                    "|:--|" + "--:|" * layers]
            for variant in per_layer:
                values = mean[variant.run_key]["recall"]["per_layer_cache"]
                body.append("| " + variant.label + " | " + " | ".join(f"{value:.3f}" for value in values) + " |")
            section(f"Cache recall per global layer ({sweep_budget:g} frames per layer)", body)

    policies = [variant for variant in variants if variant.group == POLICY_GROUP]
    if policies:
        section("Memory policies at equal budgets", _policy_table(policies, mean, reference),
                "Every policy at the same total budget (tokens: the settings above); `none` is the full cache. Error "
                "against the ground truth, drift = ‖x − x_none‖ / ‖x_none‖ of the raw outputs (the error against the "
                "unbounded stream), recall / cache recall as above (– where not replayed). The presets keep their "
                "camera caches as the upstream codes do: `infinitevggt` unbounded, `ovggt` within its camera budget.")

    titles = {
        "merge_ratio": "Merge ratio r_m (hybrid, CLCES)",
        "clces_lambda": "CLCES strength λ (hybrid)",
        "clces_window": "CLCES window W (hybrid)",
        "dap": "Dynamic anchor protection (hybrid, CLCES)",
        "budget_allocation": "Per-layer budget allocation (hybrid, CLCES)",
        CAMERA_GROUP: "Camera-cache budget: entries per camera cache (hybrid, CLCES)",
    }
    for group, title in titles.items():
        rows = [variant for variant in variants if variant.group == group]
        if not rows:
            continue
        headers = ["Setting", "Abs Rel ↓", "δ<1.25 ↑", "ATE ↓", "RPE-r (°) ↓", "Acc ↓", "Abs Rel (rev) ↓",
                   "ATE (rev) ↓", "cache recall ↑"]
        body = ["| " + " | ".join(headers) + " |", "|:--|" + "--:|" * (len(headers) - 1)]
        for variant in rows:
            entry = mean[variant.run_key]
            recall = entry.get("recall", {}).get("cache_recall")
            cells = [variant.label] + [_cell(entry["overall"][m]) for m in ("Abs Rel", "δ < 1.25", "ATE",
                                                                             "RPE_rot_deg", "acc")]
            cells += [_cell(entry["revisit"]["Abs Rel"]), _cell(entry["revisit"]["ATE"]), _cell(recall, 3)]
            body.append("| " + " | ".join(cells) + " |")
        note = f"At {rows[0].budget_frames:g} frames per layer; the other settings as `{_SWEEP_BASE}`."
        section(title, body, note)
    return "\n".join(lines).rstrip() + "\n"


def write_plots(variants: Sequence[Variant], mean: Mapping[str, Any], out_dir: Path,
                revisit: Sequence[bool] | None, sweep_budget: float) -> list[str]:
    """``error_vs_budget.png`` (per compressor) and ``error_over_frames.png`` (at the sweep budget), when the main
    table has bounded rows, and ``policies_vs_budget.png`` when the policy comparison ran."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    main = [variant for variant in variants if variant.group == "main"]
    policies = [variant for variant in variants if variant.group == POLICY_GROUP]
    paths = [_policy_plot(plt, policies, mean, out_dir / "policies_vs_budget.png")] if policies else []
    budgets = sorted({float(v.budget_frames) for v in main if v.bounded and v.budget_frames is not None})
    if not budgets:
        return [str(path) for path in paths]
    none = next(variant for variant in main if not variant.bounded)
    panels = [("overall", "Abs Rel", "depth Abs Rel"), ("overall", "ATE", "ATE"), ("revisit", "ATE", "ATE, revisits"),
              ("overall", "acc", "Acc")]
    figure, axes = plt.subplots(1, len(panels), figsize=(13, 3.2), dpi=80)
    for axis, (part, metric, title) in zip(axes, panels):
        for label in MAIN_METHODS:
            values = []
            for budget in budgets:
                match = [v for v in main if v.label == label and v.budget_frames == budget]
                value = mean[match[0].run_key][part][metric] if match else None
                values.append(np.nan if value is None else value)
            axis.plot(budgets, values, marker="o", label=label, linestyle="--" if label == "OVGGT" else "-")
        reference = mean[none.run_key][part][metric]
        if reference is not None:
            axis.axhline(reference, color="black", linestyle=":", label="none (full cache)")
        _budget_axis(axis, budgets, "budget (frames per layer)", title)
    axes[0].legend(fontsize=7)
    figure.tight_layout()
    paths.append(out_dir / "error_vs_budget.png")
    figure.savefig(paths[-1])
    plt.close(figure)

    figure, axes = plt.subplots(2, 1, figsize=(10, 5), dpi=80, sharex=True)
    rows = [none] + [v for v in main if v.bounded and v.budget_frames == sweep_budget]
    for variant in rows:
        curves = mean[variant.run_key]["per_frame"]
        style = {"color": "black", "linestyle": ":"} if not variant.bounded else {}
        axes[0].plot(curves["abs_rel"], label=variant.label, linewidth=0.9, **style)
        axes[1].plot(curves["position_error"], label=variant.label, linewidth=0.9, **style)
    if revisit is not None:
        flags = np.asarray(revisit, dtype=bool)
        for axis in axes:
            low, high = axis.get_ylim()
            axis.fill_between(np.arange(flags.size), low, high, where=flags, color="grey", alpha=0.15, step="mid")
            axis.set_ylim(low, high)
    axes[0].set_ylabel("Abs Rel")
    axes[1].set_ylabel("position error")
    axes[1].set_xlabel("frame (grey: revisit frames of the first sequence)")
    axes[0].set_title(f"per-frame error, mean over sequences, {sweep_budget:g} frames per layer")
    axes[0].legend(fontsize=7, ncol=4)
    figure.tight_layout()
    paths.append(out_dir / "error_over_frames.png")
    figure.savefig(paths[-1])
    plt.close(figure)
    return [str(path) for path in paths]


def _budget_axis(axis: Any, budgets: Sequence[float], label: str, title: str) -> None:
    """A panel against the budget: log-2 axis, one tick per measured budget."""
    axis.set_xscale("log", base=2)
    axis.set_xticks(budgets, [f"{b:g}" for b in budgets])
    axis.set_xlabel(label)
    axis.set_title(title)


def _policy_plot(plt, rows: Sequence[Variant], mean: Mapping[str, Any], path: Path) -> Path:
    """``policies_vs_budget.png``: per policy against the budget, depth Abs Rel, ATE on the revisits, the depth
    drift from ``none`` and the cache recall (an unbounded policy as a horizontal line)."""
    budgets = sorted({float(v.budget_frames) for v in rows if v.budget_frames is not None})
    panels = [(("overall", "Abs Rel"), "depth Abs Rel"), (("revisit", "ATE"), "ATE, revisits"),
              (("drift", "depth"), "depth drift from none"), (("recall", "cache_recall"), "cache recall")]
    figure, axes = plt.subplots(1, len(panels), figsize=(14, 3.4), dpi=80)
    labels = list(dict.fromkeys(variant.label for variant in rows))
    for axis, ((part, metric), title) in zip(axes, panels):
        for label in labels:
            matches = {v.budget_frames: v for v in rows if v.label == label}
            if None in matches:  # unbounded: the full cache's value at every budget
                value = (mean[matches[None].run_key].get(part) or {}).get(metric)
                if part == "recall" and value is None:
                    value = 1.0  # nothing dropped
                if value is not None:
                    axis.axhline(value, color="black", linestyle=":", label=f"{label} (unbounded)")
                continue
            values = []
            for budget in budgets:
                entry = mean[matches[budget].run_key] if budget in matches else {}
                value = (entry.get(part) or {}).get(metric)
                values.append(np.nan if value is None else value)
            axis.plot(budgets, values, marker="o", label=label)
        _budget_axis(axis, budgets, "budget (frames per layer, equal for all)", title)
    axes[0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)
    return path
