"""Learning curves on one budget grid shared by every learner (SB3 callback).

Budgets are **counted evaluations of the dynamics f** (SPEC §8). A learner's count is
``model.num_timesteps × f_per_timestep``: for PPO/SAC one timestep is one env step, which
costs the integrator's evaluations per step (:func:`f_evals_per_step`: RK4 ``4 · substeps``,
Euler 1); for NeuralPMP/DiscretePMP a timestep already is one counted evaluation
(``f_per_timestep = 1``).

:class:`CurveCallback` works with every SB3 ``BaseAlgorithm`` (PPO, SAC, NeuralPMP all call
``on_step``): when the count crosses the next point of the grid it evaluates the model in
the true dynamics on a fixed set of states, records ``J`` and the training wall time (its
own evaluation time excluded), and optionally hands the record to ``report`` (Ray Tune's
``tune.report`` in :mod:`pmp_agents.tune`). ``snapshots`` name budgets at which a full
evaluation (any callable) is taken as well: the benchmark's matched-budget evaluation on all
test states, or an RL row's tuned-budget evaluation when it trains on to a larger matched
budget.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from pmp_agents.envs import ControlProblem, Rollout

__all__ = ["CurveCallback", "f_evals_per_step", "rollout_J"]


def f_evals_per_step(problem: ControlProblem) -> int:
    """Counted ``f`` evaluations of one env step (one control interval): RK4 evaluates ``f``
    4 times per substep; an Euler problem (``integrator="euler"``) once."""
    if getattr(problem, "integrator", "rk4") == "euler":
        return 1
    return 4 * int(problem.substeps)


def rollout_J(
    model: Any, problem: ControlProblem, q0: torch.Tensor, observe_time: bool = False
) -> Rollout:
    """The model's closed-loop rollout in the true dynamics (``rollout_model``)."""
    from pmp_agents.evaluation import rollout_model

    return rollout_model(model, problem, q0, observe_time=observe_time)


class CurveCallback(BaseCallback):
    """Record true-dynamics ``J`` at each budget of a shared grid of ``f`` evaluations.

    :param problem: the control problem (true dynamics of the evaluation).
    :param q0: evaluation states ``[S, n]`` (the benchmark: its first ``n_curve`` test states;
        tuning: validation states).
    :param budgets: the grid, in counted ``f`` evaluations (increasing).
    :param f_per_timestep: ``f`` evaluations per ``model.num_timesteps`` unit.
    :param observe_time: the model observes ``t/T`` (PPO/SAC ``(q, t)`` rows).
    :param snapshots: name → budget: also call ``snapshot_fn(model)`` once the count reaches
        it (results in :attr:`snapshots`).
    :param snapshot_fn: the full evaluation of a snapshot.
    :param report: called with each curve record (e.g. Ray Tune's report).
    :param kill_marker: testing: SIGKILL this process at the first curve point unless the
        marker file exists (it is created first), to test retries of killed trials.

    After training, :attr:`curve` holds lists ``budget``, ``f_evals`` (the count when it was
    taken: a NeuralPMP iteration may cross several points at once), ``env_steps`` (RL rows),
    ``wall_time_s`` (training time, evaluations excluded), ``J`` and ``eval_T`` (means over
    the evaluation states).
    """

    def __init__(
        self,
        problem: ControlProblem,
        q0: torch.Tensor,
        budgets: Sequence[int],
        f_per_timestep: int = 1,
        observe_time: bool = False,
        snapshots: dict[str, int] | None = None,
        snapshot_fn: Callable[[Any], Any] | None = None,
        report: Callable[[dict[str, Any]], None] | None = None,
        kill_marker: str | None = None,
    ) -> None:
        super().__init__(verbose=0)
        grid = [int(b) for b in budgets]
        if any(b <= 0 for b in grid) or grid != sorted(set(grid)):
            raise ValueError(
                f"budgets must be increasing positive integers (f evaluations); received {grid}."
            )
        if f_per_timestep < 1:
            raise ValueError(f"f_per_timestep must be >= 1; received {f_per_timestep}.")
        self.problem, self.q0, self.budgets = problem, q0, grid
        self.f_per_timestep, self.observe_time = int(f_per_timestep), observe_time
        self.pending_snapshots = dict(sorted((snapshots or {}).items(), key=lambda kv: kv[1]))
        self.snapshot_fn, self.report, self.kill_marker = snapshot_fn, report, kill_marker
        self.snapshots: dict[str, Any] = {}
        self.curve: dict[str, list] = {
            k: [] for k in ("budget", "f_evals", "env_steps", "wall_time_s", "J", "eval_T")
        }
        self._next = 0
        self._t_start: float | None = None
        self._eval_time = 0.0

    # SB3 calls this at the start of every learn(); NeuralPMP's phases are two learn() calls
    def _on_training_start(self) -> None:
        if self._t_start is None:
            self._t_start = time.perf_counter()

    def counted(self) -> int:
        """The learner's counted ``f`` evaluations so far."""
        return int(self.model.num_timesteps) * self.f_per_timestep

    @property
    def eval_time_s(self) -> float:
        """Seconds spent in this callback's own evaluations (curve points and snapshots)."""
        return self._eval_time

    def train_time(self) -> float:
        if self._t_start is None:
            return 0.0
        return time.perf_counter() - self._t_start - self._eval_time

    def _on_step(self) -> bool:
        self.check()
        return True

    def check(self) -> None:
        """Take every curve point and snapshot the count has reached (also after training)."""
        count = self.counted()
        while self._next < len(self.budgets) and count >= self.budgets[self._next]:
            self._record(self.budgets[self._next], count)
            self._next += 1
        for name, budget in list(self.pending_snapshots.items()):
            if count >= budget and self.snapshot_fn is not None:
                t0 = time.perf_counter()
                self.snapshots[name] = {
                    "f_evals": count,
                    "wall_time_s": self.train_time(),
                    "value": self.snapshot_fn(self.model),
                }
                self._eval_time += time.perf_counter() - t0
                del self.pending_snapshots[name]

    def _record(self, budget: int, count: int) -> None:
        if self.kill_marker:
            try:  # atomic: of two trials racing here, only one creates it (and dies)
                fd = os.open(self.kill_marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                self.kill_marker = None
            else:
                os.write(fd, f"{os.getpid()}\n".encode())
                os.close(fd)
                os.kill(os.getpid(), signal.SIGKILL)
        t0 = time.perf_counter()
        wall = self.train_time()
        roll = rollout_J(self.model, self.problem, self.q0, self.observe_time)
        record = {
            "budget": int(budget),
            "f_evals": int(count),
            "env_steps": int(self.model.num_timesteps) if self.f_per_timestep > 1 else None,
            "wall_time_s": float(wall),
            "J": _finite_mean(roll.total_cost),
            "eval_T": _finite_mean(roll.eval_costs[:, -1]),
        }
        self._eval_time += time.perf_counter() - t0
        for k, v in record.items():
            self.curve[k].append(v)
        if self.report is not None:
            self.report(record)


def _finite_mean(x: torch.Tensor) -> float | None:
    val = float(np.mean(x.detach().cpu().double().numpy()))
    return val if np.isfinite(val) else None
