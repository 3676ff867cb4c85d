"""rliable aggregates of the benchmark (pmp_agents.benchmark.aggregate) against hand
computations on a toy score matrix, and the normalised scores of a toy results object."""

import numpy as np
import pytest

pytest.importorskip("rliable")

from pmp_agents.benchmark.aggregate import (  # noqa: E402
    budget_to_gap,
    rliable_aggregates,
    score_matrices,
)
from pmp_agents.benchmark.config import BenchmarkConfig, EnvSpec  # noqa: E402
from pmp_agents.benchmark.results import BenchmarkResults, EnvResult, RowResult  # noqa: E402
from pmp_agents.benchmark.stats import summarize  # noqa: E402

# runs × tasks
A = np.array([[0.1, 0.9], [0.5, 0.3], [0.7, 0.2], [0.4, 1.0]])
B = np.array([[0.0, 0.8], [0.2, 0.3], [0.6, 0.1], [0.3, 0.5]])


def _iqm(x):
    flat = sorted(x.ravel())
    cut = len(flat) // 4
    middle = flat[cut : len(flat) - cut]
    return sum(middle) / len(middle)


def _prob_improvement(x, y):
    per_task = []
    for t in range(x.shape[1]):
        wins = sum((a > b) + 0.5 * (a == b) for a in x[:, t] for b in y[:, t])
        per_task.append(wins / (len(x) * len(y)))
    return sum(per_task) / len(per_task)


def test_rliable_aggregates_match_hand_computation():
    taus = np.array([0.0, 0.25, 0.5, 1.0])
    agg = rliable_aggregates({"a": A, "b": B}, seed=3, reps=500, taus=taus, pairs=[("a", "b")])
    for key, x in (("a", A), ("b", B)):
        assert agg["iqm"][key]["value"] == pytest.approx(_iqm(x))
        assert agg["mean"][key]["value"] == pytest.approx(x.mean())
        for name in ("iqm", "mean"):
            lo, hi = agg[name][key]["ci"]
            assert lo <= agg[name][key]["value"] <= hi
        profile = [float((x > t).mean()) for t in taus]
        assert agg["profile"][key]["value"] == pytest.approx(profile)
    poi = agg["probability_of_improvement"]["a>b"]
    assert poi["value"] == pytest.approx(_prob_improvement(A, B))
    assert poi["ci"][0] <= poi["value"] <= poi["ci"][1]
    # seeded: the same draws again
    again = rliable_aggregates({"a": A, "b": B}, seed=3, reps=500, taus=taus, pairs=[("a", "b")])
    assert again == agg


def _row(key, j, seed=None, mode=None, default=None):
    stats = {"total_cost": summarize(np.array([j]), n_replicates=10, n_resamples=10)}
    extra = {"default_control_mode": default} if default else {}
    return RowResult(key, key, key, seed, mode, "ok", true_dynamics=stats, extra=extra)


def _env(env_id, rows):
    return EnvResult(EnvSpec(env_id), {}, [0.0, 1.0], rows, 0.0, True)


def test_normalised_scores_of_a_results_object():
    pend = _env(
        "Pendulum-cont",
        [
            _row("zero", 5.0),
            _row("oracle", 1.0),
            _row("ppo", 2.0, seed=0),
            _row("ppo", 3.0, seed=1),
            # the default control mode enters, the other mode does not
            _row("neuralpmp", 1.5, seed=0, mode="sweep", default="sweep"),
            _row("neuralpmp", 4.9, seed=0, mode="open_loop", default="sweep"),
        ],
    )
    car = _env("MountainCar-cont", [_row("zero", 1.7), _row("oracle", 1.7), _row("ppo", 1.7, 0)])
    res = BenchmarkResults(BenchmarkConfig(), {}, {}, {}, [pend, car], 0.0, "now")
    scores, kept, excluded, left_out = score_matrices(res)
    assert kept == ["Pendulum-cont"] and "MountainCar-cont" in excluded[0]
    np.testing.assert_allclose(scores["ppo"], [[0.75], [0.5]])  # (5 − J) / (5 − 1)
    np.testing.assert_allclose(scores["neuralpmp"], [[0.875]])
    assert not left_out


def _curve_row(key, seed, js, final_j, final_evals, budgets=(10, 20, 40)):
    row = _row(key, final_j, seed=seed)
    row.curve = {"budget": list(budgets), "J": list(js), "wall_time_s": [1.0] * len(js)}
    row.extra["J_curve_states"] = final_j
    row.f_evals, row.train_time_s = final_evals, 9.0
    return row


def test_budget_to_gap_reads_the_iqm_of_the_seeds_curves_and_the_final_model():
    oracle = _row("oracle", 1.0)
    oracle.extra["J_curve_states"] = 1.0
    rows = [oracle, _row("zero", 3.0)]
    # gaps per seed at 10 / 20 / 40 evaluations, then the final model at 50-55
    fast = [(1.5, 1.005, 1.001), (1.4, 1.008, 1.002), (1.6, 1.02, 1.003), (1.3, 1.009, 1.0)]
    for seed, js in enumerate(fast):
        rows.append(_curve_row("neuralpmp", seed, js, 1.0, 50 + seed))
    for seed in range(4):  # never within 1 %; its final model (at 100) is its best
        rows.append(_curve_row("ppo", seed, (2.0, 1.5, 1.2), 1.1 + 0.01 * seed, 100))
    res = BenchmarkResults(BenchmarkConfig(), {}, {}, {}, [_env("Pendulum-cont", rows)], 0.0, "")
    out = budget_to_gap(res, reps=200)["Pendulum-cont"]
    npmp, ppo = out["neuralpmp"], out["ppo"]
    # IQM of 4 seeds = mean of the middle two: at 20, gaps 0.5, 0.8, 2, 0.9 % -> 0.85 %
    assert npmp["budget"] == 20 and npmp["seeds"] == 4
    sure, possible = npmp["budget_ci"]
    assert possible <= 20 <= sure
    assert ppo["budget"] is None and ppo["budget_ci"] == [None, None]
    assert ppo["best"]["budget"] == 100  # the final point past the grid
    assert ppo["best"]["iqm"] == pytest.approx(0.115)  # middle two of 10, 11, 12, 13 %
    lo, hi = ppo["best"]["ci"]
    assert lo <= 0.115 <= hi
    assert budget_to_gap(res, reps=200) == budget_to_gap(res, reps=200)  # seeded
    from pmp_agents.benchmark.tables import budget_to_gap_markdown

    res.aggregates = {"budget_to_gap": {"threshold": 0.01, "envs": budget_to_gap(res, reps=200)}}
    text = "\n".join(budget_to_gap_markdown(res))
    assert "to a 1 % gap" in text and "| neuralpmp | 4 | 20 |" in text
    assert "| ppo | 4 | — | —, — |" in text.replace("[", "").replace("]", "")


def test_compute_section_sums_the_trials_and_bounds_the_time_on_n_machines():
    from pmp_agents.benchmark.tables import compute_markdown

    times = {"Pendulum-cont": {"ppo__seed0": 100.0, "ppo__seed1": 300.0, "oracle__seed0": 20.0}}
    machine = {"cpu_count": 2, "trial_times_s": times}
    res = BenchmarkResults(BenchmarkConfig(), {}, {}, machine, [], 0.0, "")
    text = "\n".join(compute_markdown(res))
    assert "3 trials, 7.0 min in all, the longest 300.0 s" in text
    # 1 × 2 CPUs: max(300, 420 / 2) = 300 s .. 210 + 300 = 510 s
    assert "1 × 2 CPUs: 5.0 min–8.5 min" in text
    assert "| Pendulum-cont | ppo | 2 | 200.0 | 300.0 | 400.0 |" in text
    assert compute_markdown(BenchmarkResults(BenchmarkConfig(), {}, {}, {}, [], 0.0, "")) == []
