"""Costates chosen by predicted cost (ours): the cost along the model's own flow, a
cross-entropy multi-start search over ``p0``, and the table of searched costates over the
pool of train states that ``P_φ`` is distilled from.

Everything here runs on the learned model and the declared costs ``l``, ``g``: no
evaluation of the true dynamics (SPEC §8).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from pmp_agents.flows import ControlRunningCost, hamiltonian_flow

__all__ = ["CostSearch", "predicted_cost", "shooting"]


def predicted_cost(
    net: torch.nn.Module,
    control: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    running_cost: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    terminal_cost: Callable[[torch.Tensor], torch.Tensor],
    q0: torch.Tensor,
    p0: torch.Tensor,
    grid: torch.Tensor,
    flow_kwargs: dict,
    create_graph: bool = False,
):
    """``Ĵ = ∫ l(q̂, u(q̂, p̂)) dt + g(q̂_T)`` along the flow of ``net`` from ``(q0, p0)``
    through ``grid`` (the model's own control ``u``; declared ``l``, ``g``).

    :return: ``(Ĵ [B], flow)``.
    """

    cost = ControlRunningCost(running_cost, control)
    fl = hamiltonian_flow(
        net, q0, p0, grid, create_graph=create_graph, running_cost=cost, **flow_kwargs
    )
    return fl.cost[:, -1] + terminal_cost(fl.q[:, -1]), fl


def shooting(
    cost_of: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    states: torch.Tensor,
    inits: list[torch.Tensor],
    scale: torch.Tensor,
    rounds: int = 5,
    samples: int = 48,
    std: float = 0.3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-entropy search of the costate ``p0 [B, n]`` minimising ``cost_of(q0, p0)``.

    Candidates: ``inits`` (e.g. ``P_φ(q0)``), then per round Gaussian clouds around the best
    (``std`` in ``p`` scales) and, in the first round, uniform draws over ``±3·scale``.
    Returns ``(best p0 [B, n], best Ĵ [B])`` (inf where nothing was finite).
    """
    b, n = states.shape
    best_p = best_j = None
    with torch.no_grad():
        for cand in inits:
            jj = cost_of(states, cand)
            jj = torch.where(torch.isfinite(jj), jj, torch.full_like(jj, math.inf))
            if best_j is None:
                best_p, best_j = cand.clone(), jj
            else:
                better = jj < best_j
                best_p = torch.where(better[:, None], cand, best_p)
                best_j = torch.where(better, jj, best_j)
        sig = std * scale.expand(b, n)
        for r in range(rounds):
            noise = torch.randn(b, samples, n, dtype=states.dtype)
            cand = best_p[:, None] + sig[:, None] * noise
            if r == 0:
                uni = (torch.rand(b, samples // 2, n, dtype=states.dtype) * 2 - 1) * 3.0 * scale
                cand = torch.cat([cand[:, : samples - samples // 2], uni], 1)
            cand = torch.maximum(torch.minimum(cand, 3.0 * scale), -3.0 * scale)
            qq = states[:, None].expand(-1, samples, -1).reshape(-1, n)
            jj = cost_of(qq, cand.reshape(-1, n))
            jj = torch.where(torch.isfinite(jj), jj, torch.full_like(jj, math.inf))
            jj = jj.reshape(b, samples)
            top = jj.topk(max(2, samples // 8), dim=1, largest=False)
            elite = torch.gather(cand, 1, top.indices[..., None].expand(-1, -1, n))
            better = top.values[:, 0] < best_j
            best_p = torch.where(better[:, None], elite[:, 0], best_p)
            best_j = torch.where(better, top.values[:, 0], best_j)
            sig = (elite.std(1) * 0.5).clamp_min(1e-3 * scale)
    return best_p, best_j


class CostSearch:
    """The table of costates chosen by predicted cost over a pool of train states.

    Each :meth:`run` searches the next ``states_per_search`` pool states (cyclically) with
    :func:`shooting`, starting from ``P_φ(q0)`` and the stored costate.

    :param pool: train states ``[P, n]``.
    :param states_per_search: pool states per :meth:`run`.
    """

    def __init__(self, pool: torch.Tensor, states_per_search: int = 32) -> None:
        self.pool = pool
        self.states_per_search = int(states_per_search)
        self.costates = torch.zeros_like(pool)
        self.valid = torch.zeros(pool.shape[0], dtype=torch.bool)
        self._cursor = 0

    def run(self, adjoint: torch.nn.Module, cost_of, scale: torch.Tensor) -> None:
        size = self.pool.shape[0]
        idx = torch.arange(self._cursor, self._cursor + self.states_per_search) % size
        self._cursor = int((self._cursor + self.states_per_search) % size)
        states = self.pool[idx]
        with torch.no_grad():
            inits = [adjoint(states)]
            if bool(self.valid[idx].any()):
                inits.append(torch.where(self.valid[idx, None], self.costates[idx], inits[0]))
        best_p, best_j = shooting(cost_of, states, inits, scale)
        self.costates[idx] = best_p
        self.valid[idx] = torch.isfinite(best_j)

    def batch(self, size: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``size`` (state, searched costate) pairs drawn from the valid table rows."""
        valid = torch.nonzero(self.valid)
        if valid.numel() == 0:
            return None
        pick = valid[torch.randint(0, valid.shape[0], (int(size),)), 0]
        return self.pool[pick], self.costates[pick]
