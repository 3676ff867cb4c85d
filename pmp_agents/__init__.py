"""pmp-agents: Pontryagin's Maximum Principle for reinforcement-learning tooling.

Importing this package registers the Gymnasium ids ``Pendulum-cont``, ``CartPole-cont``,
``MountainCar-cont`` and ``LQR-uneven`` (see :mod:`pmp_agents.envs`). The algorithms are
imported lazily (``from pmp_agents import NeuralPMP`` loads torch nets only when asked).
"""

from __future__ import annotations

import importlib
from typing import Any

from pmp_agents import envs
from pmp_agents.envs import ENV_IDS, ControlEnv, ControlProblem, make, rollout

__version__ = "0.1.0"

_LAZY = {
    "NeuralPMP": "pmp_agents.neural_pmp",
    "DiscretePMP": "pmp_agents.discrete_pmp",
}

__all__ = [
    "ENV_IDS",
    "ControlEnv",
    "ControlProblem",
    "DiscretePMP",
    "NeuralPMP",
    "__version__",
    "envs",
    "make",
    "rollout",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'pmp_agents' has no attribute {name!r}")
