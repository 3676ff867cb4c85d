"""Continuous-time control problems with a differentiable torch interface, as Gymnasium envs.

Importing :mod:`pmp_agents` (or this module) registers the ids in :data:`ENV_IDS`::

    import gymnasium as gym, pmp_agents
    env = gym.make("Pendulum-cont", horizon=2.0, dt=0.02, observe_time=True)
    problem = env.unwrapped.problem      # f, f_u, l, g, ∇g, H, u*(q, p), h(q, p), ...
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from .acrobot import AcrobotProblem
from .core import ControlEnv, ControlProblem, resolve_problem
from .double_integrator import DoubleIntegratorProblem
from .lqr import LQRUnevenProblem, RiccatiSolution, solve_riccati
from .lqr_n import (
    LQRn2Problem,
    LQRn4Problem,
    LQRn8Problem,
    LQRn16Problem,
    LQRn32Problem,
    LQRn64Problem,
    LQRNProblem,
    ZOHRiccatiSolution,
)
from .mountaincar_long import MountainCarLongProblem
from .problems import CartPoleProblem, MountainCarProblem, PendulumProblem, ScalarFormProblem
from .quadrotor import Quadrotor2DProblem
from .rollout import Rollout, rollout
from .substeps import measure_substeps
from .swingup import CartPoleSwingUpProblem

__all__ = [
    "ENV_IDS",
    "AcrobotProblem",
    "CartPoleProblem",
    "CartPoleSwingUpProblem",
    "ControlEnv",
    "ControlProblem",
    "DoubleIntegratorProblem",
    "LQRNProblem",
    "LQRUnevenProblem",
    "LQRn16Problem",
    "LQRn2Problem",
    "LQRn32Problem",
    "LQRn4Problem",
    "LQRn64Problem",
    "LQRn8Problem",
    "MountainCarLongProblem",
    "MountainCarProblem",
    "PendulumProblem",
    "Quadrotor2DProblem",
    "VARIANT_IDS",
    "RiccatiSolution",
    "Rollout",
    "ScalarFormProblem",
    "get_problem",
    "make",
    "measure_substeps",
    "register_envs",
    "resolve_problem",
    "rollout",
    "solve_riccati",
    "ZOHRiccatiSolution",
]

#: registered id -> problem class
ENV_IDS: dict[str, type[ControlProblem]] = {
    "Pendulum-cont": PendulumProblem,
    "CartPole-cont": CartPoleProblem,
    "MountainCar-cont": MountainCarProblem,
    "LQR-uneven": LQRUnevenProblem,
    "MountainCarLong-cont": MountainCarLongProblem,
    "CartPoleSwingUp-cont": CartPoleSwingUpProblem,
    "Acrobot-cont": AcrobotProblem,
    "Quadrotor2D-cont": Quadrotor2DProblem,
    "LQR-n2": LQRn2Problem,
    "LQR-n4": LQRn4Problem,
    "LQR-n8": LQRn8Problem,
    "LQR-n16": LQRn16Problem,
    "LQR-n32": LQRn32Problem,
    "LQR-n64": LQRn64Problem,
    "DoubleIntegrator-cont": DoubleIntegratorProblem,
}


#: registered variant id -> (base id in :data:`ENV_IDS`, the kwargs it fixes). Tools that key
#: settings by the Gymnasium id (rl-baselines3-zoo's YAML, its log folders) see each variant
#: as its own env: ``{id}-time`` observes ``t/T``; ``MountainCar-cont-T200`` is the long
#: horizon of the paper's appendix (``horizon=200, dt=1, substeps=2``).
VARIANT_IDS: dict[str, tuple[str, dict[str, Any]]] = {
    **{f"{env_id}-time": (env_id, {"observe_time": True}) for env_id in ENV_IDS},
    "MountainCar-cont-T200": ("MountainCar-cont", {"horizon": 200, "dt": 1, "substeps": 2}),
    "MountainCar-cont-T200-time": (
        "MountainCar-cont",
        {"horizon": 200, "dt": 1, "substeps": 2, "observe_time": True},
    ),
}


def register_envs() -> None:
    """Register :data:`ENV_IDS` and :data:`VARIANT_IDS` with Gymnasium (idempotent; no
    ``max_episode_steps``)."""
    ids = {env_id: (env_id, {}) for env_id in ENV_IDS} | VARIANT_IDS
    for env_id, (base, fixed) in ids.items():
        if env_id in gym.registry:
            continue
        cls = ENV_IDS[base]
        gym.register(
            id=env_id,
            entry_point="pmp_agents.envs.core:ControlEnv",
            kwargs={"problem": f"{cls.__module__}:{cls.__qualname__}", **fixed},
        )


def _check_id(env_id: str) -> None:
    if env_id not in ENV_IDS:
        raise ValueError(
            f"unknown env id {env_id!r}; valid ids: {', '.join(ENV_IDS)}. To use your own "
            "problem, pass a ControlEnv(YourProblem()) instead of an id."
        )


def make(env_id: str, **kwargs: Any) -> gym.Env:
    """``gymnasium.make`` for the ids of this package, with an error listing the valid ids."""
    _check_id(env_id)
    register_envs()
    return gym.make(env_id, **kwargs)


def get_problem(env_id: str, **kwargs: Any) -> ControlProblem:
    """The control problem behind ``env_id`` (kwargs as for :func:`make`)."""
    _check_id(env_id)
    return ENV_IDS[env_id](**kwargs)


register_envs()
