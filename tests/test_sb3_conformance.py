"""SB3 conformance: the same checks against NeuralPMP, DiscretePMP and, as the control
group, SB3's PPO on the same env. A row that PPO passes and ours fails is a bug.

Budgets are SB3 ``total_timesteps``: env steps for PPO, counted evaluations of ``f`` for
ours (SPEC §8); the callbacks' schedule in ``on_step`` calls is the same for all three.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    ProgressBarCallback,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import pmp_agents
from pmp_agents import DiscretePMP, NeuralPMP
from pmp_agents.training.scales import scale_cost

ENV = "Pendulum-cont"
BUDGET = 12_000
N_ENVS = 2
EVAL_FREQ = 1_000  # on_step calls: an evaluation every EVAL_FREQ · N_ENVS timesteps

NEURAL = dict(
    forward_iterations=10_000, backward_iterations=2, warmup_iterations=2, search_interval=50,
    n_train_states=32, batch_size=8, local_samples=8, n_validation_states=4, eval_interval=20,
    gradient_steps=1,
)  # fmt: skip


def _make(algo: str, env, seed: int = 0):
    if algo == "NeuralPMP":
        return NeuralPMP(env, seed=seed, **NEURAL)
    if algo == "DiscretePMP":
        return DiscretePMP(env, batch_size=8, gradient_steps=1, n_eval_states=4, seed=seed)
    return PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=1, seed=seed)


def _largest_chunk(model) -> int:
    """Timesteps of one iteration: SB3 stops at iteration ends (PPO: whole rollouts, so it
    may run past the budget by up to one; ours stay within it)."""
    if isinstance(model, NeuralPMP):
        return scale_cost(model._access, model.config.n_train_states, model.config.batch_size)
    if isinstance(model, DiscretePMP):
        return model.timesteps_per_iteration + model._evaluation_cost()
    return model.n_steps * N_ENVS


ALGOS = ["NeuralPMP", "DiscretePMP", "PPO"]


class Recorder(BaseCallback):
    def __init__(self):
        super().__init__()
        self.events = {"training_start": 0, "training_end": 0, "rollout_start": 0, "rollout_end": 0}

    def _on_training_start(self):
        self.events["training_start"] += 1

    def _on_rollout_start(self):
        self.events["rollout_start"] += 1

    def _on_rollout_end(self):
        self.events["rollout_end"] += 1

    def _on_step(self):
        assert "dones" in self.locals and len(self.locals["dones"]) == N_ENVS
        return True

    def _on_training_end(self):
        self.events["training_end"] += 1


@pytest.fixture(scope="module")
def venv():
    return make_vec_env(ENV, n_envs=N_ENVS, seed=0)


@pytest.mark.parametrize("algo", ALGOS)
def test_callbacks_on_sb3_schedule(algo, venv, tmp_path):
    model = _make(algo, venv)
    rec, bar = Recorder(), ProgressBarCallback()
    evals = EvalCallback(
        gym.make(ENV), eval_freq=EVAL_FREQ, n_eval_episodes=2, log_path=str(tmp_path), verbose=0
    )
    ckpt = CheckpointCallback(save_freq=2 * EVAL_FREQ, save_path=str(tmp_path), name_prefix="m")
    model.learn(BUDGET, callback=CallbackList([rec, evals, ckpt, bar]))
    steps = model.num_timesteps
    assert abs(steps - BUDGET) <= _largest_chunk(model)
    assert abs(rec.n_calls * N_ENVS - steps) <= N_ENVS  # n_calls · n_envs tracks timesteps
    assert len(evals.evaluations_timesteps) == pytest.approx(steps // (EVAL_FREQ * N_ENVS), abs=1)
    assert len(evals.evaluations_timesteps) >= BUDGET // (EVAL_FREQ * N_ENVS) - 1
    assert rec.events["training_start"] == rec.events["training_end"] == 1
    assert rec.events["rollout_start"] == rec.events["rollout_end"] >= 1
    saved = sorted(tmp_path.glob("m_*_steps.zip"))
    assert len(saved) == pytest.approx(steps // (2 * EVAL_FREQ * N_ENVS), abs=1)
    reloaded = type(model).load(saved[-1])
    action, _ = reloaded.predict(venv.reset())
    assert action.shape == (N_ENVS, 1)
    assert abs(bar.pbar.total - BUDGET) <= _largest_chunk(model)  # PPO: whole rollouts
    assert abs(bar.pbar.n - steps) <= N_ENVS


@pytest.mark.parametrize("algo", ALGOS)
def test_early_stop_is_honoured_within_one_iteration(algo, venv, tmp_path):
    model = _make(algo, venv)
    stop = StopTrainingOnRewardThreshold(reward_threshold=-1e9)  # stops at the first eval
    evals = EvalCallback(gym.make(ENV), callback_on_new_best=stop, eval_freq=EVAL_FREQ,
                         n_eval_episodes=1, log_path=str(tmp_path))  # fmt: skip
    model.learn(BUDGET, callback=evals)
    assert len(evals.evaluations_timesteps) == 1
    assert model.num_timesteps <= EVAL_FREQ * N_ENVS + _largest_chunk(model)


@pytest.mark.parametrize("algo", ALGOS)
def test_continue_learning_and_reset(algo, venv):
    model = _make(algo, venv).learn(BUDGET)
    first = model.num_timesteps
    model.learn(BUDGET, reset_num_timesteps=False)
    assert model.num_timesteps > first + BUDGET // 2
    model.learn(BUDGET, reset_num_timesteps=True)
    assert model.num_timesteps <= BUDGET + _largest_chunk(model)


@pytest.mark.parametrize("algo", ALGOS)
def test_save_load_and_parameters_round_trip(algo, venv, tmp_path):
    model = _make(algo, venv).learn(BUDGET)
    obs = venv.reset()
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "m.zip")
    loaded = type(model).load(tmp_path / "m.zip", env=venv)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)
    fresh = _make(algo, venv, seed=5)
    fresh.set_parameters(model.get_parameters())
    np.testing.assert_allclose(fresh.predict(obs, deterministic=True)[0], action, atol=1e-6)
    loaded.set_env(make_vec_env(ENV, n_envs=N_ENVS, seed=1))
    loaded.learn(BUDGET // 2, reset_num_timesteps=False)


@pytest.mark.parametrize("algo", ALGOS)
def test_same_seed_same_model(algo):
    actions = []
    for _ in range(2):
        env = make_vec_env(ENV, n_envs=N_ENVS, seed=0)
        model = _make(algo, env, seed=3)
        model.set_random_seed(3)
        model.learn(BUDGET)
        actions.append(model.predict(np.full((N_ENVS, 2), 0.05, np.float32), deterministic=True)[0])
    np.testing.assert_array_equal(actions[0], actions[1])


@pytest.mark.parametrize("algo", ALGOS)
def test_predict_shapes_and_evaluate_policy(algo, venv):
    model = _make(algo, venv)
    single, _ = model.predict(np.zeros(2, np.float32), deterministic=True)
    batch, _ = model.predict(np.zeros((3, 2), np.float32), deterministic=True)
    assert single.shape == (1,) and batch.shape == (3, 1)
    mean, std = evaluate_policy(model, venv, n_eval_episodes=4)
    assert np.isfinite(mean) and mean < 0 and std >= 0  # rewards are −J


@pytest.mark.parametrize("algo", ["NeuralPMP", "DiscretePMP"])
def test_default_torch_threads_are_restored(algo, venv):
    before = torch.get_num_threads()
    model = _make(algo, venv)
    model.learn(BUDGET)
    model.predict(np.zeros((2, 2), np.float32))
    assert torch.get_num_threads() == before


@pytest.mark.parametrize("env_id", list(pmp_agents.ENV_IDS))
def test_env_checkers_on_every_env(env_id):
    gym_check_env(gym.make(env_id).unwrapped, skip_render_check=True)
    sb3_check_env(gym.make(env_id), warn=False)
