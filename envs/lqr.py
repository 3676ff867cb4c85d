"""The uneven-step LQR of the paper's §3 and its exact Riccati solution."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from .problems import ScalarFormProblem, _check_split, _clip_slope, _uniform

__all__ = ["LQRUnevenProblem", "RiccatiSolution", "solve_riccati"]


class LQRUnevenProblem(ScalarFormProblem):
    """Scalar discrete-time LQR on an uneven time grid (paper §3).

    ``q_{k+1} = q_k + Δ_{k+1}·u_k`` with ``Δ_{k+1} = t_{k+1} − t_k`` on ``grid`` (default
    ``[0, 1, 2, 4, 8]``); cost ``Σ_k Δ_{k+1}·½(q_k² + r·u_k²) + ½·s·q_N²`` (paper: ``r = s =
    0``). As a control problem: ``f = u``, ``l = ½(q² + r·u²)``, ``g = ½ s q²``, integrated
    with one explicit Euler step per interval; ``eval = ½ q²``. Initial states ``U(−2, 2)``
    for both splits; control box ``[−10, 10]``.

    :param r: control weight ``r ≥ 0``.
    :param s: terminal weight ``s ≥ 0``.
    :param grid: strictly increasing time grid starting at 0.
    """

    state_dim = 1
    control_dim = 1
    control_low = (-10.0,)
    control_high = (10.0,)
    integrator: ClassVar[str] = "euler"
    default_substeps = 1

    def __init__(
        self,
        r: float = 0.0,
        s: float = 0.0,
        grid=(0.0, 1.0, 2.0, 4.0, 8.0),
        horizon: float | None = None,
        dt: float | None = None,
        substeps: int | None = None,
    ) -> None:
        grid_arr = np.asarray(grid, dtype=np.float64).reshape(-1)
        if grid_arr.size < 2 or grid_arr[0] != 0.0 or np.any(np.diff(grid_arr) <= 0):
            raise ValueError(f"grid must start at 0 and increase strictly; received {list(grid)}.")
        if horizon is not None and float(horizon) != grid_arr[-1]:
            raise ValueError(
                f"LQR-uneven's horizon is the last grid time {grid_arr[-1]}; received "
                f"horizon={horizon}. To change it, pass grid=[...] instead."
            )
        if dt is not None or (substeps is not None and substeps != 1):
            raise ValueError(
                "LQR-uneven is discrete-time on its grid: it takes no dt or substeps; "
                "pass grid=[0, t_1, ..., T] to change the steps."
            )
        if not (np.isfinite(r) and np.isfinite(s) and r >= 0 and s >= 0):
            raise ValueError(f"r and s must be finite and >= 0; received r={r}, s={s}.")
        self.r, self.s = float(r), float(s)
        self._grid = grid_arr
        super().__init__(horizon=float(grid_arr[-1]), dt=float(grid_arr[-1]), substeps=1)
        self.dt = float(np.diff(grid_arr).min())

    @property
    def control_weights(self):  # type: ignore[override]
        """``R = r/2`` (``l = ½q² + ½ r u²`` is quadratic in ``u``, ``f = u`` is affine)."""
        return (0.5 * self.r,)

    @property
    def time_grid(self) -> np.ndarray:
        return self._grid.copy()

    def config(self):
        return {"r": self.r, "s": self.s, "grid": self._grid.tolist()}

    def _f(self, q, u, ops):
        return (ops.clip(u[0], -10.0, 10.0),)

    def dynamics_jacobian_u(self, q, u):
        """Analytic ``f_u = clip'(u)`` → ``[B, 1, 1]``."""
        return _clip_slope(u, -10.0, 10.0)[:, :, None]

    def _l(self, q, u, ops):
        return 0.5 * (q[0] ** 2 + self.r * ops.clip(u[0], -10.0, 10.0) ** 2)

    def _g(self, q, ops):
        return 0.5 * self.s * q[0] ** 2

    def _eval(self, q, ops):
        return 0.5 * q[0] ** 2

    def sample_initial_states(self, n, split="train", rng=None):
        _check_split(split)
        return torch.as_tensor(_uniform(rng, n, (-2.0,), (2.0,)), dtype=torch.float64)

    def riccati(self) -> RiccatiSolution:
        """The exact optimum of this problem (ignoring the control box)."""
        return solve_riccati(self._grid, self.r, self.s)


@dataclass(frozen=True)
class RiccatiSolution:
    """Backward Riccati recursion of the scalar uneven-step LQR.

    ``V_k(q) = ½ P_k q²``; optimal feedback ``u_k = −K_k q_k``; costates ``p_k = P_k q_k``
    (the discrete adjoint ``p_N = s q_N``, ``p_k = p_{k+1} + Δ_{k+1} ∂H_k/∂q``).
    """

    grid: np.ndarray  #: ``[N+1]`` times
    P: np.ndarray  #: ``[N+1]`` value coefficients
    K: np.ndarray  #: ``[N]`` feedback gains
    r: float
    s: float

    def cost(self, q0) -> np.ndarray:
        """Optimal cost ``½ P_0 q0²`` for initial states ``q0`` (any shape)."""
        return 0.5 * self.P[0] * np.asarray(q0, dtype=np.float64) ** 2

    def trajectory(self, q0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Optimal ``(q [B, N+1], u [B, N], p [B, N+1])`` from ``q0 [B]``."""
        q0 = np.asarray(q0, dtype=np.float64).reshape(-1)
        dts = np.diff(self.grid)
        qs, us = [q0], []
        for k, d in enumerate(dts):
            u = -self.K[k] * qs[-1]
            us.append(u)
            qs.append(qs[-1] + d * u)
        q = np.stack(qs, 1)
        return q, np.stack(us, 1), self.P[None, :] * q


def solve_riccati(grid, r: float, s: float) -> RiccatiSolution:
    """Solve ``min Σ Δ_{k+1}·½(q_k² + r u_k²) + ½ s q_N²`` s.t. ``q_{k+1} = q_k + Δ_{k+1} u_k``.

    Where ``r = 0`` and ``P_{k+1} = 0`` (the last control when ``s = 0``) every control is
    optimal and the gain is 0/0; it is set to 0.
    """
    grid = np.asarray(grid, dtype=np.float64)
    dts = np.diff(grid)
    n = len(dts)
    P = np.zeros(n + 1)
    K = np.zeros(n)
    P[n] = s
    for k in range(n - 1, -1, -1):
        d, pn = dts[k], P[k + 1]
        denom = r + pn * d
        K[k] = pn / denom if denom > 0 else 0.0
        a = 1.0 - d * K[k]
        P[k] = d * (1.0 + r * K[k] ** 2) + pn * a**2
    return RiccatiSolution(grid=grid, P=P, K=K, r=float(r), s=float(s))
