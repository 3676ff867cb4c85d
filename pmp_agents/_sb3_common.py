"""Plumbing shared by the SB3-style algorithms (NeuralPMP, DiscretePMP). Private."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    VecEnv,
    VecEnvWrapper,
    VecFrameStack,
    VecNormalize,
)

from pmp_agents.envs import ENV_IDS, ControlProblem

__all__ = [
    "REQUIRED_PROBLEM_MEMBERS",
    "advance_timesteps",
    "one_thread",
    "single_threaded",
    "problem_of_env",
]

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


def advance_timesteps(model: Any, callback: BaseCallback, new: int) -> bool:
    """Credit ``new`` counted timesteps to ``model`` on SB3's schedule.

    SB3's callbacks count ``on_step`` calls (``EvalCallback(eval_freq)``,
    ``CheckpointCallback(save_freq)``), one per ``n_envs`` env steps. Here
    ``model.num_timesteps`` grows by ``n_envs`` per ``on_step`` call until the ``new``
    timesteps are credited (the last call takes the remainder), so ``n_calls · n_envs``
    tracks ``num_timesteps`` as with PPO. ``locals`` carry ``dones`` (no episode ends inside
    an iteration) and ``infos``. Returns False as soon as a callback asks to stop (the
    remaining timesteps are still credited: they were spent).
    """
    n_envs = max(int(getattr(model, "n_envs", 1) or 1), 1)
    locals_ = {"dones": np.zeros(n_envs, dtype=bool), "infos": [{} for _ in range(n_envs)]}
    callback.update_locals(locals_)
    target = model.num_timesteps + int(new)
    keep_going = True
    while model.num_timesteps < target:
        model.num_timesteps = min(model.num_timesteps + n_envs, target)
        if not callback.on_step():
            keep_going = False
            break
    model.num_timesteps = max(model.num_timesteps, target)
    return keep_going


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Run the block with one torch thread and restore the caller's setting.

    The nets are tiny: their cost is per-op overhead, and several threads contending with
    another process on a 2-core machine ran many times slower than one thread (measured
    in ``pmp_agents/benchmark/threads.py``).
    """
    before = torch.get_num_threads()
    if before != 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if before != 1:
            torch.set_num_threads(before)


def single_threaded(method):
    """Decorator: run ``method`` inside :func:`one_thread`."""

    @functools.wraps(method)
    def wrapper(*args, **kwargs):
        with one_thread():
            return method(*args, **kwargs)

    return wrapper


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
