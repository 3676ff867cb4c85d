"""The side-by-side benchmark: every row on the same test states, under the paper's protocol.

Read top to bottom: :class:`EnvSpec` (which env, at which horizon), :class:`BenchmarkConfig`
(every knob of a run), the row registry (:data:`MODELS`: what each row is and which
*family runner* trains and evaluates it), the runners, and :func:`run_benchmark`, which
loops over envs × seeds × families, turns raw trajectories into protocol statistics
(:mod:`pmp_agents.benchmark.stats`) and writes ``results.json``, ``results.md``, one PNG per
env and TensorBoard runs (:mod:`pmp_agents.benchmark.report`).

Protocol (SPEC §4):

* ``n_test`` (2000) initial states from the ``"test"`` split,
  ``problem.sample_initial_states(n_test, "test", np.random.default_rng(test_seed))``,
  identical for every row and seed;
* eval cost at the control times ``k·dt``, ``k = 0..N`` (21 points for ``T = 1``,
  ``dt = 0.05``), in two metrics, always labelled: **true-dynamics** (the env's integrator
  applies the controls the row outputs; every row) and **learned-flow** (the eval cost of
  ``q̂_t`` on a Hamiltonian model's own flow; the paper's metric);
* per row and time: mean, the paper's bootstrap adjusted variance and a 95% percentile
  bootstrap CI (:func:`~pmp_agents.benchmark.stats.summarize`); also the total cost ``J``
  and the optimality gap ``J / J_oracle − 1`` (means over the test states);
* wall time (training and evaluation) and env queries (black-box ``(f, l)`` evaluations
  used for training; the oracle differentiates the model instead and has none).

A row that raises (e.g. a module not yet available) is recorded with ``status="failed"``,
its error and traceback, and the benchmark goes on; ``strict=True`` re-raises instead.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pmp_agents.benchmark.stats import SummaryStats, summarize
from pmp_agents.envs import ENV_IDS, ControlProblem, Rollout, get_problem

__all__ = [
    "DEFAULT_CONTROL_MODES",
    "MODELS",
    "MODEL_GROUPS",
    "PAPER_ENVS",
    "SCHEMA",
    "BenchmarkConfig",
    "BenchmarkResults",
    "EnvResult",
    "EnvSpec",
    "ModelSpec",
    "RowOutcome",
    "RowResult",
    "RunContext",
    "load_results",
    "parse_models",
    "register_model",
    "run_benchmark",
]

#: version tag of the ``results.json`` layout (see :class:`BenchmarkResults`)
SCHEMA = "pmp-agents-benchmark/1"
#: the paper's three envs, at the paper's ``T = 1``, ``dt = 0.05``
PAPER_ENVS = ("MountainCar-cont", "CartPole-cont", "Pendulum-cont")
#: control modes evaluated for every Hamiltonian row by default
DEFAULT_CONTROL_MODES = ("default", "open_loop")

_ENV_KW_ALIASES = {"t": "horizon", "horizon": "horizon", "dt": "dt", "substeps": "substeps"}


# ======================================================================= env specification
@dataclass(frozen=True)
class EnvSpec:
    """An env id plus the problem kwargs it is benchmarked with.

    Parsed from ``"Pendulum-cont"`` or ``"MountainCar-cont:T=200:dt=1:substeps=2"``
    (keys ``T``/``horizon``, ``dt``, ``substeps``).
    """

    env_id: str
    horizon: float | None = None
    dt: float | None = None
    substeps: int | None = None

    @classmethod
    def parse(
        cls,
        text: str,
        horizon: float | None = None,
        dt: float | None = None,
        substeps: int | None = None,
    ) -> EnvSpec:
        """Parse ``"id[:key=value...]"``; the keyword defaults fill keys the text omits."""
        parts = [p.strip() for p in str(text).split(":") if p.strip()]
        if not parts:
            raise ValueError(f"empty env spec {text!r}; expected e.g. 'Pendulum-cont'.")
        env_id, values = parts[0], {"horizon": horizon, "dt": dt, "substeps": substeps}
        if env_id not in ENV_IDS:
            raise ValueError(
                f"unknown env id {env_id!r} in --env {text!r}; valid ids: {', '.join(ENV_IDS)}."
            )
        for part in parts[1:]:
            key, sep, val = part.partition("=")
            name = _ENV_KW_ALIASES.get(key.strip().lower())
            if not sep or name is None:
                raise ValueError(
                    f"cannot parse {part!r} in env spec {text!r}; expected key=value with key "
                    "in T, horizon, dt, substeps (e.g. 'MountainCar-cont:T=200:dt=1')."
                )
            values[name] = int(val) if name == "substeps" else float(val)
        return cls(env_id, **values)

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """Problem kwargs given explicitly (the others take the problem's defaults)."""
        out: dict[str, Any] = {}
        for name in ("horizon", "dt", "substeps"):
            val = getattr(self, name)
            if val is not None:
                out[name] = val
        return out

    @property
    def key(self) -> str:
        """Display name, e.g. ``"MountainCar-cont (T=200, dt=1)"``."""
        kw = self.env_kwargs
        if not kw:
            return self.env_id
        short = {"horizon": "T", "dt": "dt", "substeps": "substeps"}
        inner = ", ".join(f"{short[k]}={_fmt_num(v)}" for k, v in kw.items())
        return f"{self.env_id} ({inner})"

    @property
    def slug(self) -> str:
        """File-name-safe name, e.g. ``"MountainCar-cont_T200_dt1"``."""
        kw = self.env_kwargs
        short = {"horizon": "T", "dt": "dt", "substeps": "sub"}
        tail = "".join(f"_{short[k]}{_fmt_num(v)}" for k, v in kw.items())
        return _slug(self.env_id + tail)

    def problem(self) -> ControlProblem:
        return get_problem(self.env_id, **self.env_kwargs)

    def is_paper_setting(self) -> bool:
        """True when the problem runs at the paper's ``T = 1``, ``dt = 0.05``."""
        pb = self.problem()
        return math.isclose(pb.horizon, 1.0) and math.isclose(pb.dt, 0.05)


def _fmt_num(v: float) -> str:
    return f"{v:g}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


# ======================================================================= configuration
@dataclass
class BenchmarkConfig:
    """Every setting of a benchmark run (stored in ``results.json`` under ``config``).

    :param envs: env specs (strings as for :meth:`EnvSpec.parse`, or :class:`EnvSpec`).
    :param models: row keys or groups (see :data:`MODELS`, :data:`MODEL_GROUPS`).
    :param control_modes: modes evaluated for each Hamiltonian model; ``"default"`` is the
        model's own default, ``"all"`` every mode it offers.
    :param seeds: training seeds; seed-independent rows (zero control, oracle) run once.
    :param budget: env queries per learner (PPO/SAC timesteps, NeuralPMP phase-1
        timesteps; its phase 2 then encodes ``budget · backward_budget_fraction`` states);
        None = each learner's tuned default (YAML / the preset's iteration counts).
    :param n_test: number of test states (the paper: 2000).
    :param test_seed: seed of the test states.
    :param stats_seed: seed of the bootstrap draws.
    :param n_replicates: adjusted-variance replicates (the paper: 1000).
    :param n_resamples: CI resamples (10,000).
    :param ci_level: CI coverage.
    :param oracle_restarts: restarts of the oracle (None: its default).
    :param oracle_max_iters: iterations of the oracle (None: its default).
    :param quick: smoke configuration (set by :meth:`quick_config`).
    :param out: output folder.
    :param docs: also write a docs page there (with PNGs under ``<its folder>/benchmarks/``).
    :param strict: re-raise a failing row instead of recording it.
    :param threads: ``torch.set_num_threads`` (per process).
    :param jobs: worker processes; > 1 runs the (env, family, seed) units in parallel.
    :param tensorboard: write TensorBoard runs under ``out/tensorboard``.
    :param save_models: save trained learners under ``out/models``.
    :param verbose: print progress to stderr.
    """

    envs: list[Any] = field(default_factory=lambda: list(PAPER_ENVS))
    models: list[str] = field(default_factory=lambda: ["all"])
    control_modes: list[str] = field(default_factory=lambda: list(DEFAULT_CONTROL_MODES))
    seeds: list[int] = field(default_factory=lambda: [0])
    budget: int | None = None
    n_test: int = 2000
    test_seed: int = 0
    stats_seed: int = 0
    n_replicates: int = 1000
    n_resamples: int = 10_000
    ci_level: float = 0.95
    oracle_restarts: int | None = None
    oracle_max_iters: int | None = None
    quick: bool = False
    out: str = "results"
    docs: str | None = None
    strict: bool = False
    threads: int = 1
    jobs: int = 1
    tensorboard: bool = True
    save_models: bool = True
    verbose: bool = True

    def __post_init__(self) -> None:
        if self.quick:  # smoke settings, wherever the caller kept the full-run default
            for name, value in QUICK_SETTINGS.items():
                if getattr(self, name) == _FIELD_DEFAULTS[name]:
                    setattr(self, name, value)

    def env_specs(self) -> list[EnvSpec]:
        return [e if isinstance(e, EnvSpec) else EnvSpec.parse(e) for e in self.envs]

    def model_keys(self) -> list[str]:
        return parse_models(self.models)

    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            if f.name == "envs":
                val = [dataclasses.asdict(e) for e in self.env_specs()]
            out[f.name] = val
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BenchmarkConfig:
        kw = dict(d)
        kw["envs"] = [EnvSpec(**e) if isinstance(e, dict) else e for e in kw.get("envs", [])]
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in kw.items() if k in names})


#: the ``--quick`` smoke settings (each applies only where the user gave no value)
QUICK_SETTINGS: dict[str, Any] = {
    "n_test": 200,
    "budget": 1000,
    "oracle_restarts": 1,
    "oracle_max_iters": 40,
    "save_models": False,
}
_FIELD_DEFAULTS = {
    "n_test": 2000,
    "budget": None,
    "oracle_restarts": None,
    "oracle_max_iters": None,
    "save_models": True,
}


# ======================================================================= row registry
@dataclass(frozen=True)
class ModelSpec:
    """A row of the benchmark.

    :param key: id used by ``--models``.
    :param label: display name.
    :param family: runner that produces it (rows of one family share one training).
    :param seeded: False for rows that do not depend on the seed (run once).
    :param hamiltonian: True for Hamiltonian models (learned-flow metric, control modes).
    :param stage: ``"random"``, ``"phase1"`` or ``"full"``: its column of the paper's Table 1.
    """

    key: str
    label: str
    family: str
    seeded: bool = True
    hamiltonian: bool = False
    stage: str | None = None


@dataclass
class RowOutcome:
    """What a runner hands back for one row (raw per-trajectory arrays, before statistics).

    ``eval_costs [S, N+1]``, ``total_cost``/``running_cost``/``terminal_cost [S]`` in the true
    dynamics; ``learned_flow_eval [S, N+1]`` on the model's own flow (Hamiltonian rows);
    times in seconds; ``error`` set when the row failed.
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
    env_queries: int | None = None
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


@dataclass
class RunContext:
    """What a family runner gets: the env, its test states, the seed and the settings."""

    spec: EnvSpec
    problem: ControlProblem
    q0: torch.Tensor
    seed: int
    config: BenchmarkConfig
    out: Path

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return self.spec.env_kwargs

    @property
    def budget(self) -> int | None:
        return self.config.budget

    def tb_train_dir(self) -> str | None:
        if not self.config.tensorboard:
            return None
        path = self.out / "tensorboard" / "train" / self.spec.slug
        path.mkdir(parents=True, exist_ok=True)
        return str(path)

    def model_path(self, key: str) -> Path | None:
        if not self.config.save_models:
            return None
        path = self.out / "models" / self.spec.slug
        path.mkdir(parents=True, exist_ok=True)
        return path / f"{key}__seed{self.seed}.zip"

    def log(self, msg: str) -> None:
        if self.config.verbose:
            print(f"[{self.spec.key} seed={self.seed}] {msg}", file=sys.stderr, flush=True)


FamilyRunner = Callable[[RunContext, list[str]], list[RowOutcome]]

MODELS: dict[str, ModelSpec] = {}
FAMILIES: dict[str, FamilyRunner] = {}


def register_model(spec: ModelSpec, runner: FamilyRunner | None = None) -> None:
    """Add a row (and, if given, the runner of its family) to the registry."""
    MODELS[spec.key] = spec
    if runner is not None:
        FAMILIES[spec.family] = runner
    elif spec.family not in FAMILIES:
        raise ValueError(f"no runner registered for family {spec.family!r} of {spec.key!r}.")


#: ``--models`` groups
MODEL_GROUPS: dict[str, list[str]] = {
    "baselines": ["zero", "random", "oracle"],
    "hamiltonian": [
        "random_hamiltonian",
        "neuralpmp_phase1",
        "neuralpmp",
        "random_hamiltonian_paper",
        "neuralpmp_paper_phase1",
        "neuralpmp_paper",
    ],
    "sb3": ["ppo", "ppo_time", "sac", "sac_time"],
}


def parse_models(models: Sequence[str] | str) -> list[str]:
    """Expand keys, comma lists and groups (``all``, ``baselines``, ``hamiltonian``, ``sb3``)
    into row keys in the registry's order; unknown names raise with the valid ones."""
    if isinstance(models, str):
        models = [models]
    wanted: set[str] = set()
    for item in models:
        for name in (s.strip() for s in str(item).split(",")):
            if not name:
                continue
            if name == "all":
                wanted.update(MODELS)
            elif name in MODEL_GROUPS:
                wanted.update(MODEL_GROUPS[name])
            elif name in MODELS:
                wanted.add(name)
            else:
                raise ValueError(
                    f"unknown model {name!r}; valid: {', '.join(MODELS)}; groups: all, "
                    f"{', '.join(MODEL_GROUPS)}."
                )
    if not wanted:
        raise ValueError("no models selected; pass e.g. --models all or --models zero,oracle.")
    return [k for k in MODELS if k in wanted]


# ======================================================================= runners
def _policy_rollout(policy: Any, ctx: RunContext, observe_time: bool = False) -> Rollout:
    from pmp_agents.evaluation import rollout_model

    return rollout_model(policy, ctx.problem, ctx.q0, observe_time=observe_time)


def _run_zero(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
    from pmp_agents.baselines.policies import ZeroControlPolicy

    t0 = time.perf_counter()
    roll = _policy_rollout(ZeroControlPolicy(ctx.problem), ctx)
    return [
        RowOutcome.from_rollout("zero", roll, eval_time_s=time.perf_counter() - t0, env_queries=0)
    ]


def _run_random(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
    from pmp_agents.baselines.policies import RandomControlPolicy

    t0 = time.perf_counter()
    roll = _policy_rollout(RandomControlPolicy(ctx.problem, seed=ctx.seed), ctx)
    return [
        RowOutcome.from_rollout("random", roll, eval_time_s=time.perf_counter() - t0, env_queries=0)
    ]


def _jsonable(obj: Any) -> Any:
    """Convert numpy/torch values in a report to plain JSON (non-finite floats → None)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        if obj.size > 64:
            return {"shape": list(obj.shape), "mean": _jsonable(float(np.mean(obj)))}
        return _jsonable(obj.tolist())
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


def _run_oracle(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
    from pmp_agents.baselines.oracle import solve_oracle

    cfg = ctx.config
    ctx.log("oracle: optimising the controls of all test states ...")
    t0 = time.perf_counter()
    result = solve_oracle(
        ctx.problem,
        ctx.q0,
        restarts=cfg.oracle_restarts,
        max_iters=cfg.oracle_max_iters,
        seed=ctx.seed,
    )
    elapsed = time.perf_counter() - t0
    # the optimisation is the oracle's "training"; its evaluation is its own rollout
    return [
        RowOutcome.from_rollout(
            "oracle",
            result.rollout,
            train_time_s=elapsed,
            env_queries=None,
            extra={"report": _jsonable(getattr(result, "report", {}))},
        )
    ]


def _make_env(ctx: RunContext, observe_time: bool = False):
    from pmp_agents.envs import make

    return make(ctx.spec.env_id, observe_time=observe_time, **ctx.env_kwargs)


def _sb3_runner(algo: str, observe_time: bool) -> FamilyRunner:
    def run(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
        from pmp_agents.baselines import train_sb3

        key = keys[0]
        overrides = _quick_sb3_overrides(algo, ctx) if ctx.config.quick else None
        path = ctx.model_path(key)
        ctx.log(f"{key}: training {algo.upper()} (budget {ctx.budget or 'YAML default'}) ...")
        t0 = time.perf_counter()
        kwargs: dict[str, Any] = dict(
            observe_time=observe_time,
            seed=ctx.seed,
            total_timesteps=ctx.budget,
            env_kwargs=ctx.env_kwargs,
            tensorboard_log=ctx.tb_train_dir(),
            tb_log_name=f"{key}__seed{ctx.seed}",
            save_path=path,
        )
        if overrides:
            kwargs["overrides"] = overrides
        model = train_sb3(algo, ctx.spec.env_id, **kwargs)
        train_time = time.perf_counter() - t0
        t1 = time.perf_counter()
        roll = _policy_rollout(model, ctx, observe_time=observe_time)
        extra = {"hyperparams": _jsonable(getattr(model, "pmp_hyperparams", {}))}
        if path is not None:
            extra["model_path"] = str(path)
        return [
            RowOutcome.from_rollout(
                key,
                roll,
                train_time_s=train_time,
                eval_time_s=time.perf_counter() - t1,
                env_queries=int(model.num_timesteps),
                extra=extra,
            )
        ]

    return run


def _quick_sb3_overrides(algo: str, ctx: RunContext) -> dict[str, Any]:
    """Make a tiny budget meaningful: SAC starts learning within it."""
    if algo == "sac" and ctx.budget is not None:
        return {"learning_starts": max(1, ctx.budget // 2)}
    return {}


def _hamiltonian_modes(model: Any, requested: Sequence[str]) -> list[str]:
    """Resolve ``"default"``/``"all"`` against the model's own modes (order kept, no dups)."""
    available = list(getattr(type(model), "CONTROL_MODES", []) or [])
    default = getattr(model, "control_mode", None)
    out: list[str] = []
    for mode in requested:
        names = available if mode == "all" else [default if mode == "default" else mode]
        for name in names:
            if name is None:
                continue
            if available and name not in available:
                raise ValueError(
                    f"control mode {name!r} is not offered by {type(model).__name__}; "
                    f"available: {', '.join(available)}."
                )
            if name not in out:
                out.append(name)
    return out


def _learned_flow_eval(model: Any, problem: ControlProblem, q0: torch.Tensor) -> np.ndarray:
    """Eval cost of ``q̂_t`` along the model's own flow, ``[S, N+1]`` (the paper's metric)."""
    q_hat, _ = model.learned_flow(q0)
    q_hat = torch.as_tensor(q_hat).detach()
    s, k, n = q_hat.shape
    with torch.no_grad():
        ev = problem.eval_cost(q_hat.reshape(s * k, n).to(torch.float64)).reshape(s, k)
    return ev.cpu().double().numpy()


def _evaluate_hamiltonian(
    model: Any,
    key: str,
    ctx: RunContext,
    train_time: float,
    env_queries: int | None,
    extra: dict[str, Any],
) -> list[RowOutcome]:
    """One row per requested control mode, each with the (shared) learned-flow metric."""
    t0 = time.perf_counter()
    flow = _learned_flow_eval(model, ctx.problem, ctx.q0)
    flow_time = time.perf_counter() - t0
    rows = []
    original = model.control_mode
    try:
        for mode in _hamiltonian_modes(model, ctx.config.control_modes):
            model.control_mode = mode
            t1 = time.perf_counter()
            try:
                roll = _policy_rollout(model, ctx)
            except Exception as err:
                if ctx.config.strict:
                    raise
                rows.append(_failed(key, err, control_mode=mode))
                continue
            rows.append(
                RowOutcome.from_rollout(
                    key,
                    roll,
                    control_mode=mode,
                    learned_flow_eval=flow,
                    train_time_s=train_time,
                    eval_time_s=time.perf_counter() - t1 + flow_time,
                    env_queries=env_queries,
                    extra={**extra, "default_control_mode": original},
                )
            )
    finally:
        model.control_mode = original
    return rows


def _neuralpmp_cls():
    from pmp_agents.neural_pmp import NeuralPMP

    return NeuralPMP


def _random_hamiltonian_runner(preset: str) -> FamilyRunner:
    def run(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
        cls = _neuralpmp_cls()
        model = cls(_make_env(ctx), preset=preset, seed=ctx.seed, verbose=0)
        return _evaluate_hamiltonian(
            model, keys[0], ctx, 0.0, int(model.num_timesteps), {"preset": preset}
        )

    return run


def _neuralpmp_runner(preset: str, phase1_key: str, full_key: str) -> FamilyRunner:
    """Train once: phase 1 (evaluated as ``phase1_key``), then phase 2 (``full_key``).

    Budgets: with ``budget=None`` both phases run the preset's iteration counts; otherwise
    phase 1 spends ``budget`` env queries and phase 2 ``round(budget ·
    backward_budget_fraction)`` encoded states (phase 2 queries no env). The env-queries
    column of both rows is the phase-1 count.
    """

    def run(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
        cls = _neuralpmp_cls()
        model = cls(
            _make_env(ctx),
            preset=preset,
            seed=ctx.seed,
            tensorboard_log=ctx.tb_train_dir(),
            verbose=0,
        )
        rows: list[RowOutcome] = []
        budget = ctx.budget
        ctx.log(f"NeuralPMP[{preset}] phase 1 (budget {budget or 'default'}) ...")
        t0 = time.perf_counter()
        model.learn(
            total_timesteps=budget, phase="forward", tb_log_name=f"{phase1_key}__seed{ctx.seed}"
        )
        t_phase1 = time.perf_counter() - t0
        queries = int(model.num_timesteps)
        extra = {"preset": preset, "phase1_time_s": t_phase1}
        if phase1_key in keys:
            rows += _evaluate_hamiltonian(model, phase1_key, ctx, t_phase1, queries, extra)
        if full_key not in keys:
            return rows
        ctx.log(f"NeuralPMP[{preset}] phase 2 ...")
        t1 = time.perf_counter()
        back_budget = None
        if budget is not None:  # phase 2 counts states encoded, not env queries
            frac = float(getattr(model, "backward_budget_fraction", 0.5))
            back_budget = max(1, round(budget * frac))
        try:
            model.learn(
                total_timesteps=back_budget,
                phase="backward",
                tb_log_name=f"{full_key}__seed{ctx.seed}",
                reset_num_timesteps=False,
            )
        except Exception as err:
            if ctx.config.strict:
                raise
            return [*rows, _failed(full_key, err)]
        t_phase2 = time.perf_counter() - t1
        extra = {
            **extra,
            "phase2_time_s": t_phase2,
            "num_timesteps_total": int(model.num_timesteps),
            "completed_phases": _jsonable(list(getattr(model, "completed_phases", []))),
        }
        path = ctx.model_path(full_key)
        if path is not None:
            model.save(str(path))
            extra["model_path"] = str(path)
        rows += _evaluate_hamiltonian(model, full_key, ctx, t_phase1 + t_phase2, queries, extra)
        return rows

    return run


def _failed(key: str, err: BaseException, control_mode: str | None = None) -> RowOutcome:
    return RowOutcome(
        key=key,
        control_mode=control_mode,
        error=f"{type(err).__name__}: {err}",
        traceback="".join(traceback.format_exception(type(err), err, err.__traceback__)),
    )


def _register_defaults() -> None:
    rows = [
        (ModelSpec("zero", "Zero control", "zero", seeded=False), _run_zero),
        (ModelSpec("random", "Random control", "random"), _run_random),
        (
            ModelSpec(
                "random_hamiltonian",
                "Random Hamiltonian",
                "random_hamiltonian",
                hamiltonian=True,
                stage="random",
            ),
            _random_hamiltonian_runner("ours"),
        ),
        (
            ModelSpec(
                "neuralpmp_phase1",
                "NeuralPMP-phase1",
                "neuralpmp",
                hamiltonian=True,
                stage="phase1",
            ),
            _neuralpmp_runner("ours", "neuralpmp_phase1", "neuralpmp"),
        ),
        (ModelSpec("neuralpmp", "NeuralPMP", "neuralpmp", hamiltonian=True, stage="full"), None),
        (
            ModelSpec(
                "random_hamiltonian_paper",
                "Random Hamiltonian (paper preset)",
                "random_hamiltonian_paper",
                hamiltonian=True,
                stage="random",
            ),
            _random_hamiltonian_runner("paper"),
        ),
        (
            ModelSpec(
                "neuralpmp_paper_phase1",
                "NeuralPMP-phase1 (paper preset)",
                "neuralpmp_paper",
                hamiltonian=True,
                stage="phase1",
            ),
            _neuralpmp_runner("paper", "neuralpmp_paper_phase1", "neuralpmp_paper"),
        ),
        (
            ModelSpec(
                "neuralpmp_paper",
                "NeuralPMP (paper preset)",
                "neuralpmp_paper",
                hamiltonian=True,
                stage="full",
            ),
            None,
        ),
        (ModelSpec("ppo", "PPO", "ppo"), _sb3_runner("ppo", False)),
        (ModelSpec("ppo_time", "PPO (q, t)", "ppo_time"), _sb3_runner("ppo", True)),
        (ModelSpec("sac", "SAC", "sac"), _sb3_runner("sac", False)),
        (ModelSpec("sac_time", "SAC (q, t)", "sac_time"), _sb3_runner("sac", True)),
        (
            ModelSpec("oracle", "Oracle (trajectory optimisation)", "oracle", seeded=False),
            _run_oracle,
        ),
    ]
    for spec, runner in rows:
        register_model(spec, runner)


_register_defaults()


# ======================================================================= results
@dataclass
class RowResult:
    """One row of one env (one model, control mode and seed), as stored in ``results.json``.

    ``true_dynamics`` maps ``eval_cost`` (``K = N+1`` entries, at ``time_grid``),
    ``total_cost``, ``running_cost`` and ``terminal_cost`` (one entry each) to
    :class:`~pmp_agents.benchmark.stats.SummaryStats`; ``learned_flow`` maps ``eval_cost``
    likewise (Hamiltonian rows only, else None). ``optimality_gap = mean J / mean J_oracle
    − 1`` (None without an oracle row). ``env_queries`` is None where it does not apply
    (the oracle). ``status`` is ``"ok"`` or ``"failed"`` (then ``error``/``traceback``).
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
    env_queries: int | None = None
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
            "env_queries": self.env_queries,
            "extra": self.extra,
            "error": self.error,
            "traceback": self.traceback,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RowResult:
        def stats(x: dict | None) -> dict[str, SummaryStats] | None:
            return None if x is None else {k: SummaryStats.from_dict(v) for k, v in x.items()}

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
            env_queries=d.get("env_queries"),
            extra=dict(d.get("extra") or {}),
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

    Layout (``schema = "pmp-agents-benchmark/1"``)::

        {"schema", "created" (UTC ISO time), "command" (argv list or null),
         "config": BenchmarkConfig fields,
         "protocol": {"n_test_states", "test_split", "test_seed", "stats_seed",
                      "adjusted_variance": {...}, "confidence_interval": {...},
                      "seeds", "metrics": {...}},
         "versions": {"python", "numpy", "torch", ...}, "machine": {...},
         "total_wall_time_s",
         "envs": [{"key", "slug", "spec", "problem", "time_grid", "paper_setting",
                   "wall_time_s", "rows": [RowResult.to_dict(), ...]}, ...]}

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
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BenchmarkResults:
        if d.get("schema") != SCHEMA:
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


# ======================================================================= the run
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
            "env_queries": "black-box (f, l) evaluations used for training",
        },
    }


def _summaries(o: RowOutcome, cfg: BenchmarkConfig) -> tuple[dict | None, dict | None]:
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


def _to_row(
    o: RowOutcome,
    seed: int | None,
    cfg: BenchmarkConfig,
    problem: ControlProblem,
) -> RowResult:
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
            extra=_jsonable(o.extra),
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
        env_queries=None if o.env_queries is None else int(o.env_queries),
        extra=_jsonable(o.extra),
    )


def _fill_gaps(rows: list[RowResult]) -> None:
    oracle = next((r for r in rows if r.key == "oracle" and r.ok), None)
    j_star = None if oracle is None else oracle.mean_total_cost
    for r in rows:
        j = r.mean_total_cost
        if j_star is None or j is None or j_star <= 0:
            r.optimality_gap = None
        else:
            r.optimality_gap = j / j_star - 1.0


def _run_family(family: str, keys: list[str], ctx: RunContext) -> list[RowOutcome]:
    try:
        outcomes = FAMILIES[family](ctx, keys)
    except Exception as err:
        if ctx.config.strict:
            raise
        ctx.log(f"{family}: FAILED ({type(err).__name__}: {err})")
        return [_failed(k, err) for k in keys]
    returned = {o.key for o in outcomes}
    for k in keys:
        if k not in returned:  # a runner that stopped before this row
            outcomes.append(_failed(k, RuntimeError(f"the {family} runner returned no row")))
    return outcomes


def _test_states(problem: ControlProblem, cfg: BenchmarkConfig) -> torch.Tensor:
    q0 = problem.sample_initial_states(cfg.n_test, "test", np.random.default_rng(cfg.test_seed))
    return torch.as_tensor(q0, dtype=torch.float64)


@dataclass(frozen=True)
class _Unit:
    """One family on one env with one seed: the unit of work (and of parallelism)."""

    env_index: int
    family: str
    keys: tuple[str, ...]
    seed: int


def _units(specs: list[EnvSpec], cfg: BenchmarkConfig) -> list[_Unit]:
    families: dict[str, list[str]] = {}
    for k in cfg.model_keys():
        families.setdefault(MODELS[k].family, []).append(k)
    units = []
    for i, _ in enumerate(specs):
        for family, keys in families.items():
            seeded = any(MODELS[k].seeded for k in keys)
            for seed in cfg.seeds if seeded else cfg.seeds[:1]:
                units.append(_Unit(i, family, tuple(keys), int(seed)))
    return units


def _run_unit(
    unit: _Unit,
    spec: EnvSpec,
    cfg: BenchmarkConfig,
    out: Path,
    problem: ControlProblem | None = None,
    q0: torch.Tensor | None = None,
) -> tuple[list[RowOutcome], float]:
    t0 = time.perf_counter()
    problem = spec.problem() if problem is None else problem
    q0 = _test_states(problem, cfg) if q0 is None else q0
    ctx = RunContext(spec, problem, q0, unit.seed, cfg, out)
    outcomes = _run_family(unit.family, list(unit.keys), ctx)
    return outcomes, time.perf_counter() - t0


def _worker(unit: _Unit, spec: EnvSpec, cfg: BenchmarkConfig, out: Path):
    """Entry point of a ``--jobs`` worker process (one torch thread per process)."""
    torch.set_num_threads(max(1, int(cfg.threads)))
    return _run_unit(unit, spec, cfg, out)


def _assemble(
    spec: EnvSpec,
    problem: ControlProblem,
    done: list[tuple[_Unit, list[RowOutcome]]],
    cfg: BenchmarkConfig,
    wall_time: float,
) -> EnvResult:
    rows: list[RowResult] = []
    for unit, outcomes in done:
        for o in outcomes:
            seed = unit.seed if MODELS[o.key].seeded else None
            rows.append(_to_row(o, seed, cfg, problem))
    order = {k: i for i, k in enumerate(MODELS)}
    # stable: the control modes of one model keep the runner's order (the default first)
    rows.sort(key=lambda r: (order[r.key], -1 if r.seed is None else r.seed))
    _fill_gaps(rows)
    return EnvResult(
        spec=spec,
        problem={"spec_id": problem.spec_id, **_jsonable(problem.config())},
        time_grid=[float(t) for t in problem.time_grid],
        rows=rows,
        wall_time_s=wall_time,
        paper_setting=spec.is_paper_setting(),
    )


def _log_rows(
    spec: EnvSpec,
    unit: _Unit,
    outcomes: list[RowOutcome],
    cfg: BenchmarkConfig,
) -> None:
    if not cfg.verbose:
        return
    for o in outcomes:
        tag = f"[{spec.key} seed={unit.seed}] {o.key}" + (
            f" [{o.control_mode}]" if o.control_mode else ""
        )
        if o.error is not None:
            print(f"{tag}: FAILED: {o.error}", file=sys.stderr, flush=True)
        else:
            print(
                f"{tag}: J = {float(np.mean(o.total_cost)):.6g}, eval(q_T) = "
                f"{float(np.mean(o.eval_costs[:, -1])):.6g} (train {o.train_time_s:.1f} s, "
                f"eval {o.eval_time_s:.1f} s)",
                file=sys.stderr,
                flush=True,
            )


# the heaviest families first, so that --jobs balances the load
_COST_ORDER = (
    "neuralpmp",
    "random_hamiltonian",
    "neuralpmp_paper",
    "sac_time",
    "sac",
    "ppo_time",
    "ppo",
    "oracle",
)


def run_env(spec: EnvSpec, cfg: BenchmarkConfig, out: Path) -> EnvResult:
    """All selected rows on one env (every seed), with statistics and optimality gaps."""
    t_env = time.perf_counter()
    problem = spec.problem()
    q0 = _test_states(problem, cfg)
    done = []
    for unit in _units([spec], cfg):
        outcomes, _ = _run_unit(unit, spec, cfg, out, problem, q0)
        _log_rows(spec, unit, outcomes, cfg)
        done.append((unit, outcomes))
    return _assemble(spec, problem, done, cfg, time.perf_counter() - t_env)


def _run_parallel(specs: list[EnvSpec], cfg: BenchmarkConfig, out: Path) -> list[EnvResult]:
    import concurrent.futures as cf
    import multiprocessing as mp

    units = _units(specs, cfg)
    rank = {f: i for i, f in enumerate(_COST_ORDER)}
    units.sort(key=lambda u: rank.get(u.family, len(rank)))
    problems = [spec.problem() for spec in specs]
    done: dict[int, list] = {i: [] for i in range(len(specs))}
    busy = {i: 0.0 for i in range(len(specs))}
    with cf.ProcessPoolExecutor(max_workers=cfg.jobs, mp_context=mp.get_context("spawn")) as ex:
        futures = {ex.submit(_worker, u, specs[u.env_index], cfg, out): u for u in units}
        for fut in cf.as_completed(futures):
            unit = futures[fut]
            try:
                outcomes, seconds = fut.result()
            except Exception as err:  # a worker that died (not a row error)
                if cfg.strict:
                    raise
                outcomes, seconds = [_failed(k, err) for k in unit.keys], 0.0
            _log_rows(specs[unit.env_index], unit, outcomes, cfg)
            done[unit.env_index].append((unit, outcomes))
            busy[unit.env_index] += seconds
    return [_assemble(spec, problems[i], done[i], cfg, busy[i]) for i, spec in enumerate(specs)]


def run_benchmark(
    config: BenchmarkConfig | None = None,
    command: list[str] | None = None,
    write: bool = True,
) -> BenchmarkResults:
    """Run the benchmark of ``config`` and (if ``write``) write all outputs to ``config.out``.

    With ``config.jobs > 1`` the (env, family, seed) units run in that many worker processes
    (spawned; each with ``config.threads`` torch threads); the env wall times are then the
    sums of their units' times.

    :return: the results (also in ``config.out/results.json``).
    """
    from datetime import datetime, timezone

    cfg = config or BenchmarkConfig()
    if not cfg.seeds:
        raise ValueError("seeds must hold at least one seed; received [].")
    if cfg.jobs < 1:
        raise ValueError(f"jobs must be >= 1; received {cfg.jobs}.")
    torch.set_num_threads(max(1, int(cfg.threads)))
    out = Path(cfg.out)
    specs = cfg.env_specs()
    cfg.model_keys()  # validate before any work
    t0 = time.perf_counter()
    machine = _machine(int(cfg.threads))
    if cfg.jobs == 1:
        envs = [run_env(spec, cfg, out) for spec in specs]
    else:
        envs = _run_parallel(specs, cfg, out)
    results = BenchmarkResults(
        config=cfg,
        protocol=_protocol(cfg),
        versions=_versions(),
        machine={**machine, "load_average_end": _loadavg()},
        envs=envs,
        total_wall_time_s=time.perf_counter() - t0,
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        command=command,
    )
    if write:
        from pmp_agents.benchmark.report import write_outputs

        write_outputs(results, out, docs=cfg.docs)
    return results
