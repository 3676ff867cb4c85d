"""Phase-1 data and the fit of ``h_θ``: tuples queried from the true system (counted), and
the Hamiltonian-matching and dynamics-fit losses on them.

A replay tuple at a learned-flow node ``(q, p)`` is ``(q, p, û, f(q, û), l(q, û))`` with
``h = p·f + l`` as the value target. ``û`` is the structured net's own minimiser (ours) or,
for the paper's MLP ``h_θ``, the exact ``clip(−½ R⁻¹ f_uᵀ p)`` with ``f_u`` from counted
forward differences of ``f`` in ``u`` (``m + 1`` evaluations; exact for a control-affine
``f``), whose labels also train the input matrix ``B̂(q)`` the MLP acts with. Local tuples
``(q, u, f(q, u), l(q, u))`` at random controls around the train states fit the structured
net's ``B(q)`` where the flows' own controls leave it unidentified. At access level
``"jacobians"`` the tuples also carry ``∂H/∂q = f_qᵀ p + l_q`` for gradient matching.
"""

from __future__ import annotations

import math

import torch

from pmp_agents.config import NeuralPMPConfig
from pmp_agents.envs.access import SystemAccess
from pmp_agents.training.losses import regression_loss
from pmp_agents.training.replay import ReplayMemory

__all__ = ["TupleData", "local_capacity"]

_REPLAY_BOUND = 3.0  # bounded replay: states within this many q scales ...
_COSTATE_BOUND = 6.0  # ... and costates within this many p scales (ours)
_PLAN_BOUND = 30.0  # plan nodes are queried out to this many q scales
#: the local memory's ``anchor`` column: 1 at the box centre (its spread scales the fit),
#: 0 at a random control, -1 at a planned node
_PLAN_ROW = -1.0


#: batch and learning rate of :meth:`TupleData.final_fit`
_FINAL_BATCH = 512
_FINAL_LR = 1e-3
_FLOOR = 1e-3  # a spread below this fraction of a row's largest counts as "does not move"


def _floor(x: torch.Tensor) -> torch.Tensor:
    return x.clamp_min(_FLOOR * float(x.max()) + 1e-12)


def _drift_spread(centre: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
    """Per-column spread of ``f`` at the box centre ``centre [R, n]``; where a column is
    below ``_FLOOR`` of the largest (it does not move there), its spread over ``local [S, n]``."""
    if centre.shape[0] < 2:
        return _spread(centre)
    raw = centre.std(0)
    still = raw < _FLOOR * float(raw.max())
    return torch.where(still, _spread(local), _floor(raw))


def _spread(x: torch.Tensor) -> torch.Tensor:
    """Per-column std of ``x [R, k]`` (ones while fewer than 2 rows: no NaN scale)."""
    if x.shape[0] < 2:
        return torch.ones(x.shape[1:], dtype=x.dtype)
    return _floor(x.std(0))


def local_capacity(cfg: NeuralPMPConfig, num_steps: int) -> int:
    """Rows of the local memory: ``buffer_size / 4``, or more where one round of plan
    queries (``plan_queries · N`` nodes) and the local samples of one search interval
    (``2 · local_samples · search_interval``) do not fit in it.

    Before v0.8 it was ``buffer_size / 4`` alone: at ``N = 200`` (``MountainCarLong-cont``)
    each round of plan queries (6,400 nodes) replaced the whole memory (5,000 rows), local
    samples included, and the fit forgot every state but the last plan's.
    """
    plan = cfg.plan_queries * num_steps
    local = 2 * cfg.local_samples * cfg.search_interval
    return max(cfg.buffer_size // 4, plan + local, 1)


class TupleData:
    """The replay and local memories of phase 1 and the losses of ``h_θ`` on them.

    :param cfg: the model's configuration.
    :param policy: the :class:`~pmp_agents.policies.HamiltonianPolicy`.
    :param access: the counted view of the true system.
    """

    def __init__(self, cfg: NeuralPMPConfig, policy, access: SystemAccess) -> None:
        self.cfg, self.policy, self.access = cfg, policy, access
        self.memory = ReplayMemory(cfg.buffer_size)
        self.local = ReplayMemory(local_capacity(cfg, access.num_steps))
        self.structured = hasattr(policy.hamiltonian, "parts")

    # ------------------------------------------------------------------ queries
    def _bounded(self, q: torch.Tensor, p: torch.Tensor | None = None) -> torch.Tensor:
        ok = torch.isfinite(q).all(-1)
        if p is not None:
            ok &= torch.isfinite(p).all(-1)
        if self.cfg.normalize:
            h = self.policy.hamiltonian
            ok &= (((q - h.q_shift) / h.q_scale).abs() < _REPLAY_BOUND).all(-1)
            if p is not None:
                ok &= ((p / h.p_scale).abs() < _COSTATE_BOUND).all(-1)
        return ok

    def push_flows(self, q: torch.Tensor, p: torch.Tensor) -> int:
        """Query the tuples of flow nodes ``q, p [B, K, n]`` (``nodes_per_flow`` random valid
        nodes per flow, or all); return the number stored."""
        q, p = q.detach(), p.detach()
        ok = self._bounded(q, p)
        k = self.cfg.nodes_per_flow
        if k and k < q.shape[1]:
            score = torch.rand(ok.shape, dtype=q.dtype).masked_fill(~ok, 2.0)
            pick = score.topk(k, dim=1, largest=False).indices
            keep = torch.zeros_like(ok).scatter_(1, pick, True) & ok
        else:
            keep = ok
        q, p = q[keep], p[keep]
        if q.shape[0] == 0:
            return 0
        cols: dict[str, torch.Tensor] = {"q": q, "p": p}
        if self.structured:
            with torch.no_grad():
                u = self.policy.control(q, p, self.policy.hamiltonian)
        else:
            _, f_u = self.access.control_jacobian_fd(q)
            b = torch.einsum("bnm,bn->bm", f_u, p)
            u = -0.5 * b / self.policy.control_weights
            lo, hi = self.access.control_bounds(q)
            u = torch.maximum(torch.minimum(u, hi), lo)
            cols["fu"] = f_u.reshape(q.shape[0], -1)
        f = self.access.dynamics(q, u)
        with torch.enable_grad():
            qq = q.clone().requires_grad_(self.cfg.gradient_matching > 0)
            l_val = self.access.running_cost(qq, u)
            if self.cfg.gradient_matching > 0:  # l may not depend on q (CartPole: ½u²)
                l_q = (
                    torch.autograd.grad(l_val.sum(), qq)[0]
                    if l_val.requires_grad
                    else torch.zeros_like(q)
                )
        cols.update(u=u, f=f, l=l_val.detach(), h=(p * f).sum(-1) + l_val.detach())
        if self.cfg.gradient_matching > 0:
            _, f_q, _ = self.access.jacobians(q, u)
            cols["hq"] = torch.einsum("bnk,bn->bk", f_q, p) + l_q
        return self.memory.push(**cols)

    def push_local(self, q: torch.Tensor, keep: bool = False) -> int:
        """Query ``f`` at states ``q [B, n]`` with a uniform random control within the
        policy's ``control_span`` of the box point of least control cost, and at that point
        (2 evaluations per state); return the number of tuples stored. ``keep`` as in
        :meth:`push_plan` (``refine_dp``'s box)."""
        q = q.detach()
        q = q[self._bounded(q)]
        if q.shape[0] == 0:
            return 0
        lo, hi = self.access.control_bounds(q)
        m = self.access.control_dim
        centre = torch.zeros_like(lo).clamp(lo, hi).expand(q.shape[0], m)
        span = self.policy.control_span.to(q.dtype)
        u_rand = centre + span * (2.0 * torch.rand(q.shape[0], m, dtype=q.dtype) - 1.0)
        u_rand = torch.maximum(torch.minimum(u_rand, hi), lo)
        qq, uu = torch.cat([q, q]), torch.cat([u_rand, centre])
        anchor = torch.cat([torch.zeros(q.shape[0]), torch.ones(q.shape[0])]).to(q.dtype)
        f = self.access.dynamics(qq, uu)
        l_val = self.access.running_cost(qq, uu).detach()
        self._grow(keep, qq.shape[0])
        return self.local.push(q=qq, u=uu, f=f, l=l_val, anchor=anchor)

    def push_plan(self, q: torch.Tensor, u: torch.Tensor, keep: bool = False) -> int:
        """Query ``f`` at planned nodes ``q [B, K, n]`` with their planned controls
        ``u [B, K, m]`` into the local memory (1 evaluation per node); nodes that are
        non-finite or beyond ``_PLAN_BOUND`` q scales are skipped. With ``keep`` the memory
        grows by the rows stored, so that none of its rows is dropped (the refine rounds:
        their nodes are where the acting went, and a FIFO that forgets them lets the next
        plan return there). Return the number stored."""
        q, u = q.detach().reshape(-1, q.shape[-1]), u.detach().reshape(-1, u.shape[-1])
        h = self.policy.hamiltonian
        ok = torch.isfinite(q).all(-1) & torch.isfinite(u).all(-1)
        ok &= (((q - h.q_shift) / h.q_scale).abs() < _PLAN_BOUND).all(-1)
        q, u = q[ok], u[ok].to(q.dtype)
        if q.shape[0] == 0:
            return 0
        f = self.access.dynamics(q, u)
        l_val = self.access.running_cost(q, u).detach()
        anchor = torch.full((q.shape[0],), _PLAN_ROW, dtype=q.dtype)
        self._grow(keep, q.shape[0])
        return self.local.push(q=q, u=u, f=f, l=l_val, anchor=anchor)

    def _grow(self, keep: bool, rows: int) -> None:
        """With ``keep``, grow the local memory so that pushing ``rows`` drops none."""
        if keep:
            self.local.capacity = max(self.local.capacity, len(self.local) + rows)

    # ------------------------------------------------------------------ losses
    def _scales(self) -> dict[str, torch.Tensor]:
        if not self.cfg.normalize:
            one = torch.ones((), dtype=torch.float64)
            return {"h": one, "f": one, "hq": one, "l": one, "fu": one}
        mem = self.memory
        out = {
            "h": _spread(mem.column("h"))[0].clamp_min(1e-8),
            "f": _spread(mem.column("f")),
            "l": _spread(mem.column("l"))[0].clamp_min(1e-8),
        }
        if self.cfg.gradient_matching > 0:
            out["hq"] = _spread(mem.column("hq"))
        return out

    def _tuple_fit(self, net, b: dict[str, torch.Tensor], s_f, s_l) -> torch.Tensor:
        """``a + B u = f`` (and ``l₀ + R u² = l`` where ``l₀`` is learned, not declared)."""
        a, b_mat, l0 = net.parts(b["q"])
        f_hat = a + torch.einsum("bnm,bm->bn", b_mat, b["u"])
        kind = self.cfg.loss_type
        loss = regression_loss(f_hat / s_f, b["f"] / s_f, kind)
        if getattr(net, "declared_cost", False):
            return loss
        l_hat = l0 + (net.control_weights * b["u"] * b["u"]).sum(-1)
        return loss + regression_loss(l_hat / s_l, b["l"][:, 0] / s_l, kind)

    def final_fit(self, net, steps: int, batch_size: int = _FINAL_BATCH) -> float:
        """Fit the dynamics heads of the structured ``net`` to convergence on the local memory
        (the random and centre controls at train states and the plan nodes: where the
        controlled system goes): ``steps`` Adam steps from ``_FINAL_LR``, cosine-decayed to
        0, with a fresh optimiser, on :meth:`_tuple_fit`, each component of ``f`` normalised
        by its spread over those rows. Uses no new evaluation of ``f``.

        Why: in phase 1 the fit takes ``gradient_steps`` steps per iteration while the data
        moves; on ``CartPoleSwingUp-cont`` its pole-acceleration error on its own tuples
        stayed at median 1.4 (about 13 % of that row's RMS), and 10,000 more steps on the
        same memories took it to 0.03 (``docs/neural_pmp_generality.md``, session 20).
        Session 21 measured the pool and the rate on runs' own memories (same section):
        the replay's flow nodes spread far wider than the controlled paths, and a constant
        rate ends on a noisy iterate; on ``CartPole-cont`` (seed 0, 200 test states) the
        pooled constant-rate fit gave +59.7 %, the local cosine one +0.017 % (+0.667 %
        without a final fit).

        :return: the last batch's loss.
        """
        mem = self.local
        if len(mem) == 0 or steps <= 0:
            return float("nan")
        pool = {c: mem.column(c) for c in ("q", "u", "f", "l")}
        s_f = _spread(pool["f"])
        s_l = _spread(pool["l"])[0].clamp_min(1e-8)
        rows, steps = pool["q"].shape[0], int(steps)
        opt = torch.optim.Adam(net.parameters(), lr=_FINAL_LR)
        decay = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda k: 0.5 * (1.0 + math.cos(math.pi * min(k, steps) / steps))
        )
        loss = torch.full((), float("nan"))
        for _ in range(steps):
            idx = torch.randint(0, rows, (min(batch_size, rows),))
            loss = self._tuple_fit(net, {c: v[idx] for c, v in pool.items()}, s_f, s_l)
            opt.zero_grad()
            loss.backward()
            opt.step()
            decay.step()
        return float(loss.detach())

    def local_fit(self, net) -> torch.Tensor:
        """Tuple fit on the local memory, each component of ``f`` normalised by its spread.

        The spread of component ``i`` is taken at the box centre (the drift's spread), as
        before. Where the drift does not move there (below ``_floor``'s 1e-3 of the largest:
        the quadrotor's ``φ̈ = 0`` at hover thrust, the double integrator's ``v̇ = u``), it
        is the component's spread over all local samples (random controls included) instead.
        Before, that floor gave such a component a weight about 1e4–1e6 times the others',
        and the quadrotor's drift of ``ẍ``, ``z̈`` was barely fitted (session 10 of
        ``docs/neural_pmp_generality.md``). Planned nodes never set a scale.
        """
        mem = self.local
        anchor = mem.column("anchor")[:, 0]
        s_f = _drift_spread(mem.column("f")[anchor > 0.5], mem.column("f")[anchor > -0.5])
        s_l = _spread(mem.column("l"))[0].clamp_min(1e-8)
        return self._tuple_fit(net, mem.sample(self.cfg.hamiltonian_batch_size), s_f, s_l)

    def hamiltonian_loss(self, net) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The weighted loss of ``net`` on a replay batch, and its terms (for logging)."""
        cfg, kind = self.cfg, self.cfg.loss_type
        terms: dict[str, torch.Tensor] = {}
        total = torch.zeros((), dtype=torch.float64)
        if len(self.memory) > 0:
            b = self.memory.sample(cfg.hamiltonian_batch_size)
            s = self._scales()
            h_pred = net(b["q"], b["p"])
            h_true = b["h"][:, 0]
            terms["hamiltonian_residual"] = (h_pred - h_true).abs().mean().detach()
            if cfg.beta1 > 0:
                if cfg.normalize:  # weigh every decade of costates alike
                    w = 1.0 / ((b["p"] / net.p_scale).norm(dim=-1) + 0.01)
                else:
                    w = torch.ones_like(h_pred)
                value = regression_loss(w * h_pred / s["h"], w * h_true / s["h"], kind)
                terms["hamiltonian"] = value
                total = total + cfg.beta1 * value
            if cfg.gradient_matching > 0:
                h_q, h_p = net.gradients(b["q"], b["p"])
                grad = regression_loss(h_p / s["f"], b["f"] / s["f"], kind) + regression_loss(
                    h_q / s["hq"], b["hq"] / s["hq"], kind
                )
                terms["gradient_matching"] = grad
                total = total + cfg.gradient_matching * grad
            if self.structured and cfg.dynamics_fit > 0:
                fit = self._tuple_fit(net, b, s["f"], s["l"])
                terms["dynamics_fit"] = fit
                total = total + cfg.dynamics_fit * fit
            gain = self.policy.input_gain
            if gain is not None and net is self.policy.hamiltonian:
                scale = gain.output_scale.repeat_interleave(self.access.control_dim)
                gain_loss = regression_loss(
                    gain(b["q"]).reshape(b["q"].shape[0], -1) / scale, b["fu"] / scale, kind
                )
                terms["input_gain"] = gain_loss
                total = total + gain_loss
        if self.structured and cfg.local_dynamics_fit > 0 and len(self.local) > 0:
            local = self.local_fit(net)
            terms["local_dynamics_fit"] = local
            total = total + cfg.local_dynamics_fit * local
        return total, terms
