"""The LQR-n scaling study (pmp_agents.benchmark.lqr_scaling): its fit, its bookkeeping and a
quick end-to-end run (tiny budgets) that writes records, the JSON, the figure and the page."""

import json

import numpy as np
import pytest

from pmp_agents.benchmark import lqr_scaling
from pmp_agents.benchmark.lqr_scaling import (
    evals_to_target,
    fit_exponent,
    log_grid,
    main,
    summarise,
)


@pytest.mark.parametrize("exponent", [0.5, 1.0, 2.3])
def test_fit_recovers_a_known_exponent(exponent):
    ns = np.array([2, 4, 8, 16, 32, 64])
    rng = np.random.default_rng(0)
    exact = fit_exponent(ns, 3e4 * ns**exponent)
    assert exact["exponent"] == pytest.approx(exponent, abs=1e-10)
    assert exact["prefactor"] == pytest.approx(3e4, rel=1e-8)
    assert exact["r2"] == pytest.approx(1.0)
    noisy = fit_exponent(ns, 3e4 * ns**exponent * np.exp(rng.normal(0, 0.05, ns.size)))
    assert abs(noisy["exponent"] - exponent) < 0.1
    assert 0.95 < noisy["r2"] < 1.0
    assert fit_exponent([8], [1e5]) is None  # one size: no slope


def test_evals_to_target_takes_the_first_budget_at_or_below_one_percent():
    points = [(4000, 0.3), (1000, 0.5), (16000, 0.009), (8000, 0.0101), (32000, 0.002)]
    assert evals_to_target(points) == 16000
    assert evals_to_target([(1000, None), (2000, 0.02)]) is None
    assert evals_to_target([(1000, 0.01)]) == 1000  # "≤ 1 %" includes the boundary


def test_log_grid_spans_the_range():
    grid = log_grid(1000, 16000, per_octave=2)
    assert grid[0] == 1000 and grid[-1] == 16000 and len(grid) == 9
    assert np.allclose(np.diff(np.log(grid)), np.log(2) / 2, atol=1e-3)
    with pytest.raises(ValueError, match="start"):
        log_grid(0, 10)


def test_summary_flags_sizes_that_did_not_reach_the_target():
    def run(n, evals, gap, curve=None):
        rec = {"kind": "neuralpmp", "n": n, "seed": 0, "multiple": 1, "f_evals": evals,
               "gap_val": gap, "gap_test": gap, "learn_s": 1.0, "predict_ms_per_step": 0.1,
               "peak_rss_mib": 300.0, "rss_before_model_mib": 250.0}  # fmt: skip
        if curve:
            rec["curve"] = {"f_evals": [c[0] for c in curve], "gap": [c[1] for c in curve]}
        return rec

    records = [
        run(2, 1000, 0.005, curve=[(250, 0.2), (500, 0.008)]),
        run(4, 1000, 0.02),
        {**run(4, 4000, 0.004), "multiple": 4},
        run(8, 1000, 0.5),
    ]
    s = summarise(records)
    rows = {r["n"]: r["neuralpmp"] for r in s["rows"]}
    assert rows[2]["evals_to_1pct"] == [500]  # the curve point inside the run
    assert rows[2]["evals_to_1pct_end_of_run"] == [1000]
    assert rows[4]["evals_to_1pct"] == [4000]
    assert rows[8]["evals_to_1pct"] == [None]
    fits = s["fits"]["neuralpmp"]
    assert fits["reached"] == [2, 4] and fits["missed"] == [8]
    assert fits["fit"]["exponent"] == pytest.approx(np.log2(4000 / 500))


@pytest.mark.slow
def test_quick_study_writes_records_json_figure_and_page(tmp_path):
    out, docs = tmp_path / "runs", tmp_path / "docs" / "lqr_scaling.md"
    argv = ["--quick", "--in-process", "--ns", "2", "--multiples", "2", "--ppo-ns", "2",
            "--out", str(out), "--docs", str(docs)]  # fmt: skip
    results = main(argv)
    kinds = sorted(r["kind"] for r in results["records"])
    assert kinds == ["neuralpmp", "neuralpmp", "oracle", "ppo"]
    for rec in results["records"]:
        assert "error" not in rec, rec.get("error")
        assert rec["n"] == 2 and rec["commit"] and "dirty" in rec
    npmp = [r for r in results["records"] if r["kind"] == "neuralpmp"]
    default, larger = sorted(npmp, key=lambda r: r["multiple"])
    assert default["budget"] is None and larger["budget"] == 2 * default["f_evals"]
    # learn stays within its budget (it stops before an iteration that would exceed it)
    assert default["f_evals"] < larger["f_evals"] <= larger["budget"]
    for r in npmp:
        assert r["f_evals"] == r["access_counts"]["total"] > 0
        assert r["learn_s"] > 0 and r["predict_ms_per_step"] > 0
        assert r["peak_rss_mib"] >= r["rss_before_model_mib"] > 0
        assert np.isfinite(r["J_val"]) and r["gap_val"] == pytest.approx(
            r["J_val"] / r["J_star"]["val"] - 1
        )
        assert r["gap_val"] > -1e-6  # nothing beats the exact optimum
    curve = larger["curve"]
    assert len(curve["f_evals"]) == len(curve["gap"]) >= 2
    assert curve["f_evals"] == sorted(curve["f_evals"])
    oracle = next(r for r in results["records"] if r["kind"] == "oracle")
    assert oracle["oracle_s"] > 0 and oracle["gap_test"] > -1e-6
    ppo = next(r for r in results["records"] if r["kind"] == "ppo")
    assert ppo["f_evals"] == ppo["env_steps"] * ppo["f_per_step"]
    cap, per_update = results["protocol"]["ppo_cap_f_evals"], 8 * 16 * ppo["f_per_step"]
    assert cap <= ppo["f_evals"] < cap + per_update  # PPO stops after the update crossing it
    assert ppo["curve"]["f_evals"] and ppo["predict_ms_per_step"] > 0
    # the files: raw JSON next to the page, the figure, and a page that re-renders from it
    raw = docs.parent / "lqr_scaling" / "results.json"
    assert json.loads(raw.read_text())["records"] == results["records"]
    assert (docs.parent / "lqr_scaling" / "scaling.png").stat().st_size > 1000
    page = docs.read_text()
    assert "| n |" in page and "Growth exponent" in page and "Quick mode" in page
    assert "lqr_scaling/scaling.png" in page and default["commit"][:10] in page
    row = next(line for line in page.splitlines() if line.startswith("| 2 |"))
    assert f"{default['f_evals']:,}" in row
    docs.unlink()
    main(["--from-json", str(raw), "--docs", str(docs)])
    assert docs.read_text() == page
    # a second run reuses the cached records (no retraining)
    again = lqr_scaling.main(argv[:-2])
    assert again["records"] == results["records"]
