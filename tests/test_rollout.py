"""The one batched rollout helper: agreement with the env's float fast path, the reward sum,
policies, broadcasting, differentiability and its input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pmp_agents.envs import ENV_IDS, ControlEnv, PendulumProblem, rollout

DT = torch.float64
IDS = list(ENV_IDS)


def random_controls(pb, b: int, seed: int) -> torch.Tensor:
    """Controls mostly inside the box, some beyond it (the problem clips them)."""
    gen = np.random.default_rng(seed)
    u = gen.uniform(1.3 * pb._low_np, 1.3 * pb._high_np, size=(b, pb.num_steps, pb.control_dim))
    return torch.as_tensor(u, dtype=DT)


@pytest.mark.parametrize("env_id", IDS)
def test_env_step_equals_batched_rollout(env_id):
    """The float fast path of ``env.step`` and the torch batch integrate identically, and the
    episode's reward sum is −J of the rollout."""
    pb = ENV_IDS[env_id]()
    b = 6
    q0 = pb.sample_initial_states(b, "test", np.random.default_rng(0))
    controls = random_controls(pb, b, seed=1)
    out = rollout(pb, q0, controls=controls)
    assert out.states.shape == (b, pb.num_steps + 1, pb.state_dim)
    assert out.step_costs.shape == (b, pb.num_steps)
    assert out.eval_costs.shape == (b, pb.num_steps + 1)
    env = ControlEnv(pb)
    for i in range(b):
        env.reset(options={"state": q0[i].numpy()})
        rewards, evals, states = [], [], [q0[i].numpy()]
        for k in range(pb.num_steps):
            _, reward, terminated, _, info = env.step(controls[i, k].numpy())
            rewards.append(reward)
            evals.append(info["eval_cost"])
            states.append(env.state)
            np.testing.assert_allclose(info["running_cost"], out.step_costs[i, k].item(), 1e-12)
        assert terminated
        np.testing.assert_allclose(np.array(states), out.states[i].numpy(), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(evals, out.eval_costs[i, 1:].numpy(), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(sum(rewards), -out.total_cost[i].item(), rtol=1e-12)
        assert info["terminal_cost"] == pytest.approx(out.terminal_cost[i].item(), rel=1e-12)
    torch.testing.assert_close(out.total_cost, out.running_cost + out.terminal_cost)
    torch.testing.assert_close(out.running_cost, out.step_costs.sum(1))
    torch.testing.assert_close(out.times, torch.as_tensor(pb.time_grid, dtype=DT))


@pytest.mark.parametrize("env_id", IDS)
def test_policy_rollout_equals_control_rollout(env_id):
    pb = ENV_IDS[env_id]()
    q0 = pb.sample_initial_states(5, "train", np.random.default_rng(2))
    controls = random_controls(pb, 5, seed=3)
    seen = []

    def policy(q, k, t):
        seen.append((q.clone(), k, t))
        return controls[:, k]

    by_policy = rollout(pb, q0, policy=policy)
    by_controls = rollout(pb, q0, controls=controls)
    torch.testing.assert_close(by_policy.states, by_controls.states, rtol=0, atol=0)
    torch.testing.assert_close(by_policy.total_cost, by_controls.total_cost, rtol=0, atol=0)
    torch.testing.assert_close(by_policy.controls, controls)
    assert [k for _, k, _ in seen] == list(range(pb.num_steps))
    np.testing.assert_allclose([t for _, _, t in seen], pb.time_grid[:-1])
    for q, k, _ in seen:
        torch.testing.assert_close(q, by_controls.states[:, k])


def test_shared_control_sequence_is_broadcast_and_dtype_kept():
    pb = PendulumProblem()
    q0 = pb.sample_initial_states(4, "test", np.random.default_rng(0))
    seq = torch.linspace(-1, 1, pb.num_steps, dtype=DT)[:, None]
    shared = rollout(pb, q0, controls=seq)
    full = rollout(pb, q0, controls=seq.expand(4, -1, -1))
    torch.testing.assert_close(shared.states, full.states)
    single = rollout(pb, q0.float(), controls=seq.float(), compute_eval=False)
    assert single.states.dtype == torch.float32 and single.eval_costs.numel() == 0
    torch.testing.assert_close(single.total_cost.double(), full.total_cost, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("env_id", IDS)
def test_rollout_is_differentiable(env_id):
    """gradcheck of J with respect to q0 and the controls (inside the box), over 4 steps."""
    pb = ENV_IDS[env_id]() if env_id == "LQR-uneven" else ENV_IDS[env_id](horizon=0.2, dt=0.05)
    q0 = pb.sample_initial_states(2, "test", np.random.default_rng(4)).requires_grad_(True)
    controls = (0.7 * random_controls(pb, 2, seed=5) / 1.3).requires_grad_(True)

    def total(q, u):
        return rollout(pb, q, controls=u).total_cost

    assert torch.autograd.gradcheck(total, (q0, controls))


def test_rollout_input_errors():
    pb = PendulumProblem()
    q0 = torch.zeros(3, 2, dtype=DT)
    u = torch.zeros(3, pb.num_steps, 1, dtype=DT)
    with pytest.raises(ValueError, match="exactly one of"):
        rollout(pb, q0)
    with pytest.raises(ValueError, match="exactly one of"):
        rollout(pb, q0, controls=u, policy=lambda q, k, t: u[:, k])
    with pytest.raises(ValueError, match=r"q0 must have shape \[B, 2\]; received \(3, 3\)"):
        rollout(pb, torch.zeros(3, 3, dtype=DT), controls=u)
    with pytest.raises(ValueError, match=r"controls must have shape \[B=3, N=20, m=1\]"):
        rollout(pb, q0, controls=torch.zeros(3, 19, 1, dtype=DT))
    with pytest.raises(ValueError, match=r"must return controls \[B=3, m=1\]; received shape \(2,"):
        rollout(pb, q0, policy=lambda q, k, t: torch.zeros(2, 1))
    numpy_policy = rollout(pb, q0, policy=lambda q, k, t: np.full((3, 1), 0.5))
    torch.testing.assert_close(numpy_policy.controls, torch.full((3, 20, 1), 0.5, dtype=DT))


def test_rollout_model_carries_state_and_rejects_non_finite_actions():
    from pmp_agents.evaluation import rollout_model

    class Counter:
        """predict: u = -q at step 0, NaN for the second state at step 2 (state = k)."""

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            k = np.zeros(len(obs)) if state is None else state + 1
            assert np.array_equal(episode_start, k == 0)
            u = -obs[:, :1].astype(np.float64)
            if k[0] == 2:
                u[1] = np.nan
            return u, k

    pb = PendulumProblem()
    q0 = pb.sample_initial_states(3, "test", np.random.default_rng(0))
    with pytest.raises(FloatingPointError, match=r"non-finite actions at step k=2 .* 1 of 3"):
        rollout_model(Counter(), pb, q0)
