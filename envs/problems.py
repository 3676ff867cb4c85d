"""The paper's continuous-time control problems (paper appendix B; SPEC §2).

Each formula is written once, on the *components* of ``q`` and ``u`` with a math backend
``ops`` (torch for batches, :mod:`math` for the fast single-env step), so the batched torch
interface and the Gymnasium env evaluate the very same expressions. ``θ = 0`` is upright.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch

from .core import SPLITS, ControlProblem

__all__ = ["ScalarFormProblem", "PendulumProblem", "CartPoleProblem", "MountainCarProblem"]

Components = Sequence[Any]


class _TorchOps:
    sin = staticmethod(torch.sin)
    cos = staticmethod(torch.cos)

    @staticmethod
    def clip(x, lo: float, hi: float):
        return torch.clamp(x, lo, hi)

    @staticmethod
    def wrap(x):
        return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


class _MathOps:
    sin = staticmethod(math.sin)
    cos = staticmethod(math.cos)

    @staticmethod
    def clip(x: float, lo: float, hi: float) -> float:
        return lo if x < lo else (hi if x > hi else x)

    @staticmethod
    def wrap(x: float) -> float:
        return (x + math.pi) % (2 * math.pi) - math.pi


class ScalarFormProblem(ControlProblem):
    """A problem whose formulas are written on components with a math backend ``ops``.

    Subclasses implement ``_f(q, u, ops)`` (tuple of ``n`` components), ``_l(q, u, ops)``,
    ``_g(q, ops)`` and optionally ``_eval(q, ops)``, where ``q``/``u`` are sequences of
    components (``[B]`` tensors or floats) and ``ops`` offers ``sin, cos, clip, wrap``. The
    torch interface and the float fast path of the env are derived from them.
    """

    def _f(self, q: Components, u: Components, ops) -> tuple:
        raise NotImplementedError

    def _l(self, q: Components, u: Components, ops):
        raise NotImplementedError

    def _g(self, q: Components, ops):
        raise NotImplementedError

    def _eval(self, q: Components, ops):
        return self._g(q, ops)

    # torch interface ---------------------------------------------------------------
    def dynamics(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.stack(self._f(q.unbind(-1), u.unbind(-1), _TorchOps), dim=-1)

    def running_cost(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._l(q.unbind(-1), u.unbind(-1), _TorchOps)

    def terminal_cost(self, q: torch.Tensor) -> torch.Tensor:
        return self._g(q.unbind(-1), _TorchOps)

    def eval_cost(self, q: torch.Tensor) -> torch.Tensor:
        return self._eval(q.unbind(-1), _TorchOps)

    # float fast path (same formulas, same RK4 as integrate_interval) -------------------
    def _step_single(self, q: np.ndarray, u: np.ndarray, duration: float):
        f, l, ops = self._f, self._l, _MathOps
        x = q.tolist()
        uu = u.tolist()
        cost = 0.0
        if self.integrator == "euler":
            dx = f(x, uu, ops)
            cost = duration * l(x, uu, ops)
            x = [a + duration * b for a, b in zip(x, dx)]
        else:
            h = duration / self.substeps
            half, sixth = 0.5 * h, h / 6.0  # the same products as integrate_interval's
            for _ in range(self.substeps):
                k1, c1 = f(x, uu, ops), l(x, uu, ops)
                x2 = [a + half * b for a, b in zip(x, k1)]
                k2, c2 = f(x2, uu, ops), l(x2, uu, ops)
                x3 = [a + half * b for a, b in zip(x, k2)]
                k3, c3 = f(x3, uu, ops), l(x3, uu, ops)
                x4 = [a + h * b for a, b in zip(x, k3)]
                k4, c4 = f(x4, uu, ops), l(x4, uu, ops)
                x = [
                    a + sixth * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                    for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)
                ]
                cost += sixth * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
        return np.array(x, dtype=np.float64), cost, self._eval(x, ops)

    def _terminal_single(self, q: np.ndarray) -> float:
        return float(self._g(q.tolist(), _MathOps))

    def _eval_single(self, q: np.ndarray) -> float:
        return float(self._eval(q.tolist(), _MathOps))


def _clip_slope(u: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """``d clip(u, lo, hi) / du`` as torch's ``clamp`` backward defines it (1 on ``[lo, hi]``)."""
    return ((u >= lo) & (u <= hi)).to(u.dtype)


def _uniform(rng: np.random.Generator | None, n: int, low, high) -> np.ndarray:
    rng = np.random.default_rng() if rng is None else rng
    return rng.uniform(
        np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64), size=(n, len(low))
    )


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(
            f"split must be 'train' or 'test'; received {split!r}. To fix, pass "
            "split='train' (training states) or split='test' (evaluation states)."
        )


class PendulumProblem(ScalarFormProblem):
    """Pendulum swing to the horizontal: ``q = (θ, θ̇)``, ``θ = 0`` upright.

    ``f = (θ̇, 3·9.8/2·sin θ + 3·clip(u, ±2))``, ``l = clip(u)² + g(q)``,
    ``g = eval = (wrap(θ) + π/2)²`` with ``wrap(x) = ((x + π) mod 2π) − π``: the target is
    ``θ = −π/2`` as in the paper's code. Train states ``0.1·(U(−π, π), U(−1, 1))``, test
    states ``0.01·(same)``.
    """

    state_dim = 2
    control_dim = 1
    control_low = (-2.0,)
    control_high = (2.0,)
    control_weights = (1.0,)
    angle_dims = (0,)
    default_substeps = 2
    render_env_id = "Pendulum-v1"

    def _f(self, q, u, ops):
        th, thdot = q
        return thdot, 3.0 * 9.8 / 2.0 * ops.sin(th) + 3.0 * ops.clip(u[0], -2.0, 2.0)

    def _l(self, q, u, ops):
        return ops.clip(u[0], -2.0, 2.0) ** 2 + self._g(q, ops)

    def dynamics_jacobian_u(self, q, u):
        """Analytic ``f_u = (0, 3·clip'(u))ᵀ`` → ``[B, 2, 1]``."""
        slope = _clip_slope(u[:, 0], -2.0, 2.0)
        return torch.stack([torch.zeros_like(slope), 3.0 * slope], dim=1)[:, :, None]

    def _g(self, q, ops):
        return (ops.wrap(q[0]) + math.pi / 2) ** 2

    def sample_initial_states(self, n, split="train", rng=None):
        _check_split(split)
        scale = 0.1 if split == "train" else 0.01
        x = scale * _uniform(rng, n, (-math.pi, -1.0), (math.pi, 1.0))
        return torch.as_tensor(x, dtype=torch.float64)

    def render_state(self, gym_env, q, u):
        env = gym_env.unwrapped
        env.state = np.array(q, dtype=np.float64)
        env.last_u = None if u is None else float(np.clip(u[0], -2.0, 2.0))


class CartPoleProblem(ScalarFormProblem):
    """Cart-pole balance: ``q = (x, ẋ, θ, θ̇)``, Gym CartPole equations.

    Force ``10·clip(u, ±1)`` N, cart 1 kg, pole 0.1 kg, half-length 0.5 m, g = 9.8 m/s².
    ``l = 0.5·clip(u)²``, ``g = eval = (θ/θ₁₂)²`` with ``θ₁₂ = 12°``. Train states
    ``U(−0.01, 0.01)⁴``, test states ``U(−0.05, 0.05)⁴``.
    """

    state_dim = 4
    control_dim = 1
    control_low = (-1.0,)
    control_high = (1.0,)
    control_weights = (0.5,)
    angle_dims = (2,)
    default_substeps = 3
    render_env_id = "CartPole-v1"

    gravity: ClassVar[float] = 9.8
    masscart: ClassVar[float] = 1.0
    masspole: ClassVar[float] = 0.1
    half_length: ClassVar[float] = 0.5
    force_mag: ClassVar[float] = 10.0
    theta_threshold: ClassVar[float] = 12 * 2 * math.pi / 360

    def _f(self, q, u, ops):
        _, xdot, th, thdot = q
        total = self.masscart + self.masspole
        pml = self.masspole * self.half_length
        force = self.force_mag * ops.clip(u[0], -1.0, 1.0)
        c, s = ops.cos(th), ops.sin(th)
        temp = (force + pml * thdot**2 * s) / total
        thacc = (self.gravity * s - c * temp) / (
            self.half_length * (4.0 / 3.0 - self.masspole * c**2 / total)
        )
        xacc = temp - pml * thacc * c / total
        return xdot, xacc, thdot, thacc

    def dynamics_jacobian_u(self, q, u):
        """Analytic ``f_u`` of the Gym CartPole equations → ``[B, 4, 1]``."""
        th = q[:, 2]
        total = self.masscart + self.masspole
        pml = self.masspole * self.half_length
        c = torch.cos(th)
        dtemp = self.force_mag * _clip_slope(u[:, 0], -1.0, 1.0) / total
        dthacc = -c * dtemp / (self.half_length * (4.0 / 3.0 - self.masspole * c**2 / total))
        dxacc = dtemp - pml * dthacc * c / total
        zero = torch.zeros_like(dtemp)
        return torch.stack([zero, dxacc, zero, dthacc], dim=1)[:, :, None]

    def _l(self, q, u, ops):
        return 0.5 * ops.clip(u[0], -1.0, 1.0) ** 2

    def _g(self, q, ops):
        return (q[2] / self.theta_threshold) ** 2

    def sample_initial_states(self, n, split="train", rng=None):
        _check_split(split)
        a = 0.01 if split == "train" else 0.05
        return torch.as_tensor(_uniform(rng, n, (-a,) * 4, (a,) * 4), dtype=torch.float64)

    def render_state(self, gym_env, q, u):
        gym_env.unwrapped.state = np.array(q, dtype=np.float64)


class MountainCarProblem(ScalarFormProblem):
    """Continuous mountain car without walls or speed clips: ``q = (x, v)``.

    ``f = (v, 0.0015·clip(u, ±1) − 0.0025·cos 3x)`` (time unit: one Gym step),
    ``l = 0.1·clip(u)² + g(q)``, ``g = (x − 0.45)² + v²``, ``eval = (x − 0.45)²``. Train
    states ``(0.5·U(−1.2, 0.6), U(−0.07, 0.07))``, test ``(U(−1.2, 0.6), U(−0.07, 0.07))``.
    At ``T = 1`` the car moves by about one Gym step (the paper's setting); ``T = 200,
    dt = 1`` is a horizon where the task is physically solvable.
    """

    state_dim = 2
    control_dim = 1
    control_low = (-1.0,)
    control_high = (1.0,)
    control_weights = (0.1,)
    default_substeps = 1
    render_env_id = "MountainCarContinuous-v0"

    def _f(self, q, u, ops):
        x, v = q
        return v, 0.0015 * ops.clip(u[0], -1.0, 1.0) - 0.0025 * ops.cos(3.0 * x)

    def dynamics_jacobian_u(self, q, u):
        """Analytic ``f_u = (0, 0.0015·clip'(u))ᵀ`` → ``[B, 2, 1]``."""
        slope = _clip_slope(u[:, 0], -1.0, 1.0)
        return torch.stack([torch.zeros_like(slope), 0.0015 * slope], dim=1)[:, :, None]

    def _l(self, q, u, ops):
        return 0.1 * ops.clip(u[0], -1.0, 1.0) ** 2 + self._g(q, ops)

    def _g(self, q, ops):
        return (q[0] - 0.45) ** 2 + q[1] ** 2

    def _eval(self, q, ops):
        return (q[0] - 0.45) ** 2

    def sample_initial_states(self, n, split="train", rng=None):
        _check_split(split)
        x = _uniform(rng, n, (-1.2, -0.07), (0.6, 0.07))
        if split == "train":
            x[:, 0] *= 0.5
        return torch.as_tensor(x, dtype=torch.float64)

    def render_state(self, gym_env, q, u):
        gym_env.unwrapped.state = np.array(q, dtype=np.float64)
