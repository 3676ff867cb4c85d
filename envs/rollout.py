"""The one batched rollout helper: many initial states, one control sequence or policy each."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from .core import ControlProblem

__all__ = ["Rollout", "rollout"]

#: ``policy(q [B, n], k, t) -> u [B, m]``: state, control index and time (float) of the step
Policy = Callable[[torch.Tensor, int, float], torch.Tensor]


@dataclass
class Rollout:
    """Result of :func:`rollout` (all tensors keep the autograd graph).

    ``states [B, N+1, n]`` at the control times ``times [N+1]``; ``controls [B, N, m]`` as
    applied (before the problem's own clipping); ``step_costs [B, N]`` the running-cost
    integral of each interval; ``running_cost [B]`` their sum; ``terminal_cost [B] = g(q_T)``;
    ``total_cost [B] = J``; ``eval_costs [B, N+1]`` the evaluation cost at every control time.
    """

    states: torch.Tensor
    controls: torch.Tensor
    step_costs: torch.Tensor
    running_cost: torch.Tensor
    terminal_cost: torch.Tensor
    total_cost: torch.Tensor
    eval_costs: torch.Tensor
    times: torch.Tensor


def rollout(
    problem: ControlProblem,
    q0: torch.Tensor,
    controls: torch.Tensor | None = None,
    policy: Policy | None = None,
    compute_eval: bool = True,
) -> Rollout:
    """Integrate ``B`` initial states on the problem's control grid, differentiably.

    Exactly the integration of :meth:`ControlEnv.step` (same RK4 substeps / Euler step,
    same running-cost quadrature), batched in torch with no loop over the batch.

    :param problem: the control problem.
    :param q0: initial states ``[B, n]`` (their dtype is used throughout; float64 matches
        the env to round-off).
    :param controls: piecewise-constant controls ``[B, N, m]`` (or ``[N, m]``, broadcast).
    :param policy: instead of ``controls``, a callable ``policy(q [B, n], k, t) -> u [B, m]``
        (a tensor keeps its graph; array-likes are converted).
    :param compute_eval: also compute ``eval_costs`` (skip it in inner optimisation loops).
    """
    if (controls is None) == (policy is None):
        raise ValueError("pass exactly one of controls=[B, N, m] or policy=callable.")
    if q0.ndim != 2 or q0.shape[1] != problem.state_dim:
        raise ValueError(
            f"q0 must have shape [B, {problem.state_dim}]; received {tuple(q0.shape)}."
        )
    grid = problem.time_grid
    n_steps = len(grid) - 1
    b, m = q0.shape[0], problem.control_dim
    if controls is not None:
        if controls.ndim == 2:
            controls = controls.unsqueeze(0).expand(b, -1, -1)
        if controls.shape != (b, n_steps, m):
            raise ValueError(
                f"controls must have shape [B={b}, N={n_steps}, m={m}]; received "
                f"{tuple(controls.shape)}."
            )
        controls = controls.to(q0.dtype)
    q = q0
    states, applied, costs = [q0], [], []
    for k in range(n_steps):
        if controls is not None:
            u = controls[:, k]
        else:
            u = torch.as_tensor(policy(q, k, float(grid[k])), dtype=q0.dtype, device=q0.device)
            if u.numel() != b * m:
                raise ValueError(
                    f"policy(q, k={k}, t) must return controls [B={b}, m={m}]; received shape "
                    f"{tuple(u.shape)}. To fix, return one control row per state of q."
                )
            u = u.reshape(b, m)
        q, c = problem.integrate_interval(q, u, float(grid[k + 1] - grid[k]))
        states.append(q)
        applied.append(u)
        costs.append(c)
    states_t = torch.stack(states, 1)
    step_costs = torch.stack(costs, 1)
    running = step_costs.sum(1)
    terminal = problem.terminal_cost(q)
    if compute_eval:
        eval_costs = problem.eval_cost(states_t.reshape(-1, problem.state_dim)).reshape(b, -1)
    else:
        eval_costs = torch.empty(b, 0, dtype=q0.dtype)
    return Rollout(
        states=states_t,
        controls=torch.stack(applied, 1),
        step_costs=step_costs,
        running_cost=running,
        terminal_cost=terminal,
        total_cost=running + terminal,
        eval_costs=eval_costs,
        times=torch.as_tensor(grid, dtype=q0.dtype),
    )
