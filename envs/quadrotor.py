"""A planar (2-D) quadrotor that must reach a hover point and stop there."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch

from .problems import ScalarFormProblem, _check_split, _uniform

__all__ = ["Quadrotor2DProblem"]


class Quadrotor2DProblem(ScalarFormProblem):
    """Planar quadrotor to a hover point (``Quadrotor2D-cont``).

    ## Description
    A rigid body of mass ``m = 1 kg`` and moment of inertia ``I = 0.02 kg·m²`` moving in the
    vertical ``(x, z)`` plane (``z`` up), with two rotors at arm length ``ℓ = 0.25 m`` left
    and right of the centre, gravity ``g = 9.81 m/s²``. The controls are the rotor thrusts
    **relative to hover**: rotor ``i`` pushes with ``F_i = m g / 2 + clip(u_i)`` newtons
    along the body's up axis ``(−sin φ, cos φ)``, ``u_1`` the right rotor, ``u_2`` the left;
    so ``u = 0`` (the box centre) is hover thrust and the box ``u_i ∈ [−m g/2, m g/2]``
    is thrust ``F_i ∈ [0, m g]``. ``φ`` is the pitch (counter-clockwise, 0 level).
    ``q = (x, z, φ, ẋ, ż, φ̇)`` and::

        ẍ = −(F_1 + F_2) sin φ / m
        z̈ = (F_1 + F_2) cos φ / m − g
        φ̈ = ℓ (F_1 − F_2) / I

    ``f`` is affine in ``u``; no drag, no ground.

    ## Action Space
    ``Box(−4.905, 4.905, (2,))``: thrusts relative to hover, N (right, left).

    ## Observation Space
    ``(x [m], z [m], φ [rad], ẋ [m/s], ż [m/s], φ̇ [rad/s])``, unbounded.

    ## Rewards
    ``−∫ l dt`` per step and ``−g(q_T)`` at the end, the target being hover at rest at the
    origin::

        l(q, u) = ½ (x² + z² + φ²) + 0.1 (u_1² + u_2²)
        g(q) = 5 (x² + z² + φ²) + ẋ² + ż² + φ̇²

    ``control_weights = (0.1, 0.1)`` (exact ``u*``); ``eval = g``.

    ## Starting State
    Train: ``x, z ∈ U(−1, 1)`` m, ``φ ∈ U(−0.3, 0.3)``, velocities ``U(−0.5, 0.5)``; test:
    1.5 times wider (``x, z ∈ U(−1.5, 1.5)``, ``φ ∈ U(−0.45, 0.45)``, velocities
    ``U(−0.75, 0.75)``).

    ## Episode End
    ``terminated`` after ``T/dt = 60`` steps (``T = 3 s``, ``dt = 0.05 s``; RK4 substeps
    measured with :func:`~pmp_agents.envs.measure_substeps`).

    ## Arguments
    ``horizon``, ``dt``, ``substeps`` as for every problem.
    """

    state_dim = 6
    control_dim = 2
    mass: ClassVar[float] = 1.0
    inertia: ClassVar[float] = 0.02
    arm_length: ClassVar[float] = 0.25
    gravity: ClassVar[float] = 9.81
    #: half of the weight: the hover thrust of each rotor and the half-width of the box, N
    hover_thrust: ClassVar[float] = 0.5 * 1.0 * 9.81
    control_low = (-0.5 * 9.81, -0.5 * 9.81)
    control_high = (0.5 * 9.81, 0.5 * 9.81)
    control_weights = (0.1, 0.1)
    angle_dims = (2,)
    default_horizon = 3.0
    default_dt = 0.05
    default_substeps = 3

    def _f(self, q, u, ops):
        _, _, phi, xdot, zdot, phidot = q
        h = self.hover_thrust
        f1 = h + ops.clip(u[0], -h, h)
        f2 = h + ops.clip(u[1], -h, h)
        thrust = f1 + f2
        xacc = -thrust * ops.sin(phi) / self.mass
        zacc = thrust * ops.cos(phi) / self.mass - self.gravity
        phiacc = self.arm_length * (f1 - f2) / self.inertia
        return xdot, zdot, phidot, xacc, zacc, phiacc

    def _l(self, q, u, ops):
        h = self.hover_thrust
        u1, u2 = ops.clip(u[0], -h, h), ops.clip(u[1], -h, h)
        return 0.5 * (q[0] ** 2 + q[1] ** 2 + q[2] ** 2) + 0.1 * (u1**2 + u2**2)

    def _g(self, q, ops):
        x, z, phi, xdot, zdot, phidot = q
        return 5.0 * (x**2 + z**2 + phi**2) + xdot**2 + zdot**2 + phidot**2

    def sample_initial_states(self, n, split="train", rng=None):
        _check_split(split)
        s = 1.0 if split == "train" else 1.5
        half = np.array([1.0, 1.0, 0.3, 0.5, 0.5, 0.5]) * s
        return torch.as_tensor(_uniform(rng, n, -half, half), dtype=torch.float64)
