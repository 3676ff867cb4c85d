"""What a benchmark run is: env specs, the run configuration and the row registry.

The bottom of the benchmark's one-way import chain::

    config ← results ← run (rows, runners, curves) ← grid (Ray Tune) ← report ← __main__

Nothing here trains or evaluates anything; :mod:`pmp_agents.benchmark.run` adds the family
runners to the registry defined here (:data:`MODELS` holds the rows' labels so that the
report can name rows without importing any runner).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pmp_agents.envs import ENV_IDS, ControlProblem, get_problem

__all__ = [
    "DEFAULT_CONTROL_MODES",
    "DEFAULT_CURVE_BUDGETS",
    "MODELS",
    "MODEL_GROUPS",
    "PAPER_ENVS",
    "QUICK_SETTINGS",
    "VALIDATION_SEED",
    "BenchmarkConfig",
    "EnvSpec",
    "ModelSpec",
    "default_curve_budgets",
    "parse_models",
]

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


def default_curve_budgets(low: float = 1e4, high: float = 3e6, points: int = 11) -> list[int]:
    """A log grid of budgets in counted ``f`` evaluations, rounded to 2 significant digits.

    The default ``10k … 3M`` (11 points) is shared by every learner of a run.
    """
    if not (0 < low < high) or points < 2:
        raise ValueError(
            f"expected 0 < low < high and points >= 2; received low={low}, high={high}, "
            f"points={points}."
        )
    out = []
    for b in np.geomspace(low, high, points):
        digits = 10 ** max(0, int(math.floor(math.log10(b))) - 1)
        out.append(int(round(b / digits) * digits))
    return sorted(set(out))


#: the shared learning-curve grid (counted ``f`` evaluations)
DEFAULT_CURVE_BUDGETS: tuple[int, ...] = tuple(default_curve_budgets())
#: seed of the validation states (the ``"test"`` split drawn with another seed than the
#: benchmark's ``test_seed = 0``): every tuning choice uses these, never the test states
VALIDATION_SEED = 1_000_003


# ======================================================================= configuration
@dataclass
class BenchmarkConfig:
    """Every setting of a benchmark run (stored in ``results.json`` under ``config``).

    Budgets are in **counted evaluations of the dynamics f** (SPEC §8): an RL env step costs
    the integrator's evaluations per step (RK4: ``4 · substeps``; Euler problems 1), a
    NeuralPMP/DiscretePMP timestep is one counted evaluation.

    :param envs: env specs (strings as for :meth:`EnvSpec.parse`, or :class:`EnvSpec`).
    :param models: row keys or groups (see :data:`MODELS`, :data:`MODEL_GROUPS`).
    :param control_modes: modes evaluated for each Hamiltonian model; ``"default"`` is the
        model's own default, ``"all"`` every mode it offers.
    :param seeds: training seeds (the real run: at least 5); seed-independent rows (zero
        control, oracle) run once.
    :param budget: ``f`` evaluations per learner (RL rows: ``budget // f_per_step`` env
        steps; NeuralPMP: ``total_timesteps``); None = each learner's tuned default (YAML /
        the preset's iteration counts).
    :param matched_budget: ``f`` evaluations at which every learner is also evaluated on all
        test states (the row's ``extra["matched_budget"]``); RL rows train on to reach it;
        None: no matched evaluation. Default 100k: below NeuralPMP's default budget
        (~140-160k), PPO's and SAC's tuned ones on Pendulum and CartPole, so every learner
        is evaluated at the same count without training anyone past its own budget there.
    :param curve_budgets: the learning-curve grid in ``f`` evaluations, shared by every
        learner (default :data:`DEFAULT_CURVE_BUDGETS`); empty: no curves.
    :param n_curve: evaluation states of the learning curves (the first ``n_curve`` test
        states).
    :param n_test: number of test states (the paper: 2000).
    :param test_seed: seed of the test states.
    :param stats_seed: seed of the bootstrap draws.
    :param bootstrap_reps: rliable's stratified-bootstrap resamples of the aggregates over
        seeds and envs (IQM, profiles, probability of improvement, budget to 1 %).
    :param n_replicates: adjusted-variance replicates (the paper: 1000).
    :param n_resamples: CI resamples (10,000).
    :param ci_level: CI coverage.
    :param oracle_restarts: restarts of the oracle (None: its default).
    :param oracle_max_iters: iterations of the oracle (None: its default).
    :param neuralpmp_params: extra ``NeuralPMP(env, **params)`` kwargs (e.g. the YAML that
        ``python -m pmp_agents.tune`` writes).
    :param quick: smoke configuration (set by :meth:`quick_config`).
    :param out: output folder.
    :param docs: also write a docs page there (with PNGs under ``<its folder>/benchmarks/``).
    :param strict: re-raise a failing row instead of recording it (inline engine only).
    :param threads: ``torch.set_num_threads`` (per trial).
    :param engine: ``"ray"`` (one Ray Tune trial per (env, family, seed)) or ``"inline"``
        (the same trials one after the other in this process: debugging, tests).
    :param address: Ray cluster to join (``"auto"`` or ``"HOST:6379"``); None starts a local
        one inside this process.
    :param cpus_per_trial: CPUs Ray reserves for each trial.
    :param max_failures: retries of a failing trial (Ray ``FailureConfig``; the inline
        engine retries as often).
    :param resume: keep the trials already finished under ``out/trials`` (redo nothing that
        finished); otherwise they are run again.
    :param tensorboard: write TensorBoard runs under ``out/tensorboard``.
    :param save_models: save trained learners under ``out/models``.
    :param verbose: print progress to stderr.
    :param debug_kill_once: testing only: path of a marker file; the first trial that finds
        no marker creates it and SIGKILLs its own process at its first curve point.
    """

    envs: list[Any] = field(default_factory=lambda: list(PAPER_ENVS))
    models: list[str] = field(default_factory=lambda: ["all"])
    control_modes: list[str] = field(default_factory=lambda: list(DEFAULT_CONTROL_MODES))
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    budget: int | None = None
    matched_budget: int | None = 100_000
    curve_budgets: list[int] = field(default_factory=lambda: list(DEFAULT_CURVE_BUDGETS))
    n_curve: int = 500
    n_test: int = 2000
    test_seed: int = 0
    stats_seed: int = 0
    bootstrap_reps: int = 2000
    n_replicates: int = 1000
    n_resamples: int = 10_000
    ci_level: float = 0.95
    oracle_restarts: int | None = None
    oracle_max_iters: int | None = None
    neuralpmp_params: dict[str, Any] = field(default_factory=dict)
    quick: bool = False
    out: str = "results"
    docs: str | None = None
    strict: bool = False
    threads: int = 1
    engine: str = "ray"
    address: str | None = None
    cpus_per_trial: float = 1.0
    max_failures: int = 1
    resume: bool = False
    tensorboard: bool = True
    save_models: bool = True
    verbose: bool = True
    debug_kill_once: str | None = None

    def __post_init__(self) -> None:
        if self.quick:  # smoke settings, wherever the caller kept the full-run default
            for name, value in QUICK_SETTINGS.items():
                if getattr(self, name) == _FIELD_DEFAULTS[name]:
                    setattr(self, name, value() if callable(value) else value)
        if self.engine not in ("ray", "inline"):
            raise ValueError(
                f"unknown engine {self.engine!r}; expected 'ray' (Ray Tune trials) or 'inline' "
                "(the same trials in this process, one after the other)."
            )
        if self.max_failures < 0:
            raise ValueError(f"max_failures must be >= 0; received {self.max_failures}.")
        if isinstance(self.bootstrap_reps, bool) or not (
            isinstance(self.bootstrap_reps, int) and self.bootstrap_reps >= 1
        ):
            raise ValueError(
                f"bootstrap_reps must be an int >= 1; received {self.bootstrap_reps!r}."
            )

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
    # NeuralPMP's smallest budget is its scale fitting plus one validation (~6-12k f evals)
    "budget": 12_000,
    "matched_budget": 6000,
    "curve_budgets": lambda: [1500, 3000, 6000, 12_000],
    "n_curve": 50,
    "seeds": lambda: [0],
    "oracle_restarts": 1,
    "oracle_max_iters": 40,
    "save_models": False,
    # rliable's bootstrap over one seed is for the outputs' shape only (2000: ~90 s here)
    "bootstrap_reps": 200,
}
_FIELD_DEFAULTS = {
    "n_test": 2000,
    "budget": None,
    "matched_budget": 100_000,
    "curve_budgets": list(DEFAULT_CURVE_BUDGETS),
    "n_curve": 500,
    "seeds": [0, 1, 2, 3, 4],
    "oracle_restarts": None,
    "oracle_max_iters": None,
    "save_models": True,
    "bootstrap_reps": 2000,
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


#: the rows, in display order (labels only; :mod:`pmp_agents.benchmark.learners` registers
#: the runners of their families, :func:`pmp_agents.benchmark.run.register_model` adds rows)
MODELS: dict[str, ModelSpec] = {
    spec.key: spec
    for spec in (
        ModelSpec("zero", "Zero control", "zero", seeded=False),
        ModelSpec("random", "Random control", "random"),
        ModelSpec("random_hamiltonian", "Random Hamiltonian", "random_hamiltonian", True, True,
                  "random"),
        ModelSpec("neuralpmp_phase1", "NeuralPMP-phase1", "neuralpmp", True, True, "phase1"),
        ModelSpec("neuralpmp", "NeuralPMP", "neuralpmp", True, True, "full"),
        ModelSpec("random_hamiltonian_paper", "Random Hamiltonian (paper preset)",
                  "random_hamiltonian_paper", True, True, "random"),
        ModelSpec("neuralpmp_paper_phase1", "NeuralPMP-phase1 (paper preset)",
                  "neuralpmp_paper", True, True, "phase1"),
        ModelSpec("neuralpmp_paper", "NeuralPMP (paper preset)", "neuralpmp_paper", True,
                  True, "full"),
        ModelSpec("ppo", "PPO", "ppo"),
        ModelSpec("ppo_time", "PPO (q, t)", "ppo_time"),
        ModelSpec("sac", "SAC", "sac"),
        ModelSpec("sac_time", "SAC (q, t)", "sac_time"),
        ModelSpec("oracle", "Oracle (trajectory optimisation)", "oracle", seeded=False),
    )
}  # fmt: skip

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
