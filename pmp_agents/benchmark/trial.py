"""One trial = one family on one env with one seed: run it, summarise it, persist it.

:func:`run_trial` is what a Ray Tune trial (or the inline engine) executes. It writes
``out/trials/{env}/{family}__seed{seed}.json`` atomically when it finishes: the rows with
their protocol statistics (:class:`~pmp_agents.benchmark.results.RowResult` dicts), the
trial's wall time, process id and finishing time. ``--resume`` keeps those files and runs
only the trials without one; :func:`read_trial` reads them back.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pmp_agents.benchmark import learners  # noqa: F401  (registers the default runners)
from pmp_agents.benchmark.config import MODELS, BenchmarkConfig, EnvSpec, ModelSpec
from pmp_agents.benchmark.results import RowOutcome, RowResult, jsonable
from pmp_agents.benchmark.run import RunContext, run_family, test_states
from pmp_agents.benchmark.stats import summarize
from pmp_agents.envs import ControlProblem

__all__ = [
    "Unit",
    "config_hash",
    "read_trial",
    "run_trial",
    "to_row",
    "trial_path",
    "units",
    "write_trial",
]


@dataclass(frozen=True)
class Unit:
    """One family on one env with one seed: the unit of work (one Ray Tune trial)."""

    env_index: int
    family: str
    keys: tuple[str, ...]
    seed: int

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "keys": list(self.keys)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Unit:
        return cls(int(d["env_index"]), str(d["family"]), tuple(d["keys"]), int(d["seed"]))


def units(specs: list[EnvSpec], cfg: BenchmarkConfig) -> list[Unit]:
    """Every (env, family, seed) of the run; seed-independent families run once."""
    families: dict[str, list[str]] = {}
    for k in cfg.model_keys():
        families.setdefault(MODELS[k].family, []).append(k)
    out = []
    for i, _ in enumerate(specs):
        for family, keys in families.items():
            seeded = any(MODELS[k].seeded for k in keys)
            for seed in cfg.seeds if seeded else cfg.seeds[:1]:
                out.append(Unit(i, family, tuple(keys), int(seed)))
    return out


#: settings that do not change a trial's result (a resumed run may change them freely)
_NEUTRAL_FIELDS = {
    "envs", "models", "seeds", "out", "docs", "strict", "threads", "engine", "address",
    "cpus_per_trial", "max_failures", "resume", "tensorboard", "save_models", "verbose",
    "debug_kill_once",
}  # fmt: skip


def config_hash(cfg: BenchmarkConfig) -> str:
    """A digest of the settings a trial's result depends on: ``--resume`` reruns a trial
    whose record was made with other ones (e.g. another budget or test set)."""
    relevant = {k: v for k, v in cfg.to_dict().items() if k not in _NEUTRAL_FIELDS}
    text = json.dumps(jsonable(relevant), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def trial_path(out: Path, spec: EnvSpec, unit: Unit) -> Path:
    return Path(out) / "trials" / spec.slug / f"{unit.family}__seed{unit.seed}.json"


# ======================================================================= rows
def _summaries(o: RowOutcome, cfg: BenchmarkConfig) -> tuple[dict, dict | None]:
    kw = dict(
        n_replicates=cfg.n_replicates,
        n_resamples=cfg.n_resamples,
        level=cfg.ci_level,
        seed=cfg.stats_seed,
    )
    true = {
        "eval_cost": summarize(o.eval_costs, **kw),
        "total_cost": summarize(o.total_cost, **kw),
        "running_cost": summarize(o.running_cost, **kw),
        "terminal_cost": summarize(o.terminal_cost, **kw),
    }
    flow = None
    if o.learned_flow_eval is not None:
        flow = {"eval_cost": summarize(o.learned_flow_eval, **kw)}
    return true, flow


def _row_name(
    spec: ModelSpec, mode: str | None, seed: int | None, multi_seed: bool, default: bool
) -> str:
    name = spec.label
    if mode is not None:
        name += f" [{mode}{' (default)' if default else ''}]"
    if multi_seed and seed is not None and spec.seeded:
        name += f" (seed {seed})"
    return name


def to_row(
    o: RowOutcome, seed: int | None, cfg: BenchmarkConfig, problem: ControlProblem
) -> RowResult:
    """A runner's outcome with its protocol statistics (the optimality gap comes later)."""
    spec = MODELS[o.key]
    default = o.control_mode is not None and o.control_mode == o.extra.get("default_control_mode")
    name = _row_name(spec, o.control_mode, seed, len(cfg.seeds) > 1, default)
    if o.error is not None:
        return RowResult(
            o.key,
            name,
            spec.label,
            seed,
            o.control_mode,
            "failed",
            extra=jsonable(o.extra),
            error=o.error,
            traceback=o.traceback,
        )
    k = problem.num_steps + 1
    if o.eval_costs is None or o.eval_costs.shape != (len(o.total_cost), k):
        raise ValueError(
            f"row {o.key!r}: eval_costs must be [S, N+1={k}]; received "
            f"{None if o.eval_costs is None else o.eval_costs.shape}."
        )
    true, flow = _summaries(o, cfg)
    extra = jsonable(o.extra)
    # the row's J on the learning-curve states (the oracle's is the curves' reference)
    extra["J_curve_states"] = jsonable(float(np.mean(o.total_cost[: max(1, cfg.n_curve)])))
    return RowResult(
        key=o.key,
        name=name,
        label=spec.label,
        seed=seed,
        control_mode=o.control_mode,
        status="ok",
        true_dynamics=true,
        learned_flow=flow,
        train_time_s=float(o.train_time_s),
        eval_time_s=float(o.eval_time_s),
        f_evals=None if o.f_evals is None else int(o.f_evals),
        env_steps=None if o.env_steps is None else int(o.env_steps),
        access_counts=o.access_counts,
        curve=jsonable(o.curve) if o.curve else None,
        extra=extra,
    )


# ======================================================================= trials
def write_trial(path: Path, record: dict[str, Any]) -> Path:
    """Write a trial record atomically (a killed writer leaves no half file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(record, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def read_trial(path: Path) -> dict[str, Any] | None:
    """A trial record, or None if there is none (or it cannot be read)."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def failure_record(unit: Unit, error: str, tb: str | None, attempts: int) -> dict[str, Any]:
    """The record of a trial that failed ``attempts`` times: one failed row per key."""
    rows = []
    for key in unit.keys:
        spec = MODELS[key]
        seed = unit.seed if spec.seeded else None
        rows.append(
            RowResult(
                key,
                spec.label,
                spec.label,
                seed,
                None,
                "failed",
                error=error,
                traceback=tb,
                extra={"attempts": attempts},
            ).to_dict()
        )
    return {"unit": unit.to_dict(), "status": "failed", "rows": rows, "attempts": attempts}


def run_trial(
    spec: EnvSpec, unit: Unit, cfg: BenchmarkConfig, out: Path, catch: bool
) -> dict[str, Any]:
    """Run one trial and write its record (see the module docstring); returns the record.

    :param catch: turn a runner's exception into failed rows (inline engine); otherwise it
        propagates so that Ray Tune retries the trial.
    """
    t0, started = time.perf_counter(), time.time()
    torch.set_num_threads(max(1, int(cfg.threads)))
    problem = spec.problem()
    q0 = test_states(problem, cfg)
    ctx = RunContext(spec, problem, q0, unit.seed, cfg, Path(out))
    outcomes = run_family(unit.family, list(unit.keys), ctx, catch=catch)
    rows = []
    for o in outcomes:
        seed = unit.seed if MODELS[o.key].seeded else None
        rows.append(to_row(o, seed, cfg, problem).to_dict())
    failed = [r for r in rows if r["status"] != "ok"]
    record = {
        "unit": unit.to_dict(),
        "env": spec.key,
        "status": "ok" if not failed else "rows_failed",
        "rows": rows,
        "wall_time_s": time.perf_counter() - t0,
        "config_hash": config_hash(cfg),
        "pid": os.getpid(),
        "started_unix": started,
        "finished": datetime.now(timezone.utc).isoformat(timespec="microseconds"),
    }
    write_trial(trial_path(out, spec, unit), record)
    return record
