"""The trajectory-optimisation oracle: Riccati optimum, ≤ zero control, env.step replay."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pmp_agents.baselines.oracle import OracleResult, initial_controls, solve_oracle
from pmp_agents.envs import LQRUnevenProblem, get_problem, make, rollout


def _states(problem, n, seed=0):
    return problem.sample_initial_states(n, "test", np.random.default_rng(seed))


def _zero_cost(problem, q0):
    zeros = torch.zeros(q0.shape[0], problem.num_steps, problem.control_dim, dtype=q0.dtype)
    with torch.no_grad():
        return rollout(problem, q0, controls=zeros).total_cost


@pytest.mark.parametrize("r", [0.1, 1.0])
def test_lqr_reaches_riccati_optimum(r):
    problem = LQRUnevenProblem(r=r)
    q0 = _states(problem, 64)
    res = solve_oracle(problem, q0)
    sol = problem.riccati()
    expected = sol.cost(q0[:, 0].numpy())
    np.testing.assert_allclose(res.total_cost.numpy(), expected, rtol=1e-7, atol=1e-12)
    _, u_star, _ = sol.trajectory(q0[:, 0].numpy())
    np.testing.assert_allclose(res.controls[..., 0].numpy(), u_star, atol=1e-5)
    assert all(res.report["converged"])


def test_lqr_r0_reaches_riccati_cost():
    # r = s = 0: the last control has no effect (Riccati gain 0/0), so compare costs only
    problem = LQRUnevenProblem(r=0.0, s=0.0)
    q0 = _states(problem, 64, seed=1)
    res = solve_oracle(problem, q0)
    expected = problem.riccati().cost(q0[:, 0].numpy())
    np.testing.assert_allclose(res.total_cost.numpy(), expected, rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("env_id", ["Pendulum-cont", "CartPole-cont", "MountainCar-cont"])
def test_oracle_beats_zero_control_per_state(env_id):
    problem = get_problem(env_id)
    q0 = _states(problem, 16)
    res = solve_oracle(problem, q0, max_iters=12)
    zero = _zero_cost(problem, q0)
    assert torch.all(res.total_cost <= zero + 1e-12)
    if env_id != "MountainCar-cont":  # at T=1 MountainCar can barely do better than zero
        assert float(res.total_cost.mean()) < 0.9 * float(zero.mean())


def test_result_fields_and_box():
    problem = get_problem("Pendulum-cont")
    q0 = _states(problem, 4)
    res = solve_oracle(problem, q0, restarts=["zero", "random"], max_iters=8, seed=3)
    assert isinstance(res, OracleResult)
    assert res.controls.shape == (4, problem.num_steps, 1)
    assert res.controls.dtype == torch.float64
    assert torch.all(res.controls.abs() <= 2.0)
    torch.testing.assert_close(res.rollout.total_cost, res.total_cost)
    rep = res.report
    assert rep["restarts"] == ["zero", "random"]
    assert np.array(rep["restart_costs"]).shape == (2, 4)
    best = np.array(rep["restart_costs"]).min(0)
    np.testing.assert_allclose(res.total_cost.numpy(), best, rtol=1e-12)
    assert len(rep["converged"]) == 4 and rep["wall_s"] > 0
    # same seed, same answer
    again = solve_oracle(problem, q0, restarts=["zero", "random"], max_iters=8, seed=3)
    torch.testing.assert_close(again.controls, res.controls, rtol=0, atol=0)


@pytest.mark.parametrize("env_id", ["Pendulum-cont", "CartPole-cont"])
def test_controls_replayed_through_env_step(env_id):
    problem = get_problem(env_id)
    q0 = _states(problem, 3)
    res = solve_oracle(problem, q0, max_iters=8)
    env = make(env_id)
    for b in range(q0.shape[0]):
        env.reset(options={"state": q0[b].numpy()})
        total, terminated = 0.0, False
        for k in range(problem.num_steps):
            _, reward, terminated, truncated, _ = env.step(res.controls[b, k].numpy())
            total -= reward
            assert not truncated
        assert terminated
        np.testing.assert_allclose(total, float(res.total_cost[b]), rtol=1e-6)


def test_init_is_used_as_extra_restart():
    problem = LQRUnevenProblem(r=0.1)
    q0 = _states(problem, 8)
    _, u_star, _ = problem.riccati().trajectory(q0[:, 0].numpy())
    init = torch.as_tensor(u_star)[..., None]
    res = solve_oracle(problem, q0, restarts=["const+"], max_iters=1, init=init)
    assert res.report["restarts"] == ["const+", "init[0]"]
    expected = problem.riccati().cost(q0[:, 0].numpy())
    np.testing.assert_allclose(res.total_cost.numpy(), expected, rtol=1e-6)


def test_bad_inputs_explain_themselves():
    problem = get_problem("Pendulum-cont")
    with pytest.raises(ValueError, match=r"shape \[B, 2\]"):
        solve_oracle(problem, torch.zeros(3))
    with pytest.raises(ValueError, match="unknown initial guess"):
        solve_oracle(problem, torch.zeros(2, 2), restarts=["nope"])
    with pytest.raises(ValueError, match="init must have shape"):
        solve_oracle(problem, torch.zeros(2, 2), init=torch.zeros(2, 3, 1))
    with pytest.raises(TypeError, match="ControlProblem"):
        solve_oracle("Pendulum-cont", torch.zeros(2, 2))


@pytest.mark.parametrize("env_id", ["LQR-n4", "LQR-uneven"])
def test_lqr_guess_is_the_riccati_feedback_on_linear_quadratic_problems(env_id):
    """On a linear-quadratic problem the ``"lqr"`` guess (discrete Riccati of the problem
    linearised at the minimiser of ``l + g``) costs what the exact optimum costs."""
    problem = get_problem(env_id)
    q0 = torch.as_tensor(_states(problem, 16, seed=1), dtype=torch.float64)
    u = initial_controls(problem, q0, "lqr", np.random.default_rng(0))
    with torch.no_grad():
        j = rollout(problem, q0, controls=u).total_cost
    if hasattr(problem, "riccati_optimum"):
        optimum = problem.riccati_optimum(q0).cost
    else:
        optimum = torch.as_tensor(problem.riccati().cost(q0[:, 0].numpy()))
    np.testing.assert_allclose(j.numpy(), optimum.numpy(), rtol=1e-4)
    assert bool((j < 0.5 * _zero_cost(problem, q0)).all())


def test_lqr_guess_on_a_users_problem_with_a_clock_state():
    """A user's state may hold a clock (``ṫ = 1``, a row of ``f`` that depends on nothing):
    the ``"lqr"`` guess still works, and the default oracle (which includes it) runs."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    from custom_problem import DampedOscillator

    class ClockedOscillator(DampedOscillator):
        state_dim = 3

        def dynamics(self, q, u):
            ones = torch.ones_like(q[:, :1])
            return torch.cat([super().dynamics(q[:, :2], u), ones], 1)

        def running_cost(self, q, u):
            return super().running_cost(q[:, :2], u)

        def terminal_cost(self, q):
            return super().terminal_cost(q[:, :2])

        def sample_initial_states(self, n, split="train", rng=None):
            q = super().sample_initial_states(n, split, rng)
            return torch.cat([q, torch.zeros(n, 1, dtype=q.dtype)], 1)

    problem = ClockedOscillator()
    q0 = problem.sample_initial_states(8, "test", np.random.default_rng(2))
    u = initial_controls(problem, q0, "lqr", np.random.default_rng(0))
    assert u.shape == (8, problem.num_steps, 1) and bool(torch.isfinite(u).all())
    with torch.no_grad():
        j = rollout(problem, q0, controls=u).total_cost
    assert bool((j < _zero_cost(problem, q0)).all())
    res = solve_oracle(problem, q0, max_iters=20)
    assert "lqr" in res.report["restarts"] and bool(torch.isfinite(res.total_cost).all())


def test_quadrotor_oracle_starts_from_the_hover_lqr():
    """State 5 of the 200 validation states (rng 12345): from the zero start L-BFGS stops at
    a local minimum (J = 32.8 with 200 iterations, 55 with 100; measured), while the hover
    LQR's controls alone cost about 0.5."""
    from pmp_agents.baselines.oracle import ORACLE_SETTINGS

    assert "lqr" in ORACLE_SETTINGS["Quadrotor2DProblem"]["inits"]
    problem = get_problem("Quadrotor2D-cont")
    q0 = torch.as_tensor(_states(problem, 200, seed=12345)[5:6], dtype=torch.float64)
    u = initial_controls(problem, q0, "lqr", np.random.default_rng(0))
    with torch.no_grad():
        r = rollout(problem, q0, controls=u)
    assert float(r.total_cost[0]) < 1.0 < 100.0 < float(_zero_cost(problem, q0)[0])
    assert float(r.states[0, -1].abs().max()) < 0.2  # near hover at rest at T


def test_initial_guesses_stay_inside_box():
    problem = get_problem("MountainCar-cont", horizon=20.0, dt=1.0, substeps=2)
    q0 = _states(problem, 4)
    rng = np.random.default_rng(0)
    for name in [
        "zero",
        "const+",
        "const-",
        "random",
        "switch-0.3",
        "pump-feedback",
        "energy-capture",
        "lqr",
        "dp",
    ]:
        u = initial_controls(problem, q0, name, rng)
        assert u.shape == (4, 20, 1)
        assert torch.all(u.abs() < 1.0)


@pytest.mark.slow
def test_mountaincar_long_horizon_beats_its_initial_guesses():
    problem = get_problem("MountainCar-cont", horizon=200.0, dt=1.0, substeps=2)
    q0 = _states(problem, 8)
    res = solve_oracle(problem, q0, max_iters=15, polish_iters=0)  # L-BFGS alone
    zero = _zero_cost(problem, q0)
    assert torch.all(res.total_cost <= zero)
    assert float(res.total_cost.mean()) < 0.1 * float(zero.mean())


def test_zero_control_safeguard():
    # a single iteration from a bad constant guess: the centre (zero control) must be kept
    problem = get_problem("Pendulum-cont")
    q0 = _states(problem, 4)
    res = solve_oracle(problem, q0, restarts=["const+"], max_iters=1)
    zero = _zero_cost(problem, q0)
    assert torch.all(res.total_cost <= zero + 1e-12)
    assert res.report["zero_control_kept"] >= 1
