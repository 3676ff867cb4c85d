"""Markdown tables of a benchmark run (read from the results only).

Per env: :func:`true_dynamics_table` (every row), :func:`learned_flow_table` (Hamiltonian
rows); across envs: :func:`table1_side_by_side` (the paper's Table 1 beside ours) and
:func:`aggregates_markdown` (the rliable aggregates).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pmp_agents.benchmark.config import MODELS
from pmp_agents.benchmark.plots import env_seeds
from pmp_agents.benchmark.results import BenchmarkResults, EnvResult, RowResult

__all__ = [
    "PAPER_TABLE1",
    "aggregates_markdown",
    "learned_flow_table",
    "table1_side_by_side",
    "true_dynamics_table",
]

#: the paper's Table 1: terminal eval cost at T = 1, learned-flow metric (its reference code
#: evaluates the learned flow only), keyed by env id and stage
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "MountainCar-cont": {"random": 0.8285, "phase1": 0.5793, "full": 0.4945},
    "CartPole-cont": {"random": 0.1924, "phase1": 0.0212, "full": 0.0202},
    "Pendulum-cont": {"random": 2.375, "phase1": 0.1701, "full": 0.1986},
}
_STAGE_NAMES = {"random": "Random Hamiltonian", "phase1": "NeuralPMP-phase1", "full": "NeuralPMP"}


# ======================================================================= formatting
def _f(x: float | None, digits: int = 4) -> str:
    if x is None:
        return "n/a"
    if x == 0:
        return "0"
    return f"{x:.{digits}g}"


def _ci(stats: Any, idx: int = -1) -> str:
    return f"{_f(stats.mean[idx])} [{_f(stats.ci_low[idx])}, {_f(stats.ci_high[idx])}]"


def _pm(stats: Any, idx: int = -1) -> str:
    var = stats.adjusted_variance[idx]
    spread = None if var is None else float(np.sqrt(max(var, 0.0)))
    return f"{_f(stats.mean[idx])} ± {_f(spread, 3)}"


def _gap(g: float | None) -> str:
    if g is None:
        return "n/a"
    return f"{g * 100:+.1f}%" if abs(g) < 10 else f"{1 + g:.3g}× J*"


def _queries(n: int | None) -> str:
    return "—" if n is None else f"{n:,}"


def _matched(m: dict | None) -> str:
    if not m:
        return "—"
    j = m["total_cost"]
    return f"{_f(j['mean'][0])} [{_f(j['ci_low'][0])}, {_f(j['ci_high'][0])}] @ {m['f_evals']:,}"


def _load(machine: dict) -> str:
    start, end = machine.get("load_average_start"), machine.get("load_average_end")
    if start is None:
        return "n/a"
    return f"{start:.1f} at the start, {end:.1f} at the end" if end is not None else f"{start:.1f}"


def _secs(s: float | None) -> str:
    return "n/a" if s is None else f"{s:.1f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _env_caption(env: EnvResult) -> str:
    pb = env.problem
    n = len(env.time_grid) - 1
    return (
        f"T = {_f(pb.get('horizon'))}, dt = {_f(pb.get('dt'))} ({n} control intervals, "
        f"{n + 1} evaluation times), RK4 substeps = {pb.get('substeps')}"
    )


def _first_ok(rows: list[RowResult], key: str) -> RowResult | None:
    return next((r for r in rows if r.key == key and r.ok), None)


# ======================================================================= markdown
def true_dynamics_table(env: EnvResult, timings: bool = True) -> str:
    """Per-row J, eval(q_T), gap vs the oracle, f evaluations / env steps, J at the matched
    budget (and wall times)."""
    header = [
        "row",
        "J [95% CI]",
        "eval(q_T) [95% CI]",
        "√adj.var eval(q_T)",
        "gap vs oracle (J)",
        "f evals (env steps)",
        "J at matched budget",
    ]
    if timings:
        header += ["train s", "eval s"]
    header.append("status")
    body = []
    for r in env.rows:
        if not r.ok:
            cells = [r.name, "—", "—", "—", "—", "—", "—"] + (["—", "—"] if timings else [])
            body.append([*cells, f"FAILED: {_short_error(r.error)}"])
            continue
        td = r.true_dynamics
        var = td["eval_cost"].adjusted_variance[-1]
        cells = [
            r.name,
            _ci(td["total_cost"], 0),
            _ci(td["eval_cost"]),
            _f(None if var is None else float(np.sqrt(max(var, 0.0))), 3),
            _gap(r.optimality_gap),
            _queries(r.f_evals) + ("" if r.env_steps is None else f" ({r.env_steps:,})"),
            _matched(r.extra.get("matched_budget")),
        ]
        if timings:
            cells += [_secs(r.train_time_s), _secs(r.eval_time_s)]
        nonfinite = td["eval_cost"].nonfinite
        cells.append("ok" if not nonfinite else f"ok ({nonfinite} non-finite trajectories)")
        body.append(cells)
    return _table(header, body)


def learned_flow_table(env: EnvResult) -> str | None:
    """Hamiltonian models (one line each): learned-flow eval(q_T) beside the paper's, and the
    true-dynamics eval(q_T) and J of each control mode of the same model."""
    paper = PAPER_TABLE1.get(env.spec.env_id) if env.paper_setting else None
    header = [
        "model",
        "learned flow: eval(q_T) ± √adj.var",
        "learned flow: 95% CI",
        "paper Table 1 (learned flow)",
        "true dynamics: eval(q_T) / J, per control mode",
    ]
    groups: dict[tuple, list[RowResult]] = {}
    for r in env.rows:
        if r.ok and r.learned_flow is not None:
            groups.setdefault((r.key, r.seed), []).append(r)
    body = []
    for (key, seed), rows in groups.items():
        lf = rows[0].learned_flow["eval_cost"]
        stage = MODELS[key].stage if key in MODELS else None
        ref = paper.get(stage) if paper and stage else None
        name = rows[0].label + (f" (seed {seed})" if len(env_seeds(env)) > 1 else "")
        modes = "; ".join(
            f"{r.control_mode}: {_f(r.true_dynamics['eval_cost'].mean[-1])} / "
            f"{_f(r.true_dynamics['total_cost'].mean[0])}"
            for r in rows
        )
        body.append(
            [
                name,
                _pm(lf),
                f"[{_f(lf.ci_low[-1])}, {_f(lf.ci_high[-1])}]",
                _f(ref) if ref is not None else "—",
                modes,
            ]
        )
    return _table(header, body) if body else None


def table1_side_by_side(results: BenchmarkResults) -> str | None:
    """The paper's Table 1 (learned flow, eval(q_T) at T = 1) beside ours, both metrics."""
    body = []
    for env in results.envs:
        if not env.paper_setting or env.spec.env_id not in PAPER_TABLE1:
            continue
        if not any(MODELS.get(r.key) and MODELS[r.key].hamiltonian for r in env.rows):
            continue
        for stage, ref in PAPER_TABLE1[env.spec.env_id].items():
            cells = [env.spec.env_id, _STAGE_NAMES[stage], _f(ref)]
            for preset_suffix in ("_paper", ""):
                key = {
                    "random": "random_hamiltonian",
                    "phase1": "neuralpmp_phase1",
                    "full": "neuralpmp",
                }[stage]
                if preset_suffix:
                    key = {
                        "random": "random_hamiltonian_paper",
                        "phase1": "neuralpmp_paper_phase1",
                        "full": "neuralpmp_paper",
                    }[stage]
                row = _first_ok(env.rows, key)
                if row is None or row.learned_flow is None:
                    cells += ["—", "—"]
                else:
                    mode = f" ({row.control_mode})" if row.control_mode else ""
                    cells += [
                        _f(row.learned_flow["eval_cost"].mean[-1]),
                        _f(row.true_dynamics["eval_cost"].mean[-1]) + mode,
                    ]
            body.append(cells)
    if not body:
        return None
    header = [
        "env",
        "model",
        "paper (learned flow)",
        "ours, paper preset: learned flow",
        "ours, paper preset: true dynamics",
        "ours, default preset: learned flow",
        "ours, default preset: true dynamics",
    ]
    return _table(header, body)


def _short_error(err: str | None, limit: int = 160) -> str:
    text = (err or "unknown error").strip().splitlines()[0] if err else "unknown error"
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _engine(machine: dict) -> str:
    eng = machine.get("engine") or {}
    if eng.get("engine") == "ray":
        return (
            f"Ray Tune {eng.get('ray_version')} on {eng.get('address')}, "
            f"{_f(eng.get('cpus_per_trial'))} CPU per trial"
        )
    return "inline engine (one trial after the other)"


def aggregates_markdown(
    results: BenchmarkResults, level: int = 2, images: dict[str, str] | None = None
) -> list[str]:
    """The rliable section: IQM and mean of the normalised score with 95% stratified-
    bootstrap CIs, and the probability that NeuralPMP improves on each RL row."""
    agg = results.aggregates or {}
    if not agg.get("iqm"):
        return []
    h = "#" * level
    runs = agg.get("runs", {})
    body = [
        [
            k,
            str(runs.get(k, "")),
            f"{_f(agg['iqm'][k]['value'], 3)} [{_f(agg['iqm'][k]['ci'][0], 3)}, "
            f"{_f(agg['iqm'][k]['ci'][1], 3)}]",
            f"{_f(agg['mean'][k]['value'], 3)} [{_f(agg['mean'][k]['ci'][0], 3)}, "
            f"{_f(agg['mean'][k]['ci'][1], 3)}]",
        ]
        for k in agg["iqm"]
    ]
    lines = [
        f"{h} Aggregates over envs and seeds (rliable)",
        "",
        "Normalised score s = (J_zero − J) / (J_zero − J*) per env and seed (0 = zero control, "
        f"1 = oracle); envs: {', '.join(agg.get('envs', []))}"
        + (f"; left out: {', '.join(agg['excluded_envs'])}" if agg.get("excluded_envs") else "")
        + ". 95% stratified-bootstrap CIs (rliable).",
        "",
        _table(["learner", "runs per env", "IQM [95% CI]", "mean [95% CI]"], body),
        "",
    ]
    poi = agg.get("probability_of_improvement") or {}
    if poi:
        rows = [
            [
                name.replace(">", " over "),
                f"{_f(v['value'], 3)} [{_f(v['ci'][0], 3)}, {_f(v['ci'][1], 3)}]",
            ]
            for name, v in poi.items()
        ]
        lines += [_table(["probability of improvement", "P [95% CI]"], rows), ""]
    if images and "profiles" in images:
        lines += [f"![performance profiles]({images['profiles']})", ""]
    return lines


def budget_to_gap_markdown(results: BenchmarkResults, level: int = 2) -> list[str]:
    """Per env: the curve budget at which each learner's IQM gap over seeds first reaches
    the threshold (1 %), with the budgets of its CI's ends, or its best IQM gap."""
    block = (results.aggregates or {}).get("budget_to_gap") or {}
    envs = block.get("envs") or {}
    if not envs:
        return []
    pct = 100 * float(block.get("threshold", 0.01))
    h = "#" * level
    lines = [
        f"{h} Counted f evaluations to a {pct:g} % gap",
        "",
        f"Per env and learner: the first budget of the curve grid (and the final model, at "
        f"the seeds' largest budget) at which the IQM over seeds of J/J* − 1 on the curve "
        f"states is ≤ {pct:g} %; in brackets the budgets at which the 95% bootstrap CI's upper "
        f"and lower ends get there (rliable; — = never on the learner's curve); and the "
        f"lowest IQM gap with its CI.",
        "",
    ]
    for env_key, per in envs.items():
        body = []
        for key, v in per.items():
            sure, possible = v["budget_ci"]
            best = v["best"]
            body.append(
                [
                    key,
                    str(v["seeds"]),
                    _queries(v["budget"]),
                    f"[{_queries(sure)}, {_queries(possible)}]",
                    f"{_f(100 * best['iqm'], 3)} % [{_f(100 * best['ci'][0], 3)}, "
                    f"{_f(100 * best['ci'][1], 3)}] @ {best['budget']:,}",
                ]
            )
        header = ["learner", "seeds", f"reaches {pct:g} % at", f"CI upper, lower ≤ {pct:g} % at",
                  "best IQM gap [95% CI] @ budget"]  # fmt: skip
        lines += [f"**{env_key}**", "", _table(header, body), ""]
    return lines


def compute_markdown(results: BenchmarkResults, level: int = 2) -> list[str]:
    """Trial times per env and family (median and longest over seeds, sum), their total and
    what the grid would take on ``N`` machines (list-scheduling bounds)."""
    times = (results.machine or {}).get("trial_times_s") or {}
    if not times:
        return []
    h = "#" * level
    body, all_times = [], []
    for env_key, per in times.items():
        fams: dict[str, list[float]] = {}
        for name, t in per.items():
            fams.setdefault(name.rsplit("__seed", 1)[0], []).append(float(t))
        for fam, ts in fams.items():
            all_times += ts
            body.append(
                [
                    env_key,
                    fam,
                    str(len(ts)),
                    _secs(float(np.median(ts))),
                    _secs(max(ts)),
                    _secs(sum(ts)),
                ]  # fmt: skip
            )
    total, longest = sum(all_times), max(all_times)
    cpus = int((results.machine or {}).get("cpu_count") or 1)
    scale = [
        f"{n} × {cpus} CPUs: {_hours(max(longest, total / (n * cpus)))}–"
        f"{_hours(total / (n * cpus) + longest)}"
        for n in (1, 2, 4, 8)
    ]
    return [
        f"{h} Compute",
        "",
        f"Trial wall times in seconds (one torch thread each; each trial's own clock, the "
        f"trials of a resumed run included): {len(all_times)} trials, {_hours(total)} in all, "
        f"the longest {_secs(longest)} s. One trial per CPU on N machines like this one takes "
        f"between max(longest, total / CPUs) and total / CPUs + longest (list scheduling): "
        + "; ".join(scale)
        + ".",
        "",
        _table(["env", "family", "trials", "median s", "longest s", "sum s"], body),
        "",
    ]


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.2f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"
