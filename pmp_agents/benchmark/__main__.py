"""``python -m pmp_agents.benchmark`` (console script ``pmp-benchmark``).

Examples::

    # the full benchmark (all rows, the paper's 3 envs, seeds 0-4; Ray Tune, local) + docs
    python -m pmp_agents.benchmark --out results/full --docs docs/benchmarks.md
    # the same, continuing an interrupted run (finished trials are kept)
    python -m pmp_agents.benchmark --out results/full --resume
    # on a Ray cluster (`ray start --head` on one machine, `ray start --address HEAD:6379`
    # on the others)
    python -m pmp_agents.benchmark --out results/full --address HEAD:6379
    # a < 2 min smoke run
    python -m pmp_agents.benchmark --quick --out results/quick
    # MountainCar at a horizon where the task is solvable (the oracle needs 2 substeps there)
    python -m pmp_agents.benchmark --env MountainCar-cont --horizon 200 --dt 1 --substeps 2
    # a few rows, several seeds, a fixed budget of f evaluations per learner
    python -m pmp_agents.benchmark --env Pendulum-cont --models zero,sac_time,neuralpmp,oracle \\
        --seeds 0,1,2 --budget 200000 --neuralpmp-params best.yaml
    # regenerate results.md, the plots and the docs page from an earlier run
    python -m pmp_agents.benchmark --from-json results/full/results.json --docs docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from pmp_agents.benchmark.config import (
    DEFAULT_CONTROL_MODES,
    DEFAULT_CURVE_BUDGETS,
    MODEL_GROUPS,
    MODELS,
    PAPER_ENVS,
    QUICK_SETTINGS,
    BenchmarkConfig,
    EnvSpec,
)
from pmp_agents.benchmark.grid import run_benchmark
from pmp_agents.benchmark.report import render_markdown, write_outputs
from pmp_agents.benchmark.results import load_results


def _int_list(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers such as 0,1,2; received {text!r}."
        ) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m pmp_agents.benchmark",
        description="Side-by-side benchmark of NeuralPMP, Random Hamiltonian, PPO, SAC, zero/"
        "random control and the optimal-control oracle under the paper's protocol, in the "
        "true dynamics and (Hamiltonian rows) the learned flow.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1],
    )
    p.add_argument(
        "--env",
        action="append",
        default=None,
        metavar="ID[:T=..:dt=..:substeps=..]",
        help="env(s) to run, repeatable or comma-separated (default: "
        + ", ".join(PAPER_ENVS)
        + "). Per-env problem kwargs after colons.",
    )
    p.add_argument(
        "--models",
        default="all",
        help="rows, comma-separated keys or groups (default all). Keys: "
        + ", ".join(MODELS)
        + ". Groups: all, "
        + ", ".join(MODEL_GROUPS)
        + ".",
    )
    p.add_argument(
        "--control-modes",
        default=",".join(DEFAULT_CONTROL_MODES),
        help="control modes of every Hamiltonian row ('default' = the model's own, 'all' = "
        "every mode it offers); default %(default)s.",
    )
    p.add_argument(
        "--seeds",
        type=_int_list,
        default=None,
        help="training seeds, e.g. 0,1,2 (default 0,1,2,3,4; --quick: 0).",
    )
    p.add_argument(
        "--budget",
        type=int,
        default=None,
        help="counted f evaluations per learner (RL rows: budget // (4*substeps) env steps; "
        "default: the tuned YAML / paper settings).",
    )
    p.add_argument(
        "--matched-budget",
        type=int,
        default=None,
        help="f evaluations at which every learner is also evaluated on all test states "
        "(default 100,000; 0: none).",
    )
    p.add_argument(
        "--curve-budgets",
        type=_int_list,
        default=None,
        help="learning-curve grid in f evaluations, shared by all learners (default "
        + ",".join(str(b) for b in DEFAULT_CURVE_BUDGETS)
        + ").",
    )
    p.add_argument("--n-curve", type=int, default=None, help="curve states (default 500).")
    p.add_argument(
        "--neuralpmp-params",
        default=None,
        metavar="YAML",
        help="NeuralPMP(env, **params) kwargs for the default-preset rows (e.g. the file "
        "python -m pmp_agents.tune writes).",
    )
    p.add_argument("--horizon", type=float, default=None, help="T for every env without its own.")
    p.add_argument("--dt", type=float, default=None, help="control interval for every env.")
    p.add_argument("--substeps", type=int, default=None, help="RK4 substeps per interval.")
    p.add_argument("--n-test", type=int, default=None, help="test states (default 2000).")
    p.add_argument("--test-seed", type=int, default=0, help="seed of the test states.")
    p.add_argument("--stats-seed", type=int, default=0, help="seed of the bootstrap draws.")
    p.add_argument(
        "--bootstrap-reps", type=int, default=None,
        help="rliable bootstrap resamples of the aggregates (default 2000; --quick: 200).",
    )  # fmt: skip
    p.add_argument("--oracle-restarts", type=int, default=None)
    p.add_argument("--oracle-iters", type=int, default=None, help="oracle iterations.")
    p.add_argument(
        "--quick",
        action="store_true",
        help="smoke configuration (< 2 min): "
        + ", ".join(f"{k}={v() if callable(v) else v}" for k, v in QUICK_SETTINGS.items())
        + " unless given explicitly.",
    )
    p.add_argument("--out", default="results", help="output folder (default ./results).")
    p.add_argument(
        "--docs",
        default=None,
        metavar="PATH",
        help="also write the docs page there (PNGs under its folder/benchmarks/).",
    )
    p.add_argument(
        "--strict", action="store_true", help="stop at the first failing row (--engine inline)."
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads per trial (default 1).")
    p.add_argument(
        "--engine",
        choices=("ray", "inline"),
        default="ray",
        help="ray: one Ray Tune trial per (env, learner, seed) (default); inline: the same "
        "trials one after the other in this process.",
    )
    p.add_argument(
        "--address",
        default=None,
        help="Ray cluster to join ('auto' or HOST:6379; default: a local cluster started "
        "inside this process).",
    )
    p.add_argument("--cpus-per-trial", type=float, default=1.0, help="default 1.")
    p.add_argument(
        "--max-failures", type=int, default=1, help="retries of a failing trial (default 1)."
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the finished trials in --out/trials and run only the others.",
    )
    p.add_argument("--no-tensorboard", action="store_true", help="skip TensorBoard runs.")
    p.add_argument("--no-save-models", action="store_true", help="do not save trained models.")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr.")
    p.add_argument(
        "--from-json",
        default=None,
        metavar="RESULTS_JSON",
        help="run nothing: regenerate results.md, plots (in --out, default the "
        "JSON's folder) and --docs from an earlier results.json.",
    )
    return p


def config_from_args(args: argparse.Namespace) -> BenchmarkConfig:
    envs_text = args.env or [",".join(PAPER_ENVS)]
    specs = [
        EnvSpec.parse(part, horizon=args.horizon, dt=args.dt, substeps=args.substeps)
        for item in envs_text
        for part in item.split(",")
        if part.strip()
    ]
    extra: dict = {}
    if args.seeds is not None:
        extra["seeds"] = list(args.seeds)
    if args.matched_budget is not None:
        extra["matched_budget"] = args.matched_budget or None
    if args.curve_budgets is not None:
        extra["curve_budgets"] = list(args.curve_budgets)
    if args.n_curve is not None:
        extra["n_curve"] = args.n_curve
    if args.bootstrap_reps is not None:
        extra["bootstrap_reps"] = args.bootstrap_reps
    if args.neuralpmp_params:
        from pmp_agents.tune import read_params

        extra["neuralpmp_params"] = read_params(args.neuralpmp_params)
    cfg = BenchmarkConfig(
        envs=specs,
        models=[args.models],
        control_modes=[m.strip() for m in args.control_modes.split(",") if m.strip()],
        budget=args.budget,
        test_seed=args.test_seed,
        stats_seed=args.stats_seed,
        oracle_restarts=args.oracle_restarts,
        oracle_max_iters=args.oracle_iters,
        out=args.out,
        docs=args.docs,
        strict=args.strict,
        threads=args.threads,
        engine=args.engine,
        address=args.address,
        cpus_per_trial=args.cpus_per_trial,
        max_failures=args.max_failures,
        resume=args.resume,
        tensorboard=not args.no_tensorboard,
        save_models=not args.no_save_models,
        verbose=not args.quiet,
        **extra,
    )
    if args.n_test is not None:
        cfg.n_test = args.n_test
    if args.quick:
        cfg.quick = True
        cfg.__post_init__()
    if cfg.n_test < 1:
        raise SystemExit(f"--n-test must be >= 1; received {cfg.n_test}.")
    cfg.model_keys()
    return cfg


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (0; a failing row is reported in the outputs,
    and under ``--strict`` its exception propagates instead)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    argv_list = list(sys.argv[1:] if argv is None else argv)
    if args.from_json:
        from pathlib import Path

        results = load_results(args.from_json)
        if "budget_to_gap" not in (results.aggregates or {}):  # written before it existed
            from pmp_agents.benchmark.aggregate import aggregate_results

            results.aggregates = aggregate_results(
                results, seed=results.config.stats_seed, reps=results.config.bootstrap_reps
            )
        out = Path(args.out) if "--out" in argv_list else Path(args.from_json).parent
        paths = write_outputs(results, out, docs=args.docs, tensorboard=False)
        for name, path in paths.items():
            print(f"wrote {name}: {path}")
        return 0
    try:
        cfg = config_from_args(args)
    except ValueError as err:
        parser.error(str(err))
    results = run_benchmark(cfg, command=["python", "-m", "pmp_agents.benchmark", *argv_list])
    print(render_markdown(results))
    failed = sum(not r.ok for e in results.envs for r in e.rows)
    print(
        f"wrote {cfg.out}/results.json, results.md, {len(results.envs)} PNG(s)"
        + (f", {cfg.docs}" if cfg.docs else "")
        + f" in {results.total_wall_time_s:.1f} s; {failed} failed row(s).",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
