"""The oracle: direct trajectory optimisation of the piecewise-constant controls.

For every initial state ``q0_b`` the oracle minimises the true finite-horizon cost

    J_b(u) = Σ_k ∫_{t_k}^{t_{k+1}} l(q, u_k) dt + g(q(T)),   u_k ∈ [low, high],

over the controls ``u [N, m]`` held constant on the env's own grid, with the env's own
integrator (so the controls replayed with ``env.step`` give the same cost to round-off):
``J`` and ``∇_u J`` by the discrete adjoint of :mod:`pmp_agents.envs.adjoint` where it
applies, else by autograd through :func:`pmp_agents.envs.rollout`. All ``B`` states (and
all restarts) are optimised at once: they are independent problems, so the batch carries
one L-BFGS memory, one line search and one convergence test *per problem*.

Box constraint: the controls are parameterised as ``u = c + h·sin(z)`` (``c``, ``h`` the
centre and half-width of the box), which covers the box exactly, keeps every iterate
feasible and — unlike clipping — never has a zero gradient inside the box; a control on
the bound is a stationary point in ``z``, as it should be at a constrained optimum.
Convergence is reported in ``u``: the projected gradient ``u − clip(u − ∇_u J)`` (the KKT
residual of the box-constrained problem) per state.

Newton polish: the sine map is flat on the bounds, so where optimal controls sit on them
(the swing-ups, the quadrotor) L-BFGS creeps and stops short of its tolerance. Every
restart still above it is then polished by box-constrained Newton steps (control-limited
DDP on the same integrator, :func:`pmp_agents.envs.ilqr.polish`), which fix clamped
controls on their bounds exactly; ``J`` never rises, and most states end at KKT < 1e-7.

Restarts: several initial control sequences can be optimised (zero, constant, bang-bang
schedules, rolled-out feedbacks, seeded random ones, and for 2-D problems a grid
dynamic-programming solution, :func:`grid_dp_controls`); the best per state is kept, and
a state keeps zero control (the box centre) if that is cheaper than every restart, so the
oracle is never worse than zero control. :data:`ORACLE_SETTINGS` gives the per-problem
defaults and how they were tuned.

Example::

    from pmp_agents.envs import get_problem
    from pmp_agents.baselines.oracle import solve_oracle
    problem = get_problem("Pendulum-cont")
    q0 = problem.sample_initial_states(2000, "test", np.random.default_rng(0))
    result = solve_oracle(problem, q0, verbose=True)   # mean J 1.6057, ~3 s on one core
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from pmp_agents.envs import ControlProblem, Rollout, adjoint, ilqr, rollout

__all__ = [
    "ORACLE_SETTINGS",
    "OracleResult",
    "grid_dp_controls",
    "initial_controls",
    "solve_oracle",
]


@dataclass
class OracleResult:
    """Output of :func:`solve_oracle`.

    :ivar controls: best controls per state ``[B, N, m]`` (float64, inside the box).
    :ivar total_cost: their cost ``J`` ``[B]`` (float64), equal to ``rollout.total_cost``.
    :ivar rollout: the :class:`~pmp_agents.envs.Rollout` of ``controls`` (no graph).
    :ivar report: convergence report: ``iterations``, ``wall_s``, ``restarts`` (names of the
        initial guesses), ``restart_mean_costs [R]``, and per state (numpy arrays):
        ``restart_costs [R, B]`` final cost per restart and state,
        ``best_restart [B]``, ``zero_control_kept`` (states where holding the box centre
        beat every restart, so it was kept: the oracle is never worse than zero control),
        ``projected_grad_norm [B]`` (∞-norm of the KKT residual of the
        kept solution), ``converged [B]`` (that residual < ``max(gtol, 1e-5)``),
        ``n_converged``, ``mean_cost``, ``objective_evaluations``, ``polished`` (rows the
        Newton polish ran on), ``lbfgs_mean_cost`` (the best restart's mean ``J`` before
        the polish) and the settings used.
    """

    controls: torch.Tensor
    total_cost: torch.Tensor
    rollout: Rollout
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def mean_cost(self) -> float:
        """Mean ``J`` over the states."""
        return float(self.total_cost.mean())


#: Per-problem defaults, keyed by problem class name. ``inits`` are names understood by
#: :func:`initial_controls` (one restart each). How they were tuned (1 CPU thread, 2000 test
#: states at T=1, dt=0.05; 200 at MountainCar T=200, dt=1, substeps=2; see
#: notes/baselines_findings.md for the numbers):
#:
#: - Pendulum: from u=0 L-BFGS finds the 1.606 extremal for every test state (J 1.605719,
#:   all 2000 converged, ~3 s); restarts from u=±1.8 or random controls ended in the
#:   wrong-way extremals (mean 7.0-14.4, random 1.68) and never improved a single state.
#: - CartPole: near-linear, effectively convex around the upright: one restart from u=0.
#: - MountainCar T=1: nothing is reachable (J ≈ zero control); one restart.
#: - MountainCar T=200 (any horizon > 10): non-convex (the car must pump, and states near the
#:   hill top with v > 0 go over it into the next valley). L-BFGS from u=0, bang-bang
#:   "back-then-forward" schedules, the rolled-out u = sign(v) or an energy-regulation +
#:   LQR-capture feedback all stalled far away (mean J 175-722 after 225 iterations). What
#:   works: grid dynamic programming ("dp", :func:`grid_dp_controls`, 161x61 cells over
#:   ``dp_bounds``, 11 control levels, ~16 s) gives J 61.75 (SPEC §6 optimum 56.45), and
#:   L-BFGS polishes it to 59.09 / 58.67 / 58.5-58.7 after 50 / 75 / 100 iterations
#:   (+3.7-4.0%; 150-170 s on a loaded machine: one fwd+bwd of 200 steps x 2 substeps costs
#:   0.9 s for 200 states).
#: - LQR-uneven: convex quadratic; one restart.
#: - "default" (a user's problem): u=0, the "lqr" guess (exact on linear-quadratic problems:
#:   it equals the Riccati optimum on LQR-n4 and LQR-uneven to 1e-4, tests/test_oracle.py)
#:   and two random starts. Adding "lqr" left DoubleIntegrator-cont and the README's
#:   DampedOscillator at the same mean J on 200 states to 10 digits.
#: - LQR-n (issue 12; 32 test states): convex quadratic; one restart from u=0 reaches the
#:   exact zero-order-hold Riccati optimum (``problem.riccati_optimum``) within the env's
#:   RK4 error: max relative gap 1.4e-7 / 2.1e-6 / 4.0e-8 / 6.0e-7 / 5.5e-7 / 4.4e-7 for
#:   n = 2 / 4 / 8 / 16 / 32 / 64, all states KKT < 4.2e-7, 73-170 iterations, 4-17 CPU s.
#: - CartPoleSwingUp (T=4, 80 steps): non-convex (swing direction, number of pumps). L-BFGS
#:   from u=0 already leaves the hanging basin: u=0 / random / const+ restarts all ended at
#:   J 0.02-0.3 per state on 16 test states (zero control 20.1), but they converge slowly
#:   (KKT 1e-1-1 after 150 iterations: many controls sit on the bounds, where u = c + h·sin z
#:   is flat) and disagree per state by ~0.03. With the default ["zero", "bang-search"],
#:   150 iterations: J 0.061 (restarts 0.070 / 0.145; final g 0.0017), KKT median 0.086,
#:   max 1.7 (none converged to 1e-5): a swing-up, not a certified optimum; 134 CPU s.
#:   Session 22 (32 test states, rng 12345): that J 0.0511 was far from optimal. The same
#:   two restarts give J 0.0274 after 600 iterations and 0.0226 after 1500 (lower on all 32
#:   states each time; KKT median 0.019 / 0.0036, max 0.07 / 0.83, 1 of 32 converged; 956 s
#:   with the adjoint beside two jobs). A trained direct_lqr model had beaten the 150-iteration
#:   J on 20 of 32 states. 1500 iterations was the default in session 22.
#:   Session 23: L-BFGS in z is flat where controls sit on the bounds; the Newton polish
#:   (box-constrained DDP, :func:`pmp_agents.envs.ilqr.polish`) fixes them there. Same
#:   states, polish at most 60 iterations: 150 + polish J 0.02123 (210 s), 300 + polish
#:   0.02101 (245 s, KKT < 1e-5 on 28 of 32, median 1.7e-8), 1500 + polish 0.02088 (31 of
#:   32), 1500 alone 0.02257 (956 s). The default, 300 + polish (at most 100): J 0.02076,
#:   31 of 32 converged, 329 s, the lowest J on every state of all these runs. The
#:   restarts still end in different basins on a few states (150 vs 300 iterations: 2 of 32
#:   differ, by up to 21 %), so J* remains an upper bound, now a KKT point on most states.
#:   Session 24 (the first 200 test states of rng 0): those KKT points are local. Trained
#:   direct_lqr models beat ["zero", "bang-search"] (J 0.021451, 208 s) on 22-29 states,
#:   by up to 3.5x. Random restarts end lower than either (0.02115 each, zero 0.02266,
#:   bang-search 0.03519): with 2 of them J 0.020152 (188 s), with 4 J 0.019961 (252 s,
#:   all 200 converged, within 0.5 % of the best known per state, the minimum over all
#:   these runs and five models). Default now zero, bang-search and 4 random.
#:   On the 32 states above the same default gives J 0.019982 (98 s; the 0.02076 was 3.9 % high).
#:   Session 27 (the first 64 test states of rng 0): a state's J* depends on its batch (the
#:   random restarts are drawn for the batch). That default gives 0.019844 on the 64 alone
#:   (181 s), 0.019810 with seed 1, and 0.019981 as the first 64 of the 200-state run; the
#:   lowest per state over five such runs is 0.019763, every run at KKT points. 10 L-BFGS
#:   iterations and 120 polish steps give the same J as 300 + 100 (to 1e-11 per state, 51
#:   s), and with 12 random restarts J 0.019763 (101 s; within 2.5e-5 of that lowest on
#:   every state; on the 64 validation states of rng 777 0.0197535, the lowest of two runs).
#:   Default now zero, bang-search and 12 random, 10 iterations and the polish at most 120.
#: - Acrobot (T=5, 100 steps, |τ| ≤ 5): L-BFGS from u=0, random or const+ stalled at mean
#:   J ≈ 9.7 after 75 iterations (8 states, zero control 20.0); "pump-feedback"
#:   (u = 4.5·sign(θ̇2)) only spins link 2 (tip never above 0.14, J ≥ 204). "bang-search"
#:   (best of 2048 random 20-piece bang-bang schedules, J 2.5) is the basin L-BFGS needs.
#:   Default two "bang-search" draws, 150 iterations, 16 states: J 0.549 (restarts 0.580 /
#:   0.705, per-state spread median 25%; final g 0.043), KKT median 0.011, max 0.39 (none
#:   converged to 1e-5); 273 CPU s. Session 23 (32 test states, rng 12345): 1500
#:   iterations give J 0.45295 (13 of 32 converged, 1985 s); 150 iterations and the Newton
#:   polish (53 iterations) give 0.45294, every state within 1e-4 of it and **all 32 at KKT
#:   < 1e-7** (364 s beside two jobs). L-BFGS alone at 150 iterations had given 0.524 on
#:   these states (session 21), 16 % above. Session 34 (the first 32 test-split states of
#:   rng 0 / 777): every one of these is a KKT point, but the two draws disagree with more:
#:   8 / 16 / 32 "bang-search" starts give J 0.40506 / 0.40009 / 0.39548 on rng 0 (two:
#:   0.45777) and 8 / 16 give 0.39589 / 0.38841 on rng 777 (two: 0.45252), all 32 states
#:   at KKT points each time (228 / 306 / 467 s and 249 / 316 s, one to three jobs). Default
#:   now 16 starts; the reference is still an upper bound (32 are 1.2 % lower on rng 0).
#: - Quadrotor2D (T=3, 60 steps): from u=0 (hover thrust), 200 iterations, 16 states:
#:   J 0.763 (zero control 2508; final g 0.014), KKT median 0.67, max 3.7 (none converged:
#:   aggressive manoeuvres put thrusts on the bounds), 182 CPU s. A random restart (8
#:   states) ended at mean J 80 vs 0.435 from u=0 and never won a state. That one restart
#:   was wrong on 200 states (rng 12345): mean J 2.79, with about 10 states at J 26-36,
#:   local minima far from a trained NeuralPMP's J 0.3-1.7 there. Since v0.6 a second
#:   restart, "lqr" (the hover LQR's controls, :func:`_lqr_controls`), wins 199 of the
#:   200 states: mean J 0.591 (median 0.544), 432 s wall. KKT residuals still do not reach
#:   1e-5; the evidence is agreement with a third start: L-BFGS from a NeuralPMP model's
#:   own closed-loop controls ends at most 0.4 % below it on the 49 states where that model
#:   had beaten the u=0 oracle. Session 23 (the first 64 of the 2000 test states, rng 0):
#:   the Newton polish brings every state to KKT < 1e-7, 200 iterations + polish giving J
#:   0.62277 (L-BFGS alone 0.62744, -0.74 %) in 322 s, and 50 + polish (70 Newton
#:   iterations) the same J per state to 3e-5 in 108 s. Default now 50 iterations.
ORACLE_SETTINGS: dict[str, dict[str, Any]] = {
    "PendulumProblem": {"inits": ["zero"], "max_iters": 200},
    "CartPoleProblem": {"inits": ["zero"], "max_iters": 300},
    "MountainCarProblem": {"inits": ["zero"], "max_iters": 100},
    "MountainCarProblem@long": {
        "inits": ["dp"],
        "max_iters": 100,
        "dp_bounds": [[-1.7, 2.7], [-0.09, 0.09]],
    },
    "LQRUnevenProblem": {"inits": ["zero"], "max_iters": 100},
    "LQRNProblem": {"inits": ["zero"], "max_iters": 200},
    "CartPoleSwingUpProblem": {
        "inits": ["zero", "bang-search"] + ["random"] * 12,
        "max_iters": 10,
        "polish_iters": 120,
    },
    "AcrobotProblem": {"inits": ["bang-search"] * 16, "max_iters": 150},
    "Quadrotor2DProblem": {"inits": ["zero", "lqr"], "max_iters": 50},
    "default": {"inits": ["zero", "lqr", "random", "random"], "max_iters": 300},
}

#: the L-BFGS settings shared by all problems
LBFGS_HISTORY = 10
ARMIJO_C1 = 1e-4
MAX_BACKTRACKS = 6
#: largest change of any z (radians) in one L-BFGS step
MAX_STEP_Z = 1.0
#: a state stops after this many consecutive iterations without progress
STALL_ITERS = 6
#: iterations of the polish after L-BFGS, at most: rows whose KKT residual is above
#: gtol, each stopping at its own convergence (53 and 70 were needed on the acrobot and the
#: quadrotor, session 23)
POLISH_ITERS = 100
#: ``report['converged']`` flags states whose KKT residual is below this (or gtol if larger)
CONVERGED_KKT = 1e-5


def _settings_for(problem: ControlProblem) -> dict[str, Any]:
    """The :data:`ORACLE_SETTINGS` entry of the first class in the problem's MRO that has
    one (so ``LQRn8Problem`` uses ``LQRNProblem``'s and ``MountainCarLongProblem``
    MountainCar's), with MountainCar's long-horizon entry for any horizon > 10."""
    name = next(
        (c.__name__ for c in type(problem).__mro__ if c.__name__ in ORACLE_SETTINGS), "default"
    )
    if name == "MountainCarProblem" and problem.horizon > 10.0:
        name = "MountainCarProblem@long"
    return dict(ORACLE_SETTINGS[name])


def _box(problem: ControlProblem) -> tuple[torch.Tensor, torch.Tensor]:
    low = torch.as_tensor(problem._low_np, dtype=torch.float64)
    high = torch.as_tensor(problem._high_np, dtype=torch.float64)
    if not (torch.all(torch.isfinite(low)) and torch.all(torch.isfinite(high))):
        raise ValueError(
            f"the oracle needs a bounded control box; {type(problem).__name__} has "
            f"low={low.tolist()}, high={high.tolist()}."
        )
    return low, high


def initial_controls(
    problem: ControlProblem, q0: torch.Tensor, name: str, rng: np.random.Generator
) -> torch.Tensor:
    """One initial guess ``[B, N, m]`` (float64, strictly inside the box) named ``name``.

    ``"zero"``: the box centre; ``"const+"``/``"const-"``: 0.9 of the way to the upper/lower
    bound; ``"random"``: uniform in the inner 90% of the box (from ``rng``);
    ``"switch-<f>"``: bang-bang 0.9·low for the first fraction ``f`` of the steps, then
    0.9·high (a back-then-forward pumping schedule); ``"pump-feedback"``: the controls of the
    feedback ``u = 0.9·sign(v)`` (``v = q[:, -1]``, ``+`` at rest) rolled out from ``q0``;
    ``"lqr"``: the controls of the finite-horizon LQR feedback of the problem linearised at
    a minimiser of the costs (:func:`_lqr_controls`), rolled out from ``q0``.
    """
    low, high = _box(problem)
    centre, half = 0.5 * (low + high), 0.5 * (high - low)
    b, n_steps, m = q0.shape[0], problem.num_steps, problem.control_dim
    shape = (b, n_steps, m)
    if name == "zero":
        return centre.expand(shape).clone()
    if name in ("const+", "const-"):
        sign = 1.0 if name == "const+" else -1.0
        return (centre + sign * 0.9 * half).expand(shape).clone()
    if name == "random":
        x = torch.as_tensor(rng.uniform(-0.9, 0.9, size=shape), dtype=torch.float64)
        return centre + half * x
    if name.startswith("switch-"):
        frac = float(name.split("-", 1)[1])
        k_switch = int(round(frac * n_steps))
        u = (centre + 0.9 * half).expand(shape).clone()
        u[:, :k_switch] = centre - 0.9 * half
        return u
    if name == "pump-feedback":

        def feedback(q: torch.Tensor, k: int, t: float) -> torch.Tensor:
            s = torch.where(q[:, -1:] >= 0, 1.0, -1.0).to(q.dtype)
            return (centre + 0.9 * half * s).expand(q.shape[0], m)

        with torch.no_grad():
            return rollout(problem, q0, policy=feedback, compute_eval=False).controls.clone()
    if name.startswith("bang-search"):
        segments = int(name.split("-", 2)[2]) if name.count("-") == 2 else 20
        return _bang_bang_search(problem, q0, segments, rng)
    if name == "energy-capture":
        return _mountaincar_energy_capture(problem, q0)
    if name == "lqr":
        return _lqr_controls(problem, q0)
    if name == "dp":
        bounds = _settings_for(problem).get("dp_bounds")
        if bounds is None:
            raise ValueError(
                f"the 'dp' initial guess needs grid bounds for {type(problem).__name__}; "
                "add 'dp_bounds': [[x_lo, x_hi], [v_lo, v_hi]] to its ORACLE_SETTINGS entry."
            )
        return grid_dp_controls(problem, q0, bounds)
    raise ValueError(
        f"unknown initial guess {name!r}; valid: 'zero', 'const+', 'const-', 'random', "
        "'switch-<fraction>', 'pump-feedback', 'bang-search' or 'bang-search-<segments>', "
        "'energy-capture' (MountainCar only), 'lqr', 'dp' (problems with a 2-D state, scalar "
        "control and dp_bounds in ORACLE_SETTINGS)."
    )


def _lqr_controls(problem: ControlProblem, q0: torch.Tensor) -> torch.Tensor:
    """The controls ``[B, N, m]`` of a finite-horizon LQR feedback rolled out from ``q0``.

    Per state: ``q_g`` a minimiser of ``l(·, u_c) + g`` near ``q0`` (damped Newton; ``u_c``
    the box centre), the dynamics linearised at ``(q_g, u_c)`` and held over each
    interval (``A_d, B_d`` by the matrix exponential), the quadratic expansion of ``l`` there
    (``Δt`` times its Hessian in ``(q, u)``) and of ``g`` at ``q_g``; the discrete Riccati
    recursion gives ``u_k = u_c − K_k (q − q_g)``, clipped to the inner 90 % of the box.
    The standard initial guess of trajectory optimisation toward an equilibrium (e.g. a
    hover); it uses ``f`` and its derivatives, as the oracle does.
    """
    from pmp_agents.nets import _autograd_grad_hess
    from pmp_agents.sweep import newton_minimiser

    low, high = _box(problem)
    centre, half = 0.5 * (low + high), 0.5 * (high - low)
    b, n, m = q0.shape[0], problem.state_dim, problem.control_dim
    u_c = centre.expand(b, m).clone()
    q_g = newton_minimiser(lambda q: problem.running_cost(q, u_c) + problem.terminal_cost(q), q0)
    with torch.enable_grad():
        z = torch.cat([q_g, u_c], 1).requires_grad_(True)
        f = problem.dynamics(z[:, :n], z[:, n:])
        rows = []
        for i in range(n):  # a component that does not depend on (q, u) has a zero row
            grad = None
            if f[:, i].requires_grad:
                (grad,) = torch.autograd.grad(
                    f[:, i].sum(), z, retain_graph=True, allow_unused=True
                )
            rows.append(torch.zeros_like(z) if grad is None else grad)
        jac = torch.stack(rows, 1)  # [B, n, n + m]
    _, l_hess = _autograd_grad_hess(lambda x: problem.running_cost(x[:, :n], x[:, n:]), z)
    _, g_hess = _autograd_grad_hess(problem.terminal_cost, q_g)
    aug = torch.zeros(b, n + m, n + m, dtype=torch.float64)
    aug[:, :n] = jac.detach()
    steps = torch.as_tensor(problem.step_durations, dtype=torch.float64)
    eye_m = torch.eye(m, dtype=torch.float64)
    p_mat, gains = 0.5 * (g_hess + g_hess.transpose(1, 2)), []
    for dt in reversed(steps.tolist()):
        phi = torch.linalg.matrix_exp(aug * dt)
        a_d, b_d = phi[:, :n, :n], phi[:, :n, n:]
        q_k, n_k, r_k = (dt * l_hess[:, :n, :n], dt * l_hess[:, :n, n:], dt * l_hess[:, n:, n:])
        s_mat = r_k + b_d.transpose(1, 2) @ p_mat @ b_d
        s_mat = (
            s_mat
            + 1e-9 * (1.0 + s_mat.diagonal(dim1=1, dim2=2).abs().amax(1))[:, None, None] * eye_m
        )
        k_mat = torch.linalg.solve(s_mat, b_d.transpose(1, 2) @ p_mat @ a_d + n_k.transpose(1, 2))
        p_mat = (
            q_k
            + a_d.transpose(1, 2) @ p_mat @ a_d
            - (a_d.transpose(1, 2) @ p_mat @ b_d + n_k) @ k_mat
        )
        p_mat = 0.5 * (p_mat + p_mat.transpose(1, 2))
        gains.append(torch.nan_to_num(k_mat, nan=0.0, posinf=0.0, neginf=0.0))
    gains.reverse()

    def feedback(q: torch.Tensor, k: int, t: float) -> torch.Tensor:
        u = centre - (gains[k] @ (q - q_g)[..., None])[..., 0]
        u = torch.where(torch.isfinite(u), u, centre.expand_as(u))
        return torch.minimum(torch.maximum(u, centre - 0.9 * half), centre + 0.9 * half)

    with torch.no_grad():
        return rollout(problem, q0, policy=feedback, compute_eval=False).controls.clone()


#: random bang-bang schedules tried per state by the ``"bang-search"`` initial guess
BANG_SEARCH_SAMPLES = 2048


def _bang_bang_search(
    problem: ControlProblem,
    q0: torch.Tensor,
    segments: int,
    rng: np.random.Generator,
    samples: int = BANG_SEARCH_SAMPLES,
    shared: bool = False,
) -> torch.Tensor:
    """The best of ``samples`` random bang-bang schedules per state.

    The horizon is cut into ``segments`` equal pieces (by control index); on each piece
    every control component is ``0.9·low`` or ``0.9·high`` of the box (relative to its
    centre), drawn at random from ``rng`` (with ``shared``, one set of ``samples`` schedules
    for all states, so a state's guess does not depend on the batch it comes in). All
    schedules of all states are rolled out as one batch without gradients (cheap: the batch
    size barely changes the cost of a rollout), and the cheapest ``J`` per state is kept. A
    global, if coarse, guess for swing-ups, where L-BFGS from zero control stalls in the
    hanging basin.
    """
    if segments < 1:
        raise ValueError(f"'bang-search-<segments>' needs segments >= 1; received {segments}.")
    low, high = _box(problem)
    centre, half = 0.5 * (low + high), 0.5 * (high - low)
    b, n_steps, m = q0.shape[0], problem.num_steps, problem.control_dim
    k = int(samples)
    signs = torch.as_tensor(rng.choice([-1.0, 1.0], size=(1 if shared else b, k, segments, m)))
    piece = torch.div(torch.arange(n_steps) * segments, n_steps, rounding_mode="floor")
    u = (centre + 0.9 * half * signs[:, :, piece]).expand(b, k, n_steps, m)  # [B, K, N, m]
    best = []
    chunk = max(1, 16384 // k)  # states per rollout: bounds the memory of the stored states
    with torch.no_grad():
        for i in range(0, b, chunk):
            q = q0[i : i + chunk].repeat_interleave(k, 0)
            cost = rollout(problem, q, controls=u[i : i + chunk].reshape(-1, n_steps, m))
            best.append(cost.total_cost.reshape(-1, k).argmin(1))
    return u[torch.arange(b), torch.cat(best)].clone()


def grid_dp_controls(
    problem: ControlProblem,
    q0: torch.Tensor,
    bounds: Sequence[Sequence[float]],
    cells: Sequence[int] = (161, 61),
    levels: int = 11,
) -> torch.Tensor:
    """Controls from backward dynamic programming on a state grid (2-D state, scalar control).

    ``V_N = g`` on a ``cells[0] × cells[1]`` grid over ``bounds`` (``[[lo, hi], [lo, hi]]``), then
    ``V_k(q) = min_u [∫l + V_{k+1}(q_next)]`` over ``levels`` controls evenly spaced in the
    inner 98% of the box, with ``q_next`` from the env's own integrator and ``V_{k+1}``
    interpolated bilinearly (clamped to the grid). The greedy controls of those value
    functions are then rolled out from ``q0`` in the exact dynamics. A global, if coarse,
    solution: it picks the right basin (e.g. how many swings MountainCar needs) for L-BFGS.
    """
    if problem.state_dim != 2 or problem.control_dim != 1:
        raise ValueError(
            f"grid DP needs state_dim 2 and control_dim 1; {type(problem).__name__} has "
            f"{problem.state_dim} and {problem.control_dim}."
        )
    low, high = _box(problem)
    centre, half = 0.5 * (low + high), 0.5 * (high - low)
    u_levels = centre + half * torch.linspace(-0.98, 0.98, levels, dtype=torch.float64)
    (x_lo, x_hi), (v_lo, v_hi) = bounds
    nx, nv = int(cells[0]), int(cells[1])
    xs = torch.linspace(float(x_lo), float(x_hi), nx, dtype=torch.float64)
    vs = torch.linspace(float(v_lo), float(v_hi), nv, dtype=torch.float64)
    grid = torch.cartesian_prod(xs, vs)  # [cells², 2], row-major in (x, v)
    durations = problem.step_durations

    def interp(values: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        fx = ((q[:, 0] - xs[0]) / (xs[1] - xs[0])).clamp(0, nx - 1 - 1e-9)
        fv = ((q[:, 1] - vs[0]) / (vs[1] - vs[0])).clamp(0, nv - 1 - 1e-9)
        ix, iv = fx.floor().long(), fv.floor().long()
        ax, av = fx - ix, fv - iv
        table = values.reshape(nx, nv)
        v00, v01 = table[ix, iv], table[ix, iv + 1]
        v10, v11 = table[ix + 1, iv], table[ix + 1, iv + 1]
        return (1 - ax) * ((1 - av) * v00 + av * v01) + ax * ((1 - av) * v10 + av * v11)

    def step_all(q: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        qq = q.repeat_interleave(levels, 0)
        uu = u_levels.repeat(q.shape[0])[:, None]
        q_next, cost = problem.integrate_interval(qq, uu, float(durations[k]))
        return q_next, cost

    with torch.no_grad():
        values = [torch.empty(0)] * (problem.num_steps + 1)
        values[-1] = problem.terminal_cost(grid)
        for k in range(problem.num_steps - 1, -1, -1):
            q_next, cost = step_all(grid, k)
            total = (cost + interp(values[k + 1], q_next)).reshape(-1, levels)
            values[k] = total.min(1).values

        def greedy(q: torch.Tensor, k: int, t: float) -> torch.Tensor:
            q_next, cost = step_all(q, k)
            total = (cost + interp(values[k + 1], q_next)).reshape(-1, levels)
            return u_levels[total.argmin(1)][:, None].to(q.dtype)

        return rollout(problem, q0, policy=greedy, compute_eval=False).controls.clone()


def _mountaincar_energy_capture(problem: ControlProblem, q0: torch.Tensor) -> torch.Tensor:
    """Controls of a hand-made MountainCar feedback, rolled out from ``q0``: bang-bang energy
    regulation towards the energy of the target ``x = 0.45, v = 0`` (pump while below it,
    brake while above), and an LQR of the linearisation at the target once near it (within
    0.2 in ``x`` and 0.06 in ``v``). Alone it scores J ≈ 175 on the T=200 test states (zero
    control 3862); it puts L-BFGS in the basin of the pumping solutions."""
    from pmp_agents.envs import MountainCarProblem

    if not isinstance(problem, MountainCarProblem):
        raise ValueError(
            f"the 'energy-capture' initial guess is for MountainCarProblem; received "
            f"{type(problem).__name__}."
        )
    x_goal, power, gravity = 0.45, 0.0015, 0.0025
    u_eq = gravity / power * math.cos(3 * x_goal)  # holds the car at the goal
    e_goal = gravity / 3 * math.sin(3 * x_goal)  # energy v²/2 + (g/3) sin 3x at the goal
    # LQR gain of (δx, δv)' = [[0, 1], [3 g sin 3x*, 0]] (δx, δv) + [0, power] δu for the
    # weights Q = 2 I, R = 0.2 (twice the running cost): solved once, values below.
    k_x, k_v = 10.69247109, 119.44299106

    def feedback(q: torch.Tensor, k: int, t: float) -> torch.Tensor:
        x, v = q[:, 0], q[:, 1]
        energy = 0.5 * v**2 + gravity / 3 * torch.sin(3 * x)
        pump = torch.where(v >= 0, 1.0, -1.0) * torch.where(energy < 0.95 * e_goal, 1.0, -1.0)
        lqr = u_eq - k_x * (x - x_goal) - k_v * v
        near = ((x - x_goal).abs() < 0.2) & (v.abs() < 0.06)
        return torch.where(near, lqr, pump).clamp(-0.95, 0.95).to(q.dtype)[:, None]

    with torch.no_grad():
        return rollout(problem, q0, policy=feedback, compute_eval=False).controls.clone()


class _Objective:
    """``J(z)`` per sample for ``u = c + h·sin(z)``; ``z: [B, N·m]``."""

    def __init__(self, problem: ControlProblem, q0: torch.Tensor) -> None:
        self.problem, self.q0 = problem, q0
        low, high = _box(problem)
        self.centre, self.half = 0.5 * (low + high), 0.5 * (high - low)
        self.shape = (q0.shape[0], problem.num_steps, problem.control_dim)
        self.evals = 0
        # the discrete adjoint: the same J and gradient as autograd, 1.9-3.7x sooner (session 22)
        self.adjoint = adjoint.supports_adjoint(problem)

    def controls(self, z: torch.Tensor) -> torch.Tensor:
        u = self.centre + self.half * torch.sin(z.reshape(self.shape))
        return torch.minimum(torch.maximum(u, self.centre - self.half), self.centre + self.half)

    def value(self, z: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
        q0 = self.q0 if idx is None else self.q0[idx]
        u = self.centre + self.half * torch.sin(z.reshape(q0.shape[0], *self.shape[1:]))
        self.evals += 1
        if self.adjoint:
            return adjoint.total_cost(self.problem, q0, u)
        with torch.no_grad():
            return rollout(self.problem, q0, controls=u, compute_eval=False).total_cost

    def value_and_grad(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(J [B], ∇_z J [B, D], ∇_u J [B, N, m])``."""
        zz = z.reshape(self.shape)
        u = (self.centre + self.half * torch.sin(zz)).detach()
        self.evals += 1
        if self.adjoint:
            cost, grad_u = adjoint.cost_and_grad(self.problem, self.q0, u)
        else:
            u.requires_grad_(True)
            with torch.enable_grad():
                cost = rollout(self.problem, self.q0, controls=u, compute_eval=False).total_cost
                (grad_u,) = torch.autograd.grad(cost.sum(), u)
        grad_z = grad_u * self.half * torch.cos(zz)
        return cost.detach(), grad_z.reshape(z.shape), grad_u

    def kkt_residual(self, z: torch.Tensor, grad_u: torch.Tensor) -> torch.Tensor:
        """∞-norm per sample of ``u − clip(u − ∇_u J)`` (0 at a box-constrained stationary
        point)."""
        u = self.controls(z)
        low, high = self.centre - self.half, self.centre + self.half
        step = torch.minimum(torch.maximum(u - grad_u, low), high)
        return (u - step).abs().flatten(1).amax(1)


def _batched_lbfgs(
    obj: _Objective,
    z0: torch.Tensor,
    max_iters: int,
    gtol: float,
    ftol: float,
    history: int = LBFGS_HISTORY,
    verbose: bool = False,
    log: Callable[[str], None] = print,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Independent L-BFGS on every row of ``z [B, D]`` (per-row memory and Armijo
    backtracking). Returns ``(z, J [B], kkt [B], iterations)``."""
    z = z0.clone()
    b, d = z.shape
    f, g, gu = obj.value_and_grad(z)
    if not torch.all(torch.isfinite(f)):
        bad = int((~torch.isfinite(f)).sum())
        raise FloatingPointError(
            f"the oracle's initial guess gives non-finite costs for {bad} states."
        )
    s_mem = torch.zeros(b, history, d, dtype=z.dtype)
    y_mem = torch.zeros(b, history, d, dtype=z.dtype)
    rho = torch.zeros(b, history, dtype=z.dtype)
    slot = 0
    done = torch.zeros(b, dtype=torch.bool)
    stalls = torch.zeros(b, dtype=torch.long)  # consecutive iterations without progress
    first_step = torch.ones(b, dtype=z.dtype)  # per-row first trial step of the line search
    iters = 0
    for it in range(max_iters):
        iters = it + 1
        kkt = obj.kkt_residual(z, gu)
        done = done | (kkt < gtol)
        if bool(done.all()):
            iters = it
            break
        # two-loop recursion, newest to oldest (slots in ring order)
        order = [(slot - 1 - i) % history for i in range(history)]
        qv = g.clone()
        alphas = {}
        for j in order:
            a = rho[:, j] * (s_mem[:, j] * qv).sum(1)
            alphas[j] = a
            qv = qv - a[:, None] * y_mem[:, j]
        newest = order[0]
        sy = (s_mem[:, newest] * y_mem[:, newest]).sum(1)
        yy = (y_mem[:, newest] ** 2).sum(1)
        gnorm = g.norm(dim=1).clamp_min(1e-300)
        gamma = torch.where(rho[:, newest] > 0, sy / yy.clamp_min(1e-300), 1.0 / gnorm)
        gamma = torch.where(rho[:, newest] > 0, gamma, torch.clamp(1.0 / gnorm, max=1.0))
        r = gamma[:, None] * qv
        for j in reversed(order):
            beta = rho[:, j] * (y_mem[:, j] * r).sum(1)
            r = r + s_mem[:, j] * (alphas[j] - beta)[:, None]
        direction = -r
        slope = (g * direction).sum(1)
        bad_dir = ~(slope < 0) | ~torch.isfinite(slope)
        if bool(bad_dir.any()):  # not a descent direction: reset that row's memory
            direction[bad_dir] = -g[bad_dir] * torch.clamp(1.0 / gnorm[bad_dir], max=1.0)[:, None]
            slope = (g * direction).sum(1)
            rho[bad_dir] = 0.0
            s_mem[bad_dir] = 0.0
            y_mem[bad_dir] = 0.0
        # cap the step in z (radians of the sin parameterisation), then per-row Armijo
        # backtracking (rows that already satisfy it keep step 1)
        dmax = direction.abs().amax(1, keepdim=True)
        direction = direction * torch.clamp(MAX_STEP_Z / dmax.clamp_min(1e-300), max=1.0)
        slope = (g * direction).sum(1)
        first_step_used = first_step
        step = first_step.clone()
        z_new = z + step[:, None] * direction
        f_new, g_new, gu_new = obj.value_and_grad(z_new)
        ok = torch.isfinite(f_new) & (f_new <= f + ARMIJO_C1 * step * slope)
        pending = ~ok & ~done
        tries = 0
        while bool(pending.any()) and tries < MAX_BACKTRACKS:
            tries += 1
            idx = pending.nonzero().squeeze(1)
            step[idx] = step[idx] * 0.5
            trial = z[idx] + step[idx, None] * direction[idx]
            f_trial = obj.value(trial, idx)
            accept = torch.isfinite(f_trial) & (
                f_trial <= f[idx] + ARMIJO_C1 * step[idx] * slope[idx]
            )
            z_new[idx] = trial
            f_new[idx] = f_trial
            ok[idx] = accept
            pending[idx] = ~accept
        failed = ~ok  # no acceptable step: keep the old point
        z_new = torch.where(failed[:, None], z, z_new)
        # next first trial: double the accepted step (at most 1, the quasi-Newton step)
        # (a row that found no step within MAX_BACKTRACKS halvings goes on halving next time)
        first_step = torch.where(ok, torch.clamp(2.0 * step, max=1.0), 0.5 * step)
        if bool(((step < first_step_used) & ok).any()):  # gradients at backtracked points
            f_new, g_new, gu_new = obj.value_and_grad(z_new)
        f_new = torch.where(failed, f, f_new)
        g_new = torch.where(failed[:, None], g, g_new)
        gu_new = torch.where(failed[:, None, None], gu, gu_new)
        s = z_new - z
        y = g_new - g
        sy = (s * y).sum(1)
        good = ok & (sy > 1e-12 * s.norm(dim=1) * y.norm(dim=1)) & torch.isfinite(sy)
        rho[:, slot] = torch.where(good, 1.0 / torch.where(good, sy, torch.ones_like(sy)), 0.0)
        s_mem[:, slot] = torch.where(good[:, None], s, torch.zeros_like(s))
        y_mem[:, slot] = torch.where(good[:, None], y, torch.zeros_like(y))
        slot = (slot + 1) % history
        tiny = (f - f_new).abs() <= ftol * torch.maximum(f.abs(), f_new.abs()).clamp_min(1e-300)
        stalls = torch.where(failed | tiny, stalls + 1, torch.zeros_like(stalls))
        if bool(failed.any()):  # restart those rows from steepest descent
            rho[failed] = 0.0
            s_mem[failed] = 0.0
            y_mem[failed] = 0.0
        done = done | (stalls >= STALL_ITERS)
        z, f, g, gu = z_new, f_new, g_new, gu_new
        if verbose and (it % 25 == 0 or it == max_iters - 1):
            log(
                f"  oracle it {it:4d}  mean J {float(f.mean()):.6g}  max KKT "
                f"{float(obj.kkt_residual(z, gu).max()):.2e}  done {int(done.sum())}/{b}"
            )
    kkt = obj.kkt_residual(z, gu)
    return z, f, kkt, iters


def _polish(problem, q0, controls, cost, kkt, iterations, gtol, verbose, gauss_newton=0) -> int:
    """Newton-polish (:func:`pmp_agents.envs.ilqr.polish`) the rows of ``controls
    [R·B, N, m]`` whose KKT residual is above ``gtol``, in place with ``cost`` and ``kkt``
    where it lowers ``J``. Returns how many rows were polished."""
    rows = torch.nonzero(kkt >= gtol).flatten()
    if iterations <= 0 or rows.numel() == 0 or problem.state_dim > adjoint.MAX_STATE_DIM:
        return 0
    t0 = time.perf_counter()
    out = ilqr.polish(
        problem, q0[rows], controls[rows], iterations, gtol, gauss_newton_iters=gauss_newton
    )
    lower = out["cost"] < cost[rows]
    keep = rows[lower]
    controls[keep], cost[keep] = out["controls"][lower], out["cost"][lower]
    kkt[keep] = out["kkt"][lower]
    if verbose:
        print(
            f"  oracle polish: {rows.numel()} rows, {out['iterations']} iterations "
            f"({min(gauss_newton, out['iterations'])} Gauss-Newton), "
            f"{int(lower.sum())} lowered, max KKT {float(kkt.max()):.2e}, "
            f"{time.perf_counter() - t0:.1f} s"
        )
    return int(rows.numel())


def solve_oracle(
    problem: ControlProblem,
    q0: torch.Tensor,
    *,
    restarts: Sequence[str] | int | None = None,
    max_iters: int | None = None,
    seed: int = 0,
    init: torch.Tensor | None = None,
    gtol: float = 1e-7,
    ftol: float = 1e-12,
    polish_iters: int | None = None,
    polish_gauss_newton: int = 0,
    verbose: bool = False,
) -> OracleResult:
    """Minimise ``J`` over piecewise-constant controls for every state of ``q0``.

    :param problem: the control problem (its grid, integrator, costs and control box).
    :param q0: initial states ``[B, n]`` (converted to float64).
    :param restarts: initial guesses, as names for :func:`initial_controls` (e.g.
        ``["zero", "switch-0.2"]``) or an int (the problem's default list, cut or padded
        with seeded ``"random"`` ones to that many). Default: :data:`ORACLE_SETTINGS`.
    :param max_iters: L-BFGS iterations per restart (default per problem).
    :param seed: seeds the ``"random"`` initial guesses.
    :param init: extra initial controls ``[B, N, m]`` or ``[R, B, N, m]`` (clipped to the
        box, e.g. a policy's controls to polish), optimised as additional restarts.
    :param gtol: a state has converged when the ∞-norm of its projected gradient in ``u``
        (KKT residual) is below this.
    :param ftol: ... or when ``STALL_ITERS`` iterations in a row lower its ``J`` by less
        than this (relative) or find no acceptable step.
    :param polish_iters: after L-BFGS, iterations of the box-constrained DDP of
        :func:`pmp_agents.envs.ilqr.polish` on every restart whose KKT residual is still
        above ``gtol`` (``J`` never rises; 0: off). Default :data:`POLISH_ITERS`; skipped
        where the problem has more than :data:`~pmp_agents.envs.adjoint.MAX_STATE_DIM`
        states (dense second derivatives).
    :param polish_gauss_newton: the polish's first this many iterations are Gauss-Newton
        (``gauss_newton_iters`` of :func:`~pmp_agents.envs.ilqr.polish`; 0: all Newton).
    :param verbose: print progress.
    :return: :class:`OracleResult` with the best controls per state over all restarts.
    """
    if not isinstance(problem, ControlProblem):
        raise TypeError(
            f"problem must be a ControlProblem (e.g. pmp_agents.envs.get_problem(id)); "
            f"received {type(problem).__name__}."
        )
    q0 = torch.as_tensor(q0).to(torch.float64)
    if q0.ndim != 2 or q0.shape[1] != problem.state_dim:
        raise ValueError(
            f"q0 must have shape [B, {problem.state_dim}]; received {tuple(q0.shape)}."
        )
    t_start = time.perf_counter()
    settings = _settings_for(problem)
    names = list(settings["inits"])
    if isinstance(restarts, int):
        if restarts < 1:
            raise ValueError(f"restarts must be >= 1; received {restarts}.")
        names = (names + ["random"] * restarts)[:restarts]
    elif restarts is not None:
        names = list(restarts)
    iters = int(settings["max_iters"] if max_iters is None else max_iters)
    rng = np.random.default_rng(seed)
    guesses = [initial_controls(problem, q0, name, rng) for name in names]
    if init is not None:
        extra = torch.as_tensor(init, dtype=torch.float64)
        extra = extra[None] if extra.ndim == 3 else extra
        expected = (q0.shape[0], problem.num_steps, problem.control_dim)
        if extra.ndim != 4 or tuple(extra.shape[1:]) != expected:
            raise ValueError(
                f"init must have shape [B, N, m] = {list(expected)} or [R, B, N, m]; "
                f"received {tuple(extra.shape)}."
            )
        for r in range(extra.shape[0]):
            guesses.append(
                problem.clip_control(extra[r].reshape(-1, expected[2])).reshape(expected)
            )
            names.append(f"init[{r}]")
    if not guesses:
        raise ValueError("no initial guess: pass restarts=[...] with at least one name, or init.")
    b, n_restarts = q0.shape[0], len(guesses)
    low, high = _box(problem)
    centre, half = 0.5 * (low + high), 0.5 * (high - low)
    u0 = torch.cat(guesses, 0)  # [R·B, N, m]
    # strictly inside: on the bound itself sin'(z) = 0 and L-BFGS could never leave it
    ratio = ((u0 - centre) / half).clamp(-0.999, 0.999)
    z0 = torch.asin(ratio).reshape(u0.shape[0], -1)
    obj = _Objective(problem, q0.repeat(n_restarts, 1))
    z, cost, kkt, n_iter = _batched_lbfgs(obj, z0, iters, gtol, ftol, verbose=verbose, log=print)
    controls_all = obj.controls(z)
    lbfgs_cost = cost.reshape(n_restarts, b).amin(0).clone()
    polish = settings.get("polish_iters", POLISH_ITERS) if polish_iters is None else polish_iters
    polished = _polish(
        problem, obj.q0, controls_all, cost, kkt, int(polish), gtol, verbose,
        int(polish_gauss_newton),
    )  # fmt: skip
    cost = cost.reshape(n_restarts, b)
    kkt = kkt.reshape(n_restarts, b)
    best = cost.argmin(0)
    controls_all = controls_all.reshape(n_restarts, b, problem.num_steps, problem.control_dim)
    arange = torch.arange(b)
    controls = controls_all[best, arange].clone()
    best_kkt = kkt[best, arange]
    # safeguard: never worse than the box centre (zero control) held throughout
    centre_u = initial_controls(problem, q0, "zero", rng)
    with torch.no_grad():
        centre_cost = rollout(problem, q0, controls=centre_u, compute_eval=False).total_cost
    use_centre = centre_cost < cost[best, arange]
    if bool(use_centre.any()):
        controls[use_centre] = centre_u[use_centre]
        best_kkt = torch.where(use_centre, torch.full_like(best_kkt, float("nan")), best_kkt)
    with torch.no_grad():
        result = rollout(problem, q0, controls=controls)
    total = result.total_cost.detach()
    converged = best_kkt < max(gtol, CONVERGED_KKT)
    wall = time.perf_counter() - t_start
    report = {
        "iterations": n_iter,
        "max_iters": iters,
        "wall_s": wall,
        "restarts": names,
        "restart_costs": cost.numpy().copy(),
        "restart_mean_costs": cost.mean(1).tolist(),
        "best_restart": best.numpy().copy(),
        "zero_control_kept": int(use_centre.sum()),
        "projected_grad_norm": best_kkt.numpy().copy(),
        "max_projected_grad_norm": float(torch.nan_to_num(best_kkt, nan=0.0).max()),
        "converged": converged.numpy().copy(),
        "n_converged": int(converged.sum()),
        "n_states": b,
        "mean_cost": float(total.mean()),
        "objective_evaluations": obj.evals,
        "polish_iters": int(polish),
        "polish_gauss_newton": int(polish_gauss_newton),
        "lbfgs_mean_cost": float(lbfgs_cost.mean()),
        "polished": polished,
        "gtol": gtol,
        "ftol": ftol,
        "method": "batched L-BFGS (per-state memory, Armijo backtracking), u = c + h·sin(z)"
        + (", then box-constrained Newton (DDP) polish" if polished else ""),
    }
    if not math.isfinite(report["mean_cost"]):
        raise FloatingPointError("the oracle ended with non-finite costs; see report.")
    if verbose:
        print(
            f"oracle: mean J {report['mean_cost']:.6g} over {b} states, {n_restarts} restarts "
            f"({', '.join(names)}), {n_iter} iterations, {wall:.1f} s, "
            f"{report['n_converged']}/{b} converged "
            f"(max KKT {report['max_projected_grad_norm']:.1e})"
        )
    return OracleResult(controls=controls, total_cost=total, rollout=result, report=report)
