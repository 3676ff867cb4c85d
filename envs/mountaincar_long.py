"""MountainCar-cont at a horizon where the task is physically solvable."""

from __future__ import annotations

from .problems import MountainCarProblem

__all__ = ["MountainCarLongProblem"]


class MountainCarLongProblem(MountainCarProblem):
    """``MountainCarLong-cont``: :class:`MountainCarProblem` at ``T = 200``, ``dt = 1``.

    ## Description
    The formulas, box and initial states of ``MountainCar-cont`` (``f = (v, 0.0015·clip(u,
    ±1) − 0.0025·cos 3x)``, ``l = 0.1·clip(u)² + (x − 0.45)² + v²``, ``g = (x − 0.45)² +
    v²``, ``eval = (x − 0.45)²``; time unit one Gym step), with the horizon of 200 Gym steps
    instead of the paper's ``T = 1``: long enough for the car to pump its way up the hill.
    ``dt = 1`` (200 control intervals), RK4 with 2 substeps (measured with
    :func:`~pmp_agents.envs.measure_substeps`). Same as ``gymnasium.make("MountainCar-cont",
    horizon=200, dt=1, substeps=2)``, under its own id.

    ## Episode End
    ``terminated`` after 200 steps.
    """

    default_horizon = 200.0
    default_dt = 1.0
    default_substeps = 2
