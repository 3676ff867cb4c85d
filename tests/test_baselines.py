"""Reference policies, the oracle CLI and the evaluation command (zoo training: test_zoo.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from pmp_agents.baselines import (
    OpenLoopPolicy,
    RandomControlPolicy,
    ZeroControlPolicy,
    solve_oracle,
)
from pmp_agents.baselines.__main__ import main
from pmp_agents.envs import get_problem, make, rollout
from pmp_agents.evaluation import rollout_model


def _states(problem, n, seed=0):
    return problem.sample_initial_states(n, "test", np.random.default_rng(seed))


# ---------------------------------------------------------------- policies
def test_zero_policy_shapes_and_cost():
    problem = get_problem("CartPole-cont")
    policy = ZeroControlPolicy(problem)
    actions, state = policy.predict(np.zeros((5, 4), dtype=np.float32))
    assert actions.shape == (5, 1) and state is None
    assert np.all(actions == 0)
    single, _ = policy.predict(np.zeros(4, dtype=np.float32))
    assert single.shape == (1,)
    q0 = _states(problem, 6)
    res = rollout_model(policy, problem, q0)
    zeros = torch.zeros(6, problem.num_steps, 1, dtype=torch.float64)
    torch.testing.assert_close(res.total_cost, rollout(problem, q0, controls=zeros).total_cost)


def test_zero_policy_accepts_env():
    env = make("Pendulum-cont", observe_time=True)
    actions, _ = ZeroControlPolicy(env).predict(np.zeros((2, 3), dtype=np.float32))
    assert actions.shape == (2, 1)
    with pytest.raises(TypeError, match="ControlProblem"):
        ZeroControlPolicy("Pendulum-cont")


def test_random_policy_box_and_seed():
    problem = get_problem("Pendulum-cont")
    obs = np.zeros((1000, 2), dtype=np.float32)
    a1, _ = RandomControlPolicy(problem, seed=1).predict(obs)
    a2, _ = RandomControlPolicy(problem, seed=1).predict(obs)
    a3, _ = RandomControlPolicy(problem, seed=2).predict(obs)
    assert a1.shape == (1000, 1)
    np.testing.assert_array_equal(a1, a2)
    assert not np.array_equal(a1, a3)
    assert a1.min() >= -2.0 and a1.max() <= 2.0
    assert a1.min() < -1.8 and a1.max() > 1.8  # uses the whole box


def test_open_loop_replays_oracle_exactly():
    problem = get_problem("Pendulum-cont")
    q0 = _states(problem, 5)
    res = solve_oracle(problem, q0, max_iters=5)
    replay = rollout_model(OpenLoopPolicy(res.controls), problem, q0, observe_time=True)
    torch.testing.assert_close(replay.total_cost, res.total_cost, rtol=1e-12, atol=0)


def test_open_loop_state_protocol_and_errors():
    controls = np.arange(12, dtype=np.float64).reshape(2, 6, 1)
    policy = OpenLoopPolicy(controls)
    obs = np.zeros((2, 2), dtype=np.float32)
    a, state = policy.predict(obs, state=None, episode_start=np.array([True, True]))
    np.testing.assert_array_equal(a[:, 0], [0, 6])
    a, state = policy.predict(obs, state=state, episode_start=np.array([False, True]))
    np.testing.assert_array_equal(a[:, 0], [1, 6])
    np.testing.assert_array_equal(state[:, 0], [2, 1])
    with pytest.raises(ValueError, match="B=2"):
        policy.predict(np.zeros((3, 2)), state=None)
    with pytest.raises(ValueError, match="N=6"):
        policy.predict(obs, state=np.array([[6], [0]]), episode_start=np.array([False, False]))


def test_policies_work_with_sb3_evaluate_policy():
    venv = make_vec_env("Pendulum-cont-time", n_envs=2, seed=0)
    problem = get_problem("Pendulum-cont")
    for policy in (ZeroControlPolicy(problem), RandomControlPolicy(problem)):
        mean, std = evaluate_policy(policy, venv, n_eval_episodes=4)
        assert np.isfinite(mean) and mean < 0
    horizon = problem.num_steps
    open_loop = OpenLoopPolicy(np.zeros((2, horizon, 1)))
    mean_ol, _ = evaluate_policy(open_loop, venv, n_eval_episodes=4)
    assert np.isfinite(mean_ol)


# ---------------------------------------------------------------- CLI
def test_cli_oracle(capsys, tmp_path):
    out = tmp_path / "oracle.json"
    assert main(["oracle", "--env", "LQR-uneven", "--n-states", "20", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "oracle mean J" in text and "converged 20/20" in text
    assert json.loads(out.read_text())["n_states"] == 20


def test_cli_oracle_accepts_variant_ids(capsys):
    assert main(["oracle", "--env", "LQR-uneven-time", "--n-states", "8"]) == 0
    assert "converged 8/8" in capsys.readouterr().out
