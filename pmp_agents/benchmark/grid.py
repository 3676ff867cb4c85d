"""Running the benchmark grid: one Ray Tune trial per (env, family, seed), then assembly.

``run_benchmark(config)`` builds the grid (:func:`~pmp_agents.benchmark.trial.units`), runs
every trial that has no finished record yet (``--resume``) with the selected engine and
assembles the records into :class:`~pmp_agents.benchmark.results.BenchmarkResults`
(optimality gaps, rliable aggregates), then writes the outputs
(:mod:`pmp_agents.benchmark.report`) unless told not to.

Engines:

* ``"ray"`` (default): ``ray.init()`` starts a local cluster inside this process (nothing to
  set up) or joins ``config.address`` (a cluster started with ``ray start --head``); the
  trials are the grid of a ``tune.Tuner`` with a function trainable, ``cpus_per_trial`` CPUs
  each, retried ``max_failures`` times when they raise or their worker dies
  (``FailureConfig``); a trial that still fails is recorded with its traceback and the
  rest go on. Ray's own trial logs go to ``out/ray``.
* ``"inline"``: the same trials one after the other in this process (debugging, tests that
  monkeypatch runners), with the same retries.
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pmp_agents.benchmark.aggregate import aggregate_results
from pmp_agents.benchmark.config import MODELS, VALIDATION_SEED, BenchmarkConfig, EnvSpec
from pmp_agents.benchmark.report import write_outputs
from pmp_agents.benchmark.results import BenchmarkResults, EnvResult, RowResult, jsonable
from pmp_agents.benchmark.run import test_states
from pmp_agents.benchmark.trial import (
    Unit,
    config_hash,
    failure_record,
    read_trial,
    run_trial,
    trial_path,
    units,
    write_trial,
)

__all__ = ["assemble", "run_benchmark"]


# ======================================================================= provenance
def _versions() -> dict[str, Any]:
    import importlib.metadata as md

    out: dict[str, Any] = {"python": platform.python_version()}
    for name in (
        "pmp-agents",
        "numpy",
        "torch",
        "gymnasium",
        "stable-baselines3",
        "torchdiffeq",
        "scipy",
        "matplotlib",
        "tensorboard",
        "ray",
        "rliable",
        "optuna",
    ):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    try:
        root = Path(__file__).resolve().parents[2]
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        ).stdout.strip()
        out["git_commit"] = commit or None
    except Exception:  # pragma: no cover - git missing
        out["git_commit"] = None
    return out


def _machine(threads: int) -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": threads,
        "load_average_start": _loadavg(),
    }


def _loadavg() -> float | None:
    try:
        return float(os.getloadavg()[0])
    except (OSError, AttributeError):  # pragma: no cover - not on every platform
        return None


def _protocol(cfg: BenchmarkConfig) -> dict[str, Any]:
    return {
        "n_test_states": cfg.n_test,
        "test_split": "test",
        "test_states": "problem.sample_initial_states(n_test_states, 'test', "
        "numpy.random.default_rng(test_seed))",
        "test_seed": cfg.test_seed,
        "stats_seed": cfg.stats_seed,
        "seeds": list(cfg.seeds),
        "eval_times": "control times k*dt, k = 0..round(T/dt) (see envs[].time_grid)",
        "adjusted_variance": {
            "replicates": cfg.n_replicates,
            "resample_size": "uniform on {1..n_test_states}, per replicate",
            "statistic": "variance (ddof=0) of the replicate means",
            "rng": "numpy.random.default_rng(stats_seed)",
        },
        "confidence_interval": {
            "method": "percentile bootstrap of the mean",
            "resamples": cfg.n_resamples,
            "resample_size": cfg.n_test,
            "level": cfg.ci_level,
            "rng": "numpy.random.default_rng(stats_seed + 1)",
        },
        "metrics": {
            "true_dynamics": "the env's integrator applies the row's controls; every row",
            "learned_flow": "eval cost of q_hat on the model's own flow (the paper's metric); "
            "Hamiltonian rows only",
            "total_cost": "J = integral of l dt + g(q_T), true dynamics",
            "optimality_gap": "mean J / mean J_oracle - 1",
            "f_evals": "counted evaluations of the dynamics f used for training (SPEC 8): "
            "RL rows env steps x f_per_step (RK4 4*substeps, Euler 1), NeuralPMP/DiscretePMP "
            "model.num_timesteps; env steps beside",
            "normalised_score": "s = (J_zero - J) / (J_zero - J_oracle), per env and seed",
        },
        "learning_curves": {
            "budgets_f_evals": list(cfg.curve_budgets),
            "states": f"the first {cfg.n_curve} test states",
            "metric": "mean true-dynamics J; gap = J / J_oracle(same states) - 1",
        },
        "matched_budget_f_evals": cfg.matched_budget,
        "aggregates": "rliable: IQM and mean of the normalised score with stratified-bootstrap "
        "CIs over seeds and envs, performance profiles, probability of improvement",
        "validation_seed_of_tuning": VALIDATION_SEED,
    }


def _log(cfg: BenchmarkConfig, msg: str) -> None:
    if cfg.verbose:
        print(msg, file=sys.stderr, flush=True)


def _log_record(cfg: BenchmarkConfig, spec: EnvSpec, record: dict[str, Any]) -> None:
    if not cfg.verbose:
        return
    seed = record["unit"]["seed"]
    for r in record["rows"]:
        tag = f"[{spec.key} seed={seed}] {r['key']}" + (
            f" [{r['control_mode']}]" if r.get("control_mode") else ""
        )
        if r["status"] != "ok":
            _log(cfg, f"{tag}: FAILED: {r['error']}")
        else:
            td = r["true_dynamics"]
            _log(
                cfg,
                f"{tag}: J = {td['total_cost']['mean'][0]:.6g}, eval(q_T) = "
                f"{td['eval_cost']['mean'][-1]:.6g} (train {r['train_time_s']:.1f} s, "
                f"eval {r['eval_time_s']:.1f} s, f evals {r['f_evals']})",
            )


# ======================================================================= engines
def _run_inline(todo: list[Unit], specs: list[EnvSpec], cfg: BenchmarkConfig, out: Path) -> dict:
    t0 = time.perf_counter()
    for unit in todo:
        spec = specs[unit.env_index]
        for attempt in range(cfg.max_failures + 1):
            try:  # as in a Ray trial: a runner's exception fails the trial, which is retried
                record = run_trial(spec, unit, cfg, out, catch=False)
                break
            except Exception as err:
                if cfg.strict:
                    raise
                if attempt == cfg.max_failures:
                    tb = "".join(traceback.format_exception(type(err), err, err.__traceback__))
                    record = failure_record(unit, f"{type(err).__name__}: {err}", tb, attempt + 1)
                    write_trial(trial_path(out, spec, unit), record)
        _log_record(cfg, spec, record)
    return {"engine": "inline", "trials": len(todo), "wall_time_s": time.perf_counter() - t0}


def _trainable(config: dict[str, Any]) -> None:
    """The Ray Tune function trainable: one (env, family, seed) trial."""
    from ray import tune

    cfg = BenchmarkConfig.from_dict(config["benchmark"])
    unit = Unit.from_dict(config["unit"])
    spec = cfg.env_specs()[unit.env_index]
    record = run_trial(spec, unit, cfg, Path(config["out"]), catch=False)
    # the record also travels with the result: on a multi-machine cluster the trial may have
    # written its file on another machine's disk
    tune.report(
        {
            "trial_wall_time_s": record["wall_time_s"],
            "rows": len(record["rows"]),
            "record_json": json.dumps(record, allow_nan=False),
        }
    )


def _run_ray(todo: list[Unit], specs: list[EnvSpec], cfg: BenchmarkConfig, out: Path) -> dict:
    import ray
    from ray import tune

    started = not ray.is_initialized()
    if started:
        ray.init(
            address=cfg.address,
            include_dashboard=False,
            log_to_driver=cfg.verbose,
            configure_logging=False,
        )
    try:
        t0 = time.perf_counter()
        cfg_dict = cfg.to_dict()
        tuner = tune.Tuner(
            tune.with_resources(_trainable, {"cpu": float(cfg.cpus_per_trial)}),
            param_space={
                "unit": tune.grid_search([u.to_dict() for u in todo]),
                "benchmark": cfg_dict,
                "out": str(out.resolve()),
            },
            tune_config=tune.TuneConfig(reuse_actors=True),
            run_config=tune.RunConfig(
                name=f"benchmark_{datetime.now(timezone.utc):%Y%m%dT%H%M%S_%f}",
                storage_path=str((out / "ray").resolve()),
                failure_config=tune.FailureConfig(max_failures=int(cfg.max_failures)),
                verbose=0,
            ),
        )
        grid = tuner.fit()
        wall = time.perf_counter() - t0
        for result in grid:
            unit = Unit.from_dict(result.config["unit"])
            spec = specs[unit.env_index]
            path = trial_path(out, spec, unit)
            if result.error is not None:  # failed max_failures + 1 times: record it
                tb = re.sub(r"\x1b\[[0-9;]*m", "", str(result.error)).strip()  # no colours
                last = tb.splitlines()[-1] if tb else type(result.error).__name__
                write_trial(path, failure_record(unit, last, tb, cfg.max_failures + 1))
            record = read_trial(path)
            if record is None and (result.metrics or {}).get("record_json"):
                record = json.loads(result.metrics["record_json"])
                write_trial(path, record)
            if record is not None:
                _log_record(cfg, spec, record)
        trial_times = [
            (read_trial(trial_path(out, specs[u.env_index], u)) or {}).get("wall_time_s") or 0.0
            for u in todo
        ]
        return {
            "engine": "ray",
            "ray_version": ray.__version__,
            "address": cfg.address or "local (embedded)",
            "cluster_cpus": ray.cluster_resources().get("CPU"),
            "cpus_per_trial": cfg.cpus_per_trial,
            "max_failures": cfg.max_failures,
            "trials": len(todo),
            "wall_time_s": wall,
            "trial_time_sum_s": float(sum(trial_times)),
        }
    finally:
        if started:
            ray.shutdown()


# ======================================================================= assembly
def _fill_gaps(rows: list[RowResult]) -> None:
    oracle = next((r for r in rows if r.key == "oracle" and r.ok), None)
    j_star = None if oracle is None else oracle.mean_total_cost
    for r in rows:
        j = r.mean_total_cost
        if j_star is None or j is None or j_star <= 0:
            r.optimality_gap = None
        else:
            r.optimality_gap = j / j_star - 1.0


def assemble(spec: EnvSpec, records: list[dict[str, Any]]) -> EnvResult:
    """An env's rows from its trial records, in registry order, with optimality gaps."""
    problem = spec.problem()
    rows = [RowResult.from_dict(r) for rec in records for r in rec["rows"]]
    order = {k: i for i, k in enumerate(MODELS)}
    # stable: the control modes of one model keep the runner's order (the default first)
    rows.sort(key=lambda r: (order.get(r.key, len(order)), -1 if r.seed is None else r.seed))
    _fill_gaps(rows)
    return EnvResult(
        spec=spec,
        problem={"spec_id": problem.spec_id, **jsonable(problem.config())},
        time_grid=[float(t) for t in problem.time_grid],
        rows=rows,
        wall_time_s=float(sum(rec.get("wall_time_s") or 0.0 for rec in records)),
        paper_setting=spec.is_paper_setting(),
    )


def run_benchmark(
    config: BenchmarkConfig | None = None,
    command: list[str] | None = None,
    write: bool = True,
) -> BenchmarkResults:
    """Run the benchmark of ``config`` and (if ``write``) write all outputs to ``config.out``.

    Every (env, family, seed) is one trial (see the module docstring); with
    ``config.resume`` the trials that already have a finished record under
    ``out/trials`` are not run again. An env's wall time is the sum of its trials' times.

    :return: the results (also in ``config.out/results.json``).
    """
    cfg = config or BenchmarkConfig()
    if not cfg.seeds:
        raise ValueError("seeds must hold at least one seed; received [].")
    out = Path(cfg.out)
    specs = cfg.env_specs()
    for spec in specs:  # validate before any work; also warms the substeps cache
        test_states(spec.problem(), BenchmarkConfig(envs=[spec], n_test=1, seeds=[0]))
    grid = units(specs, cfg)
    todo, digest = [], config_hash(cfg)
    for unit in grid:
        path = trial_path(out, specs[unit.env_index], unit)
        record = read_trial(path) if cfg.resume else None
        if record is not None and record.get("status") != "failed":
            if record.get("config_hash") == digest:
                continue  # finished with these settings: kept as it is
            _log(cfg, f"{path}: made with other settings; running it again")
        path.unlink(missing_ok=True)
        todo.append(unit)
    _log(cfg, f"benchmark: {len(grid)} trials, {len(grid) - len(todo)} already finished")
    t0 = time.perf_counter()
    machine = _machine(int(cfg.threads))
    engine: dict[str, Any] = {"engine": cfg.engine, "trials": 0}
    if todo:
        run = _run_ray if cfg.engine == "ray" else _run_inline
        engine = run(todo, specs, cfg, out)
    engine["resumed_trials"] = len(grid) - len(todo)
    envs, trial_times = [], {}
    for i, spec in enumerate(specs):
        units_i = [u for u in grid if u.env_index == i]
        records = [
            read_trial(trial_path(out, spec, u))
            # a trial that left no record (Ray lost it): recorded as failed
            or failure_record(u, "RuntimeError: the trial left no record", None, 0)
            for u in units_i
        ]
        envs.append(assemble(spec, records))
        trial_times[envs[-1].key] = {
            f"{u.family}__seed{u.seed}": float(rec.get("wall_time_s") or 0.0)
            for u, rec in zip(units_i, records)
        }
    machine["trial_times_s"] = trial_times
    results = BenchmarkResults(
        config=cfg,
        protocol=_protocol(cfg),
        versions=_versions(),
        machine={**machine, "load_average_end": _loadavg(), "engine": engine},
        envs=envs,
        total_wall_time_s=time.perf_counter() - t0,
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        command=command,
    )
    results.aggregates = aggregate_results(results, seed=cfg.stats_seed, reps=cfg.bootstrap_reps)
    if write:
        write_outputs(results, out, docs=cfg.docs)
    return results
