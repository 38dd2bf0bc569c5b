"""The cache-fidelity benchmark (`streamcache_vggt.eval.fidelity`, `benchmarks/fidelity.py`) at CI size.

Two short leave-and-revisit sequences, two budgets (2 frames per layer and one larger than the stream), the
merge-ratio sweep, the tiny parity-fixture model. Checks the tables' structure and the invariants the cache
design promises (design/cache.md §10): a budget that holds the whole stream gives exactly `none`'s numbers (and
attention recall 1), `merge_ratio = 0` gives `evict`'s and `merge_ratio = 1` gives `merge`'s, rows that resolve to
one setting share one run.
"""

from __future__ import annotations

import json
import sys

import pytest
import torch

from streamcache_vggt.eval.fidelity import (
    MAIN_METHODS,
    FidelityConfig,
    budget_tokens,
    build_variants,
    run_fidelity,
)

FRAMES = 12
BIG = 20  # frames per layer: more than the stream holds


@pytest.fixture(scope="module")
def result(tiny_model, tmp_path_factory):
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("fidelity")
    config = FidelityConfig(
        paths=("loop", "sweep"),
        seeds=(3,),
        num_frames=FRAMES,
        yaw_rate_deg=36.0,  # a lap every 10 frames, a sweep every 7: revisits inside 12 frames
        revisit_min_gap=4,
        budgets=(2, BIG),
        sweep_budget=2,
        sweeps=("merge_ratio",),
        camera_frames=(6,),
        recon_stride=3,
        out_dir=str(out),
    )
    try:
        yield config, run_fidelity(config, tiny_model), out
    finally:
        torch.set_num_threads(previous)


def _rows(tables: str, heading: str) -> list[list[str]]:
    section = tables.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("|")]
    return [[cell.strip() for cell in line.strip("|").split("|")] for line in lines]


def _entry(result, label, budget, group="main"):
    variant = next(v for v in result.variants if v.label == label and v.budget_frames == budget and v.group == group)
    return result.mean[variant.run_key]


def test_tables_have_the_paper_layout(result):
    config, outcome, out = result
    tables = outcome.tables
    for heading in ("Compression strategy, all frames", "Compression strategy, revisit frames", "Relative to `none`",
                    "Attention recall", "Merge ratio r_m (hybrid, CLCES)",
                    "Camera-cache budget: entries per camera cache (hybrid, CLCES)"):
        assert f"## {heading}\n" in tables
    rows = _rows(tables, "Compression strategy, all frames")
    assert rows[0] == ["Budget", "Method", "Abs Rel ↓", "δ<1.25 ↑", "ATE ↓", "RPE-t ↓", "RPE-r (°) ↓", "Acc ↓",
                       "Comp ↓", "NC ↑"]
    body = rows[2:]
    assert [row[:2] for row in body] == [["∞", "none"]] + [
        [f"{budget:g}", label] for budget in config.budgets for label in MAIN_METHODS
    ]
    assert all(len(row) == 10 for row in body)
    assert all(cell != "–" for row in body for cell in row[2:])  # every metric is finite
    sweep = _rows(tables, "Merge ratio r_m (hybrid, CLCES)")[2:]
    assert [row[0] for row in sweep] == [f"merge_ratio = {value}" for value in (0.0, 0.05, 0.15, 0.3, 0.5, 1.0)]
    assert (out / "results.md").read_text() == tables
    saved = json.loads((out / "results.json").read_text())
    assert set(saved["mean"]) == {variant.run_key for variant in outcome.variants}
    for name in ("error_vs_budget.png", "error_over_frames.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(path.name for path in (out / "sequences").iterdir()) == ["loop-3.json", "sweep-3.json"]
    for record in outcome.records:
        assert record["num_frames"] == FRAMES and record["revisit_frames"] > 0
        # none, 5 distinct methods at each budget (OVGGT = evict (ffn) here), 5 new merge ratios, 1 camera row.
        assert record["distinct_runs"] == 1 + 5 * 2 + 5 + 1


def test_budget_holding_the_stream_gives_exactly_none(result):
    _, outcome, _ = result
    none = _entry(outcome, "none", None)
    for label in MAIN_METHODS:
        entry = _entry(outcome, label, BIG)
        assert entry["overall"] == none["overall"], label
        assert entry["revisit"] == none["revisit"], label
        assert entry["per_frame"] == none["per_frame"], label
        assert entry["drift"] == {"depth": 0.0, "world_points": 0.0, "pose_enc": 0.0}, label
        # Nothing is dropped: every share is 1 up to the float64 rounding of the per-layer ratios' mean.
        for share in ("recall", "cache_recall", "retained_recall"):
            assert entry["recall"][share] == pytest.approx(1.0, abs=1e-8), (label, share)
    # A real budget changes the outputs and drops attention mass.
    small = _entry(outcome, "evict (ffn)", 2)
    assert small["drift"]["depth"] > 0 and small["overall"] != none["overall"]
    assert 0.0 < small["recall"]["cache_recall"] < 1.0


def test_merge_ratio_zero_is_evict_and_one_is_merge(result):
    _, outcome, _ = result
    for ratio, label in ((0.0, "evict (clces)"), (1.0, "merge")):
        swept = _entry(outcome, f"merge_ratio = {ratio}", 2, group="merge_ratio")
        reference = _entry(outcome, label, 2)
        for part in ("overall", "revisit", "per_frame", "drift"):
            assert swept[part] == reference[part], (ratio, part)
        assert swept["recall"]["cache_recall"] == reference["recall"]["cache_recall"]
    # Merged tokens count as kept: merge keeps all the cached attention mass, hybrid keeps more than evict.
    assert _entry(outcome, "merge", 2)["recall"]["cache_recall"] == 1.0
    hybrid, evict = _entry(outcome, "hybrid (clces)", 2), _entry(outcome, "evict (clces)", 2)
    assert hybrid["recall"]["cache_recall"] > evict["recall"]["cache_recall"]
    # The default merge ratio row and the main hybrid row resolve to one setting.
    assert _entry(outcome, "merge_ratio = 0.15", 2, group="merge_ratio") == hybrid
    assert _entry(outcome, "OVGGT", 2) == _entry(outcome, "evict (ffn)", 2)


def test_budget_in_frames_per_layer(tiny_model):
    config = tiny_model.config.cache_config
    # 56x42 frames: a 3x4 grid, P = 5 + 12; each anchor protects ceil(0.05 * 12) + 1 = 2 tokens.
    assert budget_tokens(config, 4, 2, (3, 4), 5) == 4 * (2 * 17 + config.anchor_max * 2)
    assert budget_tokens(config, 4, 2.5, (3, 4), 5) == 4 * (43 + config.anchor_max * 2)


def test_bad_configurations_are_rejected():
    with pytest.raises(ValueError, match="Unknown camera paths"):
        FidelityConfig(paths=("orbit",))
    with pytest.raises(ValueError, match="budgets"):
        FidelityConfig(budgets=(0.5,))
    with pytest.raises(ValueError, match="Unknown sweeps"):
        build_variants((2,), 2, sweeps=("merge",))


def test_too_small_camera_budget_fails_before_streaming(tiny_model):
    config = FidelityConfig(paths=("loop",), num_frames=5, budgets=(2,), sweeps=False, camera_frames=(3,))
    with pytest.raises(ValueError, match=r"row '3' \(camera_budget\): camera_budget 48 over 16 camera caches"):
        run_fidelity(config, tiny_model)


def test_cli_reports_errors_in_one_line(capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(__import__("pathlib").Path(__file__).resolve().parents[2] / "benchmarks"))
    sys.modules.pop("fidelity", None)
    import fidelity

    assert fidelity.main(["--model", "tiny", "--paths", "spiral"]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: Unknown camera paths") and "\n" not in error
