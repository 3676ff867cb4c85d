"""LQR-uneven and its Riccati solution: against brute-force optimisation, the discrete adjoint
recursion, the problem's own u*(q, p), the rollout helper and the env."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
import torch

from pmp_agents.envs import ControlEnv, LQRUnevenProblem, rollout, solve_riccati

GRID = np.array([0.0, 1.0, 2.0, 4.0, 8.0])
DELTA = np.diff(GRID)
WEIGHTS = [(0.0, 0.0), (0.0, 1.0), (0.5, 0.0), (1.0, 0.5), (2.0, 3.0)]


def lqr_cost(u: np.ndarray, q0: float, r: float, s: float) -> float:
    """``Σ Δ_{k+1}·½(q_k² + r u_k²) + ½ s q_N²`` with ``q_{k+1} = q_k + Δ_{k+1} u_k``."""
    q, cost = q0, 0.0
    for d, uk in zip(DELTA, u):
        cost += d * 0.5 * (q**2 + r * uk**2)
        q = q + d * uk
    return cost + 0.5 * s * q**2


@pytest.mark.parametrize(("r", "s"), WEIGHTS)
def test_riccati_cost_equals_brute_force_optimisation(r, s):
    sol = solve_riccati(GRID, r, s)
    for q0 in (-1.7, 0.4, 2.0):
        best = scipy.optimize.minimize(
            lqr_cost, np.zeros(4), args=(q0, r, s), method="BFGS", options={"gtol": 1e-10}
        )
        assert sol.cost(q0) == pytest.approx(best.fun, rel=1e-7, abs=1e-10)
        _, u, _ = sol.trajectory([q0])
        assert lqr_cost(u[0], q0, r, s) == pytest.approx(best.fun, rel=1e-9, abs=1e-12)
        if r > 0:  # unique optimum: the controls agree too
            np.testing.assert_allclose(u[0], best.x, rtol=1e-5, atol=1e-5)
        else:  # r = 0 drives q_1 to 0 at once
            assert u[0, 0] == pytest.approx(-q0)


def test_paper_setting_closed_form():
    """r = s = 0: the optimum drives q to 0 in the first interval, J* = ½ Δ_1 q0² = ½ q0²;
    the last gain is 0/0 and set to 0."""
    sol = LQRUnevenProblem().riccati()
    np.testing.assert_allclose(sol.P, [1.0, 1.0, 2.0, 4.0, 0.0])
    np.testing.assert_allclose(sol.K, [1.0, 1.0, 0.5, 0.0])
    np.testing.assert_allclose(sol.cost([1.0, -2.0]), [0.5, 2.0])


@pytest.mark.parametrize(("r", "s"), WEIGHTS)
def test_riccati_costates_follow_the_discrete_adjoint(r, s):
    """``p_k = P_k q_k`` equals ``p_N = s q_N``, ``p_k = p_{k+1} + Δ_{k+1}·q_k`` along the
    optimal trajectory, and stationarity ``r u_k + p_{k+1} = 0`` holds."""
    sol = solve_riccati(GRID, r, s)
    q, u, p = sol.trajectory(np.array([-1.3, 0.6, 1.9]))
    adjoint = np.zeros_like(q)
    adjoint[:, -1] = s * q[:, -1]
    for k in range(len(DELTA) - 1, -1, -1):
        adjoint[:, k] = adjoint[:, k + 1] + DELTA[k] * q[:, k]
    np.testing.assert_allclose(p, adjoint, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(r * u + p[:, 1:], 0.0, atol=1e-12)


@pytest.mark.parametrize(("r", "s"), [(0.5, 0.0), (1.0, 0.5), (2.0, 3.0)])
def test_problem_optimal_control_reproduces_riccati(r, s):
    """The problem's u*(q_k, p_{k+1}) (argmin of H_k = l + p_{k+1}·f) is the Riccati control."""
    pb = LQRUnevenProblem(r=r, s=s)
    q, u, p = pb.riccati().trajectory(np.array([-2.0, 0.3, 1.1]))
    for k in range(pb.num_steps):
        qk = torch.as_tensor(q[:, k : k + 1])
        pk1 = torch.as_tensor(p[:, k + 1 : k + 2])
        np.testing.assert_allclose(pb.optimal_control(qk, pk1).numpy()[:, 0], u[:, k], 1e-12)


@pytest.mark.parametrize(("r", "s"), WEIGHTS)
def test_rollout_gradient_is_the_adjoint_gradient(r, s):
    """∂J/∂u_k = Δ_{k+1}·(r u_k + p_{k+1}) with the adjoint of the rolled-out trajectory, for
    any controls; zero at the Riccati controls (cost: exactly ½ P_0 q0²)."""
    pb = LQRUnevenProblem(r=r, s=s)
    q0 = torch.tensor([[-1.5], [0.7]], dtype=torch.float64)
    u = torch.tensor([[0.3, -1.0, 2.0, 0.5], [1.0, 0.2, -0.4, 0.1]], dtype=torch.float64)
    u = u[:, :, None].requires_grad_(True)
    out = rollout(pb, q0, controls=u)
    (grad,) = torch.autograd.grad(out.total_cost.sum(), u)
    q = out.states[:, :, 0].detach().numpy()
    p = np.zeros_like(q)
    p[:, -1] = s * q[:, -1]
    for k in range(3, -1, -1):
        p[:, k] = p[:, k + 1] + DELTA[k] * q[:, k]
    expected = DELTA * (r * u[:, :, 0].detach().numpy() + p[:, 1:])
    np.testing.assert_allclose(grad[:, :, 0].numpy(), expected, rtol=1e-12, atol=1e-12)
    sol = pb.riccati()
    _, u_opt, _ = sol.trajectory(q0[:, 0].numpy())
    u_opt = torch.as_tensor(u_opt)[:, :, None].requires_grad_(True)
    best = rollout(pb, q0, controls=u_opt)
    np.testing.assert_allclose(best.total_cost.detach().numpy(), sol.cost(q0[:, 0].numpy()))
    (grad_opt,) = torch.autograd.grad(best.total_cost.sum(), u_opt)
    assert grad_opt.abs().max() < 1e-12


@pytest.mark.parametrize(("r", "s"), [(0.0, 0.0), (1.0, 0.5)])
def test_env_episode_under_riccati_feedback_scores_the_optimum(r, s):
    pb = LQRUnevenProblem(r=r, s=s)
    sol = pb.riccati()
    env = ControlEnv(pb)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        q0 = env.state[0]
        total, done, k = 0.0, False, 0
        while not done:
            u = np.array([-sol.K[k] * env.state[0]], dtype=np.float64)
            _, reward, done, _, info = env.step(u)
            total += reward
            k += 1
        assert k == 4 and info["t"] == 8.0
        assert -total == pytest.approx(float(sol.cost(q0)), rel=1e-12)
        assert obs.dtype == np.float32
