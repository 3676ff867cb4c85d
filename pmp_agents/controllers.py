"""Acting rules of NeuralPMP: one class per rule, one interface, each owning its rows of
SB3's recurrent ``state``.

* :class:`OpenLoop` (the paper): flow ``(q0, p0 = P_φ(q0))`` under the acting Hamiltonian and
  apply ``u*(q̂_t, p̂_t)``; state rows ``(k, q̂_k, p̂_k)``.
* :class:`SweepFeedback` (ours): at the episode start solve the PMP boundary-value problem
  of the learned ``h`` (Newton + Riccati sweep, :mod:`pmp_agents.sweep`) and every interval
  apply the neighbouring-extremal costate ``p = p̂_k + S_k (q − q̂_k)`` at the observed
  state; state rows ``(k, then q̂_j, p̂_j, S_j for every j < N)``. With
  ``replan_interval = K > 0`` it solves again from the observed state every ``K`` intervals
  (warm-started from the kept plan) and acts on the new plan from there.
* :class:`DirectLQR` (ours): at the episode start minimise the model's cost over the
  controls (L-BFGS on the learned ``f̂``, :mod:`pmp_agents.direct`) and act with the
  time-varying LQR around that plan, ``u = û_k − K_k (q − x̂_k)``; state rows ``(k, then
  x̂_j, û_j, K_j for every j < N)``. Needs the control-affine ``h_θ``.

The first two take ``u*`` at the left end of the interval or (``midpoint=True``) half an
interval along the learned flow. Interface: ``width`` (state columns after ``k``),
``start(q0, k0, deterministic) -> rows [B, width]`` (the plan from ``t_{k0}``) and
``act(rows, k, q) -> u [B, m]``. Acting uses the learned model and the declared problem
only (SPEC §8): never ``f``, ``f_u`` or the true ``u*``. The running cost along a learned
flow is the model's own, ``l̂ = h − p·∂h/∂p`` (the envelope theorem: exact for the true
``h``; for the control-affine ``h`` with the declared ``l₀`` it is the declared ``l`` at
the model's control).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import torch

from pmp_agents.direct import (
    direct_plan,
    dp_bounds,
    dp_plan,
    long_search_plan,
    lower_plan,
    lqr_gains,
    model_problem,
    require_learned_dynamics,
)
from pmp_agents.flows import hamiltonian_flow
from pmp_agents.sweep import Extremal, newton_minimiser, solve_extremal

__all__ = [
    "CONTROLLERS",
    "DirectLQR",
    "OpenLoop",
    "SweepFeedback",
    "make_controller",
    "model_running_cost",
]


def model_running_cost(h, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """The learned model's running cost along its flow, ``l̂ = h − p·∂h/∂p`` ``[B]``."""
    _, h_p = h.gradients(q, p)
    return h(q, p) - (p * h_p).sum(-1)


#: the continuation halves a failed step in λ at most this often ...
_CONTINUATION_HALVINGS = 3
#: ... and runs at most this many times ``continuation_steps`` solves in all
_CONTINUATION_SOLVES = 3


def _rows_where(mask: torch.Tensor, new, old) -> tuple[torch.Tensor, ...]:
    """Per batch row ``mask [B]``: the tensors of ``new`` where True, of ``old`` elsewhere."""
    return tuple(
        torch.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, o) for a, o in zip(new, old)
    )


class _Controller:
    """Shared parts: the grid, the model's control and one interval of the learned flow."""

    def __init__(
        self,
        policy,
        grid: torch.Tensor,
        terminal_cost: Callable[[torch.Tensor], torch.Tensor],
        midpoint: bool,
        flow_kwargs: dict,
        control_nodes: int = 1,
    ) -> None:
        self.policy, self.grid, self.terminal_cost = policy, grid, terminal_cost
        self.midpoint = bool(midpoint)
        self.control_nodes = int(control_nodes)
        self.flow_kwargs = dict(flow_kwargs, substeps=1)
        self.n = policy.state_dim
        self.num_steps = grid.numel() - 1

    def _interval(self, q, p, k: torch.Tensor):
        """``(u [B, m], q̂_{k+1}, p̂_{k+1})`` of the flow of ``(q, p)`` over ``[t_k, t_{k+1}]``.

        ``u`` is held over the interval: ``u*`` at its left end, or (the ``_midpoint``
        modes) the mean of ``u*`` at the midpoints of ``control_nodes`` equal parts of it
        (1: the midpoint alone). The mean is the constant closest to the flow's ``u*(t)``
        and, for a control-affine ``f``, moves the state as the flow does to first order.
        Where ``u*`` switches within an interval (the quadrotor's bang-bang turns), the
        midpoint alone can be far from it: session 10 of ``docs/neural_pmp_generality.md``.
        """
        pol = self.policy
        h = pol.acting_hamiltonian
        u = torch.empty(q.shape[0], pol.action_space.shape[0], dtype=q.dtype)
        q_next, p_next = torch.empty_like(q), torch.empty_like(p)
        s = self.control_nodes if self.midpoint else 1
        with torch.no_grad():
            for kk in torch.unique(k).tolist():
                rows = k == kk
                t0, t1 = float(self.grid[kk]), float(self.grid[kk + 1])
                inner = [t0 + (j + 0.5) / s * (t1 - t0) for j in range(s)]
                times = torch.tensor([t0, *inner, t1], dtype=q.dtype)
                fl = hamiltonian_flow(
                    h, q[rows], p[rows], times, create_graph=False, **self.flow_kwargs
                )
                if self.midpoint:
                    us = [pol.control(fl.q[:, 1 + j], fl.p[:, 1 + j], h) for j in range(s)]
                    u[rows] = us[0] if s == 1 else torch.stack(us).mean(0)
                else:
                    u[rows] = pol.control(fl.q[:, 0], fl.p[:, 0], h)
                q_next[rows], p_next[rows] = fl.q[:, -1], fl.p[:, -1]
        return u, q_next, p_next


class OpenLoop(_Controller):
    """The paper's acting: the open-loop flow of ``(q0, P_φ(q0))``; rows ``(q̂_k, p̂_k)``."""

    @property
    def width(self) -> int:
        return 2 * self.n

    def start(self, q0: torch.Tensor, k0: int, deterministic: bool) -> torch.Tensor:
        p0 = self.policy.initial_costate(q0, deterministic, self.grid, self.flow_kwargs)
        return torch.cat([q0, p0], 1)

    def act(self, rows: torch.Tensor, k: torch.Tensor, q_obs: torch.Tensor):
        """``(u [B, m], rows for k + 1)``."""
        n = self.n
        u, q_next, p_next = self._interval(rows[:, :n], rows[:, n:], k)
        return u, torch.cat([q_next, p_next], 1)


class SweepFeedback(_Controller):
    """Ours: the planned extremal of the learned ``h`` and neighbouring-extremal feedback.

    :param sweep_substeps: implicit-midpoint nodes per control interval of the solve.
    :param sweep_iterations: Newton iterations at most.
    :param continuation_steps: initial states of the continuation where no start converges
        (0: none).
    :param replan_interval: solve again from the observed state at ``t_k`` for every ``k``
        that is a positive multiple of it (:meth:`replan`; 0: never, the plan of the
        episode start is kept).
    """

    def __init__(
        self,
        *args,
        sweep_substeps: int = 1,
        sweep_iterations: int = 12,
        continuation_steps: int = 8,
        replan_interval: int = 0,
        **kw,
    ):
        super().__init__(*args, **kw)
        self.sweep_substeps = int(sweep_substeps)
        self.sweep_iterations = int(sweep_iterations)
        self.continuation_steps = int(continuation_steps)
        self.replan_interval = int(replan_interval)

    @property
    def width(self) -> int:
        return self.num_steps * self._node_width

    @property
    def _node_width(self) -> int:
        """One control time's plan row: ``(q̂ [n], p̂ [n], S [n·n])``."""
        return 2 * self.n + self.n * self.n

    def _pack(self, q_hat, p_hat, gain) -> torch.Tensor:
        """``[B, K, node width]`` rows from ``q̂, p̂ [B, K, n]`` and ``S [B, K, n, n]``."""
        b, k = q_hat.shape[:2]
        return torch.cat([q_hat, p_hat, gain.reshape(b, k, -1)], -1)

    def _unpack(self, plan: torch.Tensor):
        """``(q̂, p̂, S)`` of rows ``[B, K, node width]`` (views)."""
        n = self.n
        b, k = plan.shape[:2]
        return plan[..., :n], plan[..., n : 2 * n], plan[..., 2 * n :].reshape(b, k, n, n)

    def _times(self) -> torch.Tensor:
        s, g = self.sweep_substeps, self.grid
        frac = torch.arange(s, dtype=g.dtype) / s
        inner = g[:-1, None] + (g[1:] - g[:-1])[:, None] * frac[None]
        return torch.cat([inner.reshape(-1), g[-1:]])

    def _predicted_cost(self, h, ex, tau: torch.Tensor) -> torch.Tensor:
        """``Ĵ = Σ τ l̂ + g(q̂_T) [B]`` of a solved extremal (midpoint rule on its grid)."""
        b, n = ex.q.shape[0], ex.q.shape[2]
        with torch.no_grad():
            qm = 0.5 * (ex.q[:, 1:] + ex.q[:, :-1]).reshape(-1, n)
            pm = 0.5 * (ex.p[:, 1:] + ex.p[:, :-1]).reshape(-1, n)
            run = (model_running_cost(h, qm, pm).reshape(b, -1) * tau).sum(1)
            return run + self.terminal_cost(ex.q[:, -1])

    def _continuation(
        self, h, q0: torch.Tensor, times: torch.Tensor, origin=None, path=None
    ) -> Extremal:
        """The extremal from ``q0 [B, n]`` reached by continuation in the initial state:
        solve from ``q_g + λ (q0 − q_g)`` for ``λ = 1/K, 2/K, … 1`` (``q_g`` the ``origin``,
        by default a minimiser of ``g``; ``K = continuation_steps``), each solve
        warm-started by the last converged one, its path shifted to the new start (the
        shift fading to zero at ``T``). ``path``: ``(q, p) [B, M+1, n]``, an extremal from
        ``origin`` on ``times`` to warm-start the first solve (:meth:`replan`'s kept plan).

        Where a solve does not converge, the step in ``λ`` is halved (down to
        ``1/(K·2^_CONTINUATION_HALVINGS)``) and doubled again, up to ``1/K``, after each
        solve that converges; a row gives up at the smallest step or after
        ``_CONTINUATION_SOLVES · K`` solves in all, and keeps its last solve. Rows that
        converge at every ``k/K`` get exactly the fixed schedule's solves (v0.5). On the
        quadrotor (session 10) a fixed schedule of 8 failed at ``λ = 7/8`` and ended at a
        stalled iterate whose gains reached 910; halving converges.
        """
        if path is not None and origin is None:
            raise ValueError("_continuation: a warm-start path needs the origin it starts from.")
        goal = newton_minimiser(self.terminal_cost, q0) if origin is None else origin
        fade = torch.linspace(1.0, 0.0, times.numel(), dtype=q0.dtype)[None, :, None]
        b, k_steps = q0.shape[0], self.continuation_steps
        unit = 2**_CONTINUATION_HALVINGS  # λ in integer units of 1/(K·unit): exact
        full = k_steps * unit
        done = torch.zeros(b, dtype=torch.long)  # λ of the last converged solve, in units
        step = torch.full((b,), unit, dtype=torch.long)
        q_path = q0[:, None].expand(b, times.numel(), -1).clone()
        p_path = torch.zeros_like(q_path)
        solved = torch.zeros(b, dtype=torch.bool)  # a converged path to warm-start from
        if path is not None:
            q_path, p_path = path[0].clone(), path[1].clone()
            solved[:] = True
        out = Extremal(
            q_path.clone(), p_path.clone(), torch.zeros(*q_path.shape, q0.shape[1]).to(q0),
            torch.full((b,), math.inf, dtype=q0.dtype), torch.zeros(b, dtype=torch.bool), 0,
        )  # fmt: skip
        active = torch.ones(b, dtype=torch.bool)
        for _ in range(_CONTINUATION_SOLVES * k_steps):
            rows = torch.nonzero(active)[:, 0]
            if rows.numel() == 0:
                break
            target = torch.minimum(done[rows] + step[rows], torch.tensor(full))
            lam = (target.to(q0.dtype) / full)[:, None]
            start = goal[rows] + lam * (q0[rows] - goal[rows])
            start = torch.where(target[:, None] == full, q0[rows], start)
            warm = solved[rows][:, None, None]
            guess = torch.where(  # the last converged path shifted, or solve_extremal's default
                warm, q_path[rows] + (start - q_path[rows, 0])[:, None] * fade, start[:, None]
            )
            ex = solve_extremal(
                h, self.terminal_cost, start, times, guess.contiguous(),
                torch.where(warm, p_path[rows], 0.0), max_iter=self.sweep_iterations,
            )  # fmt: skip
            ok = ex.converged
            last = ok & (target == full)
            for field in ("q", "p", "gain", "residual", "converged"):
                getattr(out, field)[rows] = getattr(ex, field)
            q_path[rows[ok]], p_path[rows[ok]] = ex.q[ok], ex.p[ok]
            solved[rows[ok]] = True
            done[rows[ok]] = target[ok]
            step[rows[ok]] = torch.minimum(2 * step[rows[ok]], torch.tensor(unit))
            step[rows[~ok]] = step[rows[~ok]] // 2
            active[rows[last]] = False
            active[rows[~ok & (step[rows] == 0)]] = False
        out.converged &= done == full  # converged from q0 itself
        return out

    def plan(self, q0: torch.Tensor, k0: int = 0, deterministic: bool = True):
        """The extremal of the acting ``h`` from ``q0`` at ``t_{k0}`` and its gains.

        Newton with a Riccati sweep from two starts, the zero costate and the flow of
        ``P_φ(q0)``; per state the converged solution with the lowest predicted cost
        ``Ĵ = Σ τ l̂ + g(q̂_T)`` wins. Where neither converges, continuation in the initial
        state from a minimiser of ``g`` (:meth:`_continuation`). Where that does not
        converge either: the last iterate of the start with the smallest residual and the
        gains of its last linearisation (a stalled Newton iterate is still a path from
        ``q0`` with its feedback); where no start has a finite residual, the open-loop flow
        of ``P_φ(q0)`` with zero gain.

        :return: ``(q̂ [B, N−k0, n], p̂ [B, N−k0, n], S [B, N−k0, n, n], Ĵ [B])`` at the
            control times ``t_{k0} … t_{N−1}`` (``Ĵ`` inf where neither a start nor the
            continuation converged).
        """
        pol = self.policy
        h = pol.acting_hamiltonian
        b, n = q0.shape
        s = self.sweep_substeps
        times = self._times()[k0 * s :]
        tau = times[1:] - times[:-1]
        with torch.no_grad():
            p_init = pol.initial_costate(q0, deterministic, self.grid, self.flow_kwargs)
            fl = hamiltonian_flow(h, q0, p_init, times, create_graph=False, **self.flow_kwargs)
        flow_q = torch.nan_to_num(fl.q, nan=0.0).clamp(-1e6, 1e6)
        flow_p = torch.nan_to_num(fl.p, nan=0.0).clamp(-1e6, 1e6)
        best = nearest = None  # lowest converged Ĵ; smallest residual, converged or not
        for guess in ((None, None), (flow_q, flow_p)):
            ex = solve_extremal(
                h, self.terminal_cost, q0, times, *guess, max_iter=self.sweep_iterations
            )
            j = self._predicted_cost(h, ex, tau)
            j = torch.where(ex.converged & torch.isfinite(j), j, torch.full_like(j, math.inf))
            if best is None:
                best, nearest = (ex.q, ex.p, ex.gain, j), (ex.q, ex.p, ex.gain, ex.residual)
            else:
                best = _rows_where(j < best[3], (ex.q, ex.p, ex.gain, j), best)
                nearest = _rows_where(
                    ex.residual < nearest[3], (ex.q, ex.p, ex.gain, ex.residual), nearest
                )
        failed = ~torch.isfinite(best[3])
        if bool(failed.any()) and self.continuation_steps > 0:
            rows = torch.nonzero(failed)[:, 0]
            ex = self._continuation(h, q0[rows], times)
            j = self._predicted_cost(h, ex, tau)
            ok = ex.converged & torch.isfinite(j)
            for full, part in zip(best, (ex.q, ex.p, ex.gain, j)):
                full[rows[ok]] = part[ok]
            failed = ~torch.isfinite(best[3])
        stalled = failed & torch.isfinite(nearest[3])
        q_hat, p_hat, gain, _ = _rows_where(stalled, nearest, best)
        lost = failed & ~stalled
        q_hat, p_hat, gain = _rows_where(
            lost, (flow_q, flow_p, torch.zeros_like(gain)), (q_hat, p_hat, gain)
        )
        j = best[3]
        nodes = torch.arange(self.num_steps - k0) * s
        return q_hat[:, nodes], p_hat[:, nodes], gain[:, nodes], j

    def start(self, q0: torch.Tensor, k0: int, deterministic: bool) -> torch.Tensor:
        rows = torch.zeros(q0.shape[0], self.num_steps, self._node_width, dtype=q0.dtype)
        q_hat, p_hat, gain, _ = self.plan(q0, k0, deterministic)
        rows[:, k0:] = self._pack(q_hat, p_hat, gain)
        return rows.reshape(q0.shape[0], -1)

    def replan(self, rows: torch.Tensor, k0: int, q_obs: torch.Tensor) -> torch.Tensor:
        """The plan rows ``[B, width]`` with their part from ``t_{k0}`` solved again from
        the observed states ``q_obs [B, n]`` (a new copy; the part before ``k0`` is kept).

        Warm start: the kept plan shifted to ``q_obs`` (the shift ``δ = q_obs − q̂_{k0}``
        fading linearly to zero at ``T``) with its neighbouring-extremal costates
        ``p̂_j + S_j δ_j`` (linear between the control times on the sweep's finer grid).
        Where that solve does not converge, two more: continuation in the initial state
        from the kept plan's ``q̂_{k0}`` to ``q_obs`` (:meth:`_continuation` warm-started by
        the kept plan, an extremal from ``q̂_{k0}``: smaller steps along the same family of
        extremals), and :meth:`plan` from ``q_obs`` at ``t_{k0}`` (its two starts and the
        continuation from ``g``'s minimiser, ``P_φ`` taken deterministic). Of those that
        converge the lowest ``Ĵ`` wins; where neither converges the plan is kept. On a model
        refitted to be accurate along ``CartPoleSwingUp-cont``'s swing, v0.9 took
        :meth:`plan`'s alone, the hanging extremal (``Ĵ`` ≈ 20 against the swing-up's
        0.03), and lost 9 of 12 swing-ups (``docs/neural_pmp_generality.md``, session 19).
        On MountainCarLong-cont the extremal of the learned ``h`` leaves the true path
        within tens of intervals (session 15), which the linear feedback alone does not
        correct.
        """
        n, b, s = self.n, q_obs.shape[0], self.sweep_substeps
        steps = self.num_steps - k0
        out = rows.clone()
        plan = out.reshape(b, self.num_steps, self._node_width)
        q_hat, p_hat, gain = self._unpack(plan[:, k0:])
        fade = torch.linspace(1.0, 1.0 / steps, steps, dtype=q_obs.dtype)[None, :, None]
        shift = (q_obs - q_hat[:, 0])[:, None] * fade
        nodes_q = torch.cat([q_hat + shift, q_hat[:, -1:]], 1)  # [B, steps + 1, n]
        nodes_p = p_hat + (gain @ shift[..., None])[..., 0]
        nodes_p = torch.cat([nodes_p, p_hat[:, -1:]], 1)
        frac = (torch.arange(s, dtype=q_obs.dtype) / s)[None, None, :, None]

        def fine(x):  # [B, steps+1, n] -> [B, steps*s+1, n], linear between the nodes
            inner = x[:, :-1, None] + frac * (x[:, 1:, None] - x[:, :-1, None])
            return torch.cat([inner.reshape(x.shape[0], steps * s, n), x[:, -1:]], 1)

        times = self._times()[k0 * s :]
        tau = times[1:] - times[:-1]
        h = self.policy.acting_hamiltonian
        ex = solve_extremal(
            h, self.terminal_cost, q_obs, times, fine(nodes_q), fine(nodes_p),
            max_iter=self.sweep_iterations,
        )  # fmt: skip
        idx = torch.arange(steps) * s
        new = self._pack(ex.q[:, idx], ex.p[:, idx], ex.gain[:, idx])
        ok = ex.converged & torch.isfinite(new).all(-1).all(-1)
        if not bool(ok.all()):
            cold = torch.nonzero(~ok)[:, 0]
            q_c, p_c, g_c, j_c = self.plan(q_obs[cold], k0, True)
            new[cold] = self._pack(q_c, p_c, g_c)
            ok[cold] = torch.isfinite(j_c)
            if self.continuation_steps > 0:
                kept = [fine(torch.cat([x[cold], x[cold, -1:]], 1)) for x in (q_hat, p_hat)]
                ex = self._continuation(h, q_obs[cold], times, q_hat[cold, 0], kept)
                j_cont = self._predicted_cost(h, ex, tau)
                cont = self._pack(ex.q[:, idx], ex.p[:, idx], ex.gain[:, idx])
                take = ex.converged & torch.isfinite(j_cont) & ~(j_c <= j_cont)
                take &= torch.isfinite(cont).all(-1).all(-1)
                new[cold] = torch.where(take[:, None, None], cont, new[cold])
                ok[cold] |= take
        plan[ok, k0:] = new[ok]
        return out

    def act(self, rows: torch.Tensor, k: torch.Tensor, q_obs: torch.Tensor):
        """``(u [B, m], rows)``: the plan is kept, or solved again (:meth:`replan`) for the
        rows whose ``k`` is a positive multiple of ``replan_interval``."""
        b = q_obs.shape[0]
        if self.replan_interval > 0:
            due = (k > 0) & (k % self.replan_interval == 0)
            if bool(due.any()):
                rows = rows.clone()
            for kk in torch.unique(k[due]).tolist():
                sel = due & (k == kk)
                rows[sel] = self.replan(rows[sel], int(kk), q_obs[sel])
        plan = rows.reshape(b, self.num_steps, self._node_width)
        q_k, p_k, s_k = (x[:, 0] for x in self._unpack(plan[torch.arange(b), k][:, None]))
        p_fb = p_k + (s_k @ (q_obs - q_k)[..., None])[..., 0]
        u, _, _ = self._interval(q_obs, p_fb, k)
        return u, rows


class DirectLQR:
    """Direct plan on the learned model and a time-varying LQR around it (``direct_lqr``).

    :param policy: the :class:`~pmp_agents.policies.HamiltonianPolicy` (its acting ``h``
        must be control-affine: :func:`~pmp_agents.direct.model_problem`).
    :param problem: the declared problem (costs, box, grid; never its ``f``).
    :param iterations: L-BFGS iterations of each plan.
    :param polish: iterations of the box-constrained DDP after them, at most.
    :param restarts: starts of each short plan (:func:`~pmp_agents.direct.direct_plan`; 0, only
        with ``dp``: no short plan, the DP start alone).
    :param gauss_newton: how many of the polish's first iterations are Gauss-Newton (Newton
        after them).
    :param search: bang-bang schedules of each plan's search start (0: none).
    :param search_sets: starts of the long search (:func:`~pmp_agents.direct.long_search_plan`,
        each from its own set of ``search`` schedules; 0, or ``search`` 0: none); per state
        the plan with the lower ``Ĵ`` of it and the short plan is kept.
    :param search_iterations: L-BFGS iterations of the long search, before the polish.
    :param dp: one more start from grid dynamic programming on the model
        (:func:`~pmp_agents.direct.dp_plan`, over :func:`~pmp_agents.direct.dp_bounds`); per
        state the plan with the lower ``Ĵ`` is kept. 2-D states and a scalar control only.
    :raises ValueError: for ``dp`` on a problem without a 2-D state and a scalar control.
    """

    def __init__(
        self, policy, problem, iterations: int, polish: int = 0, restarts: int = 1,
        gauss_newton: int = 0, search: int = 0, search_sets: int = 0,
        search_iterations: int = 150, dp: bool = False,
    ) -> None:  # fmt: skip
        require_learned_dynamics(policy.acting_hamiltonian)
        if dp and (problem.state_dim, problem.control_dim) != (2, 1):
            raise ValueError(
                "act_direct_dp plans on a grid of a 2-D state with a scalar control; "
                f"{type(problem).__name__} has state_dim {problem.state_dim} and control_dim "
                f"{problem.control_dim}. To fix, pass act_direct_dp=False (the default) or use "
                "act_direct_search for a global start in higher dimensions."
            )
        if int(restarts) < (0 if dp else 1):
            raise ValueError(
                f"restarts must be >= 1 (>= 0 with dp, the DP start alone); received {restarts!r}."
            )
        self.dp = bool(dp)
        self.policy, self.problem, self.iterations = policy, problem, int(iterations)
        self.polish, self.restarts = int(polish), int(restarts)
        self.gauss_newton, self.search = int(gauss_newton), int(search)
        self.search_sets, self.search_iterations = int(search_sets), int(search_iterations)
        self.n, self.m = problem.state_dim, problem.control_dim
        self.num_steps = problem.num_steps

    @property
    def width(self) -> int:
        return self.num_steps * self._node_width

    @property
    def _node_width(self) -> int:
        return self.n + self.m + self.m * self.n

    def solve(self, q0: torch.Tensor, k0: int = 0):
        """``(x̂ [B, N−k0+1, n], û [B, N−k0, m], Ĵ [B])``: the plan on the learned model from
        ``q0`` at ``t_{k0}`` (the short plan, and the long search and the DP start where
        they are on)."""
        learned = model_problem(self.problem, self.policy.acting_hamiltonian, k0)
        plans = []
        if self.restarts > 0:  # the short plan (0 only with the DP start)
            plans.append(direct_plan(
                learned, q0, self.iterations, self.polish, self.restarts, self.gauss_newton,
                self.search,
            ))  # fmt: skip
        if self.search > 0 and self.search_sets > 0:
            plans.append(long_search_plan(
                learned, q0, self.search, self.search_sets, self.search_iterations,
                self.polish, self.gauss_newton,
            ))  # fmt: skip
        if self.dp:
            bounds = dp_bounds(self.policy.acting_hamiltonian)
            plans.append(
                dp_plan(learned, q0, bounds, self.iterations, self.polish, self.gauss_newton)
            )
        return functools.reduce(lower_plan, plans)

    def plan(self, q0: torch.Tensor, k0: int = 0):
        """``(x̂ [B, N−k0+1, n], û [B, N−k0, m], K [B, N−k0, m, n], Ĵ [B])`` from ``q0`` at
        ``t_{k0}`` (:meth:`solve`, then the LQR gains around it)."""
        states, controls, cost = self.solve(q0, k0)
        learned = model_problem(self.problem, self.policy.acting_hamiltonian, k0)
        return states, controls, lqr_gains(learned, states, controls), cost

    def start(self, q0: torch.Tensor, k0: int, deterministic: bool) -> torch.Tensor:
        states, controls, gains, _ = self.plan(q0, k0)
        b = q0.shape[0]
        nodes = torch.zeros(b, self.num_steps, self._node_width, dtype=torch.float64)
        nodes[:, k0:] = torch.cat(
            [states[:, :-1], controls, gains.reshape(b, -1, self.m * self.n)], -1
        )
        return nodes.reshape(b, -1)

    def act(self, rows: torch.Tensor, k: torch.Tensor, q_obs: torch.Tensor):
        """``(u [B, m], rows)``: ``clip(û_k − K_k (q − x̂_k))``; the plan is kept."""
        b, n, m = q_obs.shape[0], self.n, self.m
        node = rows.reshape(b, self.num_steps, self._node_width)[torch.arange(b), k]
        x_k, u_k = node[:, :n], node[:, n : n + m]
        gain = node[:, n + m :].reshape(b, m, n)
        u = u_k - (gain @ (q_obs - x_k)[..., None])[..., 0]
        return self.problem.clip_control(u), rows


#: control-mode family -> controller class
CONTROLLERS = {"open_loop": OpenLoop, "sweep_feedback": SweepFeedback, "direct_lqr": DirectLQR}


def make_controller(
    mode: str, policy, grid, terminal_cost, flow_kwargs, cfg, substeps: int, problem=None
):
    """The controller of a :data:`~pmp_agents.config.CONTROL_MODES` name (``direct_lqr``
    needs the declared ``problem``)."""
    if mode == "direct_lqr":
        return DirectLQR(
            policy, problem, cfg.act_direct_iterations, cfg.act_direct_polish,
            cfg.direct_restarts(), cfg.act_direct_gauss_newton, cfg.act_direct_search,
            cfg.act_direct_search_sets, cfg.act_direct_search_iterations, cfg.act_direct_dp,
        )  # fmt: skip
    midpoint = mode.endswith("_midpoint")
    family = mode[: -len("_midpoint")] if midpoint else mode
    if family == "sweep_feedback":
        return SweepFeedback(
            policy, grid, terminal_cost, midpoint, flow_kwargs, cfg.act_control_nodes,
            sweep_substeps=cfg.act_sweep_substeps or substeps,
            sweep_iterations=cfg.act_sweep_iterations,
            continuation_steps=cfg.act_continuation_steps,
            replan_interval=cfg.replan_interval(grid.numel() - 1),
        )  # fmt: skip
    return OpenLoop(policy, grid, terminal_cost, midpoint, flow_kwargs, cfg.act_control_nodes)
