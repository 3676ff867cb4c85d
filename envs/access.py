"""Counted access to the true system: the only view of it that a learner gets (SPEC §8).

A learner is judged by what it takes from the true system, so :class:`SystemAccess` splits a
:class:`~pmp_agents.envs.ControlProblem` into what the user *declares* (free) and what the
unknown physics must be *asked* for (counted):

===========================  ==============================================  ==================
access                       members                                         counted as
===========================  ==============================================  ==================
declared problem             sizes, box, ``control_weights``, horizon, grid,  free (cost calls are
                             ``running_cost``, ``terminal_cost`` (+ grad),   logged in
                             ``eval_cost``, ``initial_states("train" |       ``cost_evaluations``)
                             "validation")``
dynamics values              :meth:`SystemAccess.dynamics` (detached)        1 per point
f_u by differences           :meth:`SystemAccess.control_jacobian_fd`        ``m + 1`` per point
rollouts                     :meth:`SystemAccess.rollout` (no graph)         ``4·substeps`` (RK4)
                                                                             or 1 (Euler) per
                                                                             state-step
Jacobians (level             :meth:`SystemAccess.jacobians`,                 ``1 + n + m`` per
``"jacobians"`` only)        :meth:`SystemAccess.dynamics_with_graph`        point (value + f_q,
                                                                             f_u); rows labelled
===========================  ==============================================  ==================

``"validation"`` states are drawn from the test distribution with the learner's own
generator (never the benchmark's test seed); the ``"test"`` split is refused inside
``learn()``. :attr:`SystemAccess.total` is what an algorithm reports as ``num_timesteps``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from .core import ControlProblem
from .rollout import Policy, Rollout, rollout

__all__ = ["ACCESS_LEVELS", "AccessCounts", "SystemAccess", "evaluations_per_step"]

#: valid access levels, weakest first
ACCESS_LEVELS = ("values", "jacobians")
#: the splits a learner may draw initial states from
LEARNER_SPLITS = ("train", "validation")


def evaluations_per_step(problem: ControlProblem) -> int:
    """Evaluations of ``f`` that one env step (one state, one control interval) costs:
    ``4 · substeps`` for RK4, 1 for an Euler problem. RL rows' budgets are env steps times
    this."""
    if getattr(problem, "integrator", "rk4") == "euler":
        return 1
    return 4 * int(problem.substeps)


@dataclass
class AccessCounts:
    """What a learner took from the true system (every field an integer count).

    ``dynamics_values``: points where ``f`` was evaluated directly (finite differences
    included); ``rollout_evaluations``: evaluations of ``f`` inside true rollouts
    (``rollout_state_steps`` × :func:`evaluations_per_step`); ``jacobians``: points where
    ``f_q`` and ``f_u`` were taken (each counts ``n + m`` evaluations in :attr:`total`, its
    value one more in ``dynamics_values``);
    ``cost_evaluations``: rows of the declared costs ``l``, ``g`` (free, logged only);
    ``total``: the counted evaluations of ``f`` of every kind.
    """

    dynamics_values: int = 0
    rollout_evaluations: int = 0
    rollout_state_steps: int = 0
    jacobians: int = 0
    cost_evaluations: int = 0
    total: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class SystemAccess:
    """A counted view of a control problem for a learner (see the module docstring).

    :param problem: the true control problem.
    :param level: ``"values"`` (default: values of ``f`` and rollouts only) or
        ``"jacobians"`` (also ``f_q``, ``f_u`` and differentiable rollouts, counted).
    :param counts: continue an existing tally (e.g. ``learn(reset_num_timesteps=False)``).
    """

    def __init__(
        self, problem: ControlProblem, level: str = "values", counts: AccessCounts | None = None
    ) -> None:
        if level not in ACCESS_LEVELS:
            raise ValueError(
                f"unknown access level {level!r}; valid levels: {', '.join(ACCESS_LEVELS)} "
                "('values': f at chosen points and rollouts; 'jacobians': also f_q, f_u)."
            )
        self._problem = problem
        self.level = level
        self.counts = counts if counts is not None else AccessCounts()
        self._per_step = evaluations_per_step(problem)
        n, m = problem.state_dim, problem.control_dim
        self._jacobian_cost = n + m
        # declared members, copied so that nothing else of the problem is reachable by name
        self.state_dim: int = n
        self.control_dim: int = m
        self.control_low = tuple(float(v) for v in np.asarray(problem.control_low).reshape(-1))
        self.control_high = tuple(float(v) for v in np.asarray(problem.control_high).reshape(-1))
        cw = problem.control_weights
        self.control_weights = None if cw is None else tuple(float(r) for r in cw)
        self.angle_dims = tuple(int(i) for i in getattr(problem, "angle_dims", ()))
        self.horizon = float(problem.horizon)
        self.dt = float(problem.dt)
        self.substeps = int(problem.substeps)
        self.integrator = getattr(problem, "integrator", "rk4")
        self.spec_id = problem.spec_id

    # ------------------------------------------------------------------ declared (free)
    @property
    def time_grid(self) -> np.ndarray:
        return self._problem.time_grid

    @property
    def num_steps(self) -> int:
        return self._problem.num_steps

    @property
    def evaluations_per_step(self) -> int:
        return self._per_step

    def control_bounds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._problem.control_bounds(like)

    def clip_control(self, u: torch.Tensor) -> torch.Tensor:
        return self._problem.clip_control(u)

    def running_cost(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The declared ``l(q, u) [B]`` (free; differentiable)."""
        self.counts.cost_evaluations += int(q.shape[0])
        return self._problem.running_cost(q, u)

    def terminal_cost(self, q: torch.Tensor) -> torch.Tensor:
        """The declared ``g(q) [B]`` (free; differentiable)."""
        self.counts.cost_evaluations += int(q.shape[0])
        return self._problem.terminal_cost(q)

    def terminal_cost_grad(self, q: torch.Tensor) -> torch.Tensor:
        """``∇g(q) [B, n]`` of the declared terminal cost (free)."""
        self.counts.cost_evaluations += int(q.shape[0])
        return self._problem.terminal_cost_grad(q)

    def eval_cost(self, q: torch.Tensor) -> torch.Tensor:
        self.counts.cost_evaluations += int(q.shape[0])
        return self._problem.eval_cost(q)

    def initial_states(
        self, n: int, split: str = "train", rng: np.random.Generator | None = None
    ) -> torch.Tensor:
        """``n`` initial states ``[n, state_dim]`` (float64) from ``"train"`` or
        ``"validation"`` (the test distribution drawn with the learner's own ``rng``)."""
        if split not in LEARNER_SPLITS:
            raise ValueError(
                f"a learner may draw initial states from {LEARNER_SPLITS}; received split "
                f"{split!r}. The 'test' split is the benchmark's: choose checkpoints and "
                "hyper-parameters on 'validation' states instead."
            )
        source = "train" if split == "train" else "test"
        return self._problem.sample_initial_states(int(n), source, rng).to(torch.float64)

    # ------------------------------------------------------------------ counted
    def _add(self, field: str, amount: int, weight: int = 1) -> None:
        setattr(self.counts, field, getattr(self.counts, field) + int(amount))
        self.counts.total += int(amount) * weight

    def dynamics(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Values of ``f(q, u) [B, n]`` at chosen points, detached (1 evaluation each)."""
        if q.ndim != 2 or q.shape[1] != self.state_dim:
            raise ValueError(f"q must have shape [B, {self.state_dim}]; received {tuple(q.shape)}.")
        self._add("dynamics_values", q.shape[0])
        with torch.no_grad():
            return self._problem.dynamics(q.detach(), u.detach()).detach()

    def control_jacobian_fd(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(f(q, c) [B, n], f_u [B, n, m])`` by forward differences of values of ``f`` in
        ``u`` around the box centre ``c`` (steps of a quarter of the box width: inside the
        box, so a clip in ``f`` does not bend them). Exact for a control-affine ``f``;
        ``m + 1`` evaluations per point."""
        b, m = q.shape[0], self.control_dim
        low, high = self.control_bounds(q)
        centre = (0.5 * (low + high)).expand(b, m)
        step = 0.25 * (high - low)
        us = [centre] + [centre + torch.diag(step)[i].expand(b, m) for i in range(m)]
        f_all = self.dynamics(torch.cat([q] * (m + 1)), torch.cat(us)).reshape(m + 1, b, -1)
        f_c = f_all[0]
        f_u = torch.stack([(f_all[i + 1] - f_c) / step[i] for i in range(m)], dim=-1)
        return f_c, f_u

    def rollout(
        self,
        q0: torch.Tensor,
        controls: torch.Tensor | None = None,
        policy: Policy | None = None,
        compute_eval: bool = False,
    ) -> Rollout:
        """True-system rollout of ``B`` states (no autograd graph), counted as
        ``B · N ·`` :attr:`evaluations_per_step` evaluations."""
        self._add("rollout_state_steps", q0.shape[0] * self.num_steps, 0)
        self._add("rollout_evaluations", q0.shape[0] * self.num_steps * self._per_step)
        with torch.no_grad():
            return rollout(
                self._problem, q0.detach(), controls=controls, policy=policy,
                compute_eval=compute_eval,
            )  # fmt: skip

    def _require_jacobians(self, what: str) -> None:
        if self.level != "jacobians":
            raise PermissionError(
                f"{what} differentiates the true dynamics, which access level {self.level!r} "
                "does not allow. To fix, construct the learner with access='jacobians' (its "
                "results are then labelled as white-box)."
            )

    def jacobians(self, q: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(f [B, n], f_q [B, n, n], f_u [B, n, m])`` at chosen points (level
        ``"jacobians"``): each point counts its value and one Jacobian (``1 + n + m``)."""
        self._require_jacobians("jacobians()")
        self._add("dynamics_values", q.shape[0])
        self._add("jacobians", q.shape[0], self._jacobian_cost)
        with torch.enable_grad():
            qq = q.detach().clone().requires_grad_(True)
            uu = u.detach().clone().requires_grad_(True)
            f = self._problem.dynamics(qq, uu)
            rows_q, rows_u = [], []
            for i in range(self.state_dim):
                gq, gu = torch.autograd.grad(
                    f[:, i].sum(), (qq, uu), retain_graph=True, allow_unused=True
                )
                rows_q.append(torch.zeros_like(qq) if gq is None else gq)
                rows_u.append(torch.zeros_like(uu) if gu is None else gu)
        return f.detach(), torch.stack(rows_q, 1), torch.stack(rows_u, 1)

    def dynamics_with_graph(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``f(q, u) [B, n]`` keeping the autograd graph through the true dynamics (level
        ``"jacobians"``): each point counts its value and one Jacobian (``1 + n + m``)."""
        self._require_jacobians("dynamics_with_graph()")
        self._add("dynamics_values", q.shape[0])
        self._add("jacobians", q.shape[0], self._jacobian_cost)
        return self._problem.dynamics(q, u)

    def __getattr__(self, name: str) -> Any:
        # only reached for names not defined above: say why instead of a bare AttributeError
        if name.startswith("__"):
            raise AttributeError(name)
        raise AttributeError(
            f"SystemAccess has no member {name!r}: a learner sees the declared problem and "
            "counted calls only (dynamics, control_jacobian_fd, rollout; jacobians and "
            "dynamics_with_graph at level 'jacobians'). See pmp_agents.envs.access."
        )
