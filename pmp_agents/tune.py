"""``python -m pmp_agents.tune``: tune NeuralPMP's constructor kwargs with Ray Tune.

Optuna's TPE sampler proposes configurations (``OptunaSearch``), an ASHA (asynchronous
HyperBand) or HyperBand scheduler stops the poor ones early. Every trial trains
``NeuralPMP(env, seed=..., **params)`` for ``--budget`` counted ``f`` evaluations with the
benchmark's :class:`~pmp_agents.benchmark.curves.CurveCallback`: at each point of the budget
grid it reports the true-dynamics ``J`` on the **validation states** (the ``"test"``
distribution drawn with ``--validation-seed``, default
:data:`~pmp_agents.benchmark.config.VALIDATION_SEED` = 1000003; the benchmark's test states
use seed 0 and are never used here). The best configuration is written as YAML, a plain
mapping that ``NeuralPMP(env, **yaml.safe_load(open(path)))`` and ``python -m
pmp_agents.benchmark --neuralpmp-params PATH`` read.

Search space: a YAML/dict ``{kwarg: spec}``, each spec ``{"loguniform": [low, high]}``,
``{"uniform": [low, high]}``, ``{"randint": [low, high]}`` (high exclusive) or
``{"choice": [values...]}``; a plain value is held fixed. Default :data:`DEFAULT_SPACE`.

Examples::

    python -m pmp_agents.tune --env Pendulum-cont --trials 20 --budget 300000 \\
        --out tune/pendulum                      # writes tune/pendulum/best_params.yaml
    python -m pmp_agents.tune --env Pendulum-cont --trials 8 --space space.yaml
    python -m pmp_agents.benchmark --neuralpmp-params tune/pendulum/best_params.yaml
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from pmp_agents.benchmark.config import VALIDATION_SEED, EnvSpec, default_curve_budgets

__all__ = [
    "DEFAULT_SPACE",
    "neuralpmp_trainable",
    "read_params",
    "run_study",
    "search_space",
    "tune_reporter",
    "validation_states",
]

#: the default search space over NeuralPMP constructor kwargs: the knobs the ablation on
#: validation states (docs/neural_pmp_ablation.md) found to move the result — the weights of
#: the tuple fits, the rates of the two nets and how many values of f each iteration buys
DEFAULT_SPACE: dict[str, Any] = {
    "dynamics_fit": {"loguniform": [1.0, 1000.0]},
    "local_dynamics_fit": {"loguniform": [10.0, 10000.0]},
    "hamiltonian_learning_rate": {"loguniform": [1e-3, 1e-2]},
    "learning_rate": {"loguniform": [1e-4, 3e-3]},
    "nodes_per_flow": {"choice": [1, 2, 4]},
    "local_samples": {"choice": [16, 32, 64]},
}


def search_space(space: dict[str, Any] | str | Path | None) -> dict[str, Any]:
    """Ray Tune domains from a spec dict or a YAML file (see the module docstring)."""
    from ray import tune

    if space is None:
        space = DEFAULT_SPACE
    if isinstance(space, (str, Path)):
        space = yaml.safe_load(Path(space).read_text(encoding="utf-8")) or {}
    if not isinstance(space, dict) or not space:
        raise ValueError(
            f"the search space must be a non-empty mapping of NeuralPMP kwargs to specs; "
            f"received {space!r}. Example: {{'learning_rate': {{'loguniform': [1e-4, 1e-2]}}}}."
        )
    kinds = {
        "loguniform": lambda a: tune.loguniform(float(a[0]), float(a[1])),
        "uniform": lambda a: tune.uniform(float(a[0]), float(a[1])),
        "randint": lambda a: tune.randint(int(a[0]), int(a[1])),
        "choice": lambda a: tune.choice(list(a)),
    }
    out = {}
    for name, spec in space.items():
        if isinstance(spec, dict):
            if len(spec) != 1 or next(iter(spec)) not in kinds:
                raise ValueError(
                    f"search-space entry {name!r}: received {spec!r}; expected one of "
                    f"{', '.join(kinds)} as its only key, e.g. {{'uniform': [0.1, 1.0]}}."
                )
            kind, args = next(iter(spec.items()))
            out[name] = kinds[kind](args)
        else:
            out[name] = spec  # held fixed
    return out


def read_params(path: str | Path) -> dict[str, Any]:
    """NeuralPMP kwargs from a YAML mapping (what :func:`run_study` writes)."""
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(
            f"no parameter file at {str(path)!r}; write one with `python -m pmp_agents.tune "
            "--env ID --trials N --out DIR` (DIR/best_params.yaml)."
        ) from None
    if data is None:
        return {}
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise ValueError(
            f"{str(path)!r} must hold a mapping of NeuralPMP kwarg names to values; received "
            f"{type(data).__name__}."
        )
    return data


def validation_states(spec: EnvSpec, n: int, seed: int) -> torch.Tensor:
    """``n`` validation states: the ``"test"`` split drawn with ``seed`` (never 0, the
    benchmark's test seed)."""
    if seed == 0:
        raise ValueError(
            "validation_seed 0 is the benchmark's test seed; tuning on the test states would "
            f"leak them. Use another seed (default {VALIDATION_SEED})."
        )
    q0 = spec.problem().sample_initial_states(n, "test", np.random.default_rng(seed))
    return torch.as_tensor(q0, dtype=torch.float64)


def neuralpmp_trainable(config: dict[str, Any], setup: dict[str, Any]) -> None:
    """One trial: NeuralPMP with ``config``'s kwargs, J on the validation states reported at
    every budget point (``tune.report({"J", "f_evals", "budget", "wall_time_s"})``)."""

    from pmp_agents.benchmark.curves import CurveCallback
    from pmp_agents.envs import make
    from pmp_agents.neural_pmp import NeuralPMP

    torch.set_num_threads(1)
    spec = EnvSpec.parse(setup["env"])
    q_val = validation_states(spec, setup["n_val"], setup["validation_seed"])
    cb = CurveCallback(spec.problem(), q_val, setup["budgets"], report=tune_reporter())
    model = NeuralPMP(
        make(spec.env_id, **spec.env_kwargs), seed=setup["seed"], verbose=0, **dict(config)
    )
    model.learn(total_timesteps=int(setup["budget"]), callback=cb)
    if getattr(cb, "model", None) is None:
        cb.model = model
    cb.check()


def tune_reporter() -> Callable[[dict[str, Any]], None]:
    """A :class:`CurveCallback` ``report`` that hands each curve point to ``tune.report``
    (``J``; non-finite as 1e30, so that the scheduler and the searcher can rank it)."""
    from ray import tune

    def report(record: dict[str, Any]) -> None:
        j = record["J"]
        tune.report(
            {
                "J": float(j) if j is not None and math.isfinite(j) else 1e30,
                "f_evals": int(record["f_evals"]),
                "budget": int(record["budget"]),
                "wall_time_s": float(record["wall_time_s"]),
            }
        )

    return report


def run_study(
    env: str,
    trials: int,
    space: dict[str, Any] | str | Path | None = None,
    budget: int = 300_000,
    budgets: Sequence[int] | None = None,
    n_val: int = 500,
    validation_seed: int = VALIDATION_SEED,
    seed: int = 0,
    scheduler: str = "asha",
    reduction_factor: int = 3,
    points_to_evaluate: list[dict[str, Any]] | None = None,
    max_concurrent: int | None = None,
    out: str | Path = "tune_results",
    address: str | None = None,
    cpus_per_trial: float = 1.0,
    trainable: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run the study; write ``out/best_params.yaml`` and ``out/trials.yaml``.

    :param env: env spec (``"Pendulum-cont"`` or ``"MountainCar-cont:T=200:dt=1"``).
    :param trials: number of configurations (Ray Tune ``num_samples``).
    :param space: the search space (dict or YAML path; default :data:`DEFAULT_SPACE`).
    :param budget: counted ``f`` evaluations per trial.
    :param budgets: the report grid (default: the log grid from ``budget / 30`` to ``budget``).
    :param n_val: validation states; :param validation_seed: their seed (not 0).
    :param scheduler: ``"asha"`` (asynchronous HyperBand) or ``"hyperband"``.
    :param points_to_evaluate: configurations Optuna tries first (then TPE samples).
    :param trainable: ``(config, setup) -> None`` reporting ``J`` through Ray Tune (default
        :func:`neuralpmp_trainable`).
    :return: ``{"best_params", "best_J", "trials": [{"params", "J", "reports", "pruned"}]}``.
    """
    import ray
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler, HyperBandScheduler
    from ray.tune.search.optuna import OptunaSearch

    if trials < 1:
        raise ValueError(f"trials must be >= 1; received {trials}.")
    spec = EnvSpec.parse(env)
    validation_states(spec, 1, validation_seed)  # refuse the test seed before any work
    grid = list(budgets) if budgets else default_curve_budgets(budget / 30, budget, 7)
    domains = search_space(space)
    setup = {
        "env": env,
        "budget": int(budget),
        "budgets": grid,
        "n_val": int(n_val),
        "validation_seed": int(validation_seed),
        "seed": int(seed),
    }
    if scheduler == "asha":
        sched = ASHAScheduler(
            time_attr="training_iteration",
            max_t=len(grid),
            grace_period=1,
            reduction_factor=reduction_factor,
        )
    elif scheduler == "hyperband":
        sched = HyperBandScheduler(
            time_attr="training_iteration", max_t=len(grid), reduction_factor=reduction_factor
        )
    else:
        raise ValueError(f"unknown scheduler {scheduler!r}; expected 'asha' or 'hyperband'.")
    searcher = OptunaSearch(points_to_evaluate=points_to_evaluate, seed=seed)
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, configure_logging=False)
    out = Path(out)
    try:
        t0 = time.perf_counter()
        tuner = tune.Tuner(
            tune.with_resources(
                tune.with_parameters(trainable or neuralpmp_trainable, setup=setup),
                {"cpu": float(cpus_per_trial)},
            ),
            param_space=domains,
            tune_config=tune.TuneConfig(
                metric="J",
                mode="min",
                search_alg=searcher,
                scheduler=sched,
                num_samples=int(trials),
                max_concurrent_trials=max_concurrent,
            ),
            run_config=tune.RunConfig(
                name=f"tune_{spec.slug}_{time.strftime('%Y%m%dT%H%M%S')}",
                storage_path=str((out / "ray").resolve()),
                verbose=0,
            ),
        )
        results = tuner.fit()
        wall = time.perf_counter() - t0
    finally:
        if started:
            ray.shutdown()
    rows = []
    for r in results:
        hist = r.metrics_dataframe
        reports = [] if hist is None or "J" not in hist else [float(v) for v in hist["J"]]
        params = {k: _plain(r.config[k]) for k in domains}
        rows.append(
            {
                "params": params,
                "J": min(reports) if reports else None,
                "final_J": reports[-1] if reports else None,
                "reports": len(reports),
                "pruned": len(reports) < len(grid),
                "error": None if r.error is None else str(r.error).splitlines()[-1],
            }
        )
    done = [x for x in rows if x["final_J"] is not None and not x["pruned"]]
    done = done or [x for x in rows if x["final_J"] is not None]
    best = min(done, key=lambda x: x["final_J"]) if done else None
    summary = {
        "env": env,
        "validation_seed": validation_seed,
        "n_val": n_val,
        "budget_f_evals": budget,
        "report_grid_f_evals": grid,
        "scheduler": scheduler,
        "searcher": "optuna TPE",
        "wall_time_s": wall,
        "best_J": None if best is None else best["final_J"],
        "best_params": None if best is None else dict(best["params"]),
        "trials": rows,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "trials.yaml").write_text(yaml.safe_dump(summary, sort_keys=False), encoding="utf-8")
    if best is not None:
        head = (
            f"# NeuralPMP kwargs tuned by pmp_agents.tune on {env}: validation J "
            f"{best['final_J']:.6g} ({n_val} validation states, seed {validation_seed}, "
            f"{budget} f evaluations, {trials} trials)\n"
        )
        text = head + yaml.safe_dump(best["params"], sort_keys=True)
        (out / "best_params.yaml").write_text(text, encoding="utf-8")
    return summary


def _plain(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, tuple):
        return list(v)
    return v


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m pmp_agents.tune",
        description=__doc__.split("Examples::")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", required=True, help="env spec, e.g. Pendulum-cont.")
    p.add_argument("--trials", type=int, required=True, help="configurations to try.")
    p.add_argument("--space", default=None, help="search-space YAML (default: a small one).")
    p.add_argument("--budget", type=int, default=300_000, help="f evaluations per trial.")
    p.add_argument("--n-val", type=int, default=500, help="validation states (default 500).")
    p.add_argument("--validation-seed", type=int, default=VALIDATION_SEED)
    p.add_argument("--seed", type=int, default=0, help="training seed and TPE seed.")
    p.add_argument("--scheduler", choices=("asha", "hyperband"), default="asha")
    p.add_argument("--address", default=None, help="Ray cluster to join (default: local).")
    p.add_argument("--cpus-per-trial", type=float, default=1.0)
    p.add_argument("--out", default="tune_results", help="output folder.")
    args = p.parse_args(argv)
    try:
        summary = run_study(
            args.env,
            args.trials,
            space=args.space,
            budget=args.budget,
            n_val=args.n_val,
            validation_seed=args.validation_seed,
            seed=args.seed,
            scheduler=args.scheduler,
            out=args.out,
            address=args.address,
            cpus_per_trial=args.cpus_per_trial,
        )
    except ValueError as err:
        p.error(str(err))
    print(yaml.safe_dump({k: summary[k] for k in ("best_J", "best_params")}, sort_keys=False))
    print(f"wrote {args.out}/best_params.yaml and {args.out}/trials.yaml", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
