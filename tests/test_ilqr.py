"""Box-constrained iLQR / DDP (``pmp_agents.envs.ilqr``): its linearisation against autograd
through the rollout, its costates against the discrete adjoint, its fixed points against the
exact LQR optimum, the box QP against enumeration, and the oracle's polish."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from pmp_agents.baselines.oracle import solve_oracle
from pmp_agents.envs import adjoint, get_problem, ilqr, rollout


def _states(problem, b: int, seed: int = 0) -> torch.Tensor:
    return problem.sample_initial_states(b, "test", np.random.default_rng(seed)).double()


def _random_controls(problem, b: int, seed: int, scale: float = 1.0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    low = torch.as_tensor(problem._low_np, dtype=torch.float64)
    high = torch.as_tensor(problem._high_np, dtype=torch.float64)
    centre, half = 0.5 * (low + high), 0.5 * (high - low)
    shape = (b, problem.num_steps, problem.control_dim)
    return centre + scale * half * (2 * torch.rand(shape, generator=gen, dtype=torch.float64) - 1)


@pytest.mark.parametrize("env_id", ["Pendulum-cont", "CartPoleSwingUp-cont", "LQR-uneven"])
def test_linearisation_matches_autograd_and_the_costates_give_the_adjoint_gradient(env_id):
    """``A_k``, ``B_k`` against autograd through one interval; ``∂J/∂u`` of the Riccati pass
    (``c_u + B_kᵀ λ_{k+1}``) against the discrete adjoint (RK4 substeps; Euler on the uneven
    grid)."""
    problem = get_problem(env_id)
    q0 = _states(problem, 3)
    u = _random_controls(problem, 3, seed=1, scale=0.5)
    states = rollout(problem, q0, controls=u, compute_eval=False).states.detach()
    model = ilqr.linearise(problem, states, u)
    k = problem.num_steps // 2
    duration = float(np.diff(np.asarray(problem.time_grid))[k])
    z = torch.cat([states[:, k], u[:, k]], -1)
    for i in range(3):
        full = torch.autograd.functional.jacobian(
            lambda zz: problem.integrate_interval(
                zz[None, : problem.state_dim], zz[None, problem.state_dim :], duration
            )[0][0],
            z[i],
        )
        n = problem.state_dim
        torch.testing.assert_close(model["A"][i, k], full[:, :n], rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(model["B"][i, k], full[:, n:], rtol=1e-10, atol=1e-12)
    low = torch.as_tensor(problem._low_np, dtype=torch.float64)
    high = torch.as_tensor(problem._high_np, dtype=torch.float64)
    grad_u = ilqr.riccati(model, u, low, high)[2]
    _, expected = adjoint.cost_and_grad(problem, q0, u)
    scale = float(expected.abs().max())
    torch.testing.assert_close(grad_u, expected, rtol=1e-9, atol=1e-12 * scale)


def test_second_order_stage_hessians_give_the_hessian_of_j():
    """Without a box, the second-order model's Newton step from the optimum's perturbation
    is the exact Newton step of ``J``: the KKT residual falls quadratically (Pendulum,
    unconstrained at its optimum on these states)."""
    problem = get_problem("Pendulum-cont")
    q0 = _states(problem, 4)
    opt = solve_oracle(problem, q0, polish_iters=0)
    assert opt.report["n_converged"] == 4
    gen = torch.Generator().manual_seed(3)
    u = opt.controls + 1e-2 * torch.randn(opt.controls.shape, generator=gen, dtype=torch.float64)
    before = ilqr.polish(problem, q0, u, 0)["kkt"]
    newton = [ilqr.polish(problem, q0, u, k, gtol=0.0)["kkt"] for k in (1, 2)]
    gauss = ilqr.polish(problem, q0, u, 2, gtol=0.0, second_order=False)["kkt"]
    assert torch.all(newton[0] < 0.5 * before**2)  # quadratic: ε → O(ε²) (measured ≤ 0.23 ε²)
    assert torch.all(newton[1] < 1e-2 * gauss)  # Gauss-Newton alone is only linear here


def test_polish_reaches_the_exact_lqr_optimum_in_a_few_iterations():
    problem = get_problem("LQR-n4")
    q0 = _states(problem, 8)
    start = torch.zeros(8, problem.num_steps, problem.control_dim, dtype=torch.float64)
    out = ilqr.polish(problem, q0, start, 10)
    exact = problem.riccati_optimum(q0)
    # a quadratic problem; the first steps from u = 0 meet the box (their feed-forward at the
    # old, unstable trajectory is large), then Newton steps: KKT 2.2 -> 0.15 -> 1.5e-5 -> 3e-9
    assert out["iterations"] <= 5
    assert float(out["kkt"].max()) < 1e-7
    torch.testing.assert_close(out["cost"], exact.cost, rtol=2e-6, atol=0)
    torch.testing.assert_close(out["controls"], exact.controls, rtol=0, atol=1e-4)


@pytest.mark.parametrize("seed", range(6))
def test_box_qp_matches_enumeration_of_active_sets(seed):
    """Projected Newton (m = 3) and the closed form (m = 1) against the best feasible
    stationary point over all 3^m active sets."""
    gen = torch.Generator().manual_seed(seed)
    for m in (1, 3):
        rows = 16
        root = torch.randn(rows, m, m, generator=gen, dtype=torch.float64)
        hess = root @ root.transpose(1, 2) + 0.1 * torch.eye(m, dtype=torch.float64)
        grad = 3 * torch.randn(rows, m, generator=gen, dtype=torch.float64)
        low = -torch.rand(m, generator=gen, dtype=torch.float64)
        high = torch.rand(m, generator=gen, dtype=torch.float64)
        d, _ = ilqr._box_qp(hess, grad, low, high)
        for r in range(rows):
            best = float("inf")
            for sides in itertools.product((-1, 0, 1), repeat=m):
                x = torch.zeros(m, dtype=torch.float64)
                fixed = [i for i, s in enumerate(sides) if s != 0]
                free = [i for i, s in enumerate(sides) if s == 0]
                for i in fixed:
                    x[i] = low[i] if sides[i] < 0 else high[i]
                if free:
                    h_ff = hess[r][free][:, free]
                    rhs = grad[r][free] + hess[r][free][:, fixed] @ x[fixed]
                    x[free] = -torch.linalg.solve(h_ff, rhs)
                if torch.all(x >= low - 1e-12) and torch.all(x <= high + 1e-12):
                    best = min(best, float(0.5 * x @ hess[r] @ x + grad[r] @ x))
            value = float(0.5 * d[r] @ hess[r] @ d[r] + grad[r] @ d[r])
            assert torch.all(d[r] >= low) and torch.all(d[r] <= high)
            assert value <= best + 1e-9 * max(1.0, abs(best))


def test_polish_never_raises_j_and_keeps_the_box():
    """The swing-up from random controls (bang-bang extremals: many controls on the
    bounds)."""
    problem = get_problem("CartPoleSwingUp-cont")
    q0 = _states(problem, 4)
    u = _random_controls(problem, 4, seed=5)
    start = rollout(problem, q0, controls=u, compute_eval=False).total_cost
    out = ilqr.polish(problem, q0, u, 5)
    assert torch.all(out["cost"] <= start)
    assert float((out["cost"] / start).max()) < 0.9
    low, high = problem._low_np, problem._high_np
    assert float(out["controls"].min()) >= float(low.min())
    assert float(out["controls"].max()) <= float(high.max())
    replay = rollout(problem, q0, controls=out["controls"], compute_eval=False).total_cost
    torch.testing.assert_close(replay, out["cost"], rtol=1e-12, atol=0)


def test_lqr_gains_of_the_shared_pass_on_a_two_control_problem():
    """The quadrotor (m = 2): the box-free LQR pass gives finite gains of the right shape,
    and the polish keeps both thrusts in their box."""
    problem = get_problem("Quadrotor2D-cont")
    q0 = _states(problem, 2)
    u = _random_controls(problem, 2, seed=7, scale=0.2)
    states = rollout(problem, q0, controls=u, compute_eval=False).states.detach()
    gains = ilqr.riccati(ilqr.linearise(problem, states, u))[1]
    assert gains.shape == (2, problem.num_steps, 2, problem.state_dim)
    assert torch.all(torch.isfinite(gains))
    out = ilqr.polish(problem, q0, u, 3)
    start = rollout(problem, q0, controls=u, compute_eval=False).total_cost
    assert torch.all(out["cost"] < start)


def test_the_oracle_polish_lowers_j_where_l_bfgs_stopped_short():
    """Few L-BFGS iterations on the swing-up, then the polish: lower on every state, and the
    report says so; ``polish_iters=0`` is plain L-BFGS."""
    problem = get_problem("CartPoleSwingUp-cont")
    q0 = _states(problem, 2)
    plain = solve_oracle(problem, q0, max_iters=20, polish_iters=0)
    polished = solve_oracle(problem, q0, max_iters=20, polish_iters=10)
    assert plain.report["polished"] == 0
    assert polished.report["polished"] > 0
    assert torch.all(polished.total_cost < plain.total_cost)
    assert polished.report["max_projected_grad_norm"] < plain.report["max_projected_grad_norm"]


def test_riccati_flags_an_indefinite_stage_per_row_and_mu_clears_it():
    """Without the PSD projection, a row whose ``Q_uu`` is indefinite is flagged on its own
    (the other row is not), and a large enough ``μ`` on that row alone clears the flag."""
    problem = get_problem("Pendulum-cont")
    q0 = _states(problem, 2)
    u = _random_controls(problem, 2, seed=3, scale=0.3)
    states = rollout(problem, q0, controls=u, compute_eval=False).states.detach()
    model = ilqr.linearise(problem, states, u)
    n = problem.state_dim
    curvature = float(model["c_zz"][0, :, n:, n:].abs().max())
    model["c_zz"][0, 5, n:, n:] -= 10.0 * curvature + 1.0  # one negative stage on row 0
    low = torch.as_tensor(problem._low_np, dtype=torch.float64)
    high = torch.as_tensor(problem._high_np, dtype=torch.float64)
    small = torch.full((2,), 1e-9, dtype=torch.float64)
    failed = ilqr.riccati(model, u, low, high, small, project=False)[3]
    assert failed.tolist() == [True, False]
    big = torch.tensor([1e3 * (10.0 * curvature + 1.0), 1e-9], dtype=torch.float64)
    assert not ilqr.riccati(model, u, low, high, big, project=False)[3].any()
    # with the projection the same model is convex: nothing to flag
    assert not ilqr.riccati(model, u, low, high, small, project=True)[3].any()


def test_gauss_newton_first_iterations_are_the_gauss_newton_polish():
    """``gauss_newton_iters`` at or above ``iterations`` is the Gauss-Newton polish exactly; 0
    is the Newton polish; in between, J never rises."""
    problem = get_problem("Pendulum-cont")
    q0 = _states(problem, 3)
    u = _random_controls(problem, 3, seed=11, scale=0.5)
    gn = ilqr.polish(problem, q0, u, 4, second_order=False)
    first = ilqr.polish(problem, q0, u, 4, gauss_newton_iters=4)
    torch.testing.assert_close(first["controls"], gn["controls"], rtol=0, atol=0)
    newton = ilqr.polish(problem, q0, u, 4)
    torch.testing.assert_close(
        ilqr.polish(problem, q0, u, 4, gauss_newton_iters=0)["controls"], newton["controls"],
        rtol=0, atol=0,
    )  # fmt: skip
    mixed = ilqr.polish(problem, q0, u, 6, gauss_newton_iters=2)
    start = rollout(problem, q0, controls=u, compute_eval=False).total_cost
    assert torch.all(mixed["cost"] <= start)


@pytest.mark.slow
def test_gauss_newton_first_converges_where_newton_alone_does_not():
    """The swing-up from a 10-iteration L-BFGS plan (the direct planner's start), its true
    dynamics: Newton's model is indefinite far from a minimum, and after 120 iterations
    Newton alone is still at KKT 4e-2 on this state (J 0.0350, session 28); 20 Gauss-Newton
    iterations first converge it (KKT < 1e-7) to a lower J (0.0220) in fewer iterations."""
    problem = get_problem("CartPoleSwingUp-cont")
    q0 = _states(problem, 4)[2:3]
    u = solve_oracle(problem, q0, restarts=["zero"], max_iters=10, polish_iters=0).controls
    newton = ilqr.polish(problem, q0, u, 120)
    first = ilqr.polish(problem, q0, u, 120, gauss_newton_iters=20)
    assert float(first["kkt"].max()) < 1e-7
    assert first["iterations"] < 120
    assert float(first["cost"][0]) < float(newton["cost"][0]) - 1e-3
