"""The control problems' math: formulas (against SPEC §2 and Gymnasium itself), samplers,
derivatives (gradcheck, analytic f_u), the exact u*(q, p), the envelope identities of
h(q, p), RK4 convergence and the measured substeps."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from pmp_agents.envs import (
    ENV_IDS,
    CartPoleProblem,
    ControlProblem,
    LQRUnevenProblem,
    MountainCarProblem,
    PendulumProblem,
    get_problem,
    measure_substeps,
    resolve_problem,
    rollout,
)

DT = torch.float64

#: (problem factory, name) for every problem, LQR with r = 0 (paper) and r > 0
PROBLEMS = {
    "Pendulum-cont": PendulumProblem,
    "CartPole-cont": CartPoleProblem,
    "MountainCar-cont": MountainCarProblem,
    "LQR-r0": lambda: LQRUnevenProblem(r=0.0, s=0.0),
    "LQR-r1": lambda: LQRUnevenProblem(r=1.0, s=0.5),
}

#: costate scale per problem, chosen so that roughly half of the u* hit the box
P_SCALE = {
    "Pendulum-cont": 2.0,
    "CartPole-cont": 0.08,
    "MountainCar-cont": 200.0,
    "LQR-r0": 1.0,
    "LQR-r1": 15.0,
}


def smooth_points(pb: ControlProblem, n: int, seed: int = 0):
    """Random ``(q, u, p)`` away from clip and wrap kinks: |u| ≤ 0.9·bound, |θ| < 2."""
    gen = np.random.default_rng(seed)
    if isinstance(pb, PendulumProblem):
        q = gen.uniform((-2.0, -2.0), (2.0, 2.0), size=(n, 2))
    elif isinstance(pb, CartPoleProblem):
        q = gen.uniform(-0.5, 0.5, size=(n, 4))
    elif isinstance(pb, MountainCarProblem):
        q = gen.uniform((-1.2, -0.07), (0.6, 0.07), size=(n, 2))
    else:
        q = gen.uniform(-2.0, 2.0, size=(n, pb.state_dim))
    u = 0.9 * gen.uniform(pb._low_np, pb._high_np, size=(n, pb.control_dim))
    p = gen.normal(size=(n, pb.state_dim))
    return (torch.as_tensor(x, dtype=DT) for x in (q, u, p))


# ---------------------------------------------------------------------- formulas
def test_pendulum_formulas_match_spec_table():
    pb = PendulumProblem()
    q, u, _ = smooth_points(pb, 50)
    u = torch.cat([u, torch.tensor([[3.0], [-7.0]], dtype=DT)])  # outside the box: clipped
    q = torch.cat([q, torch.tensor([[3.5, 0.2], [-4.0, 1.0]], dtype=DT)])  # needs the wrap
    th, thdot, uc = q[:, 0].numpy(), q[:, 1].numpy(), np.clip(u[:, 0].numpy(), -2, 2)
    wrap = (th + np.pi) % (2 * np.pi) - np.pi
    g = (wrap + np.pi / 2) ** 2
    f = np.stack([thdot, 3 * 9.8 / 2 * np.sin(th) + 3 * uc], 1)
    np.testing.assert_allclose(pb.dynamics(q, u).numpy(), f, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(pb.running_cost(q, u).numpy(), uc**2 + g, rtol=1e-13)
    np.testing.assert_allclose(pb.terminal_cost(q).numpy(), g, rtol=1e-13)
    np.testing.assert_allclose(pb.eval_cost(q).numpy(), g, rtol=1e-13)
    # the target is θ = −π/2 (horizontal), a full swing counts as reaching it
    target = torch.tensor([[-math.pi / 2, 0.0], [-math.pi / 2 + 2 * math.pi, 0.0]], dtype=DT)
    assert pb.terminal_cost(target).abs().max() < 1e-12


def test_pendulum_dynamics_match_gymnasium_pendulum_v1():
    """θ̈ of Pendulum-v1 (with g = 9.8) from its Euler step equals our f."""
    env = gym.make("Pendulum-v1", g=9.8).unwrapped
    env.reset(seed=0)
    pb = PendulumProblem()
    gen = np.random.default_rng(1)
    for _ in range(10):
        th, thdot, u = gen.uniform(-3, 3), gen.uniform(-2, 2), gen.uniform(-2.5, 2.5)
        env.state = np.array([th, thdot])
        env.step(np.array([u], dtype=np.float32))
        acc_gym = (env.state[1] - thdot) / env.dt
        u32 = float(np.float32(u))
        f = pb.dynamics(torch.tensor([[th, thdot]], dtype=DT), torch.tensor([[u32]], dtype=DT))
        assert f[0, 1].item() == pytest.approx(acc_gym, rel=1e-6, abs=1e-6)  # float32 u


def test_cartpole_dynamics_match_gymnasium_cartpole_v1():
    """Our f equals Gymnasium's CartPole equations (read off its Euler step) for any force."""
    env = gym.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    pb = CartPoleProblem()
    gen = np.random.default_rng(2)
    for _ in range(10):
        q = gen.uniform(-0.5, 0.5, size=4)
        u = gen.uniform(-1.5, 1.5)
        env.state = q.copy()
        env.force_mag = 10.0 * float(np.clip(u, -1, 1))  # action 1 pushes with +force_mag
        env.steps_beyond_terminated = None
        env.step(1)
        xacc = (env.state[1] - q[1]) / env.tau
        thacc = (env.state[3] - q[3]) / env.tau
        f = pb.dynamics(torch.tensor(q)[None], torch.tensor([[u]], dtype=DT))[0].numpy()
        np.testing.assert_allclose(f, [q[1], xacc, q[3], thacc], rtol=1e-9, atol=1e-9)
    qq, uu, _ = smooth_points(pb, 20)
    theta12 = 12 * 2 * math.pi / 360
    np.testing.assert_allclose(
        pb.running_cost(qq, 3 * uu).numpy(), 0.5 * np.clip(3 * uu[:, 0].numpy(), -1, 1) ** 2
    )
    np.testing.assert_allclose(pb.terminal_cost(qq).numpy(), (qq[:, 2].numpy() / theta12) ** 2)
    np.testing.assert_allclose(pb.eval_cost(qq).numpy(), pb.terminal_cost(qq).numpy())


def test_mountaincar_formulas_match_spec_and_gymnasium():
    env = gym.make("MountainCarContinuous-v0").unwrapped
    env.reset(seed=0)
    pb = MountainCarProblem()
    gen = np.random.default_rng(3)
    for _ in range(10):
        q = gen.uniform((-1.0, -0.03), (0.4, 0.03)).astype(np.float32)
        u = np.float32(gen.uniform(-1.5, 1.5))
        env.state = q.copy()
        env.step(np.array([u]))
        acc_gym = float(env.state[1]) - float(q[1])  # time unit = one Gym step
        f = pb.dynamics(torch.tensor(q, dtype=DT)[None], torch.tensor([[float(u)]], dtype=DT))
        assert f[0, 1].item() == pytest.approx(acc_gym, abs=2e-8)
        assert f[0, 0].item() == pytest.approx(float(q[1]))
    qq, uu, _ = smooth_points(pb, 20)
    x, v, uc = qq[:, 0].numpy(), qq[:, 1].numpy(), np.clip(2 * uu[:, 0].numpy(), -1, 1)
    g = (x - 0.45) ** 2 + v**2
    np.testing.assert_allclose(pb.running_cost(qq, 2 * uu).numpy(), 0.1 * uc**2 + g)
    np.testing.assert_allclose(pb.terminal_cost(qq).numpy(), g)
    np.testing.assert_allclose(pb.eval_cost(qq).numpy(), (x - 0.45) ** 2)


def test_lqr_formulas():
    pb = LQRUnevenProblem(r=0.3, s=2.0)
    np.testing.assert_array_equal(pb.time_grid, [0, 1, 2, 4, 8])
    np.testing.assert_array_equal(pb.step_durations, [1, 1, 2, 4])
    assert pb.num_steps == 4 and pb.horizon == 8.0
    q = torch.tensor([[1.5], [-0.5]], dtype=DT)
    u = torch.tensor([[2.0], [-20.0]], dtype=DT)
    qn, c = pb.integrate_interval(q, u, 2.0)
    np.testing.assert_allclose(qn.numpy()[:, 0], [1.5 + 2 * 2.0, -0.5 - 2 * 10.0])
    np.testing.assert_allclose(
        c.numpy(), [2 * 0.5 * (1.5**2 + 0.3 * 4), 2 * 0.5 * (0.25 + 0.3 * 100)]
    )
    np.testing.assert_allclose(pb.terminal_cost(q).numpy(), [0.5 * 2 * 2.25, 0.5 * 2 * 0.25])
    assert pb.control_weights == (0.15,)


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_controls_are_clipped_before_f_and_l(name):
    pb = PROBLEMS[name]()
    q, _, _ = smooth_points(pb, 8)
    high = torch.as_tensor(pb._high_np, dtype=DT).expand(8, -1)
    low = torch.as_tensor(pb._low_np, dtype=DT).expand(8, -1)
    for edge, beyond in ((high, 3 * high + 1), (low, 3 * low - 1)):
        torch.testing.assert_close(pb.dynamics(q, beyond), pb.dynamics(q, edge))
        torch.testing.assert_close(pb.running_cost(q, beyond), pb.running_cost(q, edge))


# ---------------------------------------------------------------------- samplers
@pytest.mark.parametrize(
    ("env_id", "split", "low", "high"),
    [
        ("Pendulum-cont", "train", (-0.1 * math.pi, -0.1), (0.1 * math.pi, 0.1)),
        ("Pendulum-cont", "test", (-0.01 * math.pi, -0.01), (0.01 * math.pi, 0.01)),
        ("CartPole-cont", "train", (-0.01,) * 4, (0.01,) * 4),
        ("CartPole-cont", "test", (-0.05,) * 4, (0.05,) * 4),
        ("MountainCar-cont", "train", (-0.6, -0.07), (0.3, 0.07)),
        ("MountainCar-cont", "test", (-1.2, -0.07), (0.6, 0.07)),
        ("LQR-uneven", "train", (-2.0,), (2.0,)),
        ("LQR-uneven", "test", (-2.0,), (2.0,)),
    ],
)
def test_samplers_match_spec(env_id, split, low, high):
    pb = get_problem(env_id)
    x = pb.sample_initial_states(4000, split, np.random.default_rng(0))
    assert isinstance(x, torch.Tensor) and x.dtype == torch.float64
    assert x.shape == (4000, pb.state_dim)
    low, high = np.asarray(low), np.asarray(high)
    xn = x.numpy()
    assert np.all(xn >= low) and np.all(xn <= high)
    span = high - low  # uniform: the sample fills the whole box
    assert np.all(xn.min(0) < low + 0.01 * span) and np.all(xn.max(0) > high - 0.01 * span)
    again = pb.sample_initial_states(4000, split, np.random.default_rng(0))
    torch.testing.assert_close(x, again, rtol=0, atol=0)
    other = pb.sample_initial_states(4000, split, np.random.default_rng(1))
    assert not torch.equal(x, other)


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_sampler_rejects_a_bad_split(env_id):
    with pytest.raises(ValueError, match="split must be 'train' or 'test'; received 'val'"):
        get_problem(env_id).sample_initial_states(3, "val", np.random.default_rng(0))


# ---------------------------------------------------------------------- derivatives
@pytest.mark.parametrize("name", list(PROBLEMS))
def test_gradcheck_dynamics_and_costs(name):
    pb = PROBLEMS[name]()
    q, u, p = smooth_points(pb, 4, seed=5)
    q, u, p = (x.requires_grad_(True) for x in (q, u, p))
    assert torch.autograd.gradcheck(pb.dynamics, (q, u))
    assert torch.autograd.gradcheck(pb.running_cost, (q, u))
    assert torch.autograd.gradcheck(pb.terminal_cost, (q,))
    assert torch.autograd.gradcheck(pb.eval_cost, (q,))
    assert torch.autograd.gradcheck(pb.hamiltonian, (q, p, u))
    # ∇g against central differences, and ∇g itself differentiable (second derivatives)
    grad = pb.terminal_cost_grad(q.detach())
    eps = 1e-6
    for i in range(pb.state_dim):
        e = torch.zeros_like(q)
        e[:, i] = eps
        fd = (pb.terminal_cost(q + e) - pb.terminal_cost(q - e)).detach() / (2 * eps)
        torch.testing.assert_close(grad[:, i], fd, rtol=1e-6, atol=1e-7)
    assert torch.autograd.gradcheck(pb.terminal_cost_grad, (q,))


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_analytic_dynamics_jacobian_u_matches_autograd(name):
    pb = PROBLEMS[name]()
    q, u, _ = smooth_points(pb, 16, seed=6)
    high = torch.as_tensor(pb._high_np, dtype=DT)
    low = torch.as_tensor(pb._low_np, dtype=DT)
    edges = torch.stack([high, low, 3.0 * high, 3.0 * low])  # on the box, then outside
    u = torch.cat([u, edges])
    q = torch.cat([q, q[:4]])
    analytic = pb.dynamics_jacobian_u(q, u)
    assert analytic.shape == (20, pb.state_dim, pb.control_dim)
    autograd = ControlProblem.dynamics_jacobian_u(pb, q, u)  # the generic default
    torch.testing.assert_close(analytic, autograd, rtol=1e-12, atol=1e-12)
    assert analytic[16:18].abs().amax(1).min() > 0  # slope 1 on the closed box (clamp's)
    assert analytic[18:].abs().max() == 0  # the clip has zero slope outside the box
    # and against central differences inside the box
    eps = 1e-6
    fd = (pb.dynamics(q[:16], u[:16] + eps) - pb.dynamics(q[:16], u[:16] - eps)) / (2 * eps)
    torch.testing.assert_close(analytic[:16, :, 0], fd, rtol=1e-7, atol=1e-8)
    # differentiable in q (used when u*(q, p) is differentiated)
    qq = q[:4].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: pb.dynamics_jacobian_u(x, u[:4]), (qq,))


# ---------------------------------------------------------------------- u*(q, p) and h
def brute_force_u(pb: ControlProblem, q, p, k: int = 20001):
    """argmin of H over a fine grid of the (scalar) control box → (u [B, 1], H_min [B])."""
    grid = torch.linspace(float(pb._low_np[0]), float(pb._high_np[0]), k, dtype=DT)
    b = q.shape[0]
    hv = pb.hamiltonian(
        q.repeat_interleave(k, 0), p.repeat_interleave(k, 0), grid.repeat(b)[:, None]
    ).reshape(b, k)
    h_min, idx = hv.min(1)
    return grid[idx][:, None], h_min, float(grid[1] - grid[0])


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_optimal_control_is_the_box_constrained_argmin(name):
    pb = PROBLEMS[name]()
    q, _, p = smooth_points(pb, 64, seed=7)
    p = P_SCALE[name] * p
    u_star = pb.optimal_control(q, p)
    assert u_star.shape == (64, 1)
    low, high = float(pb._low_np[0]), float(pb._high_np[0])
    assert torch.all(u_star >= low) and torch.all(u_star <= high)
    active = (u_star[:, 0] == low) | (u_star[:, 0] == high)
    if name != "LQR-r0":  # both regimes are exercised
        assert 0.2 < active.double().mean() < 0.8
    else:  # r = 0: H is linear in u, the minimiser is bang-bang
        assert torch.all(active)
    u_grid, h_grid, spacing = brute_force_u(pb, q, p)
    h_star = pb.hamiltonian(q, p, u_star)
    assert torch.all(h_star <= h_grid + 1e-10 * (1 + h_grid.abs()))
    torch.testing.assert_close(u_star, u_grid, rtol=0, atol=spacing)


class _ShiftedBox(ControlProblem):
    """A user-style problem (generic autograd f_u) whose box [1, 3] does not contain 0."""

    state_dim, control_dim = 1, 1
    control_low, control_high = (1.0,), (3.0,)
    control_weights = (1.0,)

    def dynamics(self, q, u):
        return torch.sin(q) + self.clip_control(u)

    def running_cost(self, q, u):
        return q[:, 0] ** 2 + self.clip_control(u)[:, 0] ** 2

    def terminal_cost(self, q):
        return q[:, 0] ** 2

    def sample_initial_states(self, n, split="train", rng=None):
        return torch.as_tensor(rng.uniform(-1, 1, size=(n, 1)))


def test_optimal_control_of_a_user_problem_with_a_box_away_from_zero():
    pb = _ShiftedBox()
    gen = np.random.default_rng(12)
    q = torch.as_tensor(gen.uniform(-1, 1, size=(64, 1)))
    p = torch.as_tensor(gen.uniform(-9, 1, size=(64, 1)))
    u_star = pb.optimal_control(q, p)
    torch.testing.assert_close(u_star, torch.clamp(-p / 2, 1.0, 3.0))  # clip(−½R⁻¹f_uᵀp)
    interior = (u_star[:, 0] > 1) & (u_star[:, 0] < 3)
    assert 0.2 < interior.double().mean() < 0.8
    u_grid, h_grid, spacing = brute_force_u(pb, q, p)
    torch.testing.assert_close(u_star, u_grid, rtol=0, atol=spacing)
    assert torch.all(pb.hamiltonian(q, p, u_star) <= h_grid + 1e-12)


@pytest.mark.parametrize("name", ["Pendulum-cont", "CartPole-cont", "LQR-r1"])
def test_numeric_optimal_control_fallback(name):
    """Without ``control_weights`` the numeric minimiser finds the same u* (to 1e-3)."""
    base = PROBLEMS[name]()
    numeric = type(base).__new__(type(base))
    numeric.__dict__.update(base.__dict__)
    numeric.__class__ = type("Numeric", (type(base),), {"control_weights": None})
    q, _, p = smooth_points(base, 32, seed=8)
    p = P_SCALE[name] * p
    exact, approx = base.optimal_control(q, p), numeric.optimal_control(q, p)
    span = float(base._high_np[0] - base._low_np[0])
    torch.testing.assert_close(approx, exact, rtol=0, atol=1e-3 * span)
    h_exact, h_approx = base.hamiltonian(q, p, exact), base.hamiltonian(q, p, approx)
    assert torch.all(h_approx >= h_exact - 1e-12)
    torch.testing.assert_close(h_approx, h_exact, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_reduced_hamiltonian_envelope_identities(name):
    """∂h/∂p = f(q, u*) and ∂h/∂q = ∂H/∂q at u* (held fixed), in and off the box."""
    pb = PROBLEMS[name]()
    q, _, p = smooth_points(pb, 32, seed=9)
    q, p = q.requires_grad_(True), (P_SCALE[name] * p).requires_grad_(True)
    h = pb.reduced_hamiltonian(q, p)
    h_q, h_p = torch.autograd.grad(h.sum(), (q, p))
    u_star = pb.optimal_control(q, p).detach()
    torch.testing.assert_close(h_p, pb.dynamics(q, u_star).detach(), rtol=1e-10, atol=1e-10)
    (H_q,) = torch.autograd.grad(pb.hamiltonian(q, p, u_star).sum(), q)
    torch.testing.assert_close(h_q, H_q, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(h, pb.hamiltonian(q, p, u_star))


def test_optimal_control_is_differentiable_inside_the_box():
    """u* = −½R⁻¹f_uᵀp: its autograd derivative in p is −½R⁻¹f_uᵀ where unconstrained."""
    pb = CartPoleProblem()
    q, _, p = smooth_points(pb, 8, seed=10)
    p = (0.01 * p).requires_grad_(True)  # small costates: u* interior
    u = pb.optimal_control(q, p)
    assert torch.all(u.abs() < 1)
    (du_dp,) = torch.autograd.grad(u.sum(), p)
    fu = pb.dynamics_jacobian_u(q, torch.zeros(8, 1, dtype=DT))[:, :, 0]
    torch.testing.assert_close(du_dp, -0.5 * fu / 0.5)
    assert torch.autograd.gradcheck(pb.optimal_control, (q.requires_grad_(True), p))


# ---------------------------------------------------------------------- integration
@pytest.mark.parametrize(
    ("env_id", "duration", "scale"),
    [("Pendulum-cont", 0.2, 10.0), ("CartPole-cont", 0.2, 10.0), ("MountainCar-cont", 20.0, 1.0)],
)
def test_rk4_converges_at_fourth_order(env_id, duration, scale):
    """Halving the substep shrinks the change of (q_next, ∫l) by ≈ 2⁴ = 16."""
    cls = ENV_IDS[env_id]
    ref = cls()
    gen = np.random.default_rng(11)
    q0 = ref.sample_initial_states(16, "test", gen) * scale
    u = torch.as_tensor(0.8 * gen.uniform(ref._low_np, ref._high_np, size=(16, 1)))

    def step(substeps):
        qn, c = cls(substeps=substeps).integrate_interval(q0, u, duration)
        return torch.cat([qn, c[:, None]], 1)

    x = [step(s) for s in (2, 4, 8, 16)]
    diffs = [(a - b).norm().item() for a, b in zip(x, x[1:])]
    ratios = [d1 / d2 for d1, d2 in zip(diffs, diffs[1:])]
    assert diffs[-1] > 1e-13  # above round-off, so the ratios mean something
    for ratio in ratios:
        assert 12.0 < ratio < 20.0, (diffs, ratios)


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_default_substeps_are_the_measured_ones(env_id):
    pb = get_problem(env_id)
    assert pb.substeps == measure_substeps(pb)


def test_substeps_are_measured_for_a_non_default_dt():
    pb = PendulumProblem(horizon=2.0, dt=0.1)
    assert pb.num_steps == 20
    assert pb.substeps == measure_substeps(PendulumProblem(horizon=2.0, dt=0.1, substeps=1))
    assert PendulumProblem(horizon=2.0).substeps == PendulumProblem.default_substeps


@pytest.mark.parametrize(
    ("env_id", "zero_j", "zero_eval"),
    [
        ("Pendulum-cont", 5.09, 2.61),
        ("CartPole-cont", 13.2, 13.2),
        ("MountainCar-cont", 1.70, 0.849),
    ],
)
def test_zero_control_anchors_of_spec(env_id, zero_j, zero_eval):
    """SPEC §6: 2000 test states (seed 0), T = 1, dt = 0.05, zero control."""
    pb = get_problem(env_id)
    q0 = pb.sample_initial_states(2000, "test", np.random.default_rng(0))
    out = rollout(pb, q0, controls=torch.zeros(2000, pb.num_steps, 1, dtype=DT))
    assert out.total_cost.mean().item() == pytest.approx(zero_j, rel=5e-3)
    assert out.eval_costs[:, -1].mean().item() == pytest.approx(zero_eval, rel=5e-3)


# ---------------------------------------------------------------------- construction
def test_resolve_problem_and_config_round_trip():
    pb = PendulumProblem(horizon=2.0, dt=0.1)
    again = resolve_problem(pb.spec_id, **pb.config())
    assert type(again) is PendulumProblem and again.config() == pb.config()
    assert resolve_problem(pb) is pb
    assert isinstance(resolve_problem(CartPoleProblem, horizon=0.5), CartPoleProblem)
    lqr = LQRUnevenProblem(r=0.5, s=1.0, grid=(0, 0.5, 2))
    lqr2 = resolve_problem(lqr.spec_id, **lqr.config())
    np.testing.assert_array_equal(lqr2.time_grid, [0, 0.5, 2])
    assert (lqr2.r, lqr2.s) == (0.5, 1.0)
    with pytest.raises(TypeError, match="instance .* together with kwargs"):
        resolve_problem(pb, horizon=1.0)
    with pytest.raises(ValueError, match="expected 'module:Class'"):
        resolve_problem("PendulumProblem")
    with pytest.raises(TypeError, match="expected a ControlProblem"):
        resolve_problem(3.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"horizon": -1.0}, "horizon must be a positive finite time"),
        ({"horizon": float("nan")}, "horizon must be a positive finite time"),
        ({"dt": 0.0}, "dt must be in"),
        ({"dt": 0.03}, "integer number of control intervals"),
        ({"substeps": 0}, "substeps must be a positive integer"),
        ({"substeps": 1.5}, "substeps must be a positive integer"),
    ],
)
def test_bad_problem_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PendulumProblem(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"r": -1.0}, "r and s must be finite and >= 0"),
        ({"s": float("inf")}, "r and s must be finite and >= 0"),
        ({"grid": (1.0, 2.0)}, "grid must start at 0"),
        ({"grid": (0.0, 2.0, 1.0)}, "grid must start at 0 and increase"),
        ({"horizon": 4.0}, "horizon is the last grid time"),
        ({"dt": 0.5}, "takes no dt or substeps"),
    ],
)
def test_bad_lqr_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LQRUnevenProblem(**kwargs)


class _StiffPendulum(PendulumProblem):
    """A problem with its own constructor parameter (stiffer dynamics need more substeps)."""

    def __init__(self, gain: float = 1.0, **kwargs):
        self.gain = float(gain)
        super().__init__(**kwargs)

    def config(self):
        return {**super().config(), "gain": self.gain}

    def _f(self, q, u, ops):
        th, thdot = q
        return thdot, self.gain * 3.0 * 9.8 / 2.0 * ops.sin(th) + 3.0 * ops.clip(u[0], -2.0, 2.0)


def test_substeps_are_measured_for_the_problems_own_parameters():
    stiff = _StiffPendulum(gain=100.0, dt=0.1)
    soft = _StiffPendulum(gain=1.0, dt=0.1)
    assert stiff.substeps == measure_substeps(_StiffPendulum(gain=100.0, dt=0.1, substeps=1))
    assert stiff.substeps > soft.substeps == PendulumProblem(dt=0.1).substeps


@pytest.mark.parametrize("name", ["Pendulum-cont", "CartPole-cont", "MountainCar-cont", "LQR-r1"])
def test_reduced_hamiltonian_has_exact_second_derivatives_inside_the_box(name):
    """The flow of h needs ∂h/∂p, ∂h/∂q differentiable (create_graph): u*(q, p) must carry
    its graph, e.g. ∂²h/∂p² = −½ f_u R⁻¹ f_uᵀ where the box is inactive."""
    pb = PROBLEMS[name]()
    q, _, p = smooth_points(pb, 3, seed=13)
    p = 0.05 * P_SCALE[name] * p
    assert torch.all(pb.optimal_control(q, p).abs() < torch.as_tensor(pb._high_np))
    q, p = q.requires_grad_(True), p.requires_grad_(True)
    assert torch.autograd.gradgradcheck(pb.reduced_hamiltonian, (q, p))
