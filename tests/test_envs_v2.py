"""The second set of problems (issue 12): cart-pole swing-up, acrobot, planar quadrotor,
the LQR-n family and MountainCar at T = 200.

The generic env tests (Gymnasium and SB3 ``check_env``, episode semantics, seeding, reset
options, rendering, rollout = env.step, gradcheck, measured substeps) run on every id of
``ENV_IDS`` in test_envs.py, test_rollout.py and test_problems.py, these ids included. This
file re-derives each new problem's physics independently and checks the exact optima."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import pmp_agents  # noqa: F401  (registers the ids)
from pmp_agents.baselines.oracle import _settings_for, initial_controls, solve_oracle
from pmp_agents.envs import (
    ENV_IDS,
    AcrobotProblem,
    CartPoleSwingUpProblem,
    LQRNProblem,
    MountainCarLongProblem,
    MountainCarProblem,
    Quadrotor2DProblem,
    get_problem,
    measure_substeps,
    rollout,
)
from pmp_agents.envs.lqr_n import lqr_system, zoh_discretise

DT = torch.float64
NEW_IDS = [
    "CartPoleSwingUp-cont",
    "Acrobot-cont",
    "Quadrotor2D-cont",
    "LQR-n2",
    "LQR-n4",
    "LQR-n8",
    "LQR-n16",
    "LQR-n32",
    "LQR-n64",
    "MountainCarLong-cont",
]
LQR_IDS = [i for i in NEW_IDS if i.startswith("LQR-n")]


def states(pb, n, split="test", seed=0):
    return pb.sample_initial_states(n, split, np.random.default_rng(seed))


@pytest.mark.parametrize("env_id", NEW_IDS)
def test_registered_and_passes_the_env_checkers(env_id):
    assert env_id in ENV_IDS and env_id in gym.registry
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(infinity|symmetric|normalized).*")
        gym_check_env(gym.make(env_id).unwrapped)
        sb3_check_env(gym.make(env_id, observe_time=True), warn=True)


@pytest.mark.parametrize("env_id", NEW_IDS)
def test_test_split_is_wider_than_train(env_id):
    pb = get_problem(env_id)
    train, test = states(pb, 4000, "train"), states(pb, 4000, "test")
    assert train.shape == test.shape == (4000, pb.state_dim) and train.dtype == DT
    spread = lambda x: (x - x.mean(0)).abs().amax(0)  # noqa: E731
    assert torch.all(spread(test) >= spread(train))
    assert spread(test).sum() > 1.4 * spread(train).sum()


# ------------------------------------------------------------------ cart-pole swing-up
def cartpole_energy(pb, q):
    """Energy of a cart with a uniform rod, from its kinematics (not from Gym's equations):
    rod centre at (x + l sin θ, l cos θ), moment of inertia m_p l²/3 about the centre."""
    x, xd, th, thd = q.unbind(-1)
    mc, mp, half, g = pb.masscart, pb.masspole, pb.half_length, pb.gravity
    vx, vy = xd + half * thd * torch.cos(th), -half * thd * torch.sin(th)
    kinetic = 0.5 * mc * xd**2 + 0.5 * mp * (vx**2 + vy**2) + 0.5 * mp * half**2 / 3 * thd**2
    return kinetic + mp * g * half * torch.cos(th)


def test_cartpole_swingup_energy_balance_for_any_angle():
    """With a constant force F the energy changes by the work F·Δx, for any θ (the Gym
    equations are the full rigid-body ones); F = 0 conserves it."""
    pb = CartPoleSwingUpProblem(horizon=1.0, substeps=40)
    gen = np.random.default_rng(1)
    q0 = torch.as_tensor(gen.uniform([-1, -2, -4, -6], [1, 2, 4, 6], size=(64, 4)))
    for force in (0.0, 0.7, -1.0):
        u = torch.full((64, pb.num_steps, 1), force, dtype=DT)
        q_t = rollout(pb, q0, controls=u, compute_eval=False).states[:, -1]
        work = pb.force_mag * force * (q_t[:, 0] - q0[:, 0])
        gap = cartpole_energy(pb, q_t) - cartpole_energy(pb, q0) - work
        assert gap.abs().max() < 1e-7


def test_cartpole_swingup_costs_and_start():
    pb = get_problem("CartPoleSwingUp-cont")
    assert (pb.horizon, pb.dt, pb.num_steps) == (4.0, 0.05, 80)
    q = torch.tensor([[0.3, -0.2, math.pi, 0.5], [0.0, 0.0, 2 * math.pi, 0.0]], dtype=DT)
    g = pb.terminal_cost(q)
    torch.testing.assert_close(g[0], torch.tensor(20 + 0.5 * (0.25 + 0.09 + 0.04), dtype=DT))
    assert abs(float(g[1])) < 1e-12  # upright by a full turn is upright
    u = torch.tensor([[3.0], [-0.5]], dtype=DT)  # clipped to ±1 in l
    torch.testing.assert_close(
        pb.running_cost(q, u), torch.tensor([0.05 + 0.0045, 0.0125], dtype=DT)
    )
    q0 = states(pb, 2000, "test")
    assert torch.all((q0[:, 2] - math.pi).abs() <= 0.2) and torch.all(q0[:, [0, 1, 3]].abs() <= 0.2)


# ------------------------------------------------------------------ acrobot
def acrobot_energy(pb, q):
    """Energy from the link kinematics: θ1 from hanging down, θ2 relative to link 1."""
    th1, th2, d1, d2 = q.unbind(-1)
    l1, lc1, lc2 = pb.link_length_1, pb.link_com_pos_1, pb.link_com_pos_2
    m1, m2, inertia, g = pb.link_mass_1, pb.link_mass_2, pb.link_moi, pb.gravity
    a12 = th1 + th2
    v1 = (lc1 * torch.cos(th1) * d1, lc1 * torch.sin(th1) * d1)
    v2 = (
        l1 * torch.cos(th1) * d1 + lc2 * torch.cos(a12) * (d1 + d2),
        l1 * torch.sin(th1) * d1 + lc2 * torch.sin(a12) * (d1 + d2),
    )
    kinetic = 0.5 * m1 * (v1[0] ** 2 + v1[1] ** 2) + 0.5 * m2 * (v2[0] ** 2 + v2[1] ** 2)
    kinetic = kinetic + 0.5 * inertia * d1**2 + 0.5 * inertia * (d1 + d2) ** 2
    y1, y2 = -lc1 * torch.cos(th1), -l1 * torch.cos(th1) - lc2 * torch.cos(a12)
    return kinetic + g * (m1 * y1 + m2 * y2)


def test_acrobot_energy_balance():
    """A constant elbow torque τ does the work τ·Δθ2; τ = 0 conserves the energy."""
    pb = AcrobotProblem(horizon=1.0, substeps=40)
    gen = np.random.default_rng(2)
    q0 = torch.as_tensor(gen.uniform([-4, -4, -3, -3], [4, 4, 3, 3], size=(64, 4)))
    for tau in (0.0, 2.5, -5.0):
        u = torch.full((64, pb.num_steps, 1), tau, dtype=DT)
        q_t = rollout(pb, q0, controls=u, compute_eval=False).states[:, -1]
        gap = acrobot_energy(pb, q_t) - acrobot_energy(pb, q0) - tau * (q_t[:, 1] - q0[:, 1])
        assert gap.abs().max() < 1e-7


def test_acrobot_matches_gymnasium_book_equations():
    gym_env = gym.make("Acrobot-v1").unwrapped
    assert gym_env.book_or_nips == "book"
    pb = AcrobotProblem()
    gen = np.random.default_rng(3)
    q = gen.uniform([-4, -4, -5, -9], [4, 4, 5, 9], size=(32, 4))
    u = gen.uniform(-5, 5, size=(32, 1))
    ours = pb.dynamics(torch.as_tensor(q), torch.as_tensor(u)).numpy()
    ref = np.array([gym_env._dsdt(np.append(qi, ui))[:4] for qi, ui in zip(q, u)])
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12)


def test_acrobot_costs():
    pb = get_problem("Acrobot-cont")
    assert (pb.horizon, pb.num_steps, tuple(pb.control_high)) == (5.0, 100, (5.0,))
    q = torch.tensor([[0.0, 0.0, 0.0, 0.0], [math.pi, 0.0, 0.0, 0.0], [math.pi, 0, 1, -2]])
    torch.testing.assert_close(
        pb.terminal_cost(q.double()), torch.tensor([20.0, 0.0, 2.5]).double()
    )


# ------------------------------------------------------------------ quadrotor
def test_quadrotor_newton_euler():
    """Linear and angular momentum balance of the planar rigid body: world force = thrust
    along the body axis (rotated by φ) + weight, torque = arm × thrust difference."""
    pb = Quadrotor2DProblem()
    gen = np.random.default_rng(4)
    q = torch.as_tensor(gen.uniform(-3, 3, size=(50, 6)))
    u = torch.as_tensor(gen.uniform(-4.905, 4.905, size=(50, 2)))
    f = pb.dynamics(q, u)
    thrusts = pb.hover_thrust + u  # [B, 2]: right, left
    phi = q[:, 2]
    rot = torch.stack(
        [torch.stack([torch.cos(phi), -torch.sin(phi)], -1),
         torch.stack([torch.sin(phi), torch.cos(phi)], -1)], -2
    )  # fmt: skip
    body_force = torch.stack([torch.zeros_like(phi), thrusts.sum(1)], -1)
    force = (rot @ body_force[:, :, None])[:, :, 0] + torch.tensor(
        [0.0, -pb.mass * pb.gravity], dtype=DT
    )
    torch.testing.assert_close(f[:, :3], q[:, 3:])
    torch.testing.assert_close(pb.mass * f[:, 3:5], force)
    torch.testing.assert_close(
        pb.inertia * f[:, 5], pb.arm_length * (thrusts[:, 0] - thrusts[:, 1])
    )


def test_quadrotor_hover_and_free_fall():
    pb = get_problem("Quadrotor2D-cont")
    q0 = torch.zeros(5, 6, dtype=DT)
    q0[:, :2] = torch.as_tensor(np.random.default_rng(5).uniform(-2, 2, size=(5, 2)))
    hover = rollout(pb, q0, controls=torch.zeros(5, pb.num_steps, 2, dtype=DT))
    torch.testing.assert_close(hover.states[:, -1], q0, atol=1e-12, rtol=0)  # an equilibrium
    off = torch.full((5, pb.num_steps, 2), -pb.hover_thrust, dtype=DT)  # rotors off
    fall = rollout(pb, q0, controls=off).states[:, -1]
    t = pb.horizon
    torch.testing.assert_close(fall[:, 1], q0[:, 1] - 0.5 * pb.gravity * t**2)
    torch.testing.assert_close(fall[:, 4], torch.full((5,), -pb.gravity * t, dtype=DT))
    assert tuple(pb.control_low) == (-4.905, -4.905) and pb.control_weights == (0.1, 0.1)


# ------------------------------------------------------------------ u* and f_u
def _numeric_argmin(pb, q, p):
    """Projected gradient descent on H in u (convex in u for these problems), from the box
    centre, as an independent check of the closed form."""
    low, high = pb.control_bounds(q)
    u = (0.5 * (low + high)).expand(q.shape[0], pb.control_dim).clone()
    r = torch.as_tensor(pb.control_weights, dtype=DT)
    step = 0.5 / r  # 1/L for the quadratic part 2R
    for _ in range(200):
        uu = u.detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(pb.hamiltonian(q, p, uu).sum(), uu)
        u = torch.clamp(u - step * grad, low, high)
    return u


@pytest.mark.parametrize("env_id", ["CartPoleSwingUp-cont", "Acrobot-cont", "Quadrotor2D-cont"])
def test_exact_optimal_control_is_the_argmin(env_id):
    pb = get_problem(env_id)
    q = states(pb, 64, "test", seed=6)
    q = q + torch.as_tensor(np.random.default_rng(7).normal(0, 1, size=q.shape))
    gen = np.random.default_rng(8)
    scale = 10.0 ** gen.uniform(-3, 1, size=(64, 1))  # interior and saturated u*
    p = torch.as_tensor(scale * gen.normal(size=q.shape))
    u_star = pb.optimal_control(q, p)
    u_num = _numeric_argmin(pb, q, p)
    torch.testing.assert_close(u_star, u_num, atol=1e-6, rtol=0)
    low, high = pb.control_bounds(q)
    assert torch.any(u_star == high) and torch.any((u_star > low) & (u_star < high))


@pytest.mark.parametrize("env_id", LQR_IDS[:3] + ["Quadrotor2D-cont", "CartPoleSwingUp-cont"])
def test_analytic_or_default_f_u_matches_autograd(env_id):
    pb = get_problem(env_id)
    q = states(pb, 8, seed=9)
    low, high = pb.control_bounds(q)
    u = low + (high - low) * torch.as_tensor(
        np.random.default_rng(10).uniform(size=(8, pb.control_dim))
    )
    jac = torch.func.vmap(torch.func.jacrev(lambda qq, uu: pb.dynamics(qq[None], uu[None])[0], 1))
    torch.testing.assert_close(pb.dynamics_jacobian_u(q, u), jac(q, u))


# ------------------------------------------------------------------ LQR-n
def test_lqr_system_spectrum_and_sizes():
    for n in (2, 4, 8, 16, 32, 64):
        a, b = lqr_system(n)
        eig = np.linalg.eigvals(a)
        assert b.shape == (n, n // 2)
        assert eig.real.max() == pytest.approx(0.5) and (
            n == 2 or eig.real.min() == pytest.approx(-1)
        )
        np.testing.assert_array_equal(lqr_system(n)[0], a)  # fixed seed per n
    with pytest.raises(ValueError, match="even integer"):
        LQRNProblem(n=3)


def test_van_loan_matches_quadrature():
    """The exact ZOH matrices against a fine Simpson quadrature of the interval."""
    a, b = lqr_system(4)
    q, r, d = np.eye(4), 0.1 * np.eye(2), 0.05
    f, m_cost, ab = zoh_discretise(a, b, q, r, d)
    k = 6
    at = np.zeros((k, k))
    at[:4, :4], at[:4, 4:] = a, b
    qt = np.zeros((k, k))
    qt[:4, :4], qt[4:, 4:] = q, r
    ts = np.linspace(0, d, 401)
    exps = [torch.linalg.matrix_exp(torch.as_tensor(at * t)).numpy() for t in ts]
    vals = np.stack([e.T @ qt @ e for e in exps])
    w = np.ones(401)
    w[1:-1:2], w[2:-1:2] = 4, 2
    quad = (w[:, None, None] * vals).sum(0) * (ts[1] - ts[0]) / 3
    np.testing.assert_allclose(m_cost, quad, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(f, exps[-1], rtol=1e-12, atol=1e-14)
    assert np.abs(m_cost[:4, 4:]).max() > 1e-4  # the cross term is there


@pytest.mark.parametrize("env_id", LQR_IDS)
def test_lqr_env_cost_matches_exact_zoh_optimum(env_id):
    """RK4 with the default substeps reproduces the exact ZOH cost of the Riccati controls,
    through the batched rollout and through env.step; the box never binds on the splits."""
    pb = get_problem(env_id)
    q0 = states(pb, 64, "test")
    sol = pb.riccati_optimum(q0)
    ro = rollout(pb, q0, controls=sol.controls)
    assert ((ro.total_cost - sol.cost).abs() / sol.cost).max() < 5e-6
    torch.testing.assert_close(ro.states, sol.states, rtol=1e-5, atol=2e-5)
    env = gym.make(env_id).unwrapped
    env.reset(options={"state": q0[0].numpy()})
    total = sum(-env.step(u.numpy())[1] for u in sol.controls[0])
    assert total == pytest.approx(float(sol.cost[0]), rel=5e-6)
    both = torch.cat([states(pb, 2000, "test", 1), states(pb, 2000, "train", 2)])
    assert pb.riccati_optimum(both).controls.abs().max() <= pb.u_max / 1.5


@pytest.mark.parametrize(
    "env_id",
    [
        "LQR-n2",
        pytest.param("LQR-n8", marks=pytest.mark.slow),
        pytest.param("LQR-n32", marks=pytest.mark.slow),
    ],
)
def test_oracle_matches_riccati(env_id):
    pb = get_problem(env_id)
    q0 = states(pb, 6, "test", seed=3)
    res = solve_oracle(pb, q0)
    sol = pb.riccati_optimum(q0)
    torch.testing.assert_close(res.total_cost, sol.cost, rtol=1e-6, atol=0)
    torch.testing.assert_close(res.controls, sol.controls, rtol=0, atol=1e-3 * pb.u_max)
    assert res.report["max_projected_grad_norm"] < 1e-5


def test_lqr_riccati_is_optimal_against_perturbations():
    """J of the Riccati controls is not beaten by any perturbed control sequence (the env's
    own RK4 cost; its ZOH error is ~1e-7, far below the perturbation's cost increase)."""
    pb = get_problem("LQR-n4")
    q0 = states(pb, 4, "test", seed=4)
    sol = pb.riccati_optimum(q0)
    base = rollout(pb, q0, controls=sol.controls).total_cost
    gen = np.random.default_rng(5)
    for _ in range(5):
        du = torch.as_tensor(gen.normal(0, 0.05, size=sol.controls.shape))
        assert torch.all(rollout(pb, q0, controls=sol.controls + du).total_cost > base)


# ------------------------------------------------------------------ MountainCar T = 200
def test_mountaincar_long_is_mountaincar_at_t200():
    pb = get_problem("MountainCarLong-cont")
    assert isinstance(pb, MountainCarProblem)
    assert (pb.horizon, pb.dt, pb.substeps, pb.num_steps) == (200.0, 1.0, 2, 200)
    assert pb.substeps == measure_substeps(MountainCarLongProblem(substeps=1))
    ref = MountainCarProblem(horizon=200, dt=1, substeps=2)
    q0 = states(pb, 8)
    u = torch.as_tensor(np.random.default_rng(6).uniform(-1, 1, size=(8, 200, 1)))
    torch.testing.assert_close(
        rollout(pb, q0, controls=u).total_cost, rollout(ref, q0, controls=u).total_cost
    )
    assert _settings_for(pb)["inits"] == ["dp"]  # the long-horizon oracle settings


# ------------------------------------------------------------------ oracle swings up (slow)
@pytest.mark.slow
@pytest.mark.parametrize(
    "env_id, upright, velocities",
    [
        ("CartPoleSwingUp-cont", lambda q: torch.cos(q[:, 2]), [1, 3]),
        (
            "Acrobot-cont",
            lambda q: -0.5 * (torch.cos(q[:, 0]) + torch.cos(q[:, 0] + q[:, 1])),
            [2, 3],
        ),
    ],
)
def test_oracle_swings_up(env_id, upright, velocities):
    """From a hanging test state the oracle ends upright and nearly at rest, at a cost far
    below zero control (40 L-BFGS iterations: a swing-up, not the converged optimum)."""
    pb = get_problem(env_id)
    q0 = states(pb, 1, "test")
    zero = rollout(pb, q0, controls=torch.zeros(1, pb.num_steps, 1, dtype=DT)).total_cost
    restart = "zero" if env_id == "CartPoleSwingUp-cont" else "bang-search"
    res = solve_oracle(pb, q0, restarts=[restart], max_iters=40)
    assert torch.all(res.total_cost < 0.1 * zero)
    q_t = res.rollout.states[:, -1]
    assert torch.all(upright(q_t) > 0.95) and torch.all(q_t[:, velocities].abs() < 0.5)


def test_bang_search_initial_guess():
    """Piecewise-constant bang-bang schedules inside the box, better than zero control."""
    pb = get_problem("CartPoleSwingUp-cont")
    q0 = states(pb, 2)
    u = initial_controls(pb, q0, "bang-search-8", np.random.default_rng(0))
    assert u.shape == (2, 80, 1) and torch.all(u.abs() == 0.9)
    assert torch.all(u.reshape(2, 8, 10)[:, :, 1:] == u.reshape(2, 8, 10)[:, :, :1])
    zero = torch.zeros_like(u)
    assert torch.all(
        rollout(pb, q0, controls=u).total_cost < rollout(pb, q0, controls=zero).total_cost
    )
    with pytest.raises(ValueError, match="segments >= 1"):
        initial_controls(pb, q0, "bang-search-0", np.random.default_rng(0))
