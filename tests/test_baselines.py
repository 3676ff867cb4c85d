"""Reference policies, hyperparameter loading, SB3 runners (smoke) and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from stable_baselines3.common.evaluation import evaluate_policy

from pmp_agents.baselines import (
    OpenLoopPolicy,
    RandomControlPolicy,
    ZeroControlPolicy,
    load_hyperparams,
    load_sb3,
    make_sb3_env,
    solve_oracle,
    train_sb3,
)
from pmp_agents.baselines.__main__ import main
from pmp_agents.baselines.sb3_runner import ALGOS, _parse_policy_kwargs, _read_yaml, build_sb3
from pmp_agents.envs import ENV_IDS, get_problem, make, rollout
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
    venv = make_sb3_env("Pendulum-cont", observe_time=True, n_envs=2, seed=0)
    problem = get_problem("Pendulum-cont")
    for policy in (ZeroControlPolicy(problem), RandomControlPolicy(problem)):
        mean, std = evaluate_policy(policy, venv, n_eval_episodes=4)
        assert np.isfinite(mean) and mean < 0
    horizon = problem.num_steps
    open_loop = OpenLoopPolicy(np.zeros((2, horizon, 1)))
    mean_ol, _ = evaluate_policy(open_loop, venv, n_eval_episodes=4)
    assert np.isfinite(mean_ol)


# ---------------------------------------------------------------- hyperparameters
@pytest.mark.parametrize("algo", sorted(ALGOS))
@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
@pytest.mark.parametrize("observe_time", [False, True])
def test_every_entry_loads_and_builds(algo, env_id, observe_time):
    if env_id not in _read_yaml(algo):
        # the issue-12 ids (swing-ups, quadrotor, LQR-n, MountainCarLong) have no tuned entry
        pytest.skip(f"no tuned {algo} entry for {env_id} yet")
    params = load_hyperparams(algo, env_id, observe_time)
    for key in ("n_timesteps", "policy", "n_envs", "env_kwargs"):
        assert key in params
    assert params["n_timesteps"] > 0
    assert isinstance(_parse_policy_kwargs(params.get("policy_kwargs")), dict)
    model, used = build_sb3(algo, env_id, observe_time=observe_time)
    assert model.observation_space.shape[0] == get_problem(env_id).state_dim + observe_time
    assert used["n_timesteps"] == params["n_timesteps"]


def test_variant_is_picked_by_env_kwargs():
    long = load_hyperparams("sac", "MountainCar-cont", env_kwargs={"horizon": 200, "dt": 1})
    assert long["env_kwargs"]["horizon"] == 200
    assert load_hyperparams("sac", "MountainCar-cont@T200") == long
    short = load_hyperparams("sac", "MountainCar-cont")
    assert short["env_kwargs"] == {}


def test_unknown_algo_and_env_list_valid_ones():
    with pytest.raises(ValueError, match="ppo, sac"):
        load_hyperparams("dqn", "Pendulum-cont")
    with pytest.raises(ValueError, match="Pendulum-cont, CartPole-cont"):
        load_hyperparams("ppo", "Acrobot-cont")
    with pytest.raises(ValueError, match="entries"):
        load_hyperparams("ppo", "Pendulum-cont@nope")


def test_policy_kwargs_strings():
    out = _parse_policy_kwargs("dict(net_arch=[32, 32], activation_fn=nn.Tanh)")
    assert out == {"net_arch": [32, 32], "activation_fn": torch.nn.Tanh}
    assert _parse_policy_kwargs({"activation_fn": "nn.ReLU"})["activation_fn"] is torch.nn.ReLU
    with pytest.raises(ValueError, match="cannot parse"):
        _parse_policy_kwargs("dict(net_arch=")


# ---------------------------------------------------------------- training smoke tests
@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_train_save_load_roundtrip(algo, tmp_path):
    torch.set_num_threads(1)
    path = tmp_path / f"{algo}.zip"
    overrides = (
        {"n_envs": 2, "n_steps": 64, "batch_size": 64}
        if algo == "ppo"
        else {"learning_starts": 50, "batch_size": 32}
    )
    model = train_sb3(
        algo,
        "Pendulum-cont",
        observe_time=True,
        seed=0,
        total_timesteps=200,
        save_path=path,
        tensorboard_log=str(tmp_path / "tb"),
        overrides=overrides,
    )
    assert path.exists() and model.num_timesteps >= 200
    assert any((tmp_path / "tb").iterdir())
    loaded = load_sb3(algo, path)
    obs = np.random.default_rng(0).normal(size=(7, 3)).astype(np.float32)
    a1, _ = model.predict(obs, deterministic=True)
    a2, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(a1, a2, rtol=0, atol=0)
    problem = get_problem("Pendulum-cont")
    res = rollout_model(loaded, problem, _states(problem, 4), observe_time=True)
    assert torch.all(torch.isfinite(res.total_cost))
    with pytest.raises(FileNotFoundError):
        load_sb3(algo, tmp_path / "missing.zip")


def test_same_seed_same_model():
    kw = dict(
        observe_time=False,
        seed=3,
        total_timesteps=128,
        overrides={"n_envs": 2, "n_steps": 32, "batch_size": 32, "n_epochs": 1},
    )
    m1 = train_sb3("ppo", "LQR-uneven", **kw)
    m2 = train_sb3("ppo", "LQR-uneven", **kw)
    obs = np.linspace(-2, 2, 9, dtype=np.float32)[:, None]
    a1 = m1.predict(obs, deterministic=True)[0]
    np.testing.assert_array_equal(a1, m2.predict(obs, deterministic=True)[0])


# ---------------------------------------------------------------- CLI
def test_cli_oracle(capsys, tmp_path):
    out = tmp_path / "oracle.json"
    assert main(["oracle", "--env", "LQR-uneven", "--n-states", "20", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "oracle mean J" in text and "converged 20/20" in text
    assert json.loads(out.read_text())["n_states"] == 20


def test_cli_train_writes_run_folder(tmp_path):
    code = main(
        [
            "train",
            "--algo",
            "sac",
            "--env",
            "LQR-uneven",
            "--timesteps",
            "150",
            "--seed",
            "1",
            "--out",
            str(tmp_path),
            "--eval-states",
            "16",
        ]
    )
    assert code == 0
    (run,) = list(tmp_path.iterdir())
    assert run.name.startswith("LQR-uneven__sac__1__")
    record = json.loads((run / "args.json").read_text())
    assert record["timesteps"] >= 150 and np.isfinite(record["eval"]["mean_J"])
    assert (run / "model.zip").exists() and (run / "tb").exists()
