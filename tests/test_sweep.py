"""Newton + Riccati-sweep solve of the PMP boundary-value problem (pmp_agents.sweep)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from pmp_agents.baselines.oracle import solve_oracle
from pmp_agents.envs import get_problem, rollout
from pmp_agents.sweep import hamiltonian_hessian, newton_minimiser, solve_extremal

# an unstable linear system (eigenvalues ±2) with l = qᵀQq + uᵀRu, g = qᵀGq
A = torch.tensor([[0.0, 1.0], [4.0, 0.0]], dtype=torch.float64)
B = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
Q = torch.diag(torch.tensor([1.0, 0.1], dtype=torch.float64))
R = torch.tensor([[0.5]], dtype=torch.float64)
G = torch.diag(torch.tensor([2.0, 0.5], dtype=torch.float64))
T = 1.5


def _lqr_h(q, p):
    """Reduced Hamiltonian min_u p·(Aq + Bu) + qᵀQq + uᵀRu = p·Aq − ¼ pᵀBR⁻¹Bᵀp + qᵀQq."""
    w = B @ torch.linalg.inv(R) @ B.T
    return (p * (q @ A.T)).sum(1) - 0.25 * ((p @ w) * p).sum(1) + ((q @ Q) * q).sum(1)


def _lqr_g(q):
    return ((q @ G) * q).sum(1)


def _riccati(times):
    """P(t) of −Ṗ = AᵀP + PA − PBR⁻¹BᵀP + Q, P(T) = G (the costate is p = 2 P q)."""
    a, b, q, r, g = (x.numpy() for x in (A, B, Q, R, G))
    w = b @ np.linalg.inv(r) @ b.T

    def rhs(_, y):
        p = y.reshape(2, 2)
        return (-(a.T @ p + p @ a - p @ w @ p + q)).ravel()

    t = times.numpy()
    sol = solve_ivp(rhs, (T, 0.0), g.ravel(), t_eval=t[::-1], rtol=1e-12, atol=1e-12)
    return torch.as_tensor(sol.y.T[::-1].reshape(-1, 2, 2).copy())


def test_hessian_matches_the_quadratic_form():
    q = torch.randn(5, 2, dtype=torch.float64)
    p = torch.randn(5, 2, dtype=torch.float64)
    grad, hess = hamiltonian_hessian(_lqr_h, q, p)
    w = B @ torch.linalg.inv(R) @ B.T
    expected = torch.zeros(4, 4, dtype=torch.float64)
    expected[:2, :2] = 2 * Q
    expected[:2, 2:] = A.T
    expected[2:, :2] = A
    expected[2:, 2:] = -0.5 * w
    assert torch.allclose(hess, expected.expand(5, 4, 4), atol=1e-12)
    assert torch.allclose(grad[:, 2:], q @ A.T - 0.5 * p @ w, atol=1e-12)


def test_lqr_costates_and_gains_match_the_riccati_solution():
    """Linear problem: one Newton step is exact; the gains are 2 P(t) up to the midpoint
    rule's O(τ²) error, and p = S q along the solution."""
    times = torch.linspace(0.0, T, 301, dtype=torch.float64)
    q0 = torch.tensor([[0.3, -0.2], [-1.0, 0.5], [0.0, 1.0]], dtype=torch.float64)
    ex = solve_extremal(_lqr_h, _lqr_g, q0, times, max_iter=3, tol=1e-10)
    assert bool(ex.converged.all()) and ex.iterations == 1, (ex.residual, ex.iterations)
    s_ref = 2.0 * _riccati(times)
    err = (ex.gain - s_ref).abs().amax() / s_ref.abs().amax()
    assert float(err) < 1e-4, float(err)
    p_from_gain = (ex.gain @ ex.q[..., None])[..., 0]
    assert torch.allclose(ex.p, p_from_gain, atol=1e-9)
    p_ref = (s_ref @ ex.q[..., None])[..., 0]
    assert float((ex.p - p_ref).abs().max()) < 1e-4 * float(p_ref.abs().max())


def test_nonlinear_solution_satisfies_the_discrete_equations():
    """Exact CartPole-cont h from a zero guess: the converged trajectory solves the
    implicit-midpoint equations and p_T = ∇g(q_T) to the tolerance."""
    pb = get_problem("CartPole-cont")
    q0 = pb.sample_initial_states(16, "test", np.random.default_rng(0))
    times = torch.linspace(0.0, 1.0, 61, dtype=torch.float64)
    ex = solve_extremal(pb.reduced_hamiltonian, pb.terminal_cost, q0, times, tol=1e-10)
    assert bool(ex.converged.all())
    assert torch.allclose(ex.q[:, 0], q0)
    n = 4
    qm = 0.5 * (ex.q[:, 1:] + ex.q[:, :-1]).reshape(-1, n)
    pm = 0.5 * (ex.p[:, 1:] + ex.p[:, :-1]).reshape(-1, n)
    grad, _ = hamiltonian_hessian(pb.reduced_hamiltonian, qm, pm)
    grad = grad.reshape(16, 60, 2 * n)
    tau = 1.0 / 60
    assert torch.allclose(ex.q[:, 1:] - ex.q[:, :-1], tau * grad[..., n:], atol=1e-9)
    assert torch.allclose(ex.p[:, 1:] - ex.p[:, :-1], -tau * grad[..., :n], atol=1e-9)
    assert torch.allclose(ex.p[:, -1], pb.terminal_cost_grad(ex.q[:, -1]), atol=1e-9)


def test_neighbouring_extremal_feedback_with_the_exact_h_is_optimal_on_cartpole():
    """The unstable pole: shooting cannot hold it, the sweep's feedback p = p̂ + S(q − q̂)
    with the exact h reaches the trajectory-optimisation oracle (measured 300 states:
    2.556e-4 vs the oracle's J on the same states)."""
    torch.set_num_threads(1)
    pb = get_problem("CartPole-cont")
    q0 = pb.sample_initial_states(48, "test", np.random.default_rng(3))
    s = 3
    times = torch.linspace(0.0, 1.0, 20 * s + 1, dtype=torch.float64)
    ex = solve_extremal(pb.reduced_hamiltonian, pb.terminal_cost, q0, times)

    def policy(q, k, t):
        j = k * s
        p = ex.p[:, j] + (ex.gain[:, j] @ (q - ex.q[:, j])[..., None])[..., 0]
        return pb.optimal_control(q, p)

    with torch.no_grad():
        cost = float(rollout(pb, q0, policy=policy).total_cost.mean())
    best = float(solve_oracle(pb, q0).total_cost.mean())
    assert cost < 1.03 * best, (cost, best)
    zero = float(rollout(pb, q0, controls=torch.zeros(48, 20, 1, dtype=q0.dtype)).total_cost.mean())
    assert cost < 1e-3 * zero


def _squared_residual(pb, ex, times):
    """Σ of the squared discrete residuals and terminal residual per trajectory (the
    backtracking merit)."""
    b, m1, n = ex.q.shape
    qm = 0.5 * (ex.q[:, 1:] + ex.q[:, :-1]).reshape(-1, n)
    pm = 0.5 * (ex.p[:, 1:] + ex.p[:, :-1]).reshape(-1, n)
    grad, _ = hamiltonian_hessian(pb.reduced_hamiltonian, qm, pm)
    grad = grad.reshape(b, m1 - 1, 2 * n)
    tau = (times[1:] - times[:-1])[None, :, None]
    r_q = ex.q[:, 1:] - ex.q[:, :-1] - tau * grad[..., n:]
    r_p = ex.p[:, 1:] - ex.p[:, :-1] + tau * grad[..., :n]
    r_t = ex.p[:, -1] - pb.terminal_cost_grad(ex.q[:, -1])
    return r_q.square().sum((1, 2)) + r_p.square().sum((1, 2)) + r_t.square().sum(1)


def test_backtracking_never_raises_the_merit_and_reports_non_convergence():
    """From a far-off guess each Newton iteration lowers (or keeps) every trajectory's
    squared residual; unconverged trajectories are flagged, finite, and the result after
    enough iterations converges."""
    pb = get_problem("Pendulum-cont")
    q0 = pb.sample_initial_states(32, "test", np.random.default_rng(0))
    times = torch.linspace(0.0, 1.0, 41, dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    p_bad = 30.0 * torch.randn(32, 41, 2, dtype=torch.float64, generator=gen)
    merits = []
    for iters in range(4):
        ex = solve_extremal(pb.reduced_hamiltonian, pb.terminal_cost, q0, times, None, p_bad, iters)
        assert bool(torch.isfinite(ex.q).all() and torch.isfinite(ex.p).all())
        merits.append(_squared_residual(pb, ex, times))
        if iters == 0:
            assert not bool(ex.converged.any())  # the guess itself is far from a solution
    for a, b in zip(merits[:-1], merits[1:]):
        assert bool((b <= a * (1 + 1e-12)).all())
    assert bool((merits[-1] < merits[0]).all())
    done = solve_extremal(pb.reduced_hamiltonian, pb.terminal_cost, q0, times, None, p_bad, 40)
    assert float(done.converged.double().mean()) > 0.9, done.residual


def test_each_trajectory_is_solved_as_if_alone():
    """Converged and stalled trajectories leave the Newton iterations: a batch that mixes
    easy starts with far-off guesses gives every trajectory what it gets alone."""
    pb = get_problem("Pendulum-cont")
    q0 = pb.sample_initial_states(6, "test", np.random.default_rng(1))
    times = torch.linspace(0.0, 1.0, 21, dtype=torch.float64)
    gen = torch.Generator().manual_seed(1)
    p_guess = torch.zeros(6, 21, 2, dtype=torch.float64)
    p_guess[::2] = 40.0 * torch.randn(3, 21, 2, dtype=torch.float64, generator=gen)
    batch = solve_extremal(pb.reduced_hamiltonian, pb.terminal_cost, q0, times, None, p_guess, 5)
    assert 0 < int(batch.converged.sum()) < 6  # a mixed batch
    for i in range(6):
        one = solve_extremal(
            pb.reduced_hamiltonian, pb.terminal_cost, q0[i : i + 1], times, None,
            p_guess[i : i + 1], 5,
        )  # fmt: skip
        for name in ("q", "p", "gain", "residual"):
            torch.testing.assert_close(getattr(batch, name)[i : i + 1], getattr(one, name))
        assert bool(batch.converged[i]) == bool(one.converged[0])


def test_affine_hamiltonian_has_zero_hessian():
    q = torch.randn(3, 2, dtype=torch.float64)
    p = torch.randn(3, 2, dtype=torch.float64)
    grad, hess = hamiltonian_hessian(lambda q, p: p.sum(1) + 2.0 * q[:, 0], q, p)
    assert torch.equal(hess, torch.zeros(3, 4, 4, dtype=torch.float64))
    expected = torch.tensor([2.0, 0.0, 1.0, 1.0], dtype=torch.float64).expand(3, 4)
    assert torch.allclose(grad, expected)


def test_bad_inputs_are_rejected():
    q0 = torch.zeros(2, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="increasing"):
        solve_extremal(_lqr_h, _lqr_g, q0, torch.tensor([0.0, 0.0]))
    with pytest.raises(ValueError, match="q0 must have shape"):
        solve_extremal(_lqr_h, _lqr_g, torch.zeros(2), torch.linspace(0, 1, 3))
    with pytest.raises(ValueError, match="guesses must have shape"):
        solve_extremal(
            _lqr_h, _lqr_g, q0, torch.linspace(0, 1, 3), torch.zeros(2, 5, 2), torch.zeros(2, 5, 2)
        )


def test_closed_form_hessian_path_solves_as_autograd_does():
    """A net with ``grad_hess``/``gradients`` (the closed-form path) and the same net behind
    a plain function (autograd's 2n backward passes) give the same extremal and gains."""
    from pmp_agents.nets import ControlAffineHamiltonianNet

    torch.manual_seed(3)
    net = ControlAffineHamiltonianNet(
        2, 1, (16, 16), control_weights=(0.5,), control_low=(-3.0,), control_high=(3.0,)
    ).double()
    with torch.no_grad():
        for prm in net.parameters():
            prm.mul_(0.3)
    q0 = 0.5 * torch.randn(6, 2, dtype=torch.float64)
    times = torch.linspace(0.0, 1.0, 21, dtype=torch.float64)
    fast = solve_extremal(net, _lqr_g, q0, times)
    slow = solve_extremal(lambda q, p: net(q, p), _lqr_g, q0, times)
    assert bool(fast.converged.all()) and bool(slow.converged.all())
    assert torch.allclose(fast.q, slow.q, atol=1e-10) and torch.allclose(fast.p, slow.p, atol=1e-10)
    assert torch.allclose(fast.gain, slow.gain, atol=1e-8)


@pytest.mark.parametrize("env_id", ["CartPoleSwingUp-cont", "Acrobot-cont"])
def test_minimiser_of_g_leaves_the_hanging_maximum_for_the_nearest_upright(env_id):
    """From the hanging test states (``g ≈ 20``, near a maximum of the cosine terms) the
    minimiser ends upright (``g = 0``), not at the hanging stationary point plain Newton
    finds, and a quarter-turn or less from the start in every angle but the one it swings
    (the nearest upright, not one a turn further on)."""
    prob = get_problem(env_id)
    q0 = prob.sample_initial_states(64, "test", np.random.default_rng(1)).double()
    goal = newton_minimiser(prob.terminal_cost, q0)
    assert float(prob.terminal_cost(q0).min()) > 19.0
    assert float(prob.terminal_cost(goal).max()) < 1e-12
    moved = (goal - q0).abs()
    if env_id == "CartPoleSwingUp-cont":  # θ: π ± 0.2 -> 0 or 2π
        assert float(moved[:, 2].max()) < np.pi + 0.21
        assert torch.allclose(torch.cos(goal[:, 2]), torch.ones(64, dtype=torch.float64))
    else:  # θ1: ±0.2 -> ±π; the absolute angle of link 2 to ±π
        assert float(moved[:, 0].max()) < np.pi + 0.21
        assert float((goal[:, 0] + goal[:, 1] - q0[:, 0] - q0[:, 1]).abs().max()) < np.pi + 0.41
    at_max = torch.zeros(1, prob.state_dim, dtype=torch.float64)
    if env_id == "CartPoleSwingUp-cont":
        at_max[0, 2] = np.pi
    assert torch.equal(newton_minimiser(prob.terminal_cost, at_max), at_max)  # stationary: stays


def test_minimiser_of_a_convex_quadratic_is_its_exact_minimiser():
    """On ``g(q) = (q − c)ᵀ G (q − c)`` (ill-conditioned, 1 : 1e4) the steps are Newton's:
    the exact ``c`` to rounding from any start."""
    c = torch.tensor([0.3, -2.0, 5.0], dtype=torch.float64)
    w = torch.tensor([1.0, 1e2, 1e4], dtype=torch.float64)

    def g(q):
        return ((q - c) ** 2 * w).sum(1)

    q0 = torch.randn(8, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 10
    assert torch.allclose(newton_minimiser(g, q0), c.expand(8, 3), rtol=0, atol=1e-12)
