"""Acrobot swing-up with a continuous torque (Gymnasium Acrobot parameters, book equations)."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import torch

from .problems import ScalarFormProblem, _check_split, _uniform

__all__ = ["AcrobotProblem"]


class AcrobotProblem(ScalarFormProblem):
    """Acrobot swing-up (``Acrobot-cont``): ``q = (θ1, θ2, θ̇1, θ̇2)``, torque on joint 2.

    ## Description
    Two links hanging from a fixed pivot, actuated only at the elbow; the parameters and
    equations of Gymnasium's ``Acrobot-v1`` (``_dsdt``, ``book_or_nips="book"``): link lengths
    ``l1 = l2 = 1 m``, masses ``m1 = m2 = 1 kg``, centres of mass at ``lc1 = lc2 = 0.5 m``,
    moments of inertia about the centres ``I1 = I2 = 1 kg·m²``, ``g = 9.8 m/s²``. As in
    Gymnasium, ``θ1`` is the angle of link 1 from hanging straight down and ``θ2`` the angle
    of link 2 relative to link 1, so **hanging is (0, 0) and upright is (π, 0)**. Torque
    ``τ = clip(u, ±5)`` N·m::

        d1 = m1 lc1² + m2 (l1² + lc2² + 2 l1 lc2 cos θ2) + I1 + I2
        d2 = m2 (lc2² + l1 lc2 cos θ2) + I2
        φ2 = m2 lc2 g cos(θ1 + θ2 − π/2)
        φ1 = −m2 l1 lc2 θ̇2² sin θ2 − 2 m2 l1 lc2 θ̇2 θ̇1 sin θ2
             + (m1 lc1 + m2 l1) g cos(θ1 − π/2) + φ2
        θ̈2 = (τ + d2/d1 φ1 − m2 l1 lc2 θ̇1² sin θ2 − φ2) / (m2 lc2² + I2 − d2²/d1)
        θ̈1 = −(d2 θ̈2 + φ1) / d1

    No velocity clips and no angle wrapping (the costs use cosines). ``f`` is affine in
    ``τ``. Unlike Gymnasium's ±1 N·m (which needs tens of seconds of pumping), the box
    ±5 N·m lets a swing-up finish within ``T = 5 s``.

    ## Action Space
    ``Box(-5, 5, (1,))``: the elbow torque in N·m.

    ## Observation Space
    ``(θ1 [rad], θ2 [rad], θ̇1 [rad/s], θ̇2 [rad/s])``, unbounded.

    ## Rewards
    ``−∫ l dt`` per step and ``−g(q_T)`` at the end, with ``u`` clipped to the box::

        l(q, u) = 0.01·u²
        g(q) = 5·(2 + cos θ1 + cos(θ1 + θ2)) + 0.5·(θ̇1² + θ̇2²)

    ``2 + cos θ1 + cos(θ1 + θ2) = 2 − y_tip`` (the tip height below its top position, in
    link lengths), so ``g = 0`` exactly upright at rest and ``g = 20`` hanging at rest.
    ``control_weights = (0.01,)`` (exact ``u*``). ``eval = g``.

    ## Starting State
    ``U(−a, a)⁴`` around hanging at rest, ``a = 0.05`` (train) and ``a = 0.2`` (test).

    ## Episode End
    ``terminated`` after ``T/dt = 100`` steps (``T = 5 s``, ``dt = 0.05 s``; RK4 substeps
    measured with :func:`~pmp_agents.envs.measure_substeps`).

    ## Arguments
    ``horizon``, ``dt``, ``substeps`` as for every problem.
    """

    state_dim = 4
    control_dim = 1
    control_low = (-5.0,)
    control_high = (5.0,)
    control_weights = (0.01,)
    angle_dims = (0, 1)
    default_horizon = 5.0
    default_dt = 0.05
    default_substeps = 2
    render_env_id = "Acrobot-v1"

    link_length_1: ClassVar[float] = 1.0
    link_mass_1: ClassVar[float] = 1.0
    link_mass_2: ClassVar[float] = 1.0
    link_com_pos_1: ClassVar[float] = 0.5
    link_com_pos_2: ClassVar[float] = 0.5
    link_moi: ClassVar[float] = 1.0
    gravity: ClassVar[float] = 9.8
    max_torque: ClassVar[float] = 5.0

    def _f(self, q, u, ops):
        th1, th2, dth1, dth2 = q
        m1, m2, l1 = self.link_mass_1, self.link_mass_2, self.link_length_1
        lc1, lc2, i1, i2, g = (
            self.link_com_pos_1,
            self.link_com_pos_2,
            self.link_moi,
            self.link_moi,
            self.gravity,
        )
        tau = ops.clip(u[0], -self.max_torque, self.max_torque)
        c2, s2 = ops.cos(th2), ops.sin(th2)
        d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2.0 * l1 * lc2 * c2) + i1 + i2
        d2 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
        phi2 = m2 * lc2 * g * ops.cos(th1 + th2 - math.pi / 2.0)
        phi1 = (
            -m2 * l1 * lc2 * dth2**2 * s2
            - 2.0 * m2 * l1 * lc2 * dth2 * dth1 * s2
            + (m1 * lc1 + m2 * l1) * g * ops.cos(th1 - math.pi / 2.0)
            + phi2
        )
        ddth2 = (tau + d2 / d1 * phi1 - m2 * l1 * lc2 * dth1**2 * s2 - phi2) / (
            m2 * lc2**2 + i2 - d2**2 / d1
        )
        ddth1 = -(d2 * ddth2 + phi1) / d1
        return dth1, dth2, ddth1, ddth2

    def _l(self, q, u, ops):
        return 0.01 * ops.clip(u[0], -self.max_torque, self.max_torque) ** 2

    def _g(self, q, ops):
        th1, th2, dth1, dth2 = q
        return 5.0 * (2.0 + ops.cos(th1) + ops.cos(th1 + th2)) + 0.5 * (dth1**2 + dth2**2)

    def sample_initial_states(self, n, split="train", rng=None):
        _check_split(split)
        a = 0.05 if split == "train" else 0.2
        return torch.as_tensor(_uniform(rng, n, (-a,) * 4, (a,) * 4), dtype=torch.float64)

    def render_state(self, gym_env, q, u):
        gym_env.unwrapped.state = np.array(q, dtype=np.float64)
