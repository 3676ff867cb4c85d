"""True-dynamics evaluation of any SB3-style model on a batch of initial states."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from pmp_agents.envs import ControlProblem, Rollout, rollout

__all__ = ["closed_loop_policy", "rollout_model"]


def closed_loop_policy(
    model: Any, batch: int, horizon: float, observe_time: bool = False, deterministic: bool = True
):
    """``policy(q [B, n], k, t) -> u [B, m]`` for :func:`pmp_agents.envs.rollout`: calls
    ``model.predict`` as ``B`` copies of the env would (``t/T`` appended if
    ``observe_time``, the recurrent ``state`` carried, ``episode_start`` True at ``k = 0``).

    :raises FloatingPointError: if the model returns non-finite actions.
    """
    carry: dict[str, Any] = {"state": None}

    def policy(q: torch.Tensor, k: int, t: float) -> torch.Tensor:
        obs = q.detach().cpu().numpy().astype(np.float32)
        if observe_time:
            obs = np.concatenate([obs, np.full((batch, 1), t / horizon, dtype=np.float32)], 1)
        start = np.full(batch, k == 0, dtype=bool)
        actions, carry["state"] = model.predict(
            obs, state=carry["state"], episode_start=start, deterministic=deterministic
        )
        actions = np.asarray(actions, dtype=np.float64).reshape(batch, -1)
        bad = ~np.isfinite(actions).all(1)
        if bad.any():
            raise FloatingPointError(
                f"{type(model).__name__}.predict returned non-finite actions at step k={k} "
                f"(t={t:g}) for {int(bad.sum())} of {batch} states, e.g. observation "
                f"{obs[bad][0].tolist()} -> {actions[bad][0].tolist()}; expected finite controls "
                "in the action box. The model's outputs diverged: check its training losses or "
                "load an earlier checkpoint."
            )
        return torch.as_tensor(actions, dtype=q.dtype, device=q.device)

    return policy


def rollout_model(
    model: Any,
    problem: ControlProblem,
    q0: torch.Tensor,
    observe_time: bool = False,
    deterministic: bool = True,
) -> Rollout:
    """Run ``model.predict`` in closed loop on ``B`` states at once, in the true dynamics.

    Every control interval the model sees the observations ``q [B, n]`` (with ``t/T``
    appended if ``observe_time``) exactly as ``B`` copies of the env would give them, and its
    recurrent ``state`` is carried between calls (``episode_start`` is True at ``k = 0``).
    The actions are integrated by :func:`pmp_agents.envs.rollout`, i.e. with the env's own
    integrator, so the result equals stepping ``B`` envs (to float32 rounding of the
    observations). This is the benchmark's evaluation (not counted: it is not learning).

    :param model: anything with SB3's ``predict(observation, state, episode_start,
        deterministic) -> (actions, state)``, batched over the first axis.
    :param problem: the control problem (its grid, integrator and costs).
    :param q0: initial states ``[B, n]`` (float64 recommended).
    :param observe_time: append ``t/T`` to the observations (for models trained so).
    :return: the :class:`~pmp_agents.envs.Rollout` (no autograd graph).
    """
    policy = closed_loop_policy(model, q0.shape[0], problem.horizon, observe_time, deterministic)
    with torch.no_grad():
        return rollout(problem, q0, policy=policy)
