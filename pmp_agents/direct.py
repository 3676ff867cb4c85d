"""Direct planning on the learned model and a time-varying LQR around the plan (ours).

The acting rule ``control_mode="direct_lqr"`` (:class:`~pmp_agents.controllers.DirectLQR`)
and the plan queries of phase 1 under it use three pieces:

* :func:`model_problem`: the user's problem with its dynamics replaced by the learned
  ``f̂(q, u) = a(q) + B(q) u`` of the control-affine ``h_θ``. The costs ``l``, ``g``, the
  control box and the grid are the declared ones (free under SPEC §8); the true ``f`` is
  never called.
* :func:`direct_plan`: L-BFGS over the piecewise-constant controls of that problem from
  ``u = 0`` and fixed random starts (the oracle's solver,
  :func:`pmp_agents.baselines.oracle.solve_oracle`, run on the model): the plan
  ``(x̂_k, û_k)`` with the lowest predicted cost ``Ĵ``.
* :func:`lqr_gains`: the time-varying LQR of the model's discrete linearisation around the
  plan, with the Hessians of the model's interval cost and of ``g`` (projected onto the
  positive semi-definite cone): gains ``K_k`` so that ``u = û_k − K_k (q − x̂_k)``.

Why (``docs/neural_pmp_generality.md``, session 20): on ``CartPoleSwingUp-cont`` the
Newton sweep of the learned ``h`` stays on the hanging extremal from every start the
defaults give it, while L-BFGS on the controls of the same model leaves the hanging basin.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from pmp_agents.envs import ControlProblem, ilqr

__all__ = [
    "direct_plan", "dp_bounds", "dp_box_states", "dp_plan", "long_search_plan", "lower_plan",
    "lqr_gains", "model_problem", "require_learned_dynamics",
]  # fmt: skip


def require_learned_dynamics(hamiltonian) -> None:
    """Raise a TypeError unless ``hamiltonian`` defines ``f̂(q, u)`` (``dynamics_parts``)."""
    if not hasattr(hamiltonian, "dynamics_parts"):
        raise TypeError(
            "direct planning needs the learned dynamics a(q) + B(q)u of the control-affine "
            f"Hamiltonian; received a {type(hamiltonian).__name__}, which defines no f̂(q, u). "
            "To fix, use hamiltonian_structure='control_affine' (the 'ours' default where the "
            "problem declares control_weights) or another control_mode."
        )


def model_problem(problem: ControlProblem, hamiltonian, k0: int = 0) -> ControlProblem:
    """A copy of ``problem`` whose ``f`` is the learned ``a(q) + B(q) u`` of ``hamiltonian``
    (a :class:`~pmp_agents.nets.ControlAffineHamiltonianNet`) on the grid from ``t_{k0}``.

    :param problem: the declared problem (its costs, box, integrator and grid are kept).
    :param hamiltonian: the control-affine net; its ``dynamics_parts(q)`` give ``a``, ``B``.
    :param k0: the first control interval of the copy (its grid is ``t_{k0} .. t_N``,
        shifted to start at 0).
    :raises TypeError: for a net without ``dynamics_parts`` (the paper's MLP ``h_θ`` defines no
        ``f̂(q, u)`` away from its own minimiser).
    """
    require_learned_dynamics(hamiltonian)
    grid = np.asarray(problem.time_grid, dtype=np.float64)
    if not 0 <= int(k0) < grid.size - 1:
        raise ValueError(f"k0 must be in 0..{grid.size - 2}; received {k0}.")
    tail = grid[int(k0) :] - grid[int(k0)]

    def dynamics(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        dtype = next(self._net.parameters()).dtype
        a, b = self._net.dynamics_parts(q.to(dtype))
        return (a + torch.bmm(b, u.to(dtype).unsqueeze(-1)).squeeze(-1)).to(q.dtype)

    def dynamics_jacobian_u(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        dtype = next(self._net.parameters()).dtype
        return self._net.dynamics_parts(q.to(dtype))[1].to(q.dtype)

    base = type(problem)
    attrs = {
        "dynamics": dynamics,
        "dynamics_jacobian_u": dynamics_jacobian_u,  # not the problem's analytic f_u
        "time_grid": property(lambda self: tail),
    }
    learned = copy.copy(problem)
    learned.__class__ = type(f"Learned{base.__name__}", (base,), attrs)
    learned._net = hamiltonian
    return learned


def _float32_model(learned: ControlProblem) -> ControlProblem:
    """A copy of the :func:`model_problem` ``learned`` whose net runs in float32 (states, controls,
    the integrator and the costs stay float64); any other problem as it is. The grid DP start
    evaluates the net ``161 · 61 · 11`` times per RK4 stage: float32 is about 2.5× faster there,
    and the start is coarse (the plan from it is solved on the float64 model)."""
    net = getattr(learned, "_net", None)
    if net is None or next(net.parameters()).dtype == torch.float32:
        return learned
    coarse = copy.copy(learned)
    coarse._net = copy.deepcopy(net).float()
    return coarse


#: seeds the fixed random starts of :func:`direct_plan`
_RESTART_SEED = 0


def restart_controls(learned: ControlProblem, restarts: int) -> torch.Tensor:
    """The ``restarts − 1`` random starts of :func:`direct_plan`: control sequences
    ``[restarts − 1, N, m]`` (float64) uniform in the inner 90 % of the box, drawn from a fixed
    seed, so they are the same for every state and every call on ``N`` steps."""
    low = torch.as_tensor(learned._low_np, dtype=torch.float64)
    high = torch.as_tensor(learned._high_np, dtype=torch.float64)
    gen = torch.Generator().manual_seed(_RESTART_SEED)
    shape = (int(restarts) - 1, learned.num_steps, learned.control_dim)
    x = torch.rand(shape, generator=gen, dtype=torch.float64) * 1.8 - 0.9
    return 0.5 * (low + high) + 0.5 * (high - low) * x


#: pieces of the search start's bang-bang schedules (at most one per control step)
_SEARCH_SEGMENTS = 20


def search_controls(
    learned: ControlProblem, q0: torch.Tensor, samples: int, seed: int = _RESTART_SEED
) -> torch.Tensor:
    """The search start of :func:`direct_plan`: per state ``[B, N, m]`` the cheapest on the
    model of ``samples`` fixed random bang-bang schedules (``min(20, N)`` equal pieces, each
    control at 0.9 of the box on each piece; one set drawn from ``seed`` for every state and
    call). A global, coarse guess for the swings and winds the random starts' local minima
    miss; it costs ``samples`` model rollouts per state and no evaluation of the true ``f``."""
    from pmp_agents.baselines.oracle import _bang_bang_search  # the oracle imports the envs

    rng = np.random.default_rng(int(seed))
    segments = min(_SEARCH_SEGMENTS, learned.num_steps)
    return _bang_bang_search(learned, q0, segments, rng, samples=int(samples), shared=True)


def direct_plan(
    learned: ControlProblem,
    q0: torch.Tensor,
    iterations: int,
    polish_iters: int = 0,
    restarts: int = 1,
    gauss_newton: int = 0,
    search: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Minimise the model's cost over the controls from ``u = 0`` (box centre), from
    ``restarts − 1`` fixed random controls (:func:`restart_controls`) and, with ``search``,
    from the best of ``search`` bang-bang schedules on the model (:func:`search_controls`);
    per state the plan with the lowest ``Ĵ`` is kept.

    :param learned: a :func:`model_problem`.
    :param q0: start states ``[B, n]``.
    :param iterations: L-BFGS iterations.
    :param polish_iters: iterations of the box-constrained DDP after them
        (:func:`pmp_agents.envs.ilqr.polish`; 0: none).
    :param restarts: starts per state (1: ``u = 0`` alone); the work grows in proportion.
    :param gauss_newton: the polish's first this many iterations are Gauss-Newton, Newton
        after them (0: all Newton).
    :param search: bang-bang schedules of the search start (0: no search start).
    :return: ``(x̂ [B, N+1, n], û [B, N, m], Ĵ [B])`` (float64, no graph; ``N`` the
        learned problem's steps).
    """

    starts = []
    if int(restarts) > 1:
        starts.append(restart_controls(learned, restarts)[:, None].expand(-1, q0.shape[0], -1, -1))
    if int(search) > 0:
        starts.append(search_controls(learned, q0, search)[None])
    init = torch.cat(starts, 0) if starts else None
    return _solve(learned, q0, ["zero"], init, iterations, polish_iters, gauss_newton)


def _solve(learned, q0, names, init, iterations, polish_iters, gauss_newton):
    """The oracle's solver on the model from the named starts and ``init``: ``(x̂, û, Ĵ)``."""
    from pmp_agents.baselines.oracle import solve_oracle  # the oracle imports the envs

    res = solve_oracle(
        learned,
        q0,
        restarts=names,
        max_iters=int(iterations),
        polish_iters=int(polish_iters),
        polish_gauss_newton=int(gauss_newton),
        init=init,
    )
    return res.rollout.states.detach(), res.controls.detach(), res.total_cost.detach()


def long_search_plan(
    learned: ControlProblem,
    q0: torch.Tensor,
    samples: int,
    sets: int,
    iterations: int,
    polish_iters: int = 0,
    gauss_newton: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The long search of the acting plan (``act_direct_search_sets``): ``sets`` starts per
    state, each the cheapest on the model of its own set of ``samples`` bang-bang schedules
    (:func:`search_controls` with seeds ``1 … sets``: sets other than that of
    :func:`direct_plan`'s search start, seed 0), run for ``iterations`` L-BFGS iterations
    and the polish, apart from the short plan's starts. Same return as :func:`direct_plan`."""
    seeds = range(_RESTART_SEED + 1, _RESTART_SEED + 1 + int(sets))
    init = torch.stack([search_controls(learned, q0, samples, seed) for seed in seeds])
    return _solve(learned, q0, [], init, iterations, polish_iters, gauss_newton)


#: the grid DP start's box: the model's state shift ± this many state scales, per coordinate
#: (the bound within which the replay keeps flow nodes)
DP_SCALES = 3.0


def dp_bounds(hamiltonian) -> list[list[float]]:
    """The grid DP start's box ``[[lo, hi], [lo, hi]]``: ``q_shift ± DP_SCALES · q_scale`` of
    the learned ``hamiltonian`` (scales from the data; no constant of the problem's)."""
    shift, scale = hamiltonian.q_shift.double(), hamiltonian.q_scale.double()
    return [[float(s - DP_SCALES * c), float(s + DP_SCALES * c)] for s, c in zip(shift, scale)]


#: the grid DP start's cells (the oracle's :func:`~pmp_agents.baselines.oracle.grid_dp_controls`)
DP_CELLS = (161, 61)


def dp_box_states(hamiltonian, generator: torch.Generator | None = None) -> torch.Tensor:
    """``refine_dp``'s query states ``[161 · 61, 2]``: one per cell of the grid DP start,
    uniform in :func:`dp_bounds` of ``hamiltonian`` (the box the DP start plans over).
    Evaluates nothing."""
    bounds = torch.tensor(dp_bounds(hamiltonian), dtype=torch.float64)
    cells = DP_CELLS[0] * DP_CELLS[1]
    unit = torch.rand(cells, 2, dtype=torch.float64, generator=generator)
    return bounds[:, 0] + (bounds[:, 1] - bounds[:, 0]) * unit


def dp_plan(
    learned: ControlProblem,
    q0: torch.Tensor,
    bounds,
    iterations: int,
    polish_iters: int = 0,
    gauss_newton: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The acting plan's grid DP start (``act_direct_dp``): backward dynamic programming on the
    model's own ``f`` over ``bounds`` (the oracle's
    :func:`~pmp_agents.baselines.oracle.grid_dp_controls`: 161 × 61 cells, 11 control levels),
    its greedy controls rolled out on the model (both with the net in float32), then
    ``iterations`` L-BFGS iterations (on the model as it is) and the
    polish. A global, coarse start: it picks the basin (how many swings) where starts from
    ``u = 0`` or random controls end in a local minimum. 2-D states and a scalar control only;
    no evaluation of the true ``f``. Same return as :func:`direct_plan`."""
    from pmp_agents.baselines.oracle import grid_dp_controls  # the oracle imports the envs

    init = grid_dp_controls(_float32_model(learned), q0.to(torch.float64), bounds, DP_CELLS)[None]
    return _solve(learned, q0, [], init, iterations, polish_iters, gauss_newton)


def lower_plan(first: tuple, second: tuple) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per state the plan ``(x̂, û, Ĵ)`` of ``first`` or ``second`` with the lower ``Ĵ``
    (``first`` on ties and where ``second``'s is not finite)."""
    take = torch.isfinite(second[2]) & (second[2] < first[2])
    return tuple(
        torch.where(take.view(-1, *[1] * (a.ndim - 1)), b, a) for a, b in zip(first, second)
    )


def lqr_gains(learned: ControlProblem, states: torch.Tensor, controls: torch.Tensor):
    """Time-varying LQR gains around a plan of the learned problem.

    Stage ``k``: ``δx_{k+1} = A_k δx_k + B_k δu_k`` (the model's interval map linearised),
    cost ``½[δx; δu]ᵀ H_k [δx; δu]`` with ``H_k`` the Hessian of the interval's running cost
    and ``P_N`` that of ``g`` at ``x̂_N``, each projected onto the PSD cone; the discrete
    Riccati recursion with its cross term gives ``K_k [m, n]``.

    :param learned: a :func:`model_problem`.
    :param states: ``x̂ [B, N+1, n]``; ``controls``: ``û [B, N, m]``.
    :return: ``K [B, N, m, n]`` (float64).
    """
    return ilqr.riccati(ilqr.linearise(learned, states, controls))[1]
