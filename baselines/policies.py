"""Reference policies with Stable-Baselines3's ``predict`` interface.

Each policy's ``predict(observation, state=None, episode_start=None, deterministic=True)``
takes a batch of observations ``[n_envs, obs_dim]`` (or one ``[obs_dim]``) and returns
``(actions [n_envs, m] float32, state)``, so it works with
:func:`pmp_agents.evaluation.rollout_model` and SB3's ``evaluate_policy``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from pmp_agents.envs import ControlProblem

__all__ = ["ZeroControlPolicy", "RandomControlPolicy", "OpenLoopPolicy"]


def _batch_size(observation: Any) -> tuple[int, bool]:
    """``(n_envs, was_batched)`` of an observation ``[n_envs, d]`` or ``[d]``."""
    obs = np.asarray(observation)
    if obs.ndim == 1:
        return 1, False
    if obs.ndim != 2:
        raise ValueError(
            f"observation must have shape [n_envs, obs_dim] or [obs_dim]; received {obs.shape}."
        )
    return obs.shape[0], True


def _problem_of(problem: Any) -> ControlProblem:
    if isinstance(problem, ControlProblem):
        return problem
    inner = getattr(getattr(problem, "unwrapped", None), "problem", None)
    if isinstance(inner, ControlProblem):
        return inner
    raise TypeError(
        f"expected a ControlProblem or an env whose .unwrapped.problem is one; received "
        f"{type(problem).__name__}. To fix, pass pmp_agents.envs.get_problem(env_id)."
    )


class ZeroControlPolicy:
    """``u = 0`` (projected onto the box) whatever the observation.

    :param problem: the control problem (or an env carrying one), for ``m`` and the box.
    """

    def __init__(self, problem: Any) -> None:
        self.problem = _problem_of(problem)
        low, high = self.problem._low_np, self.problem._high_np
        self._action = np.clip(np.zeros(self.problem.control_dim), low, high).astype(np.float32)

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        n, batched = _batch_size(observation)
        actions = np.tile(self._action, (n, 1))
        return (actions if batched else actions[0]), state


class RandomControlPolicy:
    """Controls drawn uniformly from the box, independently per call and env.

    ``deterministic`` is ignored (the policy *is* the random distribution); the draws come
    from a ``numpy`` generator seeded with ``seed``, so two policies with the same seed and
    the same calls give the same actions.

    :param problem: the control problem (or an env carrying one).
    :param seed: seed of the generator.
    """

    def __init__(self, problem: Any, seed: int = 0) -> None:
        self.problem = _problem_of(problem)
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        """Restart the random stream (from ``seed``, default the constructor's)."""
        self.rng = np.random.default_rng(self.seed if seed is None else seed)

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        n, batched = _batch_size(observation)
        low, high = self.problem._low_np, self.problem._high_np
        actions = self.rng.uniform(low, high, size=(n, len(low))).astype(np.float32)
        return (actions if batched else actions[0]), state


class OpenLoopPolicy:
    """Replays fixed control sequences: env ``b`` gets ``controls[b, k]`` at its step ``k``.

    The step index is carried in SB3's recurrent ``state`` (an int array ``[n_envs, 1]``) and
    reset to 0 where ``episode_start`` is True or when ``state`` is None; observations are
    ignored. Made for replaying the oracle's controls
    (``OpenLoopPolicy(solve_oracle(problem, q0).controls)``) with
    :func:`pmp_agents.evaluation.rollout_model` on the same ``q0``; with a ``VecEnv`` of
    ``n_envs == B`` envs each env replays its own row in every episode.

    :param controls: ``[B, N, m]`` controls (tensor or array; float64 kept as given, the
        returned actions are float64 so the replay is exact).
    :raises ValueError: at ``predict`` if the batch is not ``B`` or a step ``k ≥ N`` is asked.
    """

    def __init__(self, controls: Any) -> None:
        if isinstance(controls, torch.Tensor):
            controls = controls.detach().cpu().numpy()
        arr = np.asarray(controls, dtype=np.float64)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise ValueError(f"controls must have shape [B, N, m]; received {arr.shape}.")
        self.controls = arr

    @property
    def num_steps(self) -> int:
        """``N``, the number of control intervals of each sequence."""
        return self.controls.shape[1]

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        n, batched = _batch_size(observation)
        b = self.controls.shape[0]
        if n != b:
            raise ValueError(
                f"OpenLoopPolicy holds controls for B={b} states but received {n} "
                "observations; pass the same initial states (or a VecEnv with n_envs = B)."
            )
        k = np.zeros((n, 1), dtype=np.int64) if state is None else np.array(state, dtype=np.int64)
        k = k.reshape(n, 1)
        if episode_start is not None:
            k[np.asarray(episode_start, dtype=bool).reshape(n)] = 0
        if np.any(k >= self.num_steps):
            raise ValueError(
                f"OpenLoopPolicy has N={self.num_steps} steps; step k={int(k.max())} was "
                "asked (pass episode_start=True at the start of each episode)."
            )
        actions = self.controls[np.arange(n), k[:, 0]]
        next_state = k + 1
        return (actions if batched else actions[0]), next_state
