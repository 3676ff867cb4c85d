"""Define your own control problem and get a Gymnasium env plus the whole PMP interface.

A damped oscillator (mass-spring-damper) pushed by a bounded force::

    q = (x, v),   dx/dt = v,   dv/dt = −ω²·x − 2ζω·v + clip(u, ±1)
    l(q, u) = x² + 0.1·clip(u)²          (cost per unit time)
    g(q)    = x² + v²                    (terminal cost)

Only ``dynamics``, ``running_cost``, ``terminal_cost`` and ``sample_initial_states`` are
written; declaring ``control_weights`` (f is control-affine, l = l₀(q) + 0.1·u²) makes the
minimiser of the Hamiltonian exact, ``u* = clip(−½ R⁻¹ f_uᵀ p)``. Everything else — the
Gymnasium env, f_u, ∇g, H, u*, h, RK4 with the running-cost integral, the batched
differentiable rollout — comes from :class:`pmp_agents.envs.ControlProblem`.

Run ``python examples/custom_problem.py`` (a few seconds). For ``NeuralPMP.save``/``load`` to
rebuild the problem later, put the class in an importable module (its ``spec_id`` is
``"module:Class"``), not in ``__main__``.
"""

from __future__ import annotations

import time
import warnings

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from pmp_agents.envs import ControlEnv, ControlProblem, rollout


class DampedOscillator(ControlProblem):
    """Mass-spring-damper with a bounded force; ``q = (x, v)``, ``u ∈ [−1, 1]``.

    :param omega: natural frequency ω (rad per time unit).
    :param zeta: damping ratio ζ.
    """

    state_dim = 2
    control_dim = 1
    control_low = (-1.0,)
    control_high = (1.0,)
    control_weights = (0.1,)  # l = x² + 0.1·u²  →  exact u*(q, p) = clip(−5·p_v)
    default_horizon = 2.0
    default_dt = 0.1
    default_substeps = 3  # = pmp_agents.envs.measure_substeps(DampedOscillator(substeps=1))

    def __init__(self, omega: float = 2.0, zeta: float = 0.1, **kwargs) -> None:
        self.omega, self.zeta = float(omega), float(zeta)
        super().__init__(**kwargs)

    def config(self):  # extra constructor kwargs, so the problem can be rebuilt
        return {**super().config(), "omega": self.omega, "zeta": self.zeta}

    def dynamics(self, q, u):
        x, v = q[:, 0], q[:, 1]
        force = self.clip_control(u)[:, 0]
        acc = -(self.omega**2) * x - 2 * self.zeta * self.omega * v + force
        return torch.stack([v, acc], dim=1)

    def running_cost(self, q, u):
        return q[:, 0] ** 2 + 0.1 * self.clip_control(u)[:, 0] ** 2

    def terminal_cost(self, q):
        return (q**2).sum(1)

    def sample_initial_states(self, n, split="train", rng=None):
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test'; received {split!r}.")
        rng = np.random.default_rng() if rng is None else rng
        scale = 1.0 if split == "train" else 0.5
        return torch.as_tensor(rng.uniform(-scale, scale, size=(n, 2)), dtype=torch.float64)


def main(quick: bool = False, verbose: bool = True) -> dict[str, float]:
    """Check the env, show the interface, compare three controllers; return the numbers."""
    torch.set_num_threads(1)
    start = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)

    # 1. A Gymnasium env, as SB3 wants it.
    env = ControlEnv(DampedOscillator(), observe_time=True)
    with warnings.catch_warnings():  # Gymnasium advises bounded observations; states are not
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env, skip_render_check=True)
    sb3_check_env(ControlEnv(DampedOscillator()), warn=False)
    if "DampedOscillator-cont" not in gym.registry:
        gym.register(
            id="DampedOscillator-cont",
            entry_point="pmp_agents.envs.core:ControlEnv",
            kwargs={"problem": DampedOscillator},
        )
    long_env = gym.make("DampedOscillator-cont", horizon=4.0, omega=3.0)
    pb_long = long_env.unwrapped.problem
    say(f"env ok: {env.observation_space} / {env.action_space}; gym.make -> {pb_long}")

    # 2. The batched, differentiable interface.
    pb = env.problem
    rng = np.random.default_rng(0)
    q = pb.sample_initial_states(4, "test", rng)
    p = torch.as_tensor(rng.normal(scale=0.3, size=(4, 2)))
    u_star = pb.optimal_control(q, p)  # argmin_u H(q, p, u) over the box
    grid = torch.linspace(-1, 1, 2001, dtype=torch.float64)[:, None]
    brute = torch.stack([grid[pb.hamiltonian(qi.expand(2001, 2), pi.expand(2001, 2), grid)
                                   .argmin()] for qi, pi in zip(q, p)])  # fmt: skip
    assert torch.allclose(u_star, brute, atol=1e-3), (u_star, brute)
    qg, pg = q.clone().requires_grad_(True), p.clone().requires_grad_(True)
    h = pb.reduced_hamiltonian(qg, pg)  # h(q, p) = H(q, p, u*(q, p))
    (dh_dp,) = torch.autograd.grad(h.sum(), pg)
    assert torch.allclose(dh_dp, pb.dynamics(q, u_star))  # q̇ = ∂h/∂p = f(q, u*)
    say(f"u*(q,p) = {u_star[:, 0].numpy().round(3)}  (grid argmin agrees)")
    say(f"h(q,p)  = {h.detach().numpy().round(4)};  dh/dp = f(q, u*) holds")
    say(f"f_u = {pb.dynamics_jacobian_u(q[:1], u_star[:1]).numpy().ravel()}, "
        f"grad g = {pb.terminal_cost_grad(q[:1]).numpy().ravel().round(3)}")  # fmt: skip

    # 3. Batched rollouts: zero control, a PD feedback, and open-loop controls optimised by
    #    gradient descent through the differentiable rollout.
    n_states, iters = (64, 20) if quick else (256, 60)
    q0 = pb.sample_initial_states(n_states, "test", np.random.default_rng(1))
    zero = rollout(pb, q0, controls=torch.zeros(n_states, pb.num_steps, 1, dtype=q0.dtype))
    pd = rollout(pb, q0, policy=lambda q, k, t: -(2.0 * q[:, :1] + 1.0 * q[:, 1:]))
    raw = torch.zeros(n_states, pb.num_steps, 1, dtype=q0.dtype, requires_grad=True)
    opt = torch.optim.Adam([raw], lr=0.15)
    for _ in range(iters):
        opt.zero_grad()
        cost = rollout(pb, q0, controls=torch.tanh(raw), compute_eval=False).total_cost
        cost.mean().backward()
        opt.step()
    best = rollout(pb, q0, controls=torch.tanh(raw).detach())
    results = {
        "zero_J": zero.total_cost.mean().item(),
        "pd_J": pd.total_cost.mean().item(),
        "optimised_J": best.total_cost.mean().item(),
    }
    say(f"mean J over {n_states} test states (T={pb.horizon}, dt={pb.dt}, "
        f"{pb.substeps} RK4 substeps): zero {results['zero_J']:.4f}, PD feedback "
        f"{results['pd_J']:.4f}, optimised open loop {results['optimised_J']:.4f}")  # fmt: skip

    # 4. The env integrates exactly like the rollout: episode reward sum == −J.
    env.reset(options={"state": q0[0].numpy()})
    total, done, k = 0.0, False, 0
    while not done:
        _, reward, done, _, _ = env.step(best.controls[0, k].numpy())
        total, k = total + reward, k + 1
    results["episode_minus_J_error"] = abs(-total - best.total_cost[0].item())
    assert results["episode_minus_J_error"] < 1e-10
    results["seconds"] = time.perf_counter() - start
    say(f"env episode reward sum = −J to {results['episode_minus_J_error']:.1e}; "
        f"done in {results['seconds']:.1f} s")  # fmt: skip
    return results


if __name__ == "__main__":
    main()
