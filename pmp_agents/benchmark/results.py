"""What a benchmark run produced: per-row outcomes and results, and ``results.json``.

:class:`RowOutcome` is what a family runner hands back (raw per-trajectory arrays);
:class:`RowResult` the row with its protocol statistics, as stored in ``results.json``
(:class:`BenchmarkResults`, schema :data:`SCHEMA`; :func:`load_results` reads it back, also
the ``/1`` files of the one-seed v1 benchmark).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pmp_agents.benchmark.config import BenchmarkConfig, EnvSpec
from pmp_agents.benchmark.stats import SummaryStats
from pmp_agents.envs import Rollout

__all__ = [
    "SCHEMA",
    "BenchmarkResults",
    "EnvResult",
    "RowOutcome",
    "RowResult",
    "jsonable",
    "load_results",
]

#: version tag of the ``results.json`` layout (see :class:`BenchmarkResults`)
SCHEMA = "pmp-agents-benchmark/2"
_OLD_SCHEMAS = ("pmp-agents-benchmark/1",)


@dataclass
class RowOutcome:
    """What a runner hands back for one row (raw per-trajectory arrays, before statistics).

    ``eval_costs [S, N+1]``, ``total_cost``/``running_cost``/``terminal_cost [S]`` in the true
    dynamics; ``learned_flow_eval [S, N+1]`` on the model's own flow (Hamiltonian rows);
    times in seconds; ``f_evals`` the counted evaluations of the dynamics used for training
    (the budget unit, SPEC §8), ``env_steps`` the env steps behind them (RL rows),
    ``access_counts`` the learner's own ledger if it keeps one; ``curve`` the learning curve
    (see :class:`pmp_agents.benchmark.curves.CurveCallback`); ``error`` set when it failed.
    """

    key: str
    control_mode: str | None = None
    eval_costs: np.ndarray | None = None
    total_cost: np.ndarray | None = None
    running_cost: np.ndarray | None = None
    terminal_cost: np.ndarray | None = None
    learned_flow_eval: np.ndarray | None = None
    train_time_s: float = 0.0
    eval_time_s: float = 0.0
    f_evals: int | None = None
    env_steps: int | None = None
    access_counts: dict[str, Any] | None = None
    curve: dict[str, list] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    traceback: str | None = None

    @classmethod
    def from_rollout(cls, key: str, roll: Rollout, **kw: Any) -> RowOutcome:
        def arr(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().double().numpy()

        return cls(
            key=key,
            eval_costs=arr(roll.eval_costs),
            total_cost=arr(roll.total_cost),
            running_cost=arr(roll.running_cost),
            terminal_cost=arr(roll.terminal_cost),
            **kw,
        )


def jsonable(obj: Any) -> Any:
    """Convert numpy/torch values in a report to plain JSON (non-finite floats → None)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        if obj.size > 64:
            return {"shape": list(obj.shape), "mean": jsonable(float(np.mean(obj)))}
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        val = float(obj)
        return val if math.isfinite(val) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    return repr(obj)


@dataclass
class RowResult:
    """One row of one env (one model, control mode and seed), as stored in ``results.json``.

    ``true_dynamics`` maps ``eval_cost`` (``K = N+1`` entries, at ``time_grid``),
    ``total_cost``, ``running_cost`` and ``terminal_cost`` (one entry each) to
    :class:`~pmp_agents.benchmark.stats.SummaryStats`; ``learned_flow`` maps ``eval_cost``
    likewise (Hamiltonian rows only, else None). ``optimality_gap = mean J / mean J_oracle
    − 1`` (None without an oracle row). ``f_evals`` = counted evaluations of the dynamics
    used for training (SPEC §8; None where it does not apply: the oracle differentiates the
    model), ``env_steps`` the env steps behind them (RL rows), ``access_counts`` the
    learner's own ledger (if it keeps one); ``curve`` the learning curve (true-dynamics J on
    the curve states at each budget of the shared grid; only on the default-mode row).
    ``status`` is ``"ok"`` or ``"failed"`` (then ``error``/``traceback``).
    """

    key: str
    name: str
    label: str
    seed: int | None
    control_mode: str | None
    status: str
    true_dynamics: dict[str, SummaryStats] | None = None
    learned_flow: dict[str, SummaryStats] | None = None
    optimality_gap: float | None = None
    train_time_s: float | None = None
    eval_time_s: float | None = None
    f_evals: int | None = None
    env_steps: int | None = None
    access_counts: dict[str, Any] | None = None
    curve: dict[str, list] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    traceback: str | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def wall_time_s(self) -> float | None:
        if self.train_time_s is None and self.eval_time_s is None:
            return None
        return (self.train_time_s or 0.0) + (self.eval_time_s or 0.0)

    @property
    def mean_total_cost(self) -> float | None:
        if not self.true_dynamics:
            return None
        return self.true_dynamics["total_cost"].mean[0]

    def to_dict(self) -> dict[str, Any]:
        def stats(d: dict[str, SummaryStats] | None) -> dict | None:
            return None if d is None else {k: v.to_dict() for k, v in d.items()}

        return {
            "key": self.key,
            "name": self.name,
            "label": self.label,
            "seed": self.seed,
            "control_mode": self.control_mode,
            "status": self.status,
            "true_dynamics": stats(self.true_dynamics),
            "learned_flow": stats(self.learned_flow),
            "optimality_gap": self.optimality_gap,
            "train_time_s": self.train_time_s,
            "eval_time_s": self.eval_time_s,
            "wall_time_s": self.wall_time_s,
            "f_evals": self.f_evals,
            "env_steps": self.env_steps,
            "access_counts": self.access_counts,
            "curve": self.curve,
            "extra": self.extra,
            "error": self.error,
            "traceback": self.traceback,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RowResult:
        def stats(x: dict | None) -> dict[str, SummaryStats] | None:
            return None if x is None else {k: SummaryStats.from_dict(v) for k, v in x.items()}

        extra = dict(d.get("extra") or {})
        if "env_queries" in d:  # a v1 file: env steps (RL) or NeuralPMP timesteps, kept aside
            extra["v1_env_queries"] = d["env_queries"]

        return cls(
            key=d["key"],
            name=d["name"],
            label=d["label"],
            seed=d["seed"],
            control_mode=d["control_mode"],
            status=d["status"],
            true_dynamics=stats(d.get("true_dynamics")),
            learned_flow=stats(d.get("learned_flow")),
            optimality_gap=d.get("optimality_gap"),
            train_time_s=d.get("train_time_s"),
            eval_time_s=d.get("eval_time_s"),
            f_evals=d.get("f_evals"),
            env_steps=d.get("env_steps"),
            access_counts=d.get("access_counts"),
            curve=d.get("curve"),
            extra=extra,
            error=d.get("error"),
            traceback=d.get("traceback"),
        )


@dataclass
class EnvResult:
    """All rows of one env: its spec, problem config, time grid and wall time."""

    spec: EnvSpec
    problem: dict[str, Any]
    time_grid: list[float]
    rows: list[RowResult]
    wall_time_s: float
    paper_setting: bool

    @property
    def key(self) -> str:
        return self.spec.key

    def to_dict(self) -> dict[str, Any]:
        return {
            "key": self.spec.key,
            "slug": self.spec.slug,
            "spec": dataclasses.asdict(self.spec),
            "problem": self.problem,
            "time_grid": self.time_grid,
            "paper_setting": self.paper_setting,
            "wall_time_s": self.wall_time_s,
            "rows": [r.to_dict() for r in self.rows],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EnvResult:
        return cls(
            spec=EnvSpec(**d["spec"]),
            problem=dict(d["problem"]),
            time_grid=list(d["time_grid"]),
            rows=[RowResult.from_dict(r) for r in d["rows"]],
            wall_time_s=float(d["wall_time_s"]),
            paper_setting=bool(d["paper_setting"]),
        )


@dataclass
class BenchmarkResults:
    """Everything a run produced; ``results.json`` is exactly :meth:`to_dict`.

    Layout (``schema = "pmp-agents-benchmark/2"``; ``/1`` files load too)::

        {"schema", "created" (UTC ISO time), "command" (argv list or null),
         "config": BenchmarkConfig fields,
         "protocol": {"n_test_states", "test_split", "test_seed", "stats_seed",
                      "adjusted_variance": {...}, "confidence_interval": {...},
                      "seeds", "metrics": {...}},
         "versions": {"python", "numpy", "torch", ...}, "machine": {...},
         "total_wall_time_s",
         "envs": [{"key", "slug", "spec", "problem", "time_grid", "paper_setting",
                   "wall_time_s", "rows": [RowResult.to_dict(), ...]}, ...],
         "aggregates": rliable aggregates over envs and seeds (see
                       pmp_agents.benchmark.aggregate.aggregate_results) or null}

    Each statistic (``SummaryStats``) is ``{"mean", "adjusted_variance", "ci_low",
    "ci_high"}`` lists (one per time for ``eval_cost``, one for scalars), plus ``"n"`` and
    ``"nonfinite"``; non-finite numbers are stored as null.
    """

    config: BenchmarkConfig
    protocol: dict[str, Any]
    versions: dict[str, Any]
    machine: dict[str, Any]
    envs: list[EnvResult]
    total_wall_time_s: float
    created: str
    command: list[str] | None = None
    aggregates: dict[str, Any] | None = None
    schema: str = SCHEMA

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": self.schema,
            "created": self.created,
            "command": self.command,
            "config": self.config.to_dict(),
            "protocol": self.protocol,
            "versions": self.versions,
            "machine": self.machine,
            "total_wall_time_s": self.total_wall_time_s,
            "envs": [e.to_dict() for e in self.envs],
            "aggregates": self.aggregates,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BenchmarkResults:
        if d.get("schema") not in (SCHEMA, *_OLD_SCHEMAS):
            raise ValueError(
                f"unsupported results schema {d.get('schema')!r}; expected {SCHEMA!r} (a "
                "results.json written by pmp_agents.benchmark)."
            )
        return cls(
            config=BenchmarkConfig.from_dict(d["config"]),
            protocol=d["protocol"],
            versions=d["versions"],
            machine=d["machine"],
            envs=[EnvResult.from_dict(e) for e in d["envs"]],
            total_wall_time_s=float(d["total_wall_time_s"]),
            created=d["created"],
            command=d.get("command"),
            aggregates=d.get("aggregates"),
            schema=d["schema"],
        )

    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(self.to_dict(), indent=1, allow_nan=False)
        path.write_text(text + "\n", encoding="utf-8")
        return path


def load_results(path: str | os.PathLike) -> BenchmarkResults:
    """Read a ``results.json`` written by :func:`run_benchmark` (inverse of ``save``)."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(
            f"no results file at {str(path)!r}; run `python -m pmp_agents.benchmark --out DIR` "
            "first (it writes DIR/results.json)."
        ) from None
    return BenchmarkResults.from_dict(data)
