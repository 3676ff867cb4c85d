"""Running a row: the run context a family runner gets, and the runner registry.

A *family* is what one training produces (NeuralPMP's phase-1 and full rows come from one
training); :data:`FAMILIES` maps it to its runner ``(ctx, keys) -> [RowOutcome]``. The
default runners live in :mod:`pmp_agents.benchmark.learners` (importing it registers them).

Budget unit (SPEC §8): counted evaluations of ``f``. ``config.budget`` gives an RL row
``budget // f_per_step`` env steps (:func:`~pmp_agents.benchmark.curves.f_evals_per_step`)
and NeuralPMP ``total_timesteps = budget`` (its timesteps are counted ``f`` evaluations).
"""

from __future__ import annotations

import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pmp_agents.benchmark.config import MODELS, BenchmarkConfig, EnvSpec, ModelSpec
from pmp_agents.benchmark.curves import CurveCallback, f_evals_per_step
from pmp_agents.benchmark.results import RowOutcome
from pmp_agents.benchmark.stats import summarize
from pmp_agents.envs import ControlProblem, Rollout

__all__ = ["FAMILIES", "RunContext", "register_model", "run_family", "test_states"]


# ======================================================================= context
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
        """The learner budget in ``f`` evaluations (None: its tuned default)."""
        return self.config.budget

    @property
    def f_per_step(self) -> int:
        return f_evals_per_step(self.problem)

    @property
    def q_curve(self) -> torch.Tensor:
        """The learning-curve states: the first ``n_curve`` test states."""
        return self.q0[: max(1, int(self.config.n_curve))]

    def curve_callback(
        self,
        f_per_timestep: int,
        observe_time: bool = False,
        snapshots: dict[str, int] | None = None,
        snapshot_fn: Callable[[Any], Any] | None = None,
    ) -> CurveCallback:
        return CurveCallback(
            self.problem,
            self.q_curve,
            self.config.curve_budgets,
            f_per_timestep=f_per_timestep,
            observe_time=observe_time,
            snapshots=snapshots,
            snapshot_fn=snapshot_fn,
            kill_marker=self.config.debug_kill_once,
        )

    def matched_summary(self, snap: dict[str, Any] | None) -> dict[str, Any] | None:
        """``extra["matched_budget"]``: J and eval(q_T) on all test states at that budget."""
        if snap is None:
            return None
        roll: Rollout = snap["value"]
        kw = dict(n_replicates=self.config.n_replicates, n_resamples=self.config.n_resamples)
        arr = roll.total_cost.detach().cpu().double().numpy()
        ev = roll.eval_costs[:, -1].detach().cpu().double().numpy()
        return {
            "budget": self.config.matched_budget,
            "f_evals": snap["f_evals"],
            "train_time_s": snap["wall_time_s"],
            "total_cost": summarize(arr, seed=self.config.stats_seed, **kw).to_dict(),
            "eval_T": summarize(ev, seed=self.config.stats_seed, **kw).to_dict(),
        }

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

FAMILIES: dict[str, FamilyRunner] = {}


def register_model(spec: ModelSpec, runner: FamilyRunner | None = None) -> None:
    """Add a row (and, if given, the runner of its family) to the registry."""
    MODELS[spec.key] = spec
    if runner is not None:
        FAMILIES[spec.family] = runner
    elif spec.family not in FAMILIES:
        raise ValueError(f"no runner registered for family {spec.family!r} of {spec.key!r}.")


def test_states(problem: ControlProblem, cfg: BenchmarkConfig) -> torch.Tensor:
    """The benchmark's test states (``"test"`` split, ``cfg.test_seed``), float64."""
    q0 = problem.sample_initial_states(cfg.n_test, "test", np.random.default_rng(cfg.test_seed))
    return torch.as_tensor(q0, dtype=torch.float64)


test_states.__test__ = False  # not a pytest test


def failed(key: str, err: BaseException, control_mode: str | None = None) -> RowOutcome:
    return RowOutcome(
        key=key,
        control_mode=control_mode,
        error=f"{type(err).__name__}: {err}",
        traceback="".join(traceback.format_exception(type(err), err, err.__traceback__)),
    )


def run_family(family: str, keys: list[str], ctx: RunContext, catch: bool) -> list[RowOutcome]:
    """The family's rows; with ``catch`` an exception becomes failed rows, else it propagates
    (Ray then retries the trial)."""
    try:
        outcomes = FAMILIES[family](ctx, keys)
    except Exception as err:
        if not catch:
            raise
        ctx.log(f"{family}: FAILED ({type(err).__name__}: {err})")
        return [failed(k, err) for k in keys]
    returned = {o.key for o in outcomes}
    for k in keys:
        if k not in returned:  # a runner that stopped before this row
            outcomes.append(failed(k, RuntimeError(f"the {family} runner returned no row")))
    return outcomes
