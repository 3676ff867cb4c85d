"""Box-constrained Newton (DDP) and iLQR on piecewise-constant controls.

The problem is the one :func:`~pmp_agents.envs.rollout` integrates: stage ``k`` maps
``x_{k+1} = F_k(x_k, u_k)`` (the env's own integrator held over ``[t_k, t_{k+1}]``) at the
interval cost ``c_k(x_k, u_k)``, and ``J = Σ_k c_k + g(x_N)`` with ``u_k`` in the box.

* :func:`linearise`: ``A_k = ∂F_k/∂x``, ``B_k = ∂F_k/∂u``, the stage gradient and Hessian at
  every node of a plan, and ``∇g``, ``∇²g`` at ``x_N``. All intervals of one duration are
  stacked into one batch, so it costs a few batched passes, not ``N``. With
  ``second_order`` the stage Hessian is that of ``c_k + λ_{k+1}·F_k`` (``λ`` the plan's
  discrete costates): Newton's method on ``J``; without, that of ``c_k`` (Gauss-Newton).
* :func:`riccati`: the backward pass with a control box: per stage the box QP in ``δu_k``
  (closed form for one control, projected Newton otherwise) gives the feed-forward step,
  and the feedback rows of clamped controls are zero (control-limited DDP, Tassa, Mansard &
  Todorov 2014). With ``project`` the Hessians are projected onto the PSD cone (a convex
  model); without, ``Q_uu`` must be positive definite and the caller raises ``μ`` until it
  is. The gradients are exact, so the fixed points are the KKT points of the
  box-constrained problem. Without a box it is the time-varying LQR of
  :func:`pmp_agents.direct.lqr_gains`.
* :func:`polish`: Newton iterations from given controls, with a regularisation and a line
  search per state; ``J`` never rises. Why: the oracle's L-BFGS in ``u = c + h·sin(z)`` is
  flat where controls sit on the bounds; on the swing-ups it still had not converged after
  1500 iterations, and 300 iterations and this polish end lower, at KKT points
  (``docs/neural_pmp_generality.md``, session 23).

Shapes: ``B`` states, ``N`` intervals, ``n`` states, ``m`` controls; all float64.
"""

from __future__ import annotations

import numpy as np
import torch

from .core import ControlProblem

__all__ = ["linearise", "polish", "riccati"]

#: line-search steps on the feed-forward, all tried in one batched rollout
_ALPHAS = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01)
#: regularisation of ``Q_uu`` (added to its diagonal): start, floor, cap, factors
_MU0, _MU_MIN, _MU_MAX, _MU_UP, _MU_DOWN = 1e-6, 1e-9, 1e8, 10.0, 0.3
#: projected-Newton iterations of the box QP per stage (m > 1)
_QP_ITERS = 12


def _psd(m: torch.Tensor) -> torch.Tensor:
    """The nearest symmetric positive semi-definite matrices of ``m [..., d, d]``."""
    w, v = torch.linalg.eigh(0.5 * (m + m.transpose(-1, -2)))
    return (v * w.clamp_min(0.0)[..., None, :]) @ v.transpose(-1, -2)


def _jacobian_rows(out: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``∂out_i/∂x`` for every column ``i`` of ``out [R, k]``: ``[R, k, d]`` (``x [R, d]``;
    zero where ``out`` does not depend on ``x``)."""
    if not out.requires_grad:
        return torch.zeros(*out.shape, x.shape[-1], dtype=x.dtype)
    rows = [
        torch.autograd.grad(out[:, i].sum(), x, retain_graph=True, allow_unused=True)[0]
        for i in range(out.shape[1])
    ]
    return torch.stack([torch.zeros_like(x) if r is None else r for r in rows], 1)


def _grad_and_hessian(value: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(∇ value [R, d], ∇² value [R, d, d])`` of a per-row scalar ``value [R]``."""
    if not value.requires_grad:
        zeros = torch.zeros_like(x)
        return zeros, torch.zeros(*x.shape, x.shape[-1], dtype=x.dtype)
    (grad,) = torch.autograd.grad(value.sum(), x, create_graph=True, allow_unused=True)
    if grad is None:
        return torch.zeros_like(x), torch.zeros(*x.shape, x.shape[-1], dtype=x.dtype)
    return grad.detach(), _jacobian_rows(grad, x).detach()


def linearise(
    problem: ControlProblem,
    states: torch.Tensor,
    controls: torch.Tensor,
    second_order: bool = False,
) -> dict:
    """The stage-wise linear-quadratic model of ``J`` around a plan.

    :param problem: the problem (its integrator, costs and grid).
    :param states: ``x [B, N+1, n]``, the rollout of ``controls`` from ``x_0``.
    :param controls: ``u [B, N, m]``.
    :param second_order: the stage Hessians are those of ``c_k + λ_{k+1}·F_k`` with the
        plan's discrete costates ``λ`` (Newton's method on ``J``: the curvature of the
        dynamics, which carries nearly all of it where the cost is mostly terminal); False:
        of ``c_k`` alone (Gauss-Newton iLQR, the LQR of a plan).
    :return: dict of ``A [B, N, n, n]``, ``B [B, N, n, m]``, ``c_z [B, N, n+m]``,
        ``c_zz [B, N, n+m, n+m]`` (the stage gradient in ``z = (x, u)`` and Hessian),
        ``g_x [B, n]``, ``g_xx [B, n, n]`` (no graph; Hessians as computed, not projected).
    """
    b, steps, m = controls.shape
    n = problem.state_dim
    durations = np.diff(np.asarray(problem.time_grid, dtype=np.float64))
    jac = torch.empty(b, steps, n, n + m, dtype=torch.float64)
    c_z = torch.empty(b, steps, n + m, dtype=torch.float64)
    c_zz = torch.empty(b, steps, n + m, n + m, dtype=torch.float64)
    # one batch per duration; durations equal to round-off (np.diff of a linspace grid) share
    # one, as the linear-quadratic model does not need the last bit of the interval length
    keys = np.round(durations / durations.max(), 12)
    groups = [torch.as_tensor(np.flatnonzero(keys == key)) for key in np.unique(keys)]
    with torch.enable_grad():
        x_n = states[:, -1].detach().clone().requires_grad_(True)
        g_x, g_xx = _grad_and_hessian(problem.terminal_cost(x_n), x_n)
        graphs = []
        for idx in groups:
            z = torch.cat([states[:, idx], controls[:, idx]], -1).reshape(-1, n + m)
            z = z.detach().clone().requires_grad_(True)
            duration = float(durations[idx].mean())
            x_next, cost = problem.integrate_interval(z[:, :n], z[:, n:], duration)
            jac[:, idx] = _jacobian_rows(x_next, z).detach().reshape(b, -1, n, n + m)
            if second_order:
                (grad,) = torch.autograd.grad(cost.sum(), z, retain_graph=True)
                c_z[:, idx] = grad.reshape(b, -1, n + m)
                graphs.append((idx, z, x_next, cost))
            else:
                grad, hess = _grad_and_hessian(cost, z)
                c_z[:, idx] = grad.reshape(b, -1, n + m)
                c_zz[:, idx] = hess.reshape(b, -1, n + m, n + m)
        if second_order:
            lam = torch.empty(b, steps + 1, n, dtype=torch.float64)
            lam[:, -1] = g_x
            for k in reversed(range(steps)):
                a_t = jac[:, k, :, :n].transpose(1, 2)
                lam[:, k] = c_z[:, k, :n] + (a_t @ lam[:, k + 1, :, None])[..., 0]
            for idx, z, x_next, cost in graphs:
                weights = lam[:, idx + 1].reshape(-1, n)
                _, hess = _grad_and_hessian(cost + (weights * x_next).sum(-1), z)
                c_zz[:, idx] = hess.reshape(b, -1, n + m, n + m)
    return {
        "A": jac[..., :n], "B": jac[..., n:], "c_z": c_z, "c_zz": c_zz, "g_x": g_x, "g_xx": g_xx,
    }  # fmt: skip


def _box_qp(hess, grad, low, high):
    """``argmin ½ dᵀ H d + gᵀ d`` over ``low ≤ d ≤ high`` per row (``H [R, m, m]`` positive
    definite): ``(d [R, m], clamped [R, m])``, ``clamped`` the bounds active at ``d``."""
    if hess.shape[-1] == 1:
        d = (-grad / hess[..., 0]).clamp(low, high)
        g_d = grad + hess[..., 0] * d
        return d, ((d <= low) & (g_d > 0)) | ((d >= high) & (g_d < 0))

    def value(x):
        return 0.5 * (x[:, None, :] @ hess @ x[..., None])[:, 0, 0] + (grad * x).sum(-1)

    d = torch.zeros_like(grad).clamp(low, high)
    for _ in range(_QP_ITERS):  # projected Newton (Bertsekas 1982) with Armijo backtracking
        g_d = grad + (hess @ d[..., None])[..., 0]
        clamped = ((d <= low) & (g_d > 0)) | ((d >= high) & (g_d < 0))
        free = (~clamped).to(grad.dtype)
        reduced = hess * free[:, :, None] * free[:, None, :] + torch.diag_embed(1.0 - free)
        step = -torch.linalg.solve(reduced, (g_d * free)[..., None])[..., 0]
        if float(step.abs().max()) < 1e-13:
            break
        f0, t = value(d), torch.ones_like(d[:, 0])
        for _ in range(20):
            trial = (d + t[:, None] * step).clamp(low, high)
            worse = value(trial) > f0 + 1e-12 * f0.abs()
            if not bool(worse.any()):
                break
            t = torch.where(worse, 0.5 * t, t)
        d = torch.where(worse[:, None], d, trial)
    g_d = grad + (hess @ d[..., None])[..., 0]
    return d, ((d <= low) & (g_d > 0)) | ((d >= high) & (g_d < 0))


def riccati(model: dict, controls=None, low=None, high=None, mu=None, project: bool = True):
    """Backward pass of iLQR (or of the time-varying LQR).

    :param model: :func:`linearise`'s output.
    :param controls: ``u [B, N, m]`` with ``low``, ``high`` ``[m]``: the box of the step
        ``u + δu``; None: no box (the LQR of a plan).
    :param mu: per-state regularisation added to ``Q_uu``'s diagonal ``[B]`` (None: 1e-9).
    :param project: project the Hessians onto the PSD cone (the convex model).
    :return: ``(d [B, N, m], K [B, N, m, n], grad_u [B, N, m], failed [B])``: the
        feed-forward steps, the feedback gains (``δu = d − K δx``), the exact ``∂J/∂u_k``
        (``c_u + B_kᵀ λ_{k+1}``, the discrete costate ``λ``), and where some ``Q_uu`` was
        not positive definite (only without ``project``; those rows' steps are not descent
        steps: raise ``mu``).
    """
    a_all, b_all, c_z, c_zz = model["A"], model["B"], model["c_z"], model["c_zz"]
    b, steps, n, m = b_all.shape[0], b_all.shape[1], b_all.shape[2], b_all.shape[3]
    fix = _psd if project else (lambda x: 0.5 * (x + x.transpose(-1, -2)))
    v_xx, v_x = fix(model["g_xx"]), model["g_x"].clone()
    lam = model["g_x"].clone()
    c_zz = fix(c_zz)
    reg = (torch.full((b,), 1e-9, dtype=torch.float64) if mu is None else mu)[:, None, None]
    eye = torch.eye(m, dtype=torch.float64)
    feed = torch.zeros(b, steps, m, dtype=torch.float64)
    gains = torch.zeros(b, steps, m, n, dtype=torch.float64)
    grad_u = torch.zeros(b, steps, m, dtype=torch.float64)
    failed = torch.zeros(b, dtype=torch.bool)
    for k in reversed(range(steps)):
        a_k, b_k = a_all[:, k], b_all[:, k]
        c_x, c_u = c_z[:, k, :n], c_z[:, k, n:]
        grad_u[:, k] = c_u + (b_k.transpose(1, 2) @ lam[..., None])[..., 0]
        lam = c_x + (a_k.transpose(1, 2) @ lam[..., None])[..., 0]
        bt_v = b_k.transpose(1, 2) @ v_xx
        q_x = c_x + (a_k.transpose(1, 2) @ v_x[..., None])[..., 0]
        q_u = c_u + (b_k.transpose(1, 2) @ v_x[..., None])[..., 0]
        q_xx = c_zz[:, k, :n, :n] + a_k.transpose(1, 2) @ v_xx @ a_k
        q_ux = c_zz[:, k, n:, :n] + bt_v @ a_k
        q_uu = c_zz[:, k, n:, n:] + bt_v @ b_k + reg * eye
        if not project:
            bad = torch.linalg.cholesky_ex(q_uu).info != 0
            if bool(bad.any()):
                failed |= bad
                q_uu = torch.where(bad[:, None, None], eye.expand_as(q_uu), q_uu)
        if controls is None:
            d = -torch.linalg.solve(q_uu, q_u[..., None])[..., 0]
            gain = torch.linalg.solve(q_uu, q_ux)
        else:
            u_k = controls[:, k]
            d, clamped = _box_qp(q_uu, q_u, low - u_k, high - u_k)
            free = (~clamped).to(torch.float64)
            reduced = q_uu * free[:, :, None] * free[:, None, :] + torch.diag_embed(1.0 - free)
            gain = torch.linalg.solve(reduced, q_ux * free[..., None])
        feed[:, k], gains[:, k] = d, gain
        # V(x) with δu = d − K δx
        kt = gain.transpose(1, 2)
        d_col = d[..., None]
        v_x = q_x + (q_ux.transpose(1, 2) @ d_col - kt @ (q_uu @ d_col + q_u[..., None]))[..., 0]
        v_xx = q_xx + kt @ q_uu @ gain - kt @ q_ux - q_ux.transpose(1, 2) @ gain
        v_xx = 0.5 * (v_xx + v_xx.transpose(1, 2))
    return feed, gains, grad_u, failed


def _closed_loop(problem, q0, states, controls, feed, gains, alphas, low, high):
    """Roll out ``u_k = clip(û_k + α d_k − K_k (x_k − x̂_k))`` for every ``α`` at once:
    ``(x [A, B, N+1, n], u [A, B, N, m], J [A, B])``."""
    r, b = len(alphas), q0.shape[0]
    alpha = torch.as_tensor(alphas, dtype=torch.float64).repeat_interleave(b)[:, None]
    tile = lambda t: t.repeat(r, *([1] * (t.ndim - 1)))  # noqa: E731
    x_hat, u_hat, d_all, k_all = tile(states), tile(controls), tile(feed), tile(gains)
    durations = np.diff(np.asarray(problem.time_grid, dtype=np.float64))
    q, xs, us = tile(q0), [tile(q0)], []
    total = torch.zeros(r * b, dtype=torch.float64)
    with torch.no_grad():
        for k, duration in enumerate(durations):
            dx = q - x_hat[:, k]
            u = u_hat[:, k] + alpha * d_all[:, k] - (k_all[:, k] @ dx[..., None])[..., 0]
            u = torch.minimum(torch.maximum(u, low), high)
            q, cost = problem.integrate_interval(q, u, float(duration))
            total = total + cost
            xs.append(q)
            us.append(u)
        total = total + problem.terminal_cost(q)
    shape = (r, b)
    return (
        torch.stack(xs, 1).reshape(*shape, -1, q.shape[-1]),
        torch.stack(us, 1).reshape(*shape, -1, low.shape[-1]),
        total.reshape(shape),
    )


def kkt_residual(controls, grad_u, low, high) -> torch.Tensor:
    """∞-norm per state of ``u − clip(u − ∇_u J)`` ``[B]`` (0 at a KKT point of the box)."""
    step = torch.minimum(torch.maximum(controls - grad_u, low), high)
    return (controls - step).abs().flatten(1).amax(1)


def polish(
    problem: ControlProblem,
    q0: torch.Tensor,
    controls: torch.Tensor,
    iterations: int,
    gtol: float = 1e-7,
    second_order: bool = True,
    gauss_newton_iters: int = 0,
) -> dict:
    """Box-constrained iLQR / DDP from ``controls``; ``J`` never increases on any state.

    Each iteration linearises the problem at every active state's plan (with the
    dynamics' curvature: ``second_order``), runs :func:`riccati` with the state's own
    regularisation ``μ`` (raised until every ``Q_uu`` is positive definite) and tries the
    steps :data:`_ALPHAS` in one closed-loop rollout; the best trial is kept where it
    lowers ``J`` (``μ`` then shrinks), else ``μ`` grows. A state stops when its KKT
    residual is below ``gtol``, or ``μ`` passes its cap (no descent found).

    :param problem: the problem (its box must be finite).
    :param q0: ``[B, n]``; ``controls``: ``[B, N, m]`` (clipped to the box).
    :param iterations: iterations at most.
    :param gtol: KKT residual (∞-norm of the projected gradient in ``u``) to stop at.
    :param second_order: Newton (DDP-like) stage Hessians; False: Gauss-Newton iLQR.
    :param gauss_newton_iters: with ``second_order``, the first this many iterations are
        Gauss-Newton (the convex model, so no ``μ`` is raised for an indefinite ``Q_uu``);
        Newton after them. Far from a minimum, where the dynamics' curvature makes the
        Newton model indefinite, the Gauss-Newton steps go further; near one, Newton
        converges where Gauss-Newton crawls (``docs/neural_pmp_generality.md``, session 28).
    :return: dict of ``controls [B, N, m]``, ``states [B, N+1, n]``, ``cost [B]``,
        ``kkt [B]`` (at the returned controls), ``iterations`` (run).
    """
    q0 = torch.as_tensor(q0, dtype=torch.float64)
    low = torch.as_tensor(problem._low_np, dtype=torch.float64)
    high = torch.as_tensor(problem._high_np, dtype=torch.float64)
    u = torch.minimum(torch.maximum(torch.as_tensor(controls, dtype=torch.float64), low), high)
    b, steps, n = q0.shape[0], u.shape[1], problem.state_dim
    no_gain = torch.zeros(b, steps, u.shape[2], n, dtype=torch.float64)
    plan = torch.zeros(b, steps + 1, n, dtype=torch.float64)  # unused with zero gains
    xs, _, js = _closed_loop(problem, q0, plan, u, torch.zeros_like(u), no_gain, (0.0,), low, high)
    x, cost = xs[0], js[0]  # the open-loop rollout of u, summed as the trials are
    mu = torch.full((b,), _MU0, dtype=torch.float64)
    kkt = torch.full((b,), float("inf"), dtype=torch.float64)
    active = torch.ones(b, dtype=torch.bool)
    run = 0
    for it in range(int(iterations) + 1):
        idx = torch.nonzero(active).flatten()
        if idx.numel() == 0:
            break
        newton = second_order and it >= int(gauss_newton_iters)
        model = linearise(problem, x[idx], u[idx], newton)
        feed, gains, grad_u, failed = riccati(model, u[idx], low, high, mu[idx], project=not newton)
        # raise μ on the rows whose Q_uu was indefinite, each until it passes its cap
        retry = failed & (mu[idx] <= _MU_MAX)
        while bool(retry.any()):
            sub = torch.nonzero(retry).flatten()
            mu[idx[sub]] = mu[idx[sub]] * _MU_UP
            part = {key: val[sub] for key, val in model.items()}
            out = riccati(part, u[idx[sub]], low, high, mu[idx[sub]], project=False)
            feed[sub], gains[sub], failed[sub] = out[0], out[1], out[3]
            retry = failed & (mu[idx] <= _MU_MAX)
        kkt[idx] = kkt_residual(u[idx], grad_u, low, high)
        stop = (kkt[idx] < gtol) | failed
        if it == int(iterations):
            break
        run += 1
        xs, us, js = _closed_loop(problem, q0[idx], x[idx], u[idx], feed, gains, _ALPHAS, low, high)
        js = torch.where(torch.isfinite(js), js, torch.full_like(js, float("inf")))
        best = js.argmin(0)
        j_best = js[best, torch.arange(idx.numel())]
        better = torch.isfinite(j_best) & (j_best < cost[idx]) & ~stop
        rows, which = idx[better], torch.nonzero(better).flatten()
        x[rows], u[rows], cost[rows] = xs[best[which], which], us[best[which], which], j_best[which]
        mu[idx] = torch.where(better, (mu[idx] * _MU_DOWN).clamp_min(_MU_MIN), mu[idx] * _MU_UP)
        active[idx] = ~stop & (mu[idx] <= _MU_MAX)
    return {"controls": u, "states": x, "cost": cost, "kkt": kkt, "iterations": run}
