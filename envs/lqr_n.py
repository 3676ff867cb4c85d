"""Random continuous-time LQR problems of size n and their exact zero-order-hold optimum."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from .core import ControlProblem
from .problems import _check_split, _uniform

__all__ = [
    "LQRNProblem",
    "LQRn2Problem",
    "LQRn4Problem",
    "LQRn8Problem",
    "LQRn16Problem",
    "LQRn32Problem",
    "LQRn64Problem",
    "ZOHRiccatiSolution",
    "lqr_system",
    "zoh_discretise",
]

#: control weight r (R = r·I) and terminal weight s (S = s·I); Q = I
CONTROL_WEIGHT = 0.1
TERMINAL_WEIGHT = 10.0


def lqr_system(n: int, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The random system ``(A [n, n], B [n, n/2])`` of ``LQR-n<n>`` (float64).

    ``A = U·blockdiag([[a_j, b_j], [−b_j, a_j]])·Uᵀ`` with ``U`` a random orthogonal matrix,
    so its eigenvalues are ``a_j ± i·b_j``: real parts ``a_j`` evenly spaced from ``+0.5``
    (unstable) to ``−1`` (stable) across the ``n/2`` pairs (``+0.5`` when ``n = 2``),
    imaginary parts ``b_j ~ U(0, 2)``. ``B`` has i.i.d. ``N(0, 1/n)`` entries. The seed
    defaults to ``n``, so every size has one fixed system.
    """
    if int(n) != n or n < 2 or n % 2:
        raise ValueError(
            f"n must be an even integer >= 2 (m = n/2 controls); received n={n!r}. To fix, "
            "pass e.g. n=8."
        )
    n = int(n)
    rng = np.random.default_rng(n if seed is None else seed)
    pairs = n // 2
    real = np.linspace(0.5, -1.0, pairs) if pairs > 1 else np.array([0.5])
    imag = rng.uniform(0.0, 2.0, size=pairs)
    block = np.zeros((n, n))
    for j in range(pairs):
        block[2 * j : 2 * j + 2, 2 * j : 2 * j + 2] = [[real[j], imag[j]], [-imag[j], real[j]]]
    u_orth, _ = np.linalg.qr(rng.standard_normal((n, n)))
    a = u_orth @ block @ u_orth.T
    b = rng.standard_normal((n, pairs)) / math.sqrt(n)
    return a, b


def zoh_discretise(
    a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, duration: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``ẋ = Ax + Bu`` with running cost
    ``½(xᵀQx + uᵀRu)`` over one interval of length ``duration`` (Van Loan's method).

    With ``z = (x, u)`` and ``Ã = [[A, B], [0, 0]]`` (``u`` constant), ``z(t) = e^{Ãt} z_0``
    and ``∫_0^Δ ½ z(t)ᵀ blkdiag(Q, R) z(t) dt = ½ z_0ᵀ M z_0`` with
    ``M = ∫_0^Δ e^{Ãᵀt} Q̃ e^{Ãt} dt``. Van Loan: ``exp([[−Ãᵀ, Q̃], [0, Ã]]·Δ) =
    [[·, F12], [0, F22]]`` gives ``F22 = e^{ÃΔ}`` and ``M = F22ᵀ F12``.

    :return: ``(F [n+m, n+m] = e^{ÃΔ}`` (top rows ``[A_d, B_d]``), ``M [n+m, n+m]``
        (symmetric; blocks ``M_xx``, ``M_xu``, ``M_uu``, the cross term included), and
        ``[A_d, B_d]`` as one ``[n, n+m]`` array).
    """
    n, m = b.shape
    k = n + m
    a_tilde = np.zeros((k, k))
    a_tilde[:n, :n], a_tilde[:n, n:] = a, b
    q_tilde = np.zeros((k, k))
    q_tilde[:n, :n], q_tilde[n:, n:] = q, r
    big = np.zeros((2 * k, 2 * k))
    big[:k, :k], big[:k, k:], big[k:, k:] = -a_tilde.T, q_tilde, a_tilde
    e = torch.linalg.matrix_exp(torch.as_tensor(big * duration, dtype=torch.float64)).numpy()
    f22, f12 = e[k:, k:], e[:k, k:]
    m_cost = f22.T @ f12
    m_cost = 0.5 * (m_cost + m_cost.T)
    return f22, m_cost, f22[:n]


@dataclass(frozen=True)
class ZOHRiccatiSolution:
    """Exact optimum of the piecewise-constant-control LQR, for a batch of initial states.

    :ivar cost: optimal ``J = ½ q0ᵀ P_0 q0`` ``[B]``.
    :ivar controls: optimal controls ``[B, N, m]`` (``u_k = −K_k x_k``).
    :ivar states: optimal states at the grid times ``[B, N+1, n]``.
    :ivar gains: feedback gains ``K [N, m, n]``.
    :ivar value: value matrices ``P [N+1, n, n]`` (``V_k(x) = ½ xᵀ P_k x``).
    """

    cost: torch.Tensor
    controls: torch.Tensor
    states: torch.Tensor
    gains: torch.Tensor
    value: torch.Tensor


class LQRNProblem(ControlProblem):
    """Random continuous-time LQR with ``n`` states and ``m = n/2`` controls (``LQR-n<n>``).

    ## Description
    ``ẋ = A x + B u`` with the fixed random ``(A, B)`` of :func:`lqr_system` (eigenvalues
    ``a_j ± i b_j``, real parts from +0.5 to −1: some modes unstable, some stable), running
    cost ``l = ½(xᵀQx + uᵀRu)``, terminal cost ``g = ½ xᵀSx`` with ``Q = I``,
    ``R = 0.1·I``, ``S = 10·I``; ``eval = g``. The registered ids are ``LQR-n2``, ``LQR-n4``,
    ``LQR-n8``, ``LQR-n16``, ``LQR-n32``, ``LQR-n64`` (one subclass each); other even sizes:
    ``ControlEnv(LQRNProblem(n=12))``.

    The exact optimum over piecewise-constant controls (zero-order hold on the env's grid)
    is :meth:`riccati_optimum`: exact discretisation by matrix exponentials (Van Loan, with
    the running cost's ``x``–``u`` cross term over each interval), then the discrete Riccati
    recursion.

    ## Action Space
    ``Box(−u_max, u_max, (m,))`` with ``u_max`` (21, 14, 30, 34, 41, 57 for n = 2, 4, 8, 16,
    32, 64) = 1.5 × the largest ``|u_k,i|`` the
    Riccati-optimal controls take from any state of the test cube ``[−1, 1]ⁿ`` (exact: the
    ℓ1-norm of the rows of ``K_k Φ_k``, ``Φ_k`` the closed-loop transition), rounded up to an
    integer: the box never binds on either split, so the Riccati optimum is the constrained
    one. ``u_max`` is computed for the problem's own horizon and grid (attribute ``u_max``).

    ## Observation Space
    ``x``, ``Box(−inf, inf, (n,))``.

    ## Rewards
    ``−∫ l dt`` per step, ``−g(x_T)`` at the end.

    ## Starting State
    Train ``U(−0.5, 0.5)ⁿ``, test ``U(−1, 1)ⁿ``.

    ## Episode End
    ``terminated`` after ``T/dt = 40`` steps (``T = 2``, ``dt = 0.05``). RK4 substeps as
    measured by :func:`~pmp_agents.envs.measure_substeps` per id (1, except 2 for
    ``LQR-n8``; 2 for an unregistered ``n``): the env's episode cost then agrees with the
    exact zero-order-hold cost to ≤ 2.1e-6 relative (``LQR-n4``; ≤ 7.4e-7 for the others;
    measured on 64 test states; 2 substeps give ≤ 1.4e-7 for every id).

    ## Arguments
    ``n`` (even, default per id), ``seed`` (of the random system; default ``n``),
    ``horizon``, ``dt``, ``substeps``.
    """

    default_n: ClassVar[int] = 2
    default_horizon = 2.0
    default_dt = 0.05
    default_substeps = 2
    control_weights = None  # set per instance: (r/2,)·m

    def __init__(
        self,
        n: int | None = None,
        seed: int | None = None,
        horizon: float | None = None,
        dt: float | None = None,
        substeps: int | None = None,
    ) -> None:
        n = self.default_n if n is None else n
        self.seed = None if seed is None else int(seed)
        a, b = lqr_system(n, self.seed)
        self.n = int(n)
        self.state_dim = self.n
        self.control_dim = self.n // 2
        self.control_weights = (0.5 * CONTROL_WEIGHT,) * self.control_dim
        self._a_np, self._b_np = a, b
        self.A = torch.as_tensor(a, dtype=torch.float64)
        self.B = torch.as_tensor(b, dtype=torch.float64)
        self.Q = torch.eye(self.n, dtype=torch.float64)
        self.R = CONTROL_WEIGHT * torch.eye(self.control_dim, dtype=torch.float64)
        self.S = TERMINAL_WEIGHT * torch.eye(self.n, dtype=torch.float64)
        self.control_low = (-1e300,) * self.control_dim  # placeholder until u_max is known
        self.control_high = (1e300,) * self.control_dim
        super().__init__(horizon=horizon, dt=dt, substeps=substeps)
        self._riccati = self._solve_riccati()
        self.u_max = float(math.ceil(1.5 * self._max_control_on_cube()))
        self.control_low = (-self.u_max,) * self.control_dim
        self.control_high = (self.u_max,) * self.control_dim
        self._low_np = np.full(self.control_dim, -self.u_max)
        self._high_np = np.full(self.control_dim, self.u_max)
        self.__dict__.pop("_bounds_cache", None)

    def config(self):
        cfg = {"n": self.n, "seed": self.seed}
        cfg.update(super().config())
        return cfg

    # ------------------------------------------------------------------ formulas
    def dynamics(self, q, u):
        return q @ self.A.to(q).T + self.clip_control(u) @ self.B.to(q).T

    def dynamics_jacobian_u(self, q, u):
        """Analytic ``f_u = B·clip'(u)`` → ``[B, n, m]``."""
        low, high = self.control_bounds(u)
        slope = ((u >= low) & (u <= high)).to(u.dtype)
        return self.B.to(q)[None] * slope[:, None, :]

    def running_cost(self, q, u):
        uc = self.clip_control(u)
        return 0.5 * ((q * q).sum(-1) + CONTROL_WEIGHT * (uc * uc).sum(-1))

    def terminal_cost(self, q):
        return 0.5 * TERMINAL_WEIGHT * (q * q).sum(-1)

    def sample_initial_states(self, n, split="train", rng=None):
        _check_split(split)
        a = 0.5 if split == "train" else 1.0
        return torch.as_tensor(_uniform(rng, n, (-a,) * self.n, (a,) * self.n), dtype=torch.float64)

    def _step_single(self, q: np.ndarray, u: np.ndarray, duration: float):
        """The env's step in numpy (the same RK4 as :meth:`integrate_interval`, without
        torch's per-op overhead for one state)."""
        a = self._a_np
        uc = np.clip(u, self._low_np, self._high_np)
        bu = self._b_np @ uc
        cu = 0.5 * CONTROL_WEIGHT * float(uc @ uc)
        h = duration / self.substeps
        half, sixth = 0.5 * h, h / 6.0
        x, cost = q.astype(np.float64), 0.0
        for _ in range(self.substeps):
            k1 = a @ x + bu
            x2 = x + half * k1
            k2 = a @ x2 + bu
            x3 = x + half * k2
            k3 = a @ x3 + bu
            x4 = x + h * k3
            k4 = a @ x4 + bu
            c1, c2, c3, c4 = (0.5 * float(y @ y) + cu for y in (x, x2, x3, x4))
            x = x + sixth * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            cost += sixth * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
        return x, cost, self._terminal_single(x)

    def _terminal_single(self, q: np.ndarray) -> float:
        return 0.5 * TERMINAL_WEIGHT * float(q @ q)

    def _eval_single(self, q: np.ndarray) -> float:
        return self._terminal_single(q)

    # ------------------------------------------------------------------ exact optimum
    def _solve_riccati(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A_d, B_d, K [N, m, n], P [N+1, n, n])`` of the exact ZOH problem."""
        n, m = self.n, self.control_dim
        durations = self.step_durations
        q, r = self.Q.numpy(), self.R.numpy()
        cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        p_mat = self.S.numpy().copy()
        gains = np.zeros((len(durations), m, n))
        values = np.zeros((len(durations) + 1, n, n))
        values[-1] = p_mat
        discrete = []
        for k in range(len(durations) - 1, -1, -1):
            d = round(float(durations[k]), 12)
            if d not in cache:
                _, m_cost, ab = zoh_discretise(self._a_np, self._b_np, q, r, d)
                cache[d] = (ab, m_cost)
            ab, m_cost = cache[d]
            ad, bd = ab[:, :n], ab[:, n:]
            mxx, mxu, muu = m_cost[:n, :n], m_cost[:n, n:], m_cost[n:, n:]
            g_mat = muu + bd.T @ p_mat @ bd
            h_mat = mxu.T + bd.T @ p_mat @ ad
            gain = np.linalg.solve(g_mat, h_mat)
            p_mat = mxx + ad.T @ p_mat @ ad - h_mat.T @ gain
            p_mat = 0.5 * (p_mat + p_mat.T)
            gains[k], values[k] = gain, p_mat
            discrete.append((ad, bd))
        discrete.reverse()
        ad_all = np.stack([x[0] for x in discrete])
        bd_all = np.stack([x[1] for x in discrete])
        return ad_all, bd_all, gains, values

    def _max_control_on_cube(self) -> float:
        """Max over ``x0 ∈ [−1, 1]ⁿ``, ``k``, ``i`` of the Riccati-optimal ``|u_k,i|``."""
        ad, bd, gains, _ = self._riccati
        phi = np.eye(self.n)
        worst = 0.0
        for k in range(gains.shape[0]):
            ku = gains[k] @ phi  # u_k = −K_k Φ_k x0
            worst = max(worst, float(np.abs(ku).sum(1).max()))
            phi = (ad[k] - bd[k] @ gains[k]) @ phi
        return worst

    def riccati_optimum(self, q0: torch.Tensor) -> ZOHRiccatiSolution:
        """Exact optimum of this problem over piecewise-constant controls, from ``q0 [B, n]``.

        Valid as the box-constrained optimum because the box never binds on the splits (see
        the class docstring); states far outside ``[−1, 1]ⁿ`` may need controls beyond it.
        """
        q0 = torch.as_tensor(q0, dtype=torch.float64)
        if q0.ndim != 2 or q0.shape[1] != self.n:
            raise ValueError(
                f"q0 must have shape [B, {self.n}]; received {tuple(q0.shape)}. To fix, "
                f"stack the initial states as rows, e.g. q0[None] for one state."
            )
        ad, bd, gains, values = (torch.as_tensor(x) for x in self._riccati)
        x, xs, us = q0, [q0], []
        for k in range(gains.shape[0]):
            u = -x @ gains[k].T
            x = x @ ad[k].T + u @ bd[k].T
            us.append(u)
            xs.append(x)
        cost = 0.5 * torch.einsum("bi,ij,bj->b", q0, values[0], q0)
        return ZOHRiccatiSolution(
            cost=cost,
            controls=torch.stack(us, 1),
            states=torch.stack(xs, 1),
            gains=gains,
            value=values,
        )


class LQRn2Problem(LQRNProblem):
    """``LQR-n2``: :class:`LQRNProblem` with ``n = 2``, ``m = 1``."""

    default_n = 2
    default_substeps = 1


class LQRn4Problem(LQRNProblem):
    """``LQR-n4``: :class:`LQRNProblem` with ``n = 4``, ``m = 2``."""

    default_n = 4
    default_substeps = 1


class LQRn8Problem(LQRNProblem):
    """``LQR-n8``: :class:`LQRNProblem` with ``n = 8``, ``m = 4``."""

    default_n = 8
    default_substeps = 2


class LQRn16Problem(LQRNProblem):
    """``LQR-n16``: :class:`LQRNProblem` with ``n = 16``, ``m = 8``."""

    default_n = 16
    default_substeps = 1


class LQRn32Problem(LQRNProblem):
    """``LQR-n32``: :class:`LQRNProblem` with ``n = 32``, ``m = 16``."""

    default_n = 32
    default_substeps = 1


class LQRn64Problem(LQRNProblem):
    """``LQR-n64``: :class:`LQRNProblem` with ``n = 64``, ``m = 32``."""

    default_n = 64
    default_substeps = 1
