"""The Gymnasium side: env checkers, registration and kwargs, reset/step semantics, info,
observe_time, seeding, rendering and the errors on bad input."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import pmp_agents.envs as penvs
from pmp_agents.envs import ENV_IDS, ControlEnv, PendulumProblem, measure_substeps

IDS = list(ENV_IDS)


def quiet_make(env_id: str, **kwargs) -> gym.Env:
    return penvs.make(env_id, **kwargs)


@pytest.mark.parametrize("observe_time", [False, True])
@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_and_sb3_env_checkers(env_id, observe_time):
    with warnings.catch_warnings():
        # the checkers only advise here: unbounded state observations, asymmetric action box
        warnings.filterwarnings("ignore", message=".*(infinity|symmetric|normalized).*")
        gym_check_env(gym.make(env_id, observe_time=observe_time).unwrapped)
        sb3_check_env(gym.make(env_id, observe_time=observe_time), warn=True)
        warnings.filterwarnings("ignore", message=".*alternative render modes.*")  # no spec
        gym_check_env(ControlEnv(ENV_IDS[env_id](), observe_time=observe_time))


def test_registered_without_max_episode_steps():
    for env_id in IDS:
        spec = gym.spec(env_id)
        assert spec.max_episode_steps is None
        assert spec.entry_point == "pmp_agents.envs.core:ControlEnv"


def test_gymnasium_make_kwargs_reach_the_problem():
    env = gym.make("Pendulum-cont", horizon=2.0, dt=0.02, observe_time=True)
    pb = env.unwrapped.problem
    assert isinstance(pb, PendulumProblem)
    assert (pb.horizon, pb.dt, pb.num_steps) == (2.0, 0.02, 100)
    assert pb.substeps == measure_substeps(PendulumProblem(horizon=2.0, dt=0.02, substeps=1))
    assert env.observation_space.shape == (3,)
    env.reset(seed=0)
    steps, terminated = 0, False
    while not terminated:
        obs, _, terminated, truncated, info = env.step(np.zeros(1, np.float32))
        steps += 1
        assert not truncated
    assert steps == 100 and info["t"] == pytest.approx(2.0) and obs[-1] == pytest.approx(1.0)
    lqr = gym.make("LQR-uneven", r=0.5, s=2.0).unwrapped.problem
    assert (lqr.r, lqr.s) == (0.5, 2.0)
    with pytest.raises(TypeError, match="could not build PendulumProblem"):
        gym.make("Pendulum-cont", bogus=1)


@pytest.mark.parametrize("env_id", IDS)
def test_episode_semantics_info_and_observe_time(env_id):
    env = quiet_make(env_id, observe_time=True)
    pb = env.unwrapped.problem
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and obs.shape == (pb.state_dim + 1,)
    assert obs[-1] == 0.0 and set(info) == {"eval_cost", "running_cost", "terminal_cost", "t"}
    q0 = env.unwrapped.state
    assert info["eval_cost"] == pytest.approx(pb.eval_cost(torch.as_tensor(q0)[None]).item())
    grid = pb.time_grid
    total = 0.0
    for k in range(pb.num_steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert terminated == (k == pb.num_steps - 1) and truncated is False
        assert set(info) == {"eval_cost", "running_cost", "terminal_cost", "t"}
        assert info["t"] == pytest.approx(grid[k + 1])
        assert obs[-1] == pytest.approx(grid[k + 1] / pb.horizon)
        q = torch.as_tensor(env.unwrapped.state)[None]
        np.testing.assert_allclose(obs[:-1], q[0].numpy().astype(np.float32))
        assert info["eval_cost"] == pytest.approx(pb.eval_cost(q).item(), rel=1e-12)
        g = pb.terminal_cost(q).item() if terminated else 0.0
        assert info["terminal_cost"] == pytest.approx(g, rel=1e-12, abs=0)
        assert reward == pytest.approx(-(info["running_cost"] + info["terminal_cost"]))
        total += reward
    assert np.isfinite(total)
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.unwrapped.step(np.zeros(pb.control_dim, np.float32))


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_initial_states_and_trajectories(env_id):
    def episode(seed):
        env = quiet_make(env_id)
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        out, done = [obs], False
        while not done:
            obs, rew, done, _, _ = env.step(env.action_space.sample())
            out.append(np.append(obs, rew))
        q_test, _ = env.reset(options={"split": "test"})  # continues the seeded stream
        return np.concatenate(out + [q_test])

    a, b, c = episode(7), episode(7), episode(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # the env samples through the problem's sampler with its np_random
    env = quiet_make(env_id).unwrapped
    obs, _ = env.reset(seed=11)
    pb = env.problem
    expected = pb.sample_initial_states(1, "train", np.random.Generator(np.random.PCG64(11)))
    np.testing.assert_allclose(obs, expected[0].numpy().astype(np.float32))


@pytest.mark.parametrize("env_id", IDS)
def test_reset_options_state_and_split(env_id):
    env = quiet_make(env_id).unwrapped
    pb = env.problem
    q0 = np.linspace(0.01, 0.02, pb.state_dim)
    obs, info = env.reset(options={"state": q0})
    np.testing.assert_array_equal(env.state, q0)
    env.reset(options={"state": torch.as_tensor(q0).requires_grad_(True)})  # tensors work too
    np.testing.assert_array_equal(env.state, q0)
    assert env.step_index == 0 and info["t"] == 0.0
    test = np.array([env.reset(seed=i, options={"split": "test"})[0] for i in range(200)])
    ref = pb.sample_initial_states(20000, "test", np.random.default_rng(0)).numpy()
    # margin: with many state components (LQR-n64) one of 200 draws may pass the extreme of
    # the 20000 reference draws by ~range/20000
    tol = 1e-6 + 1e-3 * (ref.max(0) - ref.min(0))
    assert np.all(test.min(0) >= ref.min(0) - tol) and np.all(test.max(0) <= ref.max(0) + tol)
    # an evaluation env: gym.make(id, split="test") draws the same states as the option
    eval_env = quiet_make(env_id, split="test").unwrapped
    same = np.array([eval_env.reset(seed=i)[0] for i in range(200)])
    np.testing.assert_array_equal(same, test)
    with pytest.raises(ValueError, match="split must be one of"):
        quiet_make(env_id, split="validation")


@pytest.mark.parametrize("env_id", IDS)
def test_actions_outside_the_box_are_clipped(env_id):
    pb = ENV_IDS[env_id]()
    env_a, env_b = ControlEnv(pb), ControlEnv(pb)
    env_a.reset(seed=0)
    env_b.reset(seed=0)
    big = 5.0 * pb._high_np
    oa = env_a.step(big.astype(np.float32))
    ob = env_b.step(pb._high_np.astype(np.float32))
    np.testing.assert_array_equal(oa[0], ob[0])
    assert oa[1] == ob[1]


@pytest.mark.parametrize("env_id", IDS)
def test_render_rgb_array(env_id):
    env = quiet_make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] >= 100
    pb = env.unwrapped.problem
    env.reset(options={"state": np.full(pb.state_dim, 0.5)})
    other = env.render()
    assert other.shape == frame.shape and not np.array_equal(other, frame)  # state drawn
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_render_human(env_id):
    env = quiet_make(env_id, render_mode="human")  # headless: SDL_VIDEODRIVER=dummy
    env.reset(seed=0)
    assert env.render() is None
    env.step(np.zeros(env.action_space.shape, np.float32))
    env.close()


def test_render_without_mode():
    plain = quiet_make("LQR-uneven")
    plain.reset(seed=0)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        assert plain.render() is None
    with pytest.raises(ValueError, match="render_mode must be one of"):
        ControlEnv(PendulumProblem(), render_mode="video")


# ---------------------------------------------------------------------- bad input
def test_unknown_id_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown env id 'Pendulum-v9'") as err:
        penvs.make("Pendulum-v9")
    for env_id in IDS:
        assert env_id in str(err.value)
    with pytest.raises(ValueError, match="valid ids"):
        penvs.get_problem("Hopper-cont")


@pytest.mark.parametrize(
    ("action", "error", "match"),
    [
        (np.zeros(2, np.float32), ValueError, r"shape \(1,\).*received shape \(2,\)"),
        (np.zeros((2, 1), np.float32), ValueError, "received shape"),
        (np.array([np.nan], np.float32), ValueError, "must be finite"),
        (np.array([np.inf]), ValueError, "must be finite"),
        (np.array([1 + 2j]), TypeError, "real numeric array"),
        ("0.5", TypeError, "real numeric array"),
        (np.array(["a"]), TypeError, "real numeric array"),
        ([None], TypeError, "real numeric array"),
    ],
)
def test_bad_actions_raise_clear_errors(action, error, match):
    env = ControlEnv(PendulumProblem())
    env.reset(seed=0)
    with pytest.raises(error, match=match):
        env.step(action)
    env.step(np.zeros(1, np.float32))  # the env is still usable
    assert env.step_index == 1


def test_scalar_and_nested_actions_are_accepted_for_scalar_controls():
    env = ControlEnv(PendulumProblem())
    env.reset(seed=0)
    env.step(0.5)
    env.step([[0.5]])
    env.step(np.float64(0.5))
    assert env.step_index == 3


@pytest.mark.parametrize(
    ("options", "error", "match"),
    [
        ({"state": [np.nan, 0.0]}, ValueError, "must be finite"),
        ({"state": [np.inf, 0.0]}, ValueError, "must be finite"),
        ({"state": [0.0, 0.0, 0.0]}, ValueError, r"shape \(2,\)"),
        ({"state": ["a", "b"]}, TypeError, "real numbers"),
        ({"split": "val"}, ValueError, r"one of \('train', 'test'\); received 'val'"),
        ({"state": [0.0, 0.0], "split": "valid"}, ValueError, "received 'valid'"),
        ({"initial_state": [0.0, 0.0]}, ValueError, "unknown reset options"),
    ],
)
def test_bad_reset_options_raise_clear_errors(options, error, match):
    env = ControlEnv(PendulumProblem())
    with pytest.raises(error, match=match):
        env.reset(seed=0, options=options)


def test_step_before_reset():
    env = ControlEnv(PendulumProblem())
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros(1, np.float32))
    wrapped = quiet_make("Pendulum-cont")
    with pytest.raises(gym.error.ResetNeeded):
        wrapped.step(np.zeros(1, np.float32))


def test_non_finite_dynamics_are_reported():
    env = ControlEnv(PendulumProblem())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the float32 observation overflows
        env.reset(options={"state": [0.0, 1e308]})
    with pytest.raises(FloatingPointError, match="non-finite state"):
        env.step(np.zeros(1, np.float32))


def test_bad_sampler_output_is_reported():
    class BadSampler(PendulumProblem):
        def sample_initial_states(self, n, split="train", rng=None):
            return torch.zeros(n, 3, dtype=torch.float64)

    with pytest.raises(ValueError, match=r"must return finite values of shape \[1, 2\]"):
        ControlEnv(BadSampler()).reset(seed=0)


def test_env_benchmark_script_runs(capsys):
    from pmp_agents.benchmark.envs import main

    out = main(["--quick", "--steps", "200", "--repeats", "1", "--batch", "64"])
    assert set(out["envs"]) == set(IDS) and out["reference"]["steps_per_s"] > 0
    for res in out["envs"].values():
        assert res["steps_per_s"] > 0 and res["batched"]["forward_s"] > 0
    assert "Pendulum-v1" in capsys.readouterr().out


@pytest.mark.parametrize("env_id", IDS)
def test_declared_angles_are_periodic_coordinates_of_f(env_id):
    """``angle_dims`` is a promise the model relies on: ``f(q ± 2π eᵢ, u) = f(q, u)``
    on the test split (and nothing is declared that is not an angle of the pinned ids)."""
    pb = ENV_IDS[env_id]()
    expected = {
        "Pendulum-cont": (0,), "CartPole-cont": (2,), "CartPoleSwingUp-cont": (2,),
        "Acrobot-cont": (0, 1), "Quadrotor2D-cont": (2,),
    }  # fmt: skip
    assert tuple(pb.angle_dims) == expected.get(env_id, ())
    q = pb.sample_initial_states(16, "test", np.random.default_rng(0)).double()
    q = q + torch.randn(q.shape, generator=torch.Generator().manual_seed(1), dtype=q.dtype)
    low, high = (torch.as_tensor(v, dtype=q.dtype) for v in (pb.control_low, pb.control_high))
    u = low + (high - low) * torch.rand(16, pb.control_dim, dtype=q.dtype)
    f = pb.dynamics(q, u)
    for i in pb.angle_dims:
        for turns in (1, -2):
            shifted = q.clone()
            shifted[:, i] += 2 * torch.pi * turns
            assert torch.allclose(pb.dynamics(shifted, u), f, rtol=1e-10, atol=1e-10)
