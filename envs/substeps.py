"""How the default RK4 substeps of each problem are measured.

This module depends on nothing else in :mod:`pmp_agents.envs` at import time (it only uses
the problem objects it is given), so :mod:`pmp_agents.envs.core` can import it.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:  # pragma: no cover - annotations only
    from .core import ControlProblem

__all__ = ["measure_substeps", "measured_substeps"]


def measure_substeps(
    problem: ControlProblem,
    n_states: int = 500,
    tol: float = 1e-6,
    max_substeps: int = 64,
    seed: int = 0,
) -> int:
    """Fewest RK4 substeps whose step agrees with a 100-substep reference to ``tol``.

    One control interval from test-split states under random controls in the box;
    agreement is the max over states of ``‖x − x_ref‖ / ‖x_ref‖`` with ``x`` the next state
    and the interval's running-cost integral. This is how each problem's
    ``default_substeps`` was chosen (returns 1 for Euler problems).
    """
    if problem.integrator != "rk4":
        return 1
    cls, cfg = type(problem), problem.config()
    rng = np.random.default_rng(seed)
    q0 = problem.sample_initial_states(n_states, "test", rng).to(torch.float64)
    u = torch.as_tensor(
        rng.uniform(problem._low_np, problem._high_np, size=(n_states, problem.control_dim))
    )
    duration = float(problem.step_durations[0])

    def run(substeps: int) -> torch.Tensor:
        pb = cls(**{**cfg, "substeps": substeps})
        q, c = pb.integrate_interval(q0, u, duration)
        return torch.cat([q, c[:, None]], 1)

    ref = run(100)
    for s in range(1, max_substeps + 1):
        err = ((run(s) - ref).norm(dim=1) / ref.norm(dim=1).clamp_min(1e-12)).max().item()
        if err <= tol:
            return s
    return max_substeps


@functools.lru_cache(maxsize=64)
def _measured_substeps_cached(cls: type, cfg: tuple[tuple[str, Any], ...]) -> int:
    return measure_substeps(cls(**dict(cfg), substeps=1))


def measured_substeps(cls: type, cfg: tuple[tuple[str, Any], ...]) -> int:
    """:func:`measure_substeps` of ``cls(**dict(cfg))``, cached per class and config (the
    default substeps of a problem built with a non-default ``dt``); configs with unhashable
    values are measured without the cache."""
    try:
        return _measured_substeps_cached(cls, cfg)
    except TypeError:  # unhashable kwargs
        return measure_substeps(cls(**dict(cfg), substeps=1))
