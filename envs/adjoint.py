"""The cost of piecewise-constant controls and its gradient by the discrete adjoint.

:func:`total_cost` and :func:`cost_and_grad` give what ``rollout(problem, q0,
controls=u).total_cost`` and autograd through it give: the same integrator (RK4 substeps or
one Euler step per interval), so ``J`` is equal to round-off (bitwise for elementwise
formulas) and ``∂J/∂u`` is the discrete adjoint of that integrator. They are faster because
the sequential part is small: the forward pass evaluates ``f`` once per stage without a
graph and keeps the stage points; ``l`` and the Jacobians ``∂f/∂(q, u)``, ``∂l/∂(q, u)`` are
then evaluated in a few batched calls over all stage points; the backward recursion is a
handful of batched products per stage. Autograd through the rollout spends most of its time
in per-op overhead of the small batched ops (the oracle and the direct planner on the learned
model, ``docs/neural_pmp_generality.md``, session 22).

Backward recursion of one RK4 substep of length ``h`` (stage points ``x₁ … x₄``, weights
``w = (h/6, h/3, h/3, h/6)``, ``x_{i+1} = x + c_i k_i`` with ``c = (h/2, h/2, h)``): with
``λ = ∂J/∂x_next``, from the last stage down, ``k̄_i = w_i λ + c_i s_{i+1}`` and
``[s_i, ū_i] = k̄_iᵀ ∂f/∂(q, u)(x_i) + w_i ∂l/∂(q, u)(x_i)``; then ``∂J/∂x = λ + Σ s_i``
and ``∂J/∂u += Σ ū_i``.
"""

from __future__ import annotations

import numpy as np
import torch

from .core import ControlProblem

__all__ = ["cost_and_grad", "supports_adjoint", "total_cost"]

#: the adjoint forms the dense Jacobians ``∂f/∂(q, u)`` (``n`` backward passes over the
#: stage points); above this state dimension one autograd pass through the rollout is cheaper
MAX_STATE_DIM = 16
#: Jacobian entries formed at once (the backward pass works in blocks of intervals)
_BLOCK_ENTRIES = 4_000_000


def supports_adjoint(problem: ControlProblem) -> bool:
    """True where :func:`cost_and_grad` applies: the problem integrates with the base
    :meth:`~pmp_agents.envs.ControlProblem.integrate_interval` (not overridden) and has at
    most :data:`MAX_STATE_DIM` states."""
    base = type(problem).integrate_interval is ControlProblem.integrate_interval
    return base and problem.state_dim <= MAX_STATE_DIM


def _stages(problem: ControlProblem, duration: float) -> tuple[tuple[float, ...], tuple]:
    """Per-stage quadrature weights ``w`` and the coefficients ``c`` of ``k_i`` in the next
    stage point, for one substep of an interval of ``duration``."""
    if problem.integrator == "euler":
        return (duration,), ()
    h = duration / problem.substeps
    return (h / 6.0, h / 3.0, h / 3.0, h / 6.0), (0.5 * h, 0.5 * h, h)


def _forward(problem: ControlProblem, q0: torch.Tensor, controls: torch.Tensor):
    """Integrate without a graph: ``(q_N [B, n], points [N, S·s, B, n])`` with ``S`` the
    substeps and ``s`` the stages (4 for RK4; 1 and ``S = 1`` for Euler)."""
    grid = np.asarray(problem.time_grid, dtype=np.float64)
    points = []
    with torch.no_grad():
        q = q0
        for k in range(grid.size - 1):
            u, duration = controls[:, k], float(grid[k + 1] - grid[k])
            if problem.integrator == "euler":
                points.append(q[None])
                q = q + duration * problem.dynamics(q, u)
                continue
            row, h = [], duration / problem.substeps
            for _ in range(problem.substeps):
                q, stage_points = problem._rk4_substep(q, u, h)
                row.extend(stage_points)
            points.append(torch.stack(row))
    return q, torch.stack(points)


def _interval_costs(problem: ControlProblem, running: torch.Tensor, k0: int) -> torch.Tensor:
    """``∫ l dt`` per interval ``[K, B]`` from ``running = l`` at the stage points ``[K, S·s,
    B]`` of intervals ``k0 … k0+K−1``, summed as :meth:`integrate_interval` sums them."""
    grid = np.asarray(problem.time_grid, dtype=np.float64)
    out = []
    for j in range(running.shape[0]):
        duration = float(grid[k0 + j + 1] - grid[k0 + j])
        if problem.integrator == "euler":
            out.append(duration * running[j, 0])
            continue
        sixth = (duration / problem.substeps) / 6.0
        cost = torch.zeros_like(running[j, 0])
        for c1, c2, c3, c4 in running[j].reshape(problem.substeps, 4, -1):
            cost = cost + sixth * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
        out.append(cost)
    return torch.stack(out)


def _check(problem: ControlProblem, q0: torch.Tensor, controls: torch.Tensor) -> None:
    if not supports_adjoint(problem):
        raise ValueError(
            f"the adjoint needs the base integrate_interval and state_dim <= {MAX_STATE_DIM}; "
            f"{type(problem).__name__} has state_dim {problem.state_dim}"
            + ("" if problem.state_dim > MAX_STATE_DIM else " and overrides integrate_interval")
            + ". To fix, check supports_adjoint(problem) first and use autograd through "
            "pmp_agents.envs.rollout otherwise."
        )
    shape = (q0.shape[0], problem.num_steps, problem.control_dim)
    if q0.ndim != 2 or q0.shape[1] != problem.state_dim or tuple(controls.shape) != shape:
        raise ValueError(
            f"expected q0 [B, {problem.state_dim}] and controls [B, N={shape[1]}, m={shape[2]}]"
            f"; received {tuple(q0.shape)} and {tuple(controls.shape)}."
        )


def total_cost(problem: ControlProblem, q0: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
    """``J [B]`` of ``controls [B, N, m]`` from ``q0 [B, n]`` (no graph)."""
    _check(problem, q0, controls)
    controls = controls.to(q0.dtype)  # as rollout converts them
    q_end, points = _forward(problem, q0, controls)
    n_int, n_pts = points.shape[:2]
    u = controls.transpose(0, 1)[:, None].expand(-1, n_pts, -1, -1)
    with torch.no_grad():
        running = problem.running_cost(points.reshape(-1, q0.shape[1]), u.reshape(-1, u.shape[-1]))
        costs = _interval_costs(problem, running.reshape(n_int, n_pts, -1), 0)
        return costs.t().contiguous().sum(1) + problem.terminal_cost(q_end)


def _derivatives(problem: ControlProblem, points: torch.Tensor, u: torch.Tensor):
    """At stage points ``[M, n]`` with controls ``[M, m]``: ``(l [M], ∂f/∂(q,u) [M, n, n+m],
    ∂l/∂(q,u) [M, n+m])`` (one graph, ``n + 1`` backward passes)."""
    n = points.shape[1]
    with torch.enable_grad():
        z = torch.cat([points, u], 1).detach().requires_grad_(True)
        f = problem.dynamics(z[:, :n], z[:, n:])
        run = problem.running_cost(z[:, :n], z[:, n:])
        outs = [f[:, i].sum() for i in range(n)] + [run.sum()]
        rows = []
        for i, out in enumerate(outs):
            keep = i < len(outs) - 1
            (g,) = torch.autograd.grad(out, z, retain_graph=keep, allow_unused=True)
            rows.append(torch.zeros_like(z) if g is None else g)
    return run.detach(), torch.stack(rows[:n], 1), rows[n]


def cost_and_grad(
    problem: ControlProblem, q0: torch.Tensor, controls: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(J [B], ∂J/∂u [B, N, m])`` of ``controls [B, N, m]`` from ``q0 [B, n]`` (no graph).

    :raises ValueError: where :func:`supports_adjoint` is False, or on wrong shapes.
    """
    _check(problem, q0, controls)
    controls = controls.to(q0.dtype)  # as rollout converts them
    b, n = q0.shape
    m = problem.control_dim
    grid = np.asarray(problem.time_grid, dtype=np.float64)
    q_end, points = _forward(problem, q0, controls)
    n_int, n_pts = points.shape[:2]
    lam = problem.terminal_cost_grad(q_end.detach()).detach()
    grad_u = torch.zeros(b, n_int, m, dtype=q0.dtype, device=q0.device)
    costs = torch.zeros(n_int, b, dtype=q0.dtype, device=q0.device)
    block = max(1, _BLOCK_ENTRIES // max(1, n_pts * b * n * (n + m)))
    stages = 1 if problem.integrator == "euler" else 4
    for k1 in range(n_int, 0, -block):
        k0 = max(0, k1 - block)
        pts = points[k0:k1]
        u = controls[:, k0:k1].transpose(0, 1)[:, None].expand(-1, n_pts, -1, -1)
        run, jac, dl = _derivatives(problem, pts.reshape(-1, n), u.reshape(-1, m))
        costs[k0:k1] = _interval_costs(problem, run.reshape(k1 - k0, n_pts, b), k0)
        jac = jac.reshape(k1 - k0, n_pts // stages, stages, b, n, n + m)
        dl = dl.reshape(k1 - k0, n_pts // stages, stages, b, n + m)
        for j in reversed(range(k1 - k0)):
            w, c = _stages(problem, float(grid[k0 + j + 1] - grid[k0 + j]))
            g = torch.zeros(b, m, dtype=q0.dtype, device=q0.device)
            for s in reversed(range(jac.shape[1])):
                total, s_next = lam, None
                for i in reversed(range(stages)):
                    kbar = w[i] * lam if s_next is None else w[i] * lam + c[i] * s_next
                    row = torch.bmm(kbar.unsqueeze(1), jac[j, s, i]).squeeze(1) + w[i] * dl[j, s, i]
                    s_next = row[:, :n]
                    total = total + s_next
                    g = g + row[:, n:]
                lam = total
            grad_u[:, k0 + j] = g
    cost = costs.t().contiguous().sum(1) + problem.terminal_cost(q_end).detach()
    return cost, grad_u
