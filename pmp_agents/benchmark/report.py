"""Outputs of a benchmark run: markdown tables, plots, TensorBoard runs and the docs page.

Everything here reads a :class:`~pmp_agents.benchmark.harness.BenchmarkResults` only (never
reruns a model), so ``python -m pmp_agents.benchmark --from-json results/full/results.json
--docs docs/benchmarks.md`` regenerates every output of an earlier run.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from pmp_agents.benchmark.harness import (
    MODELS,
    BenchmarkResults,
    EnvResult,
    RowResult,
)

__all__ = [
    "PAPER_TABLE1",
    "plot_env",
    "render_markdown",
    "write_docs",
    "write_outputs",
    "write_tensorboard",
]

#: the paper's Table 1: terminal eval cost at T = 1, learned-flow metric (its reference code
#: evaluates the learned flow only), keyed by env id and stage
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "MountainCar-cont": {"random": 0.8285, "phase1": 0.5793, "full": 0.4945},
    "CartPole-cont": {"random": 0.1924, "phase1": 0.0212, "full": 0.0202},
    "Pendulum-cont": {"random": 2.375, "phase1": 0.1701, "full": 0.1986},
}
_STAGE_NAMES = {"random": "Random Hamiltonian", "phase1": "NeuralPMP-phase1", "full": "NeuralPMP"}

EXPLANATION = """\
**Why the two metrics differ.** The paper's Table 1, and the benchmark of its reference code,
report the *learned-flow* metric: the eval cost of `q̂_t`, the state predicted by the model's
own Hamiltonian flow `q̇ = ∂h/∂p, ṗ = −∂h/∂q` started at `(q0, P(q0))`. That flow is the model's
belief about what happens; nothing forces it to obey the physics `q̇ = f(q, u)`. Training only
asks `h` to match `p·f + l` at sampled points and the flow to end at `p_T ≈ ∇g(q_T)`, so a flow
that glides to the target scores well even when no admissible control could take the real
system there — learned-flow costs can lie *below* the physical limit. The *true-dynamics*
metric (every row) feeds the controls the model outputs into the env's own integrator (the
one `env.step` uses), evaluates the states actually reached and adds up the real cost `J`;
that is what a user of the controller gets, and the oracle (direct trajectory optimisation
of the same piecewise-constant controls) bounds it from below. The reference code never
integrates the true dynamics. Measured with its shipped weights on our test states:
Pendulum learned-flow eval(q_T) 0.1535 vs true-dynamics eval(q_T) 0.258 and J 9.18 (zero
control: J 5.09); CartPole learned-flow 0.0192 vs true-dynamics 384 (its force was not
clipped).
"""

SCHEMA_NOTE = """\
## Output files

`--out DIR` receives `results.json` (every number above plus the full protocol, seeds,
configuration and package versions; schema `pmp-agents-benchmark/1`, documented in
`pmp_agents.benchmark.harness.BenchmarkResults`; `load_results(path)` reads it back),
`results.md` (these tables), one PNG per env (`{env}.png`: mean ± √(adjusted variance) of the
eval cost over time, true dynamics and learned flow), TensorBoard runs
(`tensorboard/eval/{env}/{row}`: `eval/true_dynamics/eval_cost_mean` etc. against the control
index k; `tensorboard/train/{env}`: the learners' own training logs) and the trained models
(`models/{env}/`). Each row of `results.json` holds, per metric, the mean, adjusted variance
and 95% CI at every evaluation time, `J`, the running and terminal costs, the optimality gap,
wall times, env queries, the learner's settings and, for a failed row, its error and
traceback.
"""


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
    """Per-row J, eval(q_T), gap vs the oracle, env queries (and wall times)."""
    header = [
        "row",
        "J [95% CI]",
        "eval(q_T) [95% CI]",
        "√adj.var eval(q_T)",
        "gap vs oracle (J)",
        "env queries",
    ]
    if timings:
        header += ["train s", "eval s"]
    header.append("status")
    body = []
    for r in env.rows:
        if not r.ok:
            cells = [r.name, "—", "—", "—", "—", "—"] + (["—", "—"] if timings else [])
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
            _queries(r.env_queries),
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


def env_seeds(env: EnvResult) -> set[int]:
    return {r.seed for r in env.rows if r.seed is not None}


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


def render_markdown(
    results: BenchmarkResults,
    timings: bool = True,
    images: dict[str, str] | None = None,
    title: str = "pmp-agents benchmark",
    heading_level: int = 1,
) -> str:
    """The ``results.md`` text.

    :param timings: include wall times, dates and versions (off for comparing two runs).
    :param images: env slug → image path to embed (relative to the markdown file).
    """
    h = "#" * heading_level
    cfg, proto = results.config, results.protocol
    lines = [f"{h} {title}", ""]
    if timings:
        cmd = " ".join(results.command) if results.command else "(API call)"
        lines += [
            f"Generated {results.created} by `{cmd}` in {results.total_wall_time_s / 60:.1f} min "
            f"({results.machine.get('cpu_count')} CPUs, {results.config.jobs} worker "
            f"process(es) × {results.machine.get('torch_threads')} torch thread(s), load "
            f"average {_load(results.machine)}; pmp-agents "
            f"{results.versions.get('pmp-agents')}, torch {results.versions.get('torch')}, SB3 "
            f"{results.versions.get('stable-baselines3')}, git "
            f"{(results.versions.get('git_commit') or 'n/a')[:10]}).",
            "",
        ]
    budget = "each learner's tuned default" if cfg.budget is None else f"{cfg.budget:,}"
    lines += [
        f'Protocol: {proto["n_test_states"]} test states (`"test"` split, seed '
        f"{proto['test_seed']}), identical for every row; eval cost at the control times "
        f"`k·dt`; mean, the paper's adjusted variance ({cfg.n_replicates} bootstrap replicates "
        f"of random size n ∈ {{1..{cfg.n_test}}}) and a {cfg.ci_level:.0%} percentile bootstrap "
        f"CI ({cfg.n_resamples:,} resamples), bootstrap seed {proto['stats_seed']}; training "
        f"seeds {', '.join(map(str, cfg.seeds))}; learner budget (env queries): {budget}"
        + ("; **quick smoke configuration** (numbers are not meaningful)" if cfg.quick else "")
        + ".",
        "",
        "Metrics: **true dynamics** = the env integrates the controls the row outputs (every "
        "row); **learned flow** = the eval cost of `q̂_t` on a Hamiltonian model's own flow "
        "(the paper's metric). J = ∫ l dt + g(q_T) in the true dynamics; gap = J / J_oracle − 1. "
        "Env queries count the black-box (f, l) evaluations used for training (the oracle "
        "differentiates the model instead: —).",
        "",
    ]
    side = table1_side_by_side(results)
    if side:
        lines += [f"{h}# The paper's Table 1 beside ours (eval(q_T), T = 1)", "", side, ""]
    for env in results.envs:
        lines += [f"{h}# {env.key}", "", _env_caption(env) + ".", ""]
        if timings:
            if results.config.jobs > 1:
                lines += [
                    f"Time spent on this env: {env.wall_time_s / 60:.1f} min (summed over its "
                    f"rows, which ran in {results.config.jobs} parallel workers).",
                    "",
                ]
            else:
                lines += [f"Wall time for this env: {env.wall_time_s / 60:.1f} min.", ""]
        lines += ["**True dynamics** (all rows):", "", true_dynamics_table(env, timings), ""]
        lf = learned_flow_table(env)
        if lf:
            lines += ["**Learned flow** (Hamiltonian rows; the paper's metric):", "", lf, ""]
        if images and env.spec.slug in images:
            lines += [
                f"![{env.key}: eval cost over time, mean ± √(adjusted variance)]"
                f"({images[env.spec.slug]})",
                "",
            ]
        failed = [r for r in env.rows if not r.ok]
        if failed:
            lines += ["Failed rows:", ""]
            lines += [f"- {r.name}: `{_short_error(r.error, 400)}`" for r in failed]
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


# ======================================================================= plots
def plot_env(env: EnvResult, path: str | os.PathLike) -> Path:
    """Eval cost over time per row, mean ± √(adjusted variance), like the paper's figure.

    Left: true dynamics (every row; one colour per model, one line style per control
    mode); right: learned flow (one line per Hamiltonian model: it does not depend on the
    control mode), if any.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok = [r for r in env.rows if r.ok]
    flow_rows, seen = [], set()
    for r in ok:
        if r.learned_flow is not None and (r.key, r.seed) not in seen:
            seen.add((r.key, r.seed))
            flow_rows.append(r)
    panels = [("true dynamics (all rows)", ok, "true_dynamics")]
    if flow_rows:
        panels.append(
            ("learned flow (Hamiltonian models, the paper's metric)", flow_rows, "learned_flow")
        )
    fig, axes = plt.subplots(1, len(panels), figsize=(6.8 * len(panels), 5.2), squeeze=False)
    t = np.asarray(env.time_grid)
    # tab10 without its grey (kept for zero/random control), then Dark2
    palette = [c for i, c in enumerate(plt.get_cmap("tab10").colors) if i != 7]
    palette += list(plt.get_cmap("Dark2").colors)
    fixed = {"zero": "0.45", "oracle": "black", "random": "0.7"}
    keys = [k for k in dict.fromkeys(r.key for r in ok) if k not in fixed]
    colours = {**{k: palette[i % len(palette)] for i, k in enumerate(keys)}, **fixed}
    styles = ["-", ":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1))]
    mode_rank: dict[tuple, int] = {}
    for r in ok:
        group = [x for x in ok if x.key == r.key and x.seed == r.seed]
        mode_rank[(r.key, r.seed, r.control_mode)] = group.index(r)
    for ax, (title, rows, metric) in zip(axes[0], panels):
        all_vals = []
        for r in rows:
            st = getattr(r, metric)["eval_cost"]
            mean = np.array([np.nan if v is None else v for v in st.mean], dtype=float)
            var = np.array([np.nan if v is None else v for v in st.adjusted_variance], dtype=float)
            sd = np.sqrt(np.clip(var, 0.0, None))
            if r.key in ("oracle", "zero"):
                style = "--"
            elif metric == "learned_flow":
                style = "-"
            else:
                style = styles[mode_rank[(r.key, r.seed, r.control_mode)] % len(styles)]
            label = r.name if metric == "true_dynamics" else r.label
            if metric == "learned_flow" and r.seed is not None and len(env_seeds(env)) > 1:
                label += f" (seed {r.seed})"
            colour = colours[r.key]
            ax.plot(t, mean, linestyle=style, color=colour, label=label, lw=1.6)
            ax.fill_between(t, mean - sd, mean + sd, color=colour, alpha=0.12, lw=0)
            all_vals.append(mean[np.isfinite(mean)])
        vals = np.concatenate(all_vals) if all_vals else np.array([])
        pos = vals[vals > 0]
        if pos.size and pos.max() / max(pos.min(), 1e-300) > 100:
            ax.set_yscale("log")
            ax.set_ylim(bottom=max(pos.min() * 0.5, 1e-12))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("t")
        ax.set_ylabel("eval cost: mean ± √(adjusted variance)")
        ax.grid(alpha=0.3)
        ax.legend(
            fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False
        )
    n = ok[0].true_dynamics["eval_cost"].n if ok else 0
    fig.suptitle(f"{env.key}: eval cost over {n} test states", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


# ======================================================================= TensorBoard
def write_tensorboard(results: BenchmarkResults, out: str | os.PathLike) -> Path:
    """One run per env and row under ``out/tensorboard/eval/{env}/{row}``.

    Scalars (x axis = control index ``k``, time ``t = k·dt``):
    ``eval/true_dynamics/eval_cost_mean``, ``eval/true_dynamics/eval_cost_sqrt_adjusted_variance``,
    ``eval/learned_flow/eval_cost_mean`` (+ its spread) and, at ``k = 0``,
    ``eval/true_dynamics/total_cost_mean`` and ``eval/optimality_gap``.
    """
    from torch.utils.tensorboard import SummaryWriter

    from pmp_agents.benchmark.harness import _slug

    root = Path(out) / "tensorboard" / "eval"
    for env in results.envs:
        for r in env.rows:
            if not r.ok:
                continue
            run = root / env.spec.slug / _slug(f"{r.key}_{r.control_mode or ''}_seed{r.seed}")
            if run.exists():
                shutil.rmtree(run)
            writer = SummaryWriter(log_dir=str(run))
            try:
                for metric in ("true_dynamics", "learned_flow"):
                    stats = getattr(r, metric)
                    if stats is None:
                        continue
                    st = stats["eval_cost"]
                    for k, (m, v) in enumerate(zip(st.mean, st.adjusted_variance)):
                        if m is not None:
                            writer.add_scalar(f"eval/{metric}/eval_cost_mean", m, k)
                        if v is not None:
                            writer.add_scalar(
                                f"eval/{metric}/eval_cost_sqrt_adjusted_variance",
                                float(np.sqrt(max(v, 0.0))),
                                k,
                            )
                j = r.mean_total_cost
                if j is not None:
                    writer.add_scalar("eval/true_dynamics/total_cost_mean", j, 0)
                if r.optimality_gap is not None:
                    writer.add_scalar("eval/optimality_gap", r.optimality_gap, 0)
                writer.add_text("row", f"{env.key}: {r.name} (seed {r.seed})", 0)
            finally:
                writer.close()
    return root


# ======================================================================= files
def write_outputs(
    results: BenchmarkResults,
    out: str | os.PathLike,
    docs: str | os.PathLike | None = None,
    tensorboard: bool | None = None,
) -> dict[str, Path]:
    """Write ``results.json``, ``results.md``, ``{env}.png`` (and TensorBoard, docs) to ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {"json": results.save(out / "results.json")}
    images = {}
    for env in results.envs:
        png = plot_env(env, out / f"{env.spec.slug}.png")
        images[env.spec.slug] = png.name
        paths[f"png:{env.spec.slug}"] = png
    md = out / "results.md"
    md.write_text(render_markdown(results, images=images), encoding="utf-8")
    paths["md"] = md
    if results.config.tensorboard if tensorboard is None else tensorboard:
        paths["tensorboard"] = write_tensorboard(results, out)
    if docs is not None:
        paths["docs"] = write_docs(results, docs)
    return paths


def _reproduce_command(results: BenchmarkResults, docs_path: Path) -> str:
    """The run's own command with ``--docs`` pointing at this page."""
    argv = list(results.command or ["python", "-m", "pmp_agents.benchmark"])
    if "--docs" in argv:
        i = argv.index("--docs")
        argv[i + 1 : i + 2] = [docs_path.as_posix()]
    else:
        argv += ["--docs", docs_path.as_posix()]
    return " ".join(argv)


def summary_lines(results: BenchmarkResults) -> list[str]:
    """One bullet per env: the oracle, the best learner, NeuralPMP and the paper preset, by J."""
    out = []
    for env in results.envs:
        ok = [r for r in env.rows if r.ok]
        oracle, zero = _first_ok(env.rows, "oracle"), _first_ok(env.rows, "zero")
        learners = [r for r in ok if r.key not in ("oracle", "zero", "random")]
        if not ok:
            continue

        def desc(r: RowResult) -> str:
            gap = f", gap {_gap(r.optimality_gap)}" if r.optimality_gap is not None else ""
            return f"{r.name} J = {_f(r.mean_total_cost)}{gap}"

        parts = []
        if oracle is not None:
            parts.append(f"oracle J* = {_f(oracle.mean_total_cost)}")
        if zero is not None:
            parts.append(f"zero control J = {_f(zero.mean_total_cost)}")
        if learners:
            best = min(learners, key=lambda r: r.mean_total_cost or float("inf"))
            parts.append(f"best learner: {desc(best)}")
        for key in ("neuralpmp", "neuralpmp_paper"):
            rows = [r for r in ok if r.key == key]
            if rows:
                best = min(rows, key=lambda r: r.mean_total_cost or float("inf"))
                parts.append(
                    f"best {MODELS[key].label if key in MODELS else key} mode: " + desc(best)
                )
        if zero is not None:
            limit = zero.mean_total_cost * 1.005  # ties within 0.5% do not count
            worse = [r.name for r in learners if (r.mean_total_cost or 0) > limit]
            parts.append(
                f"worse than zero control (by > 0.5%): {len(worse)} of {len(learners)} rows"
            )
        out.append(f"- **{env.key}**: " + "; ".join(parts) + ".")
    return out


def write_docs(results: BenchmarkResults, path: str | os.PathLike) -> Path:
    """The docs page (e.g. ``docs/benchmarks.md``) with its PNGs under ``benchmarks/`` beside it.

    Generated from the results only: rerun with ``--from-json`` to refresh it.
    """
    path = Path(path)
    img_dir = path.parent / "benchmarks"
    img_dir.mkdir(parents=True, exist_ok=True)
    images = {}
    for env in results.envs:
        png = plot_env(env, img_dir / f"{env.spec.slug}.png")
        images[env.spec.slug] = f"benchmarks/{png.name}"
    cmd = _reproduce_command(results, path)
    head = [
        "# Benchmarks",
        "",
        "<!-- Generated by pmp_agents.benchmark (--docs); do not edit by hand. Regenerate with "
        f"`{cmd}` or, from an earlier run, `python -m pmp_agents.benchmark --from-json "
        f"<out>/results.json --docs {path.as_posix()}`. -->",
        "",
        "NeuralPMP against a Random Hamiltonian, PPO and SAC (with and without the time "
        "observation), zero and random control, and the optimal-control oracle, on the "
        "paper's envs and test protocol. Every row is evaluated on the same test states in the "
        "**true dynamics**; Hamiltonian rows also in the paper's **learned-flow** metric.",
        "",
        "Summary of this run (by J in the true dynamics):",
        "",
        *summary_lines(results),
        "",
        EXPLANATION,
        "",
        "MountainCar-cont at the paper's T = 1 is one Gym step: the car can barely move, so "
        "every controller ties with zero control in the true dynamics (the oracle included); "
        "only the learned-flow metric separates the rows there. Run it at a solvable horizon "
        "with `--env MountainCar-cont:T=200:dt=1:substeps=2`.",
        "",
        "To reproduce (numbers vary slightly with the machine; the test states, seeds and "
        "bootstrap draws are fixed):",
        "",
        "```bash",
        cmd,
        "python -m pmp_agents.benchmark --quick --out results/quick   # < 2 min smoke run",
        "```",
        "",
    ]
    body = render_markdown(results, images=images, title="Results", heading_level=2)
    path.write_text("\n".join(head) + "\n" + body + "\n" + SCHEMA_NOTE, encoding="utf-8")
    return path
