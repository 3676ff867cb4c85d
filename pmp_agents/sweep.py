"""Newton solve of the PMP two-point boundary-value problem with a Riccati sweep.

For a reduced Hamiltonian ``h(q, p)`` the PMP extremals solve

    q̇ = ∂h/∂p,   ṗ = −∂h/∂q,   q(0) = q0,   p(T) = ∇g(q(T)).

Shooting (integrating forward from a guessed ``p0``) is ill-conditioned when the flow has
an unstable mode: on CartPole-cont a costate error grows like e^{3.9 t}, so a ``p0`` found by
search is never good enough to steer the pole. This module solves the boundary-value
problem instead, the way trajectory optimisers do (quasilinearisation, Bryson & Ho §6):

1. discretise the Hamiltonian system with the implicit midpoint rule (symplectic, second
   order) on a time grid ``t_0 < … < t_M``:
   ``z_{j+1} − z_j = τ_j · 𝕁 ∇h((z_j + z_{j+1})/2)``, ``z = (q, p)``, ``𝕁 = [[0, I], [−I, 0]]``;
2. Newton on these equations plus the two boundary conditions. Each Newton step is a
   *linear* two-point problem; it is solved by a backward Riccati sweep
   ``δp_j = S_j δq_j + v_j`` from ``δp_M = ∇²g δq_M + (∇g − p_M)`` and a forward pass.
   The sweep never integrates the unstable mode forward open loop, so it is well
   conditioned where shooting is not; a per-trajectory backtracking step keeps it robust
   far from the solution.

At the solution, ``S_j = ∂p/∂q`` along the extremal is the **neighbouring-extremal
feedback gain**: a state that drifts off the planned extremal by ``δq`` gets the costate
``p̂_j + S_j δq`` of the neighbouring extremal (the PMP analogue of time-varying LQR),
which is what :class:`~pmp_agents.NeuralPMP`'s ``sweep_feedback`` control modes apply.

Everything is batched over trajectories and needs only ``h`` (twice differentiable by
autograd) and ``g``; the learned ``h_θ`` of NeuralPMP and a problem's exact reduced
Hamiltonian are both accepted.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from pmp_agents.nets import _autograd_grad_hess

__all__ = ["Extremal", "hamiltonian_hessian", "solve_extremal", "newton_minimiser"]

Hamiltonian = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

#: step halvings of :func:`newton_minimiser`'s line search
_MINIMISER_HALVINGS = 30


@dataclass
class Extremal:
    """Result of :func:`solve_extremal` (no autograd graph).

    ``q``, ``p`` ``[B, M+1, n]`` on the time grid; ``gain [B, M+1, n, n]`` the
    neighbouring-extremal gains ``S_j = ∂p_j/∂q_j``; ``residual [B]`` the max-abs residual
    of the discrete equations and boundary conditions; ``converged [B]`` bool
    (``residual ≤ tol``); ``iterations`` Newton iterations run.
    """

    q: torch.Tensor
    p: torch.Tensor
    gain: torch.Tensor
    residual: torch.Tensor
    converged: torch.Tensor
    iterations: int


def _grad(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """``∇fn [P, d]`` at ``x [P, d]`` for a row-wise ``fn: [P, d] -> [P]`` (detached)."""
    with torch.enable_grad():
        xx = x.detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(fn(xx).sum(), xx)
    return grad


def _of_z(h: Hamiltonian, n: int) -> Callable[[torch.Tensor], torch.Tensor]:
    """``h`` as a function of ``z = (q, p) [P, 2n]``."""
    return lambda z: h(z[:, :n], z[:, n:])


def _h_grad(h: Hamiltonian, z: torch.Tensor, n: int) -> torch.Tensor:
    """``∇h(z) [P, 2n]`` (detached): the net's own closed-form gradients where it has
    them (the NeuralPMP nets), else autograd."""
    if hasattr(h, "gradients"):
        with torch.no_grad():
            h_q, h_p = h.gradients(z[:, :n], z[:, n:])
        return torch.cat([h_q, h_p], 1)
    return _grad(_of_z(h, n), z)


def _h_grad_hess(h: Hamiltonian, z: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(∇h [P, 2n], ∇²h [P, 2n, 2n])`` (detached): the net's closed form where it has
    one (``h.grad_hess``, one forward-mode pass), else ``2n`` backward passes of autograd."""
    if hasattr(h, "grad_hess"):
        return h.grad_hess(z[:, :n], z[:, n:])
    return _autograd_grad_hess(_of_z(h, n), z)


def newton_minimiser(
    fn: Callable[[torch.Tensor], torch.Tensor], q0: torch.Tensor, steps: int = 50
) -> torch.Tensor:
    """A local minimiser of a row-wise ``fn: [B, n] -> [B]`` (e.g. the terminal cost ``g``)
    near each row of ``q0 [B, n]``.

    Newton steps on the Hessian with its eigenvalues replaced by their absolute values
    (floored at ``1e-6 · (1 + the largest)``), each halved until ``fn`` decreases by at
    least a quarter of what that quadratic model predicts and ``fn`` descends at each
    quarter of the step (so a step cannot jump across a ridge of ``fn`` into a far basin).
    Plain Newton goes to the nearest *stationary* point, which is a maximum where ``q0``
    sits near one: from the hanging pole of ``CartPoleSwingUp-cont`` or ``Acrobot-cont``
    it returned the hanging state itself (``g = 20``); these steps reach the nearest
    upright one (``g = 0``). Where ``fn`` is convex near ``q0`` the steps are Newton's.
    Coordinates ``fn`` does not depend on keep their value; rows with no decreasing step
    stay (so does a row that starts exactly at a stationary point).
    """
    q = q0.detach().clone()
    for _ in range(steps):
        grad, hess = _autograd_grad_hess(fn, q)
        if float(grad.abs().max()) < 1e-10:
            break
        ev, vec = torch.linalg.eigh(0.5 * (hess + hess.transpose(1, 2)))
        ev = ev.abs().clamp_min(1e-6 * (1.0 + ev.abs().amax(1, keepdim=True)))
        step = vec @ ((vec.transpose(1, 2) @ grad[..., None]) / ev[..., None])
        step = torch.nan_to_num(step[..., 0], nan=0.0, posinf=0.0, neginf=0.0)
        with torch.no_grad():
            f0, slope = fn(q), (grad * step).sum(1)  # slope = stepᵀ|H|step: the predicted
            t = torch.ones_like(f0)  # decrease of a step t·step is slope·(t − t²/2)
            for _ in range(_MINIMISER_HALVINGS):
                along = torch.stack(  # fn at 1/4, 2/4, 3/4, 4/4 of the step: descending?
                    [fn(q - (k / 4) * t[:, None] * step) for k in range(1, 5)], 1
                )
                ok = f0 - along[:, -1] >= 0.25 * slope * (t - 0.5 * t * t)
                ok &= (torch.diff(torch.cat([f0[:, None], along], 1), dim=1) <= 0).all(1)
                if bool(ok.all()):
                    break
                t = torch.where(ok, t, 0.5 * t)
        q = torch.where(ok[:, None], q - t[:, None] * step, q)
    return torch.where(torch.isfinite(q), q, q0)


def hamiltonian_hessian(
    h: Hamiltonian, q: torch.Tensor, p: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient and Hessian of ``h`` with respect to ``z = (q, p)``.

    :param h: ``h(q [P, n], p [P, n]) -> [P]``, twice differentiable; a NeuralPMP net's
        closed-form ``h.grad_hess`` is used where it has one.
    :param q: ``[P, n]``.
    :param p: ``[P, n]``.
    :return: ``(∇h [P, 2n], ∇²h [P, 2n, 2n])`` (detached); rows ``P`` are independent.
    """
    return _h_grad_hess(h, torch.cat([q, p], 1), q.shape[1])


def _midpoints(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Interval midpoints ``z_m = (z_j + z_{j+1})/2`` flattened to ``[B·M, 2n]``."""
    zm = torch.cat([0.5 * (q[:, 1:] + q[:, :-1]), 0.5 * (p[:, 1:] + p[:, :-1])], -1)
    return zm.reshape(-1, zm.shape[-1])


def _step_residual(q, p, grad, tau) -> torch.Tensor:
    """``r_j = z_{j+1} − z_j − τ_j 𝕁 ∇h(z_m) [B, M, 2n]`` for ``grad = ∇h(z_m) [B, M, 2n]``."""
    n = q.shape[-1]
    flow = torch.cat([grad[..., n:], -grad[..., :n]], -1)  # 𝕁 ∇h
    dz = torch.cat([q[:, 1:] - q[:, :-1], p[:, 1:] - p[:, :-1]], -1)
    return dz - tau[None, :, None] * flow


def _residuals(h, terminal_cost, q, p, tau):
    """Discrete residuals ``r [B, M, 2n]`` and terminal residual ``p_M − ∇g(q_M) [B, n]``."""
    b, m1, n = q.shape
    grad = _h_grad(h, _midpoints(q, p), n).reshape(b, m1 - 1, 2 * n)
    return _step_residual(q, p, grad, tau), p[:, -1] - _grad(terminal_cost, q[:, -1])


def _max_abs(r: torch.Tensor, r_t: torch.Tensor) -> torch.Tensor:
    out = torch.maximum(r.abs().amax((1, 2)), r_t.abs().amax(1))
    return torch.where(torch.isfinite(out), out, torch.full_like(out, torch.inf))


def _linearise(hamiltonian, terminal_cost, q, p, tau, eye):
    """Residuals, the linearised steps and the backward Riccati sweep at ``(q, p) [B, M+1, n]``
    (one Newton iteration's left-hand side): ``(r, r_t, residual, S, v, Φ, c, singular)``;
    rows whose sweep broke down get ``S = v = 0`` and an infinite residual."""
    b, m1, n = q.shape
    m, dtype = m1 - 1, q.dtype
    grad, hess = _h_grad_hess(hamiltonian, _midpoints(q, p), n)
    hess = hess.reshape(b, m, 2 * n, 2 * n)
    r = _step_residual(q, p, grad.reshape(b, m, 2 * n), tau)
    g_t, g_tt = _autograd_grad_hess(terminal_cost, q[:, -1])
    r_t = p[:, -1] - g_t
    residual = _max_abs(r, r_t)
    # linearised step: (I − τ/2 𝕁H) δz_{j+1} = (I + τ/2 𝕁H) δz_j − r_j
    # 𝕁H by a block swap (𝕁 = [[0, I], [−I, 0]]), not a [2n, 2n] matmul per node
    jh = torch.cat([hess[..., n:, :], -hess[..., :n, :]], -2) * (0.5 * tau)[None, :, None, None]
    lhs = eye - jh
    sol, info = torch.linalg.solve_ex(lhs, torch.cat([eye + jh, -r[..., None]], -1))
    singular = (info != 0).any(1)  # [B]: a step's linearisation is singular
    phi, c = sol[..., : 2 * n], sol[..., 2 * n]
    # backward Riccati sweep δp_j = S_j δq_j + v_j
    s_mat = torch.empty(b, m + 1, n, n, dtype=dtype)
    v = torch.empty(b, m + 1, n, dtype=dtype)
    s_mat[:, -1] = g_tt
    v[:, -1] = -r_t
    for j in range(m - 1, -1, -1):
        f_qq, f_qp = phi[:, j, :n, :n], phi[:, j, :n, n:]
        f_pq, f_pp = phi[:, j, n:, :n], phi[:, j, n:, n:]
        s_next, v_next = s_mat[:, j + 1], v[:, j + 1]
        mat = f_pp - s_next @ f_qp
        rhs = torch.cat(
            [
                s_next @ f_qq - f_pq,
                ((s_next @ c[:, j, :n, None])[..., 0] + v_next - c[:, j, n:])[..., None],
            ],
            -1,
        )
        sol, info = torch.linalg.solve_ex(mat, rhs)
        singular = singular | (info != 0)  # a conjugate point of the linearisation
        s_mat[:, j], v[:, j] = sol[..., :n], sol[..., n]
    # rows whose sweep broke down (or whose gains overflowed) take no step and are reported
    # as not converged
    singular = singular | ~torch.isfinite(s_mat).all((1, 2, 3)) | ~torch.isfinite(v).all((1, 2))
    s_mat = torch.where(singular[:, None, None, None], torch.zeros_like(s_mat), s_mat)
    v = torch.where(singular[:, None, None], torch.zeros_like(v), v)
    residual = torch.where(singular, torch.full_like(residual, torch.inf), residual)
    return r, r_t, residual, s_mat, v, phi, c, singular


def _forward_pass(s_mat, v, phi, c, singular):
    """The Newton step ``(δq, δp) [B, M+1, n]`` of the linear problem (zero where singular)."""
    b, m1, n, _ = s_mat.shape
    m = m1 - 1
    dq = torch.zeros(b, n, dtype=s_mat.dtype)
    d_q, d_p = [dq], []
    for j in range(m):
        dp = (s_mat[:, j] @ dq[..., None])[..., 0] + v[:, j]
        d_p.append(dp)
        dq = (
            (phi[:, j, :n, :n] @ dq[..., None])[..., 0]
            + (phi[:, j, :n, n:] @ dp[..., None])[..., 0]
            + c[:, j, :n]
        )
        d_q.append(dq)
    d_p.append((s_mat[:, m] @ dq[..., None])[..., 0] + v[:, m])
    step_q = torch.nan_to_num(torch.stack(d_q, 1), nan=0.0, posinf=0.0, neginf=0.0)
    step_p = torch.nan_to_num(torch.stack(d_p, 1), nan=0.0, posinf=0.0, neginf=0.0)
    step_q = torch.where(singular[:, None, None], torch.zeros_like(step_q), step_q)
    step_p = torch.where(singular[:, None, None], torch.zeros_like(step_p), step_p)
    return step_q, step_p


def solve_extremal(
    hamiltonian: Hamiltonian,
    terminal_cost: Callable[[torch.Tensor], torch.Tensor],
    q0: torch.Tensor,
    times: torch.Tensor,
    q_guess: torch.Tensor | None = None,
    p_guess: torch.Tensor | None = None,
    max_iter: int = 12,
    tol: float = 1e-9,
    max_halvings: int = 8,
) -> Extremal:
    """Solve ``q̇ = h_p, ṗ = −h_q, q(0) = q0, p(T) = ∇g(q(T))`` by Newton with a Riccati sweep.

    :param hamiltonian: ``h(q [P, n], p [P, n]) -> [P]``, twice differentiable.
    :param terminal_cost: ``g(q [B, n]) -> [B]``, twice differentiable.
    :param q0: initial states ``[B, n]``.
    :param times: time grid ``[M+1]`` (increasing; ``times[0]`` is the start).
    :param q_guess: initial guess ``[B, M+1, n]`` (default: ``q0`` held constant); its first
        node is replaced by ``q0``.
    :param p_guess: initial guess ``[B, M+1, n]`` (default: zero costate).
    :param max_iter: Newton iterations at most.
    :param tol: convergence threshold on the max-abs residual of every trajectory.
    :param max_halvings: step halvings of the per-trajectory backtracking (a step is
        accepted when it lowers the trajectory's squared residual).
    :return: an :class:`Extremal`. Trajectories that did not converge keep their last
        iterate (``converged`` False); callers decide what to do with them.
    """
    q0 = torch.as_tensor(q0)
    if q0.ndim != 2:
        raise ValueError(f"q0 must have shape [B, n]; received {tuple(q0.shape)}.")
    b, n = q0.shape
    dtype = q0.dtype
    times = torch.as_tensor(times, dtype=dtype)
    if times.ndim != 1 or times.numel() < 2 or not bool((times[1:] > times[:-1]).all()):
        raise ValueError(f"times must be an increasing 1-D grid; received {times.tolist()}.")
    m = times.numel() - 1
    shape = (b, m + 1, n)
    q = q0[:, None].expand(shape).clone() if q_guess is None else q_guess.detach().clone()
    p = torch.zeros(shape, dtype=dtype) if p_guess is None else p_guess.detach().clone()
    if q.shape != shape or p.shape != shape:
        raise ValueError(
            f"guesses must have shape {shape}; received {tuple(q.shape)}, {tuple(p.shape)}."
        )
    q[:, 0] = q0
    tau = times[1:] - times[:-1]
    eye = torch.eye(2 * n, dtype=dtype)

    gain = torch.zeros(b, m + 1, n, n, dtype=dtype)
    residual = torch.full((b,), torch.inf, dtype=dtype)
    iterations = 0
    # the trajectories still iterating: one that converged, whose sweep broke down or whose
    # step found no improvement keeps its iterate, its residual and the gains of its last
    # linearisation (iterating it again would repeat the same computation)
    active = torch.arange(b)
    for it in range(max_iter + 1):
        iterations = it
        qa, pa = q[active], p[active]
        r, r_t, res_a, s_mat, v, phi, c, singular = _linearise(
            hamiltonian, terminal_cost, qa, pa, tau, eye
        )
        gain[active], residual[active] = s_mat, res_a
        going = res_a > tol
        if not bool(going.any()) or it == max_iter:
            break
        step_q, step_p = _forward_pass(s_mat, v, phi, c, singular)
        # per-trajectory backtracking on the squared residual
        merit = r.square().sum((1, 2)) + r_t.square().sum(1)
        merit = torch.where(torch.isfinite(merit), merit, torch.full_like(merit, torch.inf))
        alpha = torch.ones(qa.shape[0], dtype=dtype)
        accepted = ~going
        improved = torch.zeros_like(going)
        new_q, new_p = qa.clone(), pa.clone()
        for _ in range(max_halvings + 1):
            trial_q = qa + alpha[:, None, None] * step_q
            trial_p = pa + alpha[:, None, None] * step_p
            tr, tr_t = _residuals(hamiltonian, terminal_cost, trial_q, trial_p, tau)
            trial_merit = tr.square().sum((1, 2)) + tr_t.square().sum(1)
            ok = ~accepted & torch.isfinite(trial_merit) & (trial_merit < merit)
            new_q[ok], new_p[ok] = trial_q[ok], trial_p[ok]
            accepted, improved = accepted | ok, improved | ok
            if bool(accepted.all()):
                break
            alpha = torch.where(accepted, alpha, 0.5 * alpha)
        if not bool(improved.any()):
            break  # no trajectory can improve: stalled
        q[active[improved]], p[active[improved]] = new_q[improved], new_p[improved]
        active = active[improved]
    return Extremal(q, p, gain, residual, residual <= tol, iterations)
