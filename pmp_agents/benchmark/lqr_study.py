"""Study: can a feedback policy be optimal on the paper's uneven-step LQR (§3)?

The paper claims that no policy ``u_t = π(q_t)`` can be optimal on ``LQR-uneven`` (grid
``[0, 1, 2, 4, 8]``, ``q_{k+1} = q_k + Δ_{k+1} u_k``, cost ``Σ Δ_{k+1}·½(q_k² + r u_k²)``,
paper ``r = 0``). This script tests the claim on the same 2000 test states for every row:

* the exact optimum (Riccati; its open-loop plan equals the time-varying feedback
  ``u_k = −K_k q_k``),
* the best time-invariant linear feedback ``u = −k q`` (``k`` optimised numerically),
* PPO and SAC (Stable-Baselines3, small budgets) observing ``q`` only and ``(q, t/T)``,
* DiscretePMP (paper settings; PMP loss and, as a check, the direct-``J`` loss),
* zero control (reference),

for ``r = 0`` (the paper) and ``r = 0.1``, all evaluated closed-loop in the true dynamics with
:func:`pmp_agents.evaluation.rollout_model` / :func:`pmp_agents.envs.rollout`.

Run::

    python -m pmp_agents.benchmark.lqr_study --out runs/lqr_study --docs docs/lqr_study.md

It writes ``results.json`` (numbers and protocol) under ``--out`` and the markdown page with
its figures (``docs/lqr_study/*.png``) at ``--docs``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pmp_agents.benchmark.stats import bootstrap_ci
from pmp_agents.envs import ControlEnv, LQRUnevenProblem, rollout
from pmp_agents.evaluation import rollout_model

__all__ = ["RowResult", "best_constant_gain", "main", "run_study"]

N_BINS = 20  #: bins of q0 for the excess-cost plot


@dataclass
class RowResult:
    """One row of the study: a controller and its cost on the test states."""

    name: str
    kind: str  #: "open-loop plan", "feedback π(q)", "feedback π(q, t)" or "reference"
    mean_cost: float
    ci_low: float
    ci_high: float
    gap_percent: float  #: 100·(J/J* − 1)
    #: RMS over the test states of ``u_k − (−K_k q_k)`` at the states the row visits, per k
    control_error_rms: list[float | None]
    train_s: float | None = None
    env_steps: int | None = None  #: env steps (SB3) or black-box queries (DiscretePMP)
    seed: int | None = None
    notes: str = ""
    example_states: list[list[float]] = field(default_factory=list)  #: q(t) of 3 states
    #: mean excess cost ``J(q0) − J*(q0)`` in 20 equal bins of ``q0 ∈ [−2, 2]``
    excess_by_q0_bin: list[float] = field(default_factory=list)


def best_constant_gain(problem: LQRUnevenProblem, q0: torch.Tensor) -> tuple[float, float]:
    """Minimise the mean cost of ``u = −k q`` over ``k`` (true rollout, box included).

    For a linear feedback the cost is ``c(k)·q0²`` (while the box is inactive), so the
    minimiser does not depend on the states; a grid over ``[0, 3]`` is refined with bounded
    Brent to ``|Δk| < 1e-10``.

    :return: ``(k, mean J)``.
    """
    from scipy.optimize import minimize_scalar

    def cost(k: float) -> float:
        run = rollout(problem, q0, policy=lambda q, _k, _t: -k * q, compute_eval=False)
        return float(run.total_cost.mean())

    grid = np.linspace(0.0, 3.0, 301)
    values = [cost(k) for k in grid]
    i = int(np.argmin(values))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-10})
    k_best = float(res.x) if res.fun <= values[i] else float(grid[i])
    return k_best, cost(k_best)


def _control_error(problem: LQRUnevenProblem, states: torch.Tensor, controls: torch.Tensor):
    """RMS of ``u_k + K_k q_k`` per step (None where the optimal control is not unique)."""
    gains = problem.riccati().K
    out: list[float | None] = []
    for k in range(problem.num_steps):
        if problem.r == 0 and k == problem.num_steps - 1 and problem.s == 0:
            out.append(None)  # r = s = 0: the last control has no effect (gain 0/0)
            continue
        err = controls[:, k, 0] + gains[k] * states[:, k, 0]
        out.append(float(err.pow(2).mean().sqrt()))
    return out


def _row(
    name: str,
    kind: str,
    problem: LQRUnevenProblem,
    run: Any,
    j_star: float,
    **extra: Any,
) -> RowResult:
    costs = run.total_cost.detach().numpy()
    low, high = bootstrap_ci(costs, rng=0)
    mean = float(costs.mean())
    q0 = run.states.detach()[:, 0, 0].numpy()
    excess = costs - problem.riccati().cost(q0)
    bins = np.clip(((q0 + 2.0) / 4.0 * N_BINS).astype(int), 0, N_BINS - 1)
    by_bin = [
        float(excess[bins == i].mean()) if np.any(bins == i) else float("nan")
        for i in range(N_BINS)
    ]
    return RowResult(
        name=name,
        kind=kind,
        mean_cost=mean,
        ci_low=float(low),
        ci_high=float(high),
        gap_percent=100.0 * (mean / j_star - 1.0),
        control_error_rms=_control_error(problem, run.states.detach(), run.controls.detach()),
        example_states=run.states.detach()[:3, :, 0].tolist(),
        excess_by_q0_bin=by_bin,
        **extra,
    )


def _train_sb3(algo: str, r: float, observe_time: bool, steps: int, seed: int) -> tuple[Any, float]:
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    def make() -> ControlEnv:
        return ControlEnv(LQRUnevenProblem(r=r), observe_time=observe_time)

    # gamma = 1: the episode return is exactly -J (4 steps, terminated at t = 8)
    if algo == "ppo":
        env = make_vec_env(make, n_envs=8, seed=seed)
        model = PPO(
            "MlpPolicy",
            env,
            n_steps=64,
            batch_size=128,
            gamma=1.0,
            gae_lambda=0.95,
            learning_rate=3e-4,
            policy_kwargs={"net_arch": [64, 64]},
            seed=seed,
            device="cpu",
        )
    elif algo == "sac":
        # reward normalisation (not observations): without it SAC's critic has to fit returns
        # from ~0 to ~-10^3 (exploring the ±10 box from |q| <= 2) and, measured at 8k steps,
        # ended 140-4800 % above the optimum (lr 3e-4/1e-3, ent_coef auto/0.01); with it 38 %
        env = VecNormalize(
            make_vec_env(make, n_envs=1, seed=seed), norm_obs=False, norm_reward=True, gamma=1.0
        )
        model = SAC(
            "MlpPolicy",
            env,
            gamma=1.0,
            learning_starts=500,
            policy_kwargs={"net_arch": [64, 64]},
            seed=seed,
            device="cpu",
        )
    else:  # pragma: no cover - internal
        raise ValueError(algo)
    tic = time.perf_counter()
    model.learn(steps)
    return model, time.perf_counter() - tic


def run_study(
    r_values: Sequence[float] = (0.0, 0.1),
    n_test: int = 2000,
    test_seed: int = 0,
    seeds: Sequence[int] = (0, 1),
    ppo_steps: int = 150_000,
    sac_steps: int = 12_000,
    rl: bool = True,
    dpmp_iterations: int = 100,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run every row for every ``r``; return the JSON-able results."""
    torch.set_num_threads(1)
    results: dict[str, Any] = {
        "protocol": {
            "problem": "LQR-uneven",
            "grid": LQRUnevenProblem().time_grid.tolist(),
            "n_test_states": n_test,
            "test_split": "test",
            "test_seed": test_seed,
            "rl_seeds": list(seeds),
            "ppo_steps": ppo_steps,
            "sac_steps": sac_steps,
            "dpmp_iterations": dpmp_iterations,
            "evaluation": "closed loop in the true dynamics (the env's Euler step), "
            "deterministic actions; J = Σ Δ_{k+1}·½(q_k² + r u_k²) + ½ s q_N²",
            "ci": "95% percentile bootstrap of the mean, 10,000 resamples, seed 0",
            "torch_threads": 1,
            "machine": f"{platform.machine()}, {platform.python_version()}",
        },
        "r": {},
    }
    for r in r_values:
        results["r"][f"{r:g}"] = _study_r(
            r, n_test, test_seed, seeds, ppo_steps, sac_steps, rl, dpmp_iterations, log
        )
    return results


def _study_r(
    r: float,
    n_test: int,
    test_seed: int,
    seeds: Sequence[int],
    ppo_steps: int,
    sac_steps: int,
    rl: bool,
    dpmp_iterations: int,
    log: Callable[[str], None],
) -> dict[str, Any]:
    """All rows for one control weight ``r``."""
    from pmp_agents import DiscretePMP

    problem = LQRUnevenProblem(r=r)
    ric = problem.riccati()
    q0 = problem.sample_initial_states(n_test, "test", np.random.default_rng(test_seed))
    q_show = torch.tensor([[-2.0], [0.7], [1.6]], dtype=torch.float64)
    q_eval = torch.cat([q_show, q0], 0)  # rows 0..2 are the plotted examples

    j_star = float(ric.cost(q0.numpy()[:, 0]).mean())
    rows: list[RowResult] = []

    def add(name: str, kind: str, run: Any, **extra: Any) -> None:
        test = _slice_run(run, slice(3, None))
        row = _row(name, kind, problem, test, j_star, **extra)
        row.example_states = run.states.detach()[:3, :, 0].tolist()
        rows.append(row)
        log(f"r={r:g} {name:<38} J={row.mean_cost:.5f} gap={row.gap_percent:+.3f}%")

    gains = ric.K
    run = rollout(problem, q_eval, policy=lambda q, k, _t: -float(gains[k]) * q)
    add("Riccati optimum u_k = −K_k q_k", "feedback π(q, t) = open-loop plan", run)
    k_best, _ = best_constant_gain(
        problem, problem.sample_initial_states(n_test, "train", np.random.default_rng(1))
    )
    run = rollout(problem, q_eval, policy=lambda q, _k, _t: -k_best * q)
    add(
        f"best constant gain u = −k q (k = {k_best:.4f})",
        "feedback π(q)",
        run,
        notes=f"k* = {k_best:.10f}, optimised on 2000 train states",
    )
    run = rollout(problem, q_eval, controls=torch.zeros(len(q_eval), problem.num_steps, 1))
    add("zero control", "reference", run)
    for loss in ("pmp", "cost"):
        for seed in seeds:
            model = DiscretePMP(problem, loss=loss, n_iterations=dpmp_iterations, seed=seed)
            tic = time.perf_counter()
            model.learn()
            train_s = time.perf_counter() - tic
            run = rollout_model(model, problem, q_eval)
            label = "PMP loss Σ‖H_u‖ (paper)" if loss == "pmp" else "direct J loss"
            add(
                f"DiscretePMP, {label}",
                "open-loop plan F(q0)",
                run,
                train_s=train_s,
                env_steps=model.num_timesteps,
                seed=seed,
            )
    if rl:
        for algo, steps in (("ppo", ppo_steps), ("sac", sac_steps)):
            for observe_time in (False, True):
                for seed in seeds:
                    model, train_s = _train_sb3(algo, r, observe_time, steps, seed)
                    run = rollout_model(model, problem, q_eval, observe_time=observe_time)
                    obs = "(q, t/T)" if observe_time else "q"
                    add(
                        f"{algo.upper()} observing {obs}",
                        "feedback π(q, t)" if observe_time else "feedback π(q)",
                        run,
                        train_s=train_s,
                        env_steps=steps,
                        seed=seed,
                    )
    return {
        "r": r,
        "s": problem.s,
        "riccati_K": ric.K.tolist(),
        "riccati_P": ric.P.tolist(),
        "j_star": j_star,
        "best_constant_gain": k_best,
        "example_q0": q_show[:, 0].tolist(),
        "rows": [asdict(x) for x in rows],
    }


def _slice_run(run: Any, index: slice) -> Any:
    from pmp_agents.envs import Rollout

    return Rollout(
        states=run.states[index],
        controls=run.controls[index],
        step_costs=run.step_costs[index],
        running_cost=run.running_cost[index],
        terminal_cost=run.terminal_cost[index],
        total_cost=run.total_cost[index],
        eval_costs=run.eval_costs[index],
        times=run.times,
    )


# ---------------------------------------------------------------------------- report
def _fmt_err(values: list[float | None]) -> str:
    return " / ".join("–" if v is None else f"{v:.3f}" for v in values)


def _aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Merge seeds of the same row name: mean J over seeds, and the per-seed range."""
    merged: dict[str, dict[str, Any]] = {}
    for row in rows:
        entry = merged.setdefault(row["name"], {**row, "_all": []})
        entry["_all"].append(row)
    out = []
    for entry in merged.values():
        runs = entry.pop("_all")
        if len(runs) > 1:
            entry["mean_cost"] = float(np.mean([x["mean_cost"] for x in runs]))
            entry["gap_percent"] = float(np.mean([x["gap_percent"] for x in runs]))
            entry["gap_range"] = (
                min(x["gap_percent"] for x in runs),
                max(x["gap_percent"] for x in runs),
            )
            entry["train_s"] = float(np.mean([x["train_s"] for x in runs]))
            entry["control_error_rms"] = [
                None if v is None else float(np.mean([x["control_error_rms"][k] for x in runs]))
                for k, v in enumerate(runs[0]["control_error_rms"])
            ]
            entry["seed_cost_range"] = (
                min(x["mean_cost"] for x in runs),
                max(x["mean_cost"] for x in runs),
            )
        out.append(entry)
    return out


def _table(res: dict[str, Any]) -> str:
    header = (
        "| controller | class | mean J (95% CI, or range over seeds) | gap to J* "
        "| RMS(u_k + K_k q_k), k=0..3 | train time | env steps / queries |\n"
        "|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for row in _aggregate(res["rows"]):
        gap = f"{row['gap_percent']:+.3f} %"
        if "gap_range" in row:
            gap += f" ({row['gap_range'][0]:+.3f} … {row['gap_range'][1]:+.3f})"
        if "seed_cost_range" in row:  # several seeds: mean over seeds, range of the seeds
            lo, hi = row["seed_cost_range"]
            ci = f"{row['mean_cost']:.5f} (seeds {lo:.5f}–{hi:.5f})"
        else:
            ci = f"{row['mean_cost']:.5f} ({row['ci_low']:.5f}–{row['ci_high']:.5f})"
        t = "–" if row["train_s"] is None else f"{row['train_s']:.1f} s"
        steps = "–" if row["env_steps"] is None else f"{row['env_steps']:,}"
        lines.append(
            f"| {row['name']} | {row['kind']} | {ci} | {gap} | "
            f"{_fmt_err(row['control_error_rms'])} | {t} | {steps} |"
        )
    return header + "\n".join(lines) + "\n"


def _plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.2))
    centres = -2.0 + (np.arange(N_BINS) + 0.5) * 4.0 / N_BINS
    styles = ["C0--", "C1-o", "C2-s", "C3-^", "C4-v", "C5-d", "C6-x", "C7-+", "C8-*"]
    rows = [x for x in res["rows"] if not x["name"].startswith(("zero", "Riccati"))]
    seen: set[str] = set()
    for row in rows:
        if row["name"] in seen:  # one seed per name in this panel
            continue
        seen.add(row["name"])
        excess = np.maximum(np.asarray(row["excess_by_q0_bin"], dtype=float), 1e-9)
        ax1.plot(
            centres,
            excess,
            styles[(len(seen) - 1) % len(styles)],
            ms=3,
            label=row["name"],
            alpha=0.85,
        )
    ax1.set_yscale("log")
    ax1.set_xlabel("initial state q0")
    ax1.set_ylabel("mean J(q0) − J*(q0) per bin (log; floor 1e-9)")
    ax1.set_title(f"excess cost over the Riccati optimum (r = {res['r']:g}, first seed)")
    ax1.legend(fontsize=7)
    agg = [x for x in _aggregate(res["rows"]) if not x["name"].startswith("zero")]
    names = [x["name"].split(" (k =")[0] for x in agg]
    gaps = [max(x["gap_percent"], 1e-6) for x in agg]
    ax2.barh(range(len(agg)), gaps, color="C0")
    ax2.set_yticks(range(len(agg)), names, fontsize=7)
    ax2.set_xscale("log")
    ax2.set_xlabel("cost gap to the Riccati optimum [%] (log; floor 1e-6)")
    ax2.invert_yaxis()
    ax2.set_title("mean J on 2000 test states")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render_markdown(results: dict[str, Any], figures: dict[str, str]) -> str:
    """The docs page (numbers from ``results``; conclusions are computed from them)."""
    proto = results["protocol"]
    parts = [
        "# Can a feedback policy be optimal on the uneven-step LQR? (paper §3)\n",
        "*Generated by `python -m pmp_agents.benchmark.lqr_study --out runs/lqr_study --docs "
        "docs/lqr_study.md`; do not edit by hand. Its numbers are in "
        "[`lqr_study/results.json`](lqr_study/results.json); `--from-json "
        "docs/lqr_study/results.json` re-renders this page without rerunning "
        f"(the full run took {results['protocol'].get('wall_s', float('nan')) / 60:.0f} "
        "min).*\n",
        "The paper's §3 solves `q_{k+1} = q_k + Δ_{k+1} u_k` on the grid "
        f"`{proto['grid']}` with cost `Σ_k Δ_{{k+1}}·½(q_k² + r u_k²)` (paper: `r = 0`, no "
        "terminal cost) with an open-loop network `F_θ(q0) → (u_0..u_3)` and argues that *no "
        "policy `u_t = π(q_t)` can be optimal*: after the first step the car sits at 0, so "
        "`π` must be 0 there, which (it says) makes `π` approximately the zero function, "
        "contradicting `u_0 ≠ 0`.\n",
        "## Analysis\n",
        "* **r = 0 (the paper's case).** The optimum is `u_0 = −q_0/Δ_1 = −q_0`, then 0 (the "
        "last control is arbitrary: it moves only `q_N`, which costs nothing). The "
        "*time-invariant* linear feedback `u = −q` reproduces this exactly: it sends every "
        "`q_0` to 0 at `t = 1` and then outputs `π(0) = 0`. The argument confuses `π(0) = 0` "
        "with `π ≡ 0`; a feedback policy only has to vanish at the origin. (It is optimal "
        "*from the initial states*; from a perturbed `q ≠ 0` at `t = 2` or `t = 4` the "
        "optimal action is `−q/Δ` with `Δ = 2, 4`, which `u = −q` overshoots — the fully "
        "optimal closed-loop law `u_k = −q_k/Δ_{k+1}` is time-varying.)\n",
        "* **r > 0.** The Riccati gains differ between steps (`K_0 ≠ K_1`, table below). "
        "An optimal time-invariant `π` (linear or not) would have to equal `−K_0 q` on all of "
        "`[−2, 2]` (every `q_0` there starts an optimal trajectory) and `−K_1 q` at "
        "`q_1 = (1 − Δ_1 K_0) q_0`, which lies inside `[−2, 2]` as well — impossible. So here "
        "no policy of `q` alone is optimal, but the time-varying feedback `u = −K_k q_k`, a "
        "policy of `(q, t)`, is: it *is* the Riccati solution. The claim holds for "
        "state-only policies at `r > 0`, for this reason, and fails at `r = 0`.\n",
        "## Protocol\n",
        f"* {proto['n_test_states']} test states `q0 ~ U(−2, 2)` (`split='test'`, seed "
        f"{proto['test_seed']}), the same for every row; {proto['evaluation']}.\n",
        f"* CI: {proto['ci']}. `RMS(u_k + K_k q_k)` (mean over seeds) compares each row's "
        "control with the optimal feedback at the state *that row* visits at step k (– where "
        "the optimal control is not unique).\n",
        f"* PPO: {proto['ppo_steps']:,} env steps (8 envs × 64 steps per rollout, batch 128, "
        "γ = 1, GAE λ 0.95, lr 3e-4, [64, 64]); SAC: "
        f"{proto['sac_steps']:,} env steps (γ = 1, 500 warm-up steps, [64, 64], rewards "
        "normalised by `VecNormalize(norm_obs=False, norm_reward=True)`: without it SAC "
        "ended 140–4800 % above the optimum at 8k steps in four settings tried, with it "
        "38 % (r = 0, seed 0)); otherwise SB3 defaults; "
        f"seeds {proto['rl_seeds']} (the table shows the mean over seeds and the per-seed "
        "range). γ = 1 because the episode return is exactly "
        "`−J`. These are small budgets (one to two minutes each on one thread), lightly "
        "tuned, not the best these algorithms can do.\n",
        f"* DiscretePMP: paper settings ({proto['dpmp_iterations']} iterations × 1600 fresh "
        "train states, 10 Adam steps per iteration, lr 1e-2 decayed linearly to 0), the same "
        "seeds; its open-loop plan is executed through `predict` with the recurrent state.\n",
        f"* Machine: {proto['machine']}, {proto['torch_threads']} torch thread; training "
        "times are wall-clock on a machine shared with other jobs.\n",
    ]
    for key, res in results["r"].items():
        rows = {row["name"]: row for row in _aggregate(res["rows"])}
        const = _aggregate_named(res, "best constant")
        parts.append(f"## r = {key}\n")
        parts.append(
            f"Riccati gains `K = {np.round(res['riccati_K'], 4).tolist()}`, "
            f"`P = {np.round(res['riccati_P'], 4).tolist()}`; optimum "
            f"`J* = {res['j_star']:.5f}` (mean over the test states).\n"
        )
        parts.append(_table(res))
        if key in figures:
            parts.append(f"\n![r = {key}]({figures[key]})\n")
        verdict = []
        attains = abs(const["gap_percent"]) < 1e-6
        verdict.append(
            f"* Best constant gain `k = {res['best_constant_gain']:.6f}`: gap "
            f"{const['gap_percent']:+.2e} % — "
            + (
                "it **attains the optimum**: a time-invariant feedback policy is optimal here."
                if attains
                else "it does **not** attain the optimum (no time-invariant linear feedback does)."
            )
        )
        for name, row in rows.items():
            if name.startswith(("PPO", "SAC", "DiscretePMP")):
                verdict.append(f"* {name}: gap {row['gap_percent']:+.3f} %.")
        parts.append("\n" + "\n".join(verdict) + "\n")
    parts.append(_conclusion(results))
    return "\n".join(parts)


def _aggregate_named(res: dict[str, Any], prefix: str) -> dict[str, Any]:
    return next(x for x in _aggregate(res["rows"]) if x["name"].startswith(prefix))


def _conclusion(results: dict[str, Any]) -> str:
    lines = ["## Conclusion\n"]
    for key, res in results["r"].items():
        rows = {row["name"]: row for row in _aggregate(res["rows"])}
        const = _aggregate_named(res, "best constant")
        rl = {n: v["gap_percent"] for n, v in rows.items() if n.startswith(("PPO", "SAC"))}
        dpmp = rows.get("DiscretePMP, PMP loss Σ‖H_u‖ (paper)")
        text = (
            f"* **r = {key}:** best time-invariant linear feedback gap "
            f"{const['gap_percent']:+.2g} %"
        )
        if dpmp is not None:
            text += f"; DiscretePMP {dpmp['gap_percent']:+.3f} %"
        if rl:
            best = min(rl, key=rl.get)
            text += f"; best SB3 row {best} {rl[best]:+.2f} %, worst {max(rl.values()):+.2f} %"
        lines.append(text + ".")
    res0 = results["r"].get("0")
    rest = [res for key, res in results["r"].items() if key != "0"]
    summary = []
    if res0 is not None:
        gap0 = _aggregate_named(res0, "best constant")["gap_percent"]
        summary.append(
            "The paper's impossibility argument does not hold for its own case `r = 0`: the "
            f"time-invariant feedback `u = −q` is optimal on every initial state (measured gap "
            f"{gap0:+.1e} %)."
        )
    for res in rest:
        gap = _aggregate_named(res, "best constant")["gap_percent"]
        summary.append(
            f"For `r = {res['r']:g}` no policy of `q` alone is exactly optimal (see the "
            f"analysis), but the best constant gain is only {gap:.3f} % above the optimum: "
            "on this problem ignoring time costs almost nothing, because after the first "
            "step the state is already near 0."
        )
    summary.append(
        "The SB3 rows measure what generic model-free RL reaches with about a minute of "
        "training; their distance to the optimum is a sample-efficiency matter, and "
        "comparing their `q` and `(q, t/T)` rows shows how much observing time helps at "
        "that budget. DiscretePMP differentiates through the known model "
        "(its 'queries' are batched evaluations of `f` and `l`, not env steps), so its "
        "numbers are not a sample-efficiency comparison with PPO/SAC."
    )
    lines.append("\n" + " ".join(summary))
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/lqr_study"))
    parser.add_argument("--docs", type=Path, default=None, help="write the markdown page here")
    parser.add_argument("--r", type=float, nargs="+", default=[0.0, 0.1])
    parser.add_argument("--n-test", type=int, default=2000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--ppo-steps", type=int, default=150_000)
    parser.add_argument("--sac-steps", type=int, default=12_000)
    parser.add_argument("--dpmp-iterations", type=int, default=100)
    parser.add_argument("--no-rl", action="store_true", help="skip PPO/SAC")
    parser.add_argument(
        "--from-json",
        type=Path,
        default=None,
        help="re-render --docs from an earlier results.json instead of running",
    )
    args = parser.parse_args(argv)
    if args.from_json is not None:
        results = json.loads(args.from_json.read_text())
    else:
        tic = time.perf_counter()
        results = run_study(
            r_values=args.r,
            n_test=args.n_test,
            seeds=args.seeds,
            ppo_steps=args.ppo_steps,
            sac_steps=args.sac_steps,
            rl=not args.no_rl,
            dpmp_iterations=args.dpmp_iterations,
        )
        results["protocol"]["wall_s"] = time.perf_counter() - tic
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(results, indent=1))
        print(f"wrote {args.out / 'results.json'} ({results['protocol']['wall_s']:.0f} s)")
    if args.docs is not None:
        fig_dir = args.docs.parent / args.docs.stem
        fig_dir.mkdir(parents=True, exist_ok=True)
        figures = {}
        for key, res in results["r"].items():
            path = fig_dir / f"r{key}.png"
            _plot(res, path)
            figures[key] = f"{args.docs.stem}/{path.name}"
        (fig_dir / "results.json").write_text(json.dumps(results, indent=1))
        args.docs.write_text(render_markdown(results, figures))
        print(f"wrote {args.docs} and {fig_dir}/")
    return results


if __name__ == "__main__":
    main()
