"""Double integrator with a wide force box: a linear-quadratic problem a new user tries first."""

from __future__ import annotations

from .problems import ScalarFormProblem, _check_split, _uniform

__all__ = ["DoubleIntegratorProblem"]


class DoubleIntegratorProblem(ScalarFormProblem):
    """Double integrator (``DoubleIntegrator-cont``): ``q = (x, v)``, ``ẋ = v``, ``v̇ = u``.

    ## Description
    A unit mass pushed by a force ``u`` (clipped to the box), brought to rest at the origin::

        f(q, u) = (v, clip(u, ±u_max))
        l(q, u) = x² + v² + ½·clip(u)²
        g(q)    = x² + v²            (eval = g)

    Linear dynamics, quadratic costs: its optimum over piecewise-constant controls is the
    zero-order-hold Riccati solution (:func:`~pmp_agents.envs.lqr_n.zoh_discretise` with
    ``A = [[0, 1], [0, 0]]``, ``B = (0, 1)ᵀ``, ``Q = 2I``, ``R = 1``, ``S = I``; the tests
    check the oracle against it). The box ``u_max = 20`` is about 5× the largest optimal
    force from the test square (≈ 3.6), so it never binds: a problem whose declared box says
    little about the controls that matter, the case that defeats scales taken from the box.
    ``control_weights = (0.5,)`` (``f`` control-affine, ``l`` quadratic in ``u``): exact
    ``u* = clip(−p_v)``.

    ## Action Space
    ``Box(−u_max, u_max, (1,))``, ``u_max = 20`` (argument ``u_max``).

    ## Observation Space
    ``(x, v)``, unbounded.

    ## Rewards
    ``−∫ l dt`` per step and ``−g(q_T)`` at the end.

    ## Starting State
    ``U(−1, 1)²`` on both splits (independent draws).

    ## Episode End
    ``terminated`` after ``T/dt = 40`` steps (``T = 2``, ``dt = 0.05``; RK4 with 1 substep
    is exact to rounding for these polynomial dynamics and costs: the state is exact and the
    running cost's integrand is a quadratic polynomial in time over each interval).

    ## Arguments
    ``u_max`` (> 0), ``horizon``, ``dt``, ``substeps``.
    """

    state_dim = 2
    control_dim = 1
    control_weights = (0.5,)
    default_horizon = 2.0
    default_dt = 0.05
    default_substeps = 1

    def __init__(self, u_max: float = 20.0, **kwargs) -> None:
        if not float(u_max) > 0:
            raise ValueError(f"u_max must be > 0; received {u_max!r}. To fix, pass e.g. 20.")
        self.u_max = float(u_max)
        self.control_low = (-self.u_max,)
        self.control_high = (self.u_max,)
        super().__init__(**kwargs)

    def config(self):
        return {**super().config(), "u_max": self.u_max}

    def _f(self, q, u, ops):
        return q[1], ops.clip(u[0], -self.u_max, self.u_max)

    def _l(self, q, u, ops):
        uc = ops.clip(u[0], -self.u_max, self.u_max)
        return q[0] ** 2 + q[1] ** 2 + 0.5 * uc**2

    def _g(self, q, ops):
        return q[0] ** 2 + q[1] ** 2

    def sample_initial_states(self, n, split="train", rng=None):
        import torch

        _check_split(split)
        return torch.as_tensor(_uniform(rng, n, (-1.0, -1.0), (1.0, 1.0)), dtype=torch.float64)
