"""rliable aggregates of the benchmark (pmp_agents.benchmark.aggregate) against hand
computations on a toy score matrix, and the normalised scores of a toy results object."""

import numpy as np
import pytest

pytest.importorskip("rliable")

from pmp_agents.benchmark.aggregate import rliable_aggregates, score_matrices  # noqa: E402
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
