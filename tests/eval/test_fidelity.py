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
from pathlib import Path

import pytest
import torch

from streamcache_vggt.eval.fidelity import (
    DEFAULT_POLICIES,
    MAIN_METHODS,
    POLICY_GROUP,
    FidelityConfig,
    budget_tokens,
    build_variants,
    run_fidelity,
)
from streamcache_vggt.hub.policy_choices import policy_options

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
        # none, 5 distinct methods at each budget (OVGGT = evict (ffn) here), 5 new merge ratios, 1 camera row, and
        # the policy comparison's window, infinitevggt and ovggt at each budget (its evict, merge and hybrid are the
        # main rows evict (clces), merge and hybrid (clces): the fixture model's default scorer is clces).
        assert record["distinct_runs"] == 1 + 5 * 2 + 5 + 1 + 3 * 2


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


def _policy_rows(outcome, budget):
    return {v.label: v for v in outcome.variants if v.group == POLICY_GROUP and v.budget_frames == budget}


def test_the_policies_are_compared_at_equal_budgets(result, tiny_model):
    """none / window / infinitevggt / ovggt / evict / merge / hybrid: one table, one plot, the same total budget for
    every policy (the presets' through upstream_cache_config), attention recall for each."""
    config, outcome, out = result
    assert config.policies == DEFAULT_POLICIES
    rows = _rows(outcome.tables, "Memory policies at equal budgets")
    assert rows[0][:2] == ["Budget", "Policy"] and rows[0][-4:] == ["recall", "cache recall", "cache MB", "frames/s"]
    assert [row[:2] for row in rows[2:]] == [["∞", "none"]] + [
        [f"{budget:g}", name] for budget in config.budgets for name in DEFAULT_POLICIES[1:]
    ]
    assert (out / "policies_vs_budget.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    grid = (42 // 14, 56 // 14)
    for record in outcome.records:
        for budget in config.budgets:
            total = budget_tokens(tiny_model.config.cache_config, 4, budget, grid, 5)
            for name, variant in _policy_rows(outcome, budget).items():
                options = record["options"][variant.run_key]
                assert options["budget"] == total, (name, budget)  # equal for every policy
                if name in ("infinitevggt", "ovggt"):
                    assert options == policy_options(name, total)  # the preset at that budget, nothing else
    # Recall of the policies that only evict, read from their (per-head) token identities: a real share at 2 frames
    # per layer, everything at a budget holding the stream (window keeps frame 0 and the latest frames).
    for name in ("window", "infinitevggt", "ovggt"):
        small = outcome.mean[_policy_rows(outcome, 2)[name].run_key]
        assert 0.0 < small["recall"]["cache_recall"] < 1.0, name
        assert small["recall"]["retained_recall"] == small["recall"]["cache_recall"], name  # nothing merged
        assert small["drift"]["depth"] > 0, name
    window_big = outcome.mean[_policy_rows(outcome, BIG)["window"].run_key]
    none = _entry(outcome, "none", None)
    assert window_big["overall"] == none["overall"] and window_big["drift"]["depth"] == 0.0
    assert window_big["recall"]["cache_recall"] == pytest.approx(1.0, abs=1e-8)
    # evict / merge / hybrid of the comparison are the model's own policies: the main rows' runs.
    assert outcome.mean[_policy_rows(outcome, 2)["hybrid"].run_key] == _entry(outcome, "hybrid (clces)", 2)


def test_a_bad_policy_is_refused_before_streaming(capsys):
    with pytest.raises(ValueError, match=r"^`policies`: 'zip' is not a known memory policy; expected a compressor"):
        FidelityConfig(policies=("none", "zip"))
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    import fidelity as benchmark

    with pytest.raises(SystemExit) as exit_info:
        benchmark.main(["--policies", "window,zip"])
    assert exit_info.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(lines) == 1 and "--policies: 'zip' is not a known memory policy" in lines[0]
