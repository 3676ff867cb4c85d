"""Cart-pole swing-up: the pole starts hanging down and must end upright at rest."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import torch

from .problems import CartPoleProblem, _check_split, _uniform

__all__ = ["CartPoleSwingUpProblem"]


class CartPoleSwingUpProblem(CartPoleProblem):
    """Cart-pole swing-up (``CartPoleSwingUp-cont``): ``q = (x, ẋ, θ, θ̇)``, ``θ = 0`` upright.

    ## Description
    The cart-pole of ``CartPole-cont`` (same parameters: cart 1 kg, pole 0.1 kg, half-length
    0.5 m, g = 9.8 m/s², force ``10·clip(u, ±1)`` N, no friction) with Gym's CartPole
    equations, which are the full rigid-body equations of a cart with a uniform rod (moment
    of inertia ``m_p l²/3`` about its centre) and hold for every ``θ``::

        temp = (F + m_p l θ̇² sin θ) / (m_c + m_p)
        θ̈ = (g sin θ − cos θ · temp) / (l (4/3 − m_p cos²θ / (m_c + m_p)))
        ẍ = temp − m_p l θ̈ cos θ / (m_c + m_p)

    The pole starts hanging (``θ ≈ π``) and must be swung up and caught upright at rest near
    ``x = 0`` by ``T = 4 s``; with |F| ≤ 10 N this takes several back-and-forth pumps.

    ## Action Space
    ``Box(-1, 1, (1,))``: the force in units of 10 N.

    ## Observation Space
    ``(x [m], ẋ [m/s], θ [rad], θ̇ [rad/s])``, unbounded, θ not wrapped (the costs use
    ``cos θ``, so ``θ = 0`` and ``θ = ±2π`` are both upright).

    ## Rewards
    ``−∫ l dt`` per step and ``−g(q_T)`` at the end, with ``u`` clipped to ``[−1, 1]``::

        l(q, u) = 0.05·u² + 0.05·x²
        g(q) = 10·(1 − cos θ) + 0.5·θ̇² + 0.5·x² + 0.5·ẋ²

    ``l`` is quadratic in ``u`` and ``f`` affine in it, so ``control_weights = (0.05,)`` and
    the exact ``u*`` applies. ``eval = g``. Zero control leaves the pole hanging: ``g ≈ 20``.

    ## Starting State
    ``(0, 0, π, 0) + U(−a, a)⁴`` with ``a = 0.05`` (train) and ``a = 0.2`` (test).

    ## Episode End
    ``terminated`` after ``T/dt = 80`` steps (``T = 4 s``, ``dt = 0.05 s``, RK4 with 2
    substeps, measured with :func:`~pmp_agents.envs.measure_substeps`).

    ## Arguments
    ``horizon``, ``dt``, ``substeps`` as for every problem.
    """

    control_weights = (0.05,)
    default_horizon = 4.0
    default_dt = 0.05
    default_substeps = 2
    render_env_id = "CartPole-v1"

    #: weights of the terminal cost: (1 − cos θ), θ̇², x², ẋ²
    terminal_weights: ClassVar[tuple[float, float, float, float]] = (10.0, 0.5, 0.5, 0.5)

    def _l(self, q, u, ops):
        return 0.05 * ops.clip(u[0], -1.0, 1.0) ** 2 + 0.05 * q[0] ** 2

    def _g(self, q, ops):
        x, xdot, th, thdot = q
        w_th, w_thdot, w_x, w_xdot = self.terminal_weights
        return w_th * (1.0 - ops.cos(th)) + w_thdot * thdot**2 + w_x * x**2 + w_xdot * xdot**2

    def sample_initial_states(self, n, split="train", rng=None):
        _check_split(split)
        a = 0.05 if split == "train" else 0.2
        x = _uniform(rng, n, (-a,) * 4, (a,) * 4)
        x[:, 2] += math.pi
        return torch.as_tensor(x, dtype=torch.float64)

    def render_state(self, gym_env, q, u):
        gym_env.unwrapped.state = np.array(q, dtype=np.float64)
