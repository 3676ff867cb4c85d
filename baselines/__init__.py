"""Baselines for the control envs: the trajectory-optimisation oracle, zero/random/open-loop
policies and Stable-Baselines3 PPO/SAC runners with tuned rl-zoo-style hyperparameters.

Modules (imported lazily, so ``import pmp_agents.baselines`` stays cheap):

- :mod:`pmp_agents.baselines.oracle`: :func:`solve_oracle` → :class:`OracleResult`.
- :mod:`pmp_agents.baselines.policies`: :class:`ZeroControlPolicy`,
  :class:`RandomControlPolicy`, :class:`OpenLoopPolicy`.
- :mod:`pmp_agents.baselines.sb3_runner`: :func:`load_hyperparams`, :func:`make_sb3_env`,
  :func:`train_sb3`, :func:`load_sb3`.

Command line: ``python -m pmp_agents.baselines train|oracle ...``.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "OracleResult",
    "solve_oracle",
    "ZeroControlPolicy",
    "RandomControlPolicy",
    "OpenLoopPolicy",
    "load_hyperparams",
    "make_sb3_env",
    "train_sb3",
    "load_sb3",
]

_WHERE = {
    "OracleResult": "oracle",
    "solve_oracle": "oracle",
    "ZeroControlPolicy": "policies",
    "RandomControlPolicy": "policies",
    "OpenLoopPolicy": "policies",
    "load_hyperparams": "sb3_runner",
    "make_sb3_env": "sb3_runner",
    "train_sb3": "sb3_runner",
    "load_sb3": "sb3_runner",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        module = importlib.import_module(f"{__name__}.{_WHERE[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
