"""Baselines for the control envs: the trajectory-optimisation oracle, zero/random/open-loop
policies, and PPO/SAC (and NeuralPMP) through rl-baselines3-zoo with this package's YAML.

Modules (imported lazily, so ``import pmp_agents.baselines`` stays cheap):

- :mod:`pmp_agents.baselines.oracle`: :func:`solve_oracle` → :class:`OracleResult`.
- :mod:`pmp_agents.baselines.policies`: :class:`ZeroControlPolicy`,
  :class:`RandomControlPolicy`, :class:`OpenLoopPolicy`.
- :mod:`pmp_agents.baselines.zoo` (needs ``rl_zoo3``, in the ``bench`` extra):
  :func:`train_sb3`, :func:`load_sb3`, :func:`conf_file`,
  :func:`zoo_env_id`, :func:`register_neuralpmp`.

Command line: ``pmp-baselines train|enjoy|evaluate|oracle|conf-file ...`` (also
``python -m pmp_agents.baselines``).
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "OpenLoopPolicy",
    "OracleResult",
    "RandomControlPolicy",
    "ZeroControlPolicy",
    "conf_file",
    "load_sb3",
    "register_neuralpmp",
    "solve_oracle",
    "train_sb3",
    "zoo_env_id",
]

_WHERE = {
    "OracleResult": "oracle",
    "solve_oracle": "oracle",
    "ZeroControlPolicy": "policies",
    "RandomControlPolicy": "policies",
    "OpenLoopPolicy": "policies",
    "conf_file": "zoo",
    "load_sb3": "zoo",
    "register_neuralpmp": "zoo",
    "train_sb3": "zoo",
    "zoo_env_id": "zoo",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        module = importlib.import_module(f"{__name__}.{_WHERE[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
