"""Plumbing shared by the SB3-style algorithms (NeuralPMP, DiscretePMP). Private."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from stable_baselines3.common.callbacks import ProgressBarCallback
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    VecEnv,
    VecEnvWrapper,
    VecFrameStack,
    VecNormalize,
)

from pmp_agents.envs import ENV_IDS, ControlProblem

__all__ = ["REQUIRED_PROBLEM_MEMBERS", "TimestepProgressBar", "problem_of_env"]

#: members a control problem must offer (SPEC §2); checked when an algorithm gets an env
REQUIRED_PROBLEM_MEMBERS = (
    "state_dim",
    "control_dim",
    "horizon",
    "dt",
    "time_grid",
    "dynamics",
    "running_cost",
    "terminal_cost",
    "terminal_cost_grad",
    "optimal_control",
    "eval_cost",
    "sample_initial_states",
    "integrate_interval",
    "clip_control",
    "config",
    "spec_id",
)


class TimestepProgressBar(ProgressBarCallback):
    """SB3's progress bar, advanced by the timesteps of each iteration (not by ``n_envs``)."""

    def _on_training_start(self) -> None:
        super()._on_training_start()
        self._last = self.model.num_timesteps

    def _on_step(self) -> bool:
        self.pbar.update(self.model.num_timesteps - self._last)
        self._last = self.model.num_timesteps
        return True


def _wrapper_error(algo: str, wrapper: Any) -> ValueError:
    return ValueError(
        f"received an env wrapped in {type(wrapper).__name__}, which changes the observed state "
        f"q; {algo} needs the raw state of the control problem. To fix, pass the env without "
        "that wrapper."
    )


def _reject_gym_observation_wrappers(env: Any, algo: str) -> None:
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.ObservationWrapper) or "FrameStack" in type(e).__name__:
            raise _wrapper_error(algo, e)
        e = e.env


def problem_of_env(env: Any, algo: str) -> ControlProblem:
    """The control problem behind a (vectorised, wrapped) env, or a clear error.

    Refuses wrappers that change the observed state (``VecNormalize``, frame stacking,
    Gymnasium observation wrappers) and problems lacking :data:`REQUIRED_PROBLEM_MEMBERS`.

    :param env: a ``gymnasium.Env`` or SB3 ``VecEnv`` whose ``unwrapped.problem`` is a
        control problem.
    :param algo: the algorithm's name, for the error messages.
    """
    if isinstance(env, VecEnv):
        wrapper = env
        while isinstance(wrapper, VecEnvWrapper):
            if isinstance(wrapper, (VecNormalize, VecFrameStack)):
                raise _wrapper_error(algo, wrapper)
            wrapper = wrapper.venv
        if isinstance(wrapper, DummyVecEnv):
            for inner in wrapper.envs:
                _reject_gym_observation_wrappers(inner, algo)
        try:
            problem = env.get_attr("problem")[0]
        except AttributeError:
            problem = None
    elif isinstance(env, gym.Env):
        _reject_gym_observation_wrappers(env, algo)
        problem = getattr(env.unwrapped, "problem", None)
    else:
        raise TypeError(
            f"{algo} expected an env id, a gymnasium.Env or a VecEnv; received "
            f"{type(env).__name__}: {env!r}."
        )
    if problem is None:
        raise TypeError(
            f"the env {env!r} has no control problem: {algo} needs `env.unwrapped.problem` with "
            f"members {', '.join(REQUIRED_PROBLEM_MEMBERS)} (missing: all). To fix, use one of "
            f"the ids {', '.join(ENV_IDS)} or wrap your problem: "
            "pmp_agents.ControlEnv(MyProblem())."
        )
    missing = [m for m in REQUIRED_PROBLEM_MEMBERS if not hasattr(problem, m)]
    if missing:
        raise TypeError(
            f"the env's problem {type(problem).__name__} lacks the control-problem members "
            f"{missing}; {algo} needs {', '.join(REQUIRED_PROBLEM_MEMBERS)}. To fix, subclass "
            "pmp_agents.ControlProblem (it supplies defaults for most of them)."
        )
    return problem
