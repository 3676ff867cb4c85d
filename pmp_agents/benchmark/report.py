"""Outputs of a benchmark run: markdown tables, plots, TensorBoard runs and the docs page.

Everything here reads a :class:`~pmp_agents.benchmark.results.BenchmarkResults` only (never
reruns a model), so ``python -m pmp_agents.benchmark --from-json results/full/results.json
--docs docs/benchmarks.md`` regenerates every output of an earlier run.
"""

from __future__ import annotations

import os
from pathlib import Path

from pmp_agents.benchmark.config import MODELS
from pmp_agents.benchmark.plots import plot_curves, plot_env, plot_profiles, write_tensorboard
from pmp_agents.benchmark.results import BenchmarkResults, RowResult
from pmp_agents.benchmark.tables import (
    PAPER_TABLE1,
    _engine,
    _env_caption,
    _f,
    _first_ok,
    _gap,
    _load,
    _queries,
    _short_error,
    aggregates_markdown,
    budget_to_gap_markdown,
    compute_markdown,
    learned_flow_table,
    table1_side_by_side,
    true_dynamics_table,
)

__all__ = [
    "PAPER_TABLE1",
    "aggregates_markdown",
    "learned_flow_table",
    "render_markdown",
    "true_dynamics_table",
    "write_docs",
    "write_outputs",
]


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
configuration, package versions, the Ray engine's settings and the rliable aggregates;
schema `pmp-agents-benchmark/2`, documented in
`pmp_agents.benchmark.results.BenchmarkResults`; `load_results(path)` reads it back, v1 files
too), `results.md` (these tables), per env `{env}.png` (mean ± √(adjusted variance) of the
eval cost over time, true dynamics and learned flow) and `{env}_curves.png` (learning
curves), `profiles.png` (rliable performance profiles), `trials/{env}/{family}__seed{s}.json`
(one record per finished Ray Tune trial: what `--resume` keeps), `ray/` (Ray Tune's own
experiment logs), TensorBoard runs (`tensorboard/eval/{env}/{row}`:
`eval/true_dynamics/eval_cost_mean` etc. against the control index k;
`tensorboard/train/{env}`: the learners' own training logs) and the trained models
(`models/{env}/`). Each row of `results.json` holds, per metric, the mean, adjusted variance
and 95% CI at every evaluation time, `J`, the running and terminal costs, the optimality gap,
wall times, counted f evaluations (and env steps), the learner's access counts if it keeps
them, its learning curve, its J at the matched budget, its settings and, for a failed row,
its error and traceback.
"""

#: the v2 protocol, at the top of the docs page
PROTOCOL_V2 = """\
## Protocol (v2)

- **Budget unit: counted evaluations of the dynamics f** (SPEC §8). An RL env step costs
  the integrator's evaluations per step (RK4: 4 × substeps; Euler problems: 1), shown with
  the env steps beside; NeuralPMP/DiscretePMP count their own (`model.num_timesteps`; their
  `access_counts` ledger is stored when they keep one). The oracle differentiates the model
  and has no count. `--budget B` gives every learner B evaluations.
- **Learning curves.** Every learner's true-dynamics J on a fixed evaluation set (the first
  500 test states) whenever its count crosses a point of *one* log grid shared by all
  learners (default 10k … 3M f evaluations, `--curve-budgets`), recorded by an SB3 callback
  (`pmp_agents.benchmark.curves.CurveCallback`: PPO, SAC and NeuralPMP all call `on_step`).
  `{env}_curves.png`: gap to the oracle J/J* − 1 (log) against f evaluations and against
  training wall time (the curve's own evaluations excluded), median and inter-quartile band
  over seeds.
- **Final evaluation** on all 2000 test states at each learner's tuned budget (the rows of
  the tables) and at a matched budget (default 100k f evaluations, `--matched-budget`:
  below every learner's own budget on Pendulum and CartPole; RL rows whose budget is
  smaller train on to reach it), beside it in the tables.
- **Seeds.** 5 training seeds per learner by default (`--seeds`); zero control and the
  oracle run once. Per row, the paper's adjusted variance and a bootstrap CI over the test
  states, as in v1.
- **Aggregates (rliable).** Normalised score s = (J_zero − J)/(J_zero − J*) per env and
  seed; IQM and mean with 95% stratified-bootstrap CIs, performance profiles
  (`profiles.png`) and the probability of improvement of NeuralPMP over each RL row, all
  computed by the rliable library. Envs where the oracle does not beat zero control
  (MountainCar at T = 1) are left out.
- **Tuning never sees the test states.** `python -m pmp_agents.tune` (Optuna TPE + ASHA in
  Ray Tune) scores configurations on validation states: the test distribution drawn with
  seed 1000003 (the test states use seed 0). Its `best_params.yaml` feeds
  `--neuralpmp-params`.
- **Engine: Ray Tune.** One trial per (env, learner, seed), 1 CPU each (`--cpus-per-trial`),
  on a Ray cluster started inside the process (no set-up). A failing trial is retried
  (`--max-failures`, default 1) and then recorded with its traceback; the rest go on.
  `--resume` keeps every finished trial (`trials/`) and runs only the others. On two
  machines: `ray start --head --port 6379` on the first, `ray start --address FIRST:6379`
  on the second (same Python environment on both), then run the benchmark on the first
  with `--address FIRST:6379`; trial records travel back with their results (trained models
  and training TensorBoard logs stay on the machine that ran the trial unless `--out` is a
  shared folder). Ray's overhead, measured on the 2-core development machine in the 5-seed
  run of this page (one trial at a time): about 4 s from `ray.init` to the first trial once
  per run, then per trial a median 0.002 s (at most 0.07 s) between Ray's trial clock and
  the trial's own.
"""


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
            f"({results.machine.get('cpu_count')} CPUs, {_engine(results.machine)}, "
            f"{results.machine.get('torch_threads')} torch thread(s) per trial, load "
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
        f"seeds {', '.join(map(str, cfg.seeds))}; learner budget (f evaluations): {budget}"
        + ("; **quick smoke configuration** (numbers are not meaningful)" if cfg.quick else "")
        + ".",
        "",
        "Metrics: **true dynamics** = the env integrates the controls the row outputs (every "
        "row); **learned flow** = the eval cost of `q̂_t` on a Hamiltonian model's own flow "
        "(the paper's metric). J = ∫ l dt + g(q_T) in the true dynamics; gap = J / J_oracle − 1. "
        "The budget unit is the counted evaluations of the dynamics f used for training "
        "(RL rows: env steps × the integrator's evaluations per step, env steps in brackets; "
        "the oracle differentiates the model instead: —); the matched-budget column "
        f"evaluates every learner on all test states at {_queries(cfg.matched_budget)} f "
        "evaluations.",
        "",
    ]
    side = table1_side_by_side(results)
    if side:
        lines += [f"{h}# The paper's Table 1 beside ours (eval(q_T), T = 1)", "", side, ""]
    for env in results.envs:
        lines += [f"{h}# {env.key}", "", _env_caption(env) + ".", ""]
        if timings:
            lines += [
                f"Time spent on this env: {env.wall_time_s / 60:.1f} min (summed over its trials).",
                "",
            ]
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
        curve_key = f"curves:{env.spec.slug}"
        if images and curve_key in images:
            lines += [
                f"![{env.key}: learning curves, gap to the oracle vs f evaluations and wall "
                f"time]({images[curve_key]})",
                "",
            ]
        failed = [r for r in env.rows if not r.ok]
        if failed:
            lines += ["Failed rows:", ""]
            lines += [f"- {r.name}: `{_short_error(r.error, 400)}`" for r in failed]
            lines.append("")
    agg = aggregates_markdown(results, heading_level + 1, images)
    if agg:
        lines += agg
    lines += budget_to_gap_markdown(results, heading_level + 1)
    if timings:
        lines += compute_markdown(results, heading_level + 1)
    return "\n".join(lines).rstrip() + "\n"


# ======================================================================= files
def write_outputs(
    results: BenchmarkResults,
    out: str | os.PathLike,
    docs: str | os.PathLike | None = None,
    tensorboard: bool | None = None,
) -> dict[str, Path]:
    """Write ``results.json``, ``results.md``, ``{env}.png``, ``{env}_curves.png``,
    ``profiles.png`` (and TensorBoard, docs) to ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {"json": results.save(out / "results.json")}
    images = _figures(results, out, "")
    paths.update({f"png:{k}": out / v for k, v in images.items()})
    md = out / "results.md"
    md.write_text(render_markdown(results, images=images), encoding="utf-8")
    paths["md"] = md
    if results.config.tensorboard if tensorboard is None else tensorboard:
        paths["tensorboard"] = write_tensorboard(results, out)
    if docs is not None:
        paths["docs"] = write_docs(results, docs)
    return paths


def _figures(results: BenchmarkResults, folder: Path, prefix: str) -> dict[str, str]:
    """Every PNG of a run in ``folder``; image key → path relative to the markdown."""
    images = {}
    for env in results.envs:
        png = plot_env(env, folder / f"{env.spec.slug}.png")
        images[env.spec.slug] = prefix + png.name
        curves = plot_curves(env, folder / f"{env.spec.slug}_curves.png")
        if curves is not None:
            images[f"curves:{env.spec.slug}"] = prefix + curves.name
    prof = plot_profiles(results.aggregates, folder / "profiles.png")
    if prof is not None:
        images["profiles"] = prefix + prof.name
    return images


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
    images = _figures(results, img_dir, "benchmarks/")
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
        PROTOCOL_V2,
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
