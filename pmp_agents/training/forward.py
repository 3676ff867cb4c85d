"""Phase 1, ``Forward(T)``: learn ``h_θ`` and ``P_φ`` (paper §4; SPEC §3).

One :meth:`ForwardTrainer.iteration`:

1. (ours, every ``search_interval`` iterations after the warm-up) choose costates by cost:
   :class:`~pmp_agents.training.search.CostSearch` on the model's own flow;
2. data flows of the learned ``h_θ`` from train states (``P_φ(q0)``, with exploration noise,
   and the searched costates) and local samples around the train states; their tuples are
   queried from the true system through the counted access layer
   (:class:`~pmp_agents.training.tuples.TupleData`); with ``plan_queries``, at every cost
   search also the nodes of the acting plans from train states;
3. the ``P_φ`` step: the paper's α1 prior and α2 terminal condition through the flow of the
   frozen ``h_θ`` (or jointly, ``joint=True``), and ours' distillation of the searched table;
4. ``gradient_steps`` steps of ``h_θ`` on the replay (β1 value matching, dynamics fit, ...).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from pmp_agents.config import NeuralPMPConfig
from pmp_agents.envs.access import SystemAccess
from pmp_agents.flows import hamiltonian_flow
from pmp_agents.training.losses import regression_loss
from pmp_agents.training.search import CostSearch, predicted_cost
from pmp_agents.training.tuples import TupleData

__all__ = ["ForwardTrainer"]

_DISTILL_STEPS = 10
_LOCAL_SPREAD = 5.0


class ForwardTrainer:
    """Phase-1 training of a :class:`~pmp_agents.policies.HamiltonianPolicy`.

    :param cfg: the configuration.
    :param policy: the nets (with their optimizers).
    :param access: the counted view of the true system (the only one used).
    :param pool: the fixed train states ``[P, n]``.
    :param record: ``record(key, value)`` for the ``train/`` scalars.
    :param check_finite: ``check_finite(name, tensor)`` raises on nan/inf.
    :param planner: ``planner(q0 [B, n]) -> (q̂ [B, N, n], û [B, N, m])``, the acting
        plans of the current model, states and controls (needed when ``cfg.plan_queries >
        0``).
    """

    def __init__(
        self,
        cfg: NeuralPMPConfig,
        policy,
        access: SystemAccess,
        pool: torch.Tensor,
        record: Callable[[str, float], None],
        check_finite: Callable[[str, torch.Tensor], None],
        planner: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> None:
        if cfg.plan_queries > 0 and planner is None:
            raise ValueError("plan_queries > 0 needs a planner (the model's acting sweep).")
        self.cfg, self.policy, self.access, self.pool = cfg, policy, access, pool
        self.planner = planner
        self.record, self.check_finite = record, check_finite
        self.grid = torch.as_tensor(access.time_grid, dtype=torch.float64)
        self.data = TupleData(cfg, policy, access)
        self.search = CostSearch(pool, cfg.batch_size) if cfg.cost_search else None
        self.flow_kwargs = {
            "substeps": cfg.substeps, "solver": cfg.solver, "method": cfg.solver_method,
        }  # fmt: skip

    # ------------------------------------------------------------------ pieces
    def cost_of(self, net) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """``(q0, p0) -> Ĵ [B]``: the cost predicted along the flow of ``net``."""

        # the structured net's own control is what policy.control returns for it; passing
        # the bound method lets the flow take u from its vector-field pass
        if hasattr(net, "control"):
            control = net.control
        else:

            def control(q, p):
                return self.policy.control(q, p, net)

        def cost(q0: torch.Tensor, p0: torch.Tensor) -> torch.Tensor:
            j, _ = predicted_cost(
                net, control, self.access.running_cost, self.access.terminal_cost,
                q0, p0, self.grid, self.flow_kwargs,
            )  # fmt: skip
            return j

        return cost

    def _data_flows(self, q0, table, need_graph: bool, in_warmup: bool):
        """Exploration flows -> replay; returns the clean flow of ``P_φ(q0)`` (no graph)."""
        h, adj = self.policy.hamiltonian, self.policy.adjoint
        with torch.no_grad():
            parts_q, parts_p, noise = [q0, q0], [adj(q0), adj(q0)], [0.0, 1.0]
            if table is not None:
                parts_q += [table[0], table[0]]
                parts_p += [table[1], table[1]]
                noise += [0.0, 0.1]
            q_all, p_base = torch.cat(parts_q), torch.cat(parts_p)
            sigma = torch.cat(
                [torch.full_like(x, s * self.cfg.exploration_noise) for x, s in zip(parts_q, noise)]
            )
            p_all = p_base + sigma * h.p_scale * torch.randn_like(q_all)
            fl = hamiltonian_flow(
                h, q_all, p_all, self.grid, create_graph=False, **self.flow_kwargs
            )
        b0 = q0.shape[0]
        self.data.push_flows(fl.q[b0:], fl.p[b0:])
        if not need_graph or in_warmup:
            self.data.push_flows(fl.q[:b0], fl.p[:b0])
        return fl.q[:b0], fl.p[:b0]

    def _adjoint_step(self, q0, table, clean, need_graph: bool) -> None:
        cfg, pol = self.cfg, self.policy
        h, adj = pol.hamiltonian, pol.adjoint
        scale = h.p_scale
        kind = cfg.loss_type
        for prm in h.parameters():
            prm.requires_grad_(cfg.joint)
        try:
            if table is not None:
                for _ in range(_DISTILL_STEPS - 1):
                    d_loss = regression_loss(adj(table[0]) / scale, table[1] / scale, kind)
                    pol.optimizer_adjoint.zero_grad()
                    d_loss.backward()
                    pol.optimizer_adjoint.step()
            p0 = adj(q0)
            if need_graph or clean is None:
                fl = hamiltonian_flow(
                    h, q0, p0, self.grid, create_graph=need_graph, **self.flow_kwargs
                )
                q_nodes, p_nodes = fl.q, fl.p
            else:
                q_nodes, p_nodes = clean
            self.check_finite("the learned flow (q̂, p̂)", torch.cat([q_nodes, p_nodes], -1))
            grad_g = self.access.terminal_cost_grad
            terms = {
                "adjoint_prior": regression_loss(p0, grad_g(q0).detach(), kind),
                "terminal": regression_loss(p_nodes[:, -1], grad_g(q_nodes[:, -1]), kind),
            }
            loss = cfg.alpha1 * terms["adjoint_prior"] + cfg.alpha2 * terms["terminal"]
            if table is not None:
                terms["distill"] = regression_loss(adj(table[0]) / scale, table[1] / scale, kind)
                loss = loss + terms["distill"]
            if cfg.joint:
                h_loss, _ = self.data.hamiltonian_loss(h)
                loss = loss + h_loss
            self.check_finite("the phase-1 adjoint loss", loss)
            pol.optimizer_adjoint.zero_grad()
            if cfg.joint:
                pol.optimizer_hamiltonian.zero_grad()
            loss.backward()
            pol.optimizer_adjoint.step()
            if cfg.joint:
                pol.optimizer_hamiltonian.step()
        finally:
            for prm in h.parameters():
                prm.requires_grad_(True)
        for name, value in terms.items():
            self.record(f"train/loss_{name}", float(value.detach()))
        if cfg.exploration_noise == 0 or need_graph:
            self.data.push_flows(q_nodes, p_nodes)

    def _hamiltonian_steps(self) -> None:
        pol = self.policy
        terms: dict[str, torch.Tensor] = {}
        for _ in range(self.cfg.gradient_steps):
            loss, terms = self.data.hamiltonian_loss(pol.hamiltonian)
            if not loss.requires_grad:
                return
            self.check_finite("the Hamiltonian-matching loss (β1 term)", loss)
            pol.optimizer_hamiltonian.zero_grad()
            loss.backward()
            pol.optimizer_hamiltonian.step()
        for name, value in terms.items():
            key = name if name == "hamiltonian_residual" else f"loss_{name}"
            self.record(f"train/{key}", float(value.detach()))

    # ------------------------------------------------------------------ iteration
    def iteration(self, it: int) -> None:
        """One phase-1 iteration (``it`` counts from 0 over the model's life)."""
        cfg = self.cfg
        q0 = self.pool[torch.randint(0, self.pool.shape[0], (cfg.batch_size,))]
        in_warmup = it < cfg.warmup_iterations
        need_graph = cfg.alpha2 > 0 or cfg.joint
        if self._search_round(it):
            if self.search is not None:
                self.search.run(
                    self.policy.adjoint,
                    self.cost_of(self.policy.hamiltonian),
                    self.policy.hamiltonian.p_scale,
                )
            if cfg.plan_queries > 0:
                pick = torch.randint(0, self.pool.shape[0], (cfg.plan_queries,))
                q_plan, u_plan = self.planner(self.pool[pick])
                self.record("train/plan_nodes", float(self.data.push_plan(q_plan, u_plan)))
        table = self.search.batch(cfg.batch_size) if self.search is not None else None
        clean = None
        if cfg.exploration_noise > 0:
            clean = self._data_flows(q0, table, need_graph, in_warmup)
        if cfg.local_samples > 0 and self.data.structured:
            spread = self.pool.std(0)
            pick = self.pool[torch.randint(0, self.pool.shape[0], (cfg.local_samples,))]
            self.data.push_local(pick + _LOCAL_SPREAD * spread * torch.randn_like(pick))
        if not in_warmup:
            self._adjoint_step(q0, table, clean, need_graph)
        if not cfg.joint:
            self._hamiltonian_steps()

    def _search_round(self, it: int) -> bool:
        """Whether iteration ``it`` starts with a cost search (and the plan queries)."""
        cfg = self.cfg
        return (
            it >= cfg.warmup_iterations and (it - cfg.warmup_iterations) % cfg.search_interval == 0
        )

    def plan_cost(self) -> int:
        """Counted evaluations of one round of plan queries at most."""
        return self.cfg.plan_queries * self.access.num_steps

    def iteration_cost(self, it: int | None = None) -> int:
        """Counted evaluations of iteration ``it`` at most (None: an iteration after the
        warm-up that is not a search round)."""
        extra = self.plan_cost() if it is not None and self._search_round(it) else 0
        return self._flow_cost() + extra

    def _flow_cost(self) -> int:
        cfg, acc = self.cfg, self.access
        nodes = acc.num_steps + 1
        per_flow = min(cfg.nodes_per_flow, nodes) if cfg.nodes_per_flow else nodes
        per_tuple = 1 if self.data.structured else acc.control_dim + 2
        if cfg.gradient_matching > 0:
            per_tuple += acc.state_dim + acc.control_dim
        flows = cfg.batch_size * (4 if cfg.cost_search else 2) if cfg.exploration_noise > 0 else 0
        if cfg.exploration_noise == 0 or cfg.alpha2 > 0 or cfg.joint:
            flows += cfg.batch_size
        local = 2 * cfg.local_samples if self.data.structured else 0
        return flows * per_flow * per_tuple + local
