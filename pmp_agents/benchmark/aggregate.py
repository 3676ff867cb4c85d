"""Aggregates over seeds and envs with the **rliable** library (Agarwal et al., 2021).

Per env and training seed, a learner's normalised score is

    s = (J_zero − J) / (J_zero − J*)

(``J`` its mean true-dynamics cost on the test states, ``J_zero`` zero control's, ``J*`` the
oracle's): 0 = zero control, 1 = the oracle. Envs where the oracle does not beat zero control
by more than ``min_spread`` (relative; MountainCar at ``T = 1``) are left out (listed under
``excluded_envs``). A learner enters with its default control mode's row, and only with
seeds present on every kept env (rliable needs a full ``runs × tasks`` matrix).

rliable computes everything: IQM and mean (``metrics.aggregate_iqm``/``aggregate_mean``) with
stratified-bootstrap CIs (``library.get_interval_estimates``), performance profiles
(``library.score_distributions``) and the probability of improvement
(``metrics.probability_of_improvement``) of NeuralPMP over each RL row. The bootstrap is
seeded: rliable 1.2 resamples with numpy's global generator, so :func:`rliable_aggregates`
seeds it for the call (and restores its state afterwards).

:func:`budget_to_gap`: per env and learner, the first budget of the shared curve grid at
which the IQM over seeds of the gap to the oracle (``J/J* − 1`` on the curve states) is at
most 1 %, with the budgets at which the bootstrap CI's upper and lower ends get there (the
IQM and its CI from rliable, one task).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np

from pmp_agents.benchmark.results import BenchmarkResults, RowResult, jsonable

__all__ = [
    "RL_KEYS", "aggregate_results", "budget_to_gap", "rliable_aggregates", "score_matrices",
]  # fmt: skip

#: the RL rows NeuralPMP is compared with (probability of improvement)
RL_KEYS = ("ppo", "ppo_time", "sac", "sac_time")
_REFERENCE_KEYS = ("zero", "oracle", "random")


def _default_row(rows: list[RowResult]) -> RowResult | None:
    for r in rows:
        default = r.extra.get("default_control_mode")
        if r.ok and (r.control_mode is None or r.control_mode == default):
            return r
    return None


def score_matrices(
    results: BenchmarkResults, min_spread: float = 1e-3
) -> tuple[dict[str, np.ndarray], list[str], list[str], dict[str, str]]:
    """Normalised scores ``{learner: [runs, envs]}``, the env keys kept, the envs left out
    and the learners left out (with why)."""
    per_env: dict[str, dict[str, dict[int, float]]] = {}
    kept, excluded = [], []
    for env in results.envs:
        zero = next((r for r in env.rows if r.key == "zero" and r.ok), None)
        oracle = next((r for r in env.rows if r.key == "oracle" and r.ok), None)
        if zero is None or oracle is None:
            excluded.append(f"{env.key} (needs ok zero and oracle rows)")
            continue
        j0, js = zero.mean_total_cost, oracle.mean_total_cost
        if j0 is None or js is None or (j0 - js) <= min_spread * max(abs(j0), 1e-300):
            excluded.append(f"{env.key} (oracle does not beat zero control)")
            continue
        kept.append(env.key)
        groups: dict[tuple[str, int], list[RowResult]] = {}
        for r in env.rows:
            if r.key not in _REFERENCE_KEYS and r.seed is not None:
                groups.setdefault((r.key, r.seed), []).append(r)
        scores: dict[str, dict[int, float]] = {}
        for (key, seed), rows in groups.items():
            row = _default_row(rows)
            j = None if row is None else row.mean_total_cost
            if j is not None:
                scores.setdefault(key, {})[seed] = (j0 - j) / (j0 - js)
        per_env[env.key] = scores
    out: dict[str, np.ndarray] = {}
    left_out: dict[str, str] = {}
    learners = sorted({k for s in per_env.values() for k in s}, key=_order(results))
    for key in learners:
        seed_sets = [set(per_env[e].get(key, {})) for e in kept]
        common = sorted(set.intersection(*seed_sets)) if seed_sets else []
        if not common:
            left_out[key] = "no seed with an ok row on every kept env"
            continue
        out[key] = np.array([[per_env[e][key][s] for e in kept] for s in common], dtype=float)
    return out, kept, excluded, left_out


def _order(results: BenchmarkResults):
    keys = [r.key for env in results.envs for r in env.rows]
    rank = {k: i for i, k in enumerate(dict.fromkeys(keys))}
    return lambda k: rank.get(k, len(rank))


def rliable_aggregates(
    scores: dict[str, np.ndarray],
    seed: int = 0,
    reps: int = 2000,
    taus: np.ndarray | None = None,
    pairs: list[tuple[str, str]] | None = None,
    level: float = 0.95,
) -> dict[str, Any]:
    """IQM and mean with stratified-bootstrap CIs, performance profiles and probabilities of
    improvement of ``pairs`` (``(x, y)``: P(x > y)), all from rliable.

    :param scores: ``{learner: [runs, tasks]}`` normalised scores.
    :return: ``{"iqm": {k: {"value", "ci"}}, "mean": ..., "profile": {"tau", k: {"value",
        "ci_low", "ci_high"}}, "probability_of_improvement": {"x>y": {"value", "ci"}}}``.
    """
    with _seeded_rliable(seed):
        return _rliable_aggregates(scores, seed, reps, taus, pairs, level)


@contextlib.contextmanager
def _seeded_rliable(seed: int) -> Iterator[None]:
    """rliable's StratifiedBootstrap draws its resamples from numpy's *global* generator
    (np.random.choice; its random_state argument is not used for them): seed that one for
    reproducible intervals, give the caller's global state back afterwards, and silence
    arch's (under rliable) deprecation of the RandomState rliable hands it."""
    state = np.random.get_state()  # noqa: NPY002  (rliable uses the legacy global one)
    np.random.seed(seed)  # noqa: NPY002
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def _rliable_aggregates(scores, seed, reps, taus, pairs, level) -> dict[str, Any]:
    from rliable import library as rly
    from rliable import metrics

    if not scores:
        return {}
    taus = np.linspace(0.0, 1.0, 21) if taus is None else np.asarray(taus, dtype=float)

    def both(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    kw = dict(reps=reps, confidence_interval_size=level)
    point, ci = rly.get_interval_estimates(
        scores, both, random_state=np.random.RandomState(seed), **kw
    )
    out: dict[str, Any] = {"iqm": {}, "mean": {}}
    for k in scores:
        for i, name in enumerate(("iqm", "mean")):
            out[name][k] = {"value": float(point[k][i]), "ci": [float(v) for v in ci[k][:, i]]}
    prof, prof_ci = rly.get_interval_estimates(
        scores,
        lambda x: rly.score_distributions(x, taus),
        random_state=np.random.RandomState(seed + 1),
        **kw,
    )
    out["profile"] = {"tau": taus.tolist()}
    for k in scores:
        out["profile"][k] = {
            "value": prof[k].tolist(),
            "ci_low": prof_ci[k][0].tolist(),
            "ci_high": prof_ci[k][1].tolist(),
        }
    pairs = [(x, y) for x, y in (pairs or []) if x in scores and y in scores]
    out["probability_of_improvement"] = {}
    if pairs:
        pair_scores = {f"{x}>{y}": (scores[x], scores[y]) for x, y in pairs}
        p_point, p_ci = rly.get_interval_estimates(
            pair_scores,
            metrics.probability_of_improvement,
            random_state=np.random.RandomState(seed + 2),
            **kw,
        )
        for name in pair_scores:
            out["probability_of_improvement"][name] = {
                "value": float(np.squeeze(p_point[name])),
                "ci": [float(v) for v in np.ravel(p_ci[name])],
            }
    return out


def _crossing(
    budgets: np.ndarray, gap: np.ndarray, threshold: float, seed: int, reps: int, level: float
) -> dict[str, Any] | None:
    """One learner's entry of :func:`budget_to_gap` (``gap [seeds, P]`` on ``budgets [P]``)."""
    from rliable import library as rly
    from rliable import metrics

    full = ~np.isnan(gap).any(0)
    budgets = budgets[full]
    if budgets.size == 0:
        return None
    cols = {f"{i}": gap[:, [i]] for i in np.flatnonzero(full)}
    point, ci = rly.get_interval_estimates(
        cols,
        metrics.aggregate_iqm,
        reps=reps,
        confidence_interval_size=level,
        random_state=np.random.RandomState(seed),
    )
    iqm = np.array([float(np.squeeze(point[k])) for k in cols])
    lo = np.array([float(np.ravel(ci[k])[0]) for k in cols])
    hi = np.array([float(np.ravel(ci[k])[1]) for k in cols])

    def first(mask: np.ndarray) -> int | None:
        idx = np.flatnonzero(mask)
        return int(budgets[idx[0]]) if idx.size else None

    b = int(np.argmin(iqm))
    return {
        "seeds": int(gap.shape[0]),
        "budget": first(iqm <= threshold),
        "budget_ci": [first(hi <= threshold), first(lo <= threshold)],
        "best": {
            "budget": int(budgets[b]),
            "iqm": float(iqm[b]),
            "ci": [float(lo[b]), float(hi[b])],
        },
    }


def budget_to_gap(
    results: BenchmarkResults,
    threshold: float = 0.01,
    seed: int = 0,
    reps: int = 2000,
    level: float = 0.95,
) -> dict[str, dict[str, Any]]:
    """``{env: {learner: {...}}}``: where the IQM over seeds of a learner's curve gap first
    reaches ``threshold``.

    Per learner and curve budget reached by every seed, the IQM of the seeds' gaps and its
    stratified-bootstrap CI (rliable, one task). ``budget``: the first budget with IQM
    ``<= threshold`` (None: never on the learner's curve); ``budget_ci``: the first budgets
    at which the CI's upper end and its lower end are ``<= threshold`` (``[sure, possible]``;
    None where never); ``best``: the budget of the lowest IQM and that IQM with its CI.
    """
    from pmp_agents.benchmark.plots import curve_series

    out: dict[str, dict[str, Any]] = {}
    with _seeded_rliable(seed):
        for env in results.envs:
            if next((r for r in env.rows if r.key == "oracle" and r.ok), None) is None:
                continue
            per = {}
            for key, series in curve_series(env).items():
                entry = _crossing(series["budget"], series["gap"], threshold, seed, reps, level)
                if entry is not None:
                    per[key] = entry
            if per:
                out[env.key] = per
    return out


def aggregate_results(
    results: BenchmarkResults, seed: int = 0, reps: int = 2000
) -> dict[str, Any] | None:
    """The ``aggregates`` block of ``results.json`` (None when no env has a score)."""
    scores, kept, excluded, left_out = score_matrices(results)
    crossing = {
        "threshold": 0.01,
        "metric": "IQM over seeds of J/J* - 1 on the curve states (rliable, 95% CI)",
        "envs": budget_to_gap(results, seed=seed, reps=reps),
    }
    if not scores:
        return jsonable(
            {
                "envs": kept,
                "excluded_envs": excluded,
                "excluded_learners": left_out,
                "budget_to_gap": crossing,
            }
        )
    nets = [k for k in ("neuralpmp", "neuralpmp_paper") if k in scores]
    pairs = [(x, y) for x in nets for y in RL_KEYS if y in scores]
    agg = rliable_aggregates(scores, seed=seed, reps=reps, pairs=pairs)
    return jsonable(
        {
            "score": "s = (J_zero - J) / (J_zero - J_oracle)",
            "envs": kept,
            "excluded_envs": excluded,
            "excluded_learners": left_out,
            "runs": {k: int(v.shape[0]) for k, v in scores.items()},
            "scores": {k: v.tolist() for k, v in scores.items()},
            "bootstrap": {
                "library": "rliable",
                "method": "stratified percentile",
                "reps": reps,
                "seed": seed,
            },
            **agg,
            "budget_to_gap": crossing,
        }
    )
