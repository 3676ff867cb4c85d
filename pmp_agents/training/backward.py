"""Phase 2, ``Backward(T)``: the Hamiltonian VAE (paper §4; SPEC §3).

With phase 1 frozen, ``x = (q0, P_φ(q0))`` and ``y = (q_T, p_T)`` come from the phase-1
flow of the train pool (detached); ``z ~ E(y)``, ``ŷ = D(z)``, ``x̂`` = the flow of
``h_λ`` from ``ŷ`` backwards over ``[0, T]``; the loss is
``‖x − x̂‖² + ‖y − ŷ‖² + β2·KL(E(y) ‖ N(0, I))``. It trains on the model's own flows and
evaluates no ``f``. Nothing ties ``h_λ`` to the true ``h`` between the two ends; ours keeps
``h_λ = h_θ`` (``train_decoder_hamiltonian=False``) and trains ``E``, ``D`` only.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import torch

from pmp_agents.config import NeuralPMPConfig
from pmp_agents.flows import hamiltonian_flow
from pmp_agents.training.losses import regression_loss

__all__ = ["BackwardTrainer"]


@contextlib.contextmanager
def _frozen(module: torch.nn.Module, enabled: bool) -> Iterator[None]:
    """Build graphs without ``module``'s parameters (where it is not trained, autograd then
    skips their gradients; the gradients of everything else are unchanged)."""
    params = [prm for prm in module.parameters() if prm.requires_grad] if enabled else []
    for prm in params:
        prm.requires_grad_(False)
    try:
        yield
    finally:
        for prm in params:
            prm.requires_grad_(True)


class BackwardTrainer:
    """Phase-2 training of a :class:`~pmp_agents.policies.HamiltonianPolicy`.

    :param cfg: the configuration.
    :param policy: the nets (phase 1 done).
    :param pool: train states ``[P, n]``.
    :param grid: the control times ``[N+1]``.
    :param record: ``record(key, value)`` for the ``train/`` scalars.
    :param check_finite: ``check_finite(name, tensor)`` raises on nan/inf.
    :param first: True if no phase-2 iteration has run yet (``h_λ`` starts as ``h_θ``).
    """

    def __init__(
        self,
        cfg: NeuralPMPConfig,
        policy,
        pool: torch.Tensor,
        grid: torch.Tensor,
        record: Callable[[str, float], None],
        check_finite: Callable[[str, torch.Tensor], None],
        first: bool,
    ) -> None:
        self.cfg, self.policy, self.pool, self.grid = cfg, policy, pool, grid
        self.record, self.check_finite = record, check_finite
        self.flow_kwargs = {
            "substeps": cfg.substeps, "solver": cfg.solver, "method": cfg.solver_method,
        }  # fmt: skip
        if first or not cfg.train_decoder_hamiltonian:
            policy.decoder_hamiltonian.load_state_dict(policy.hamiltonian.state_dict())
        with torch.no_grad():
            p0 = policy.adjoint(pool)
            fl = hamiltonian_flow(
                policy.hamiltonian, pool, p0, grid, create_graph=False, **self.flow_kwargs
            )
        self.x = torch.cat([pool, p0], 1)
        self.y = torch.cat([fl.q[:, -1], fl.p[:, -1]], 1)

    def iteration(self) -> None:
        cfg, pol = self.cfg, self.policy
        n = pol.state_dim
        idx = torch.randint(0, self.pool.shape[0], (cfg.batch_size,))
        x, y = self.x[idx], self.y[idx]
        h = pol.hamiltonian
        scale = torch.cat([h.q_scale, h.p_scale]) if cfg.normalize else torch.ones(2 * n).to(x)
        mu, logvar = pol.encoder(y[:, :n], y[:, n:])
        z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
        q_hat_t, p_hat_t = pol.decoder(z)
        with _frozen(pol.decoder_hamiltonian, not cfg.train_decoder_hamiltonian):
            back = hamiltonian_flow(
                pol.decoder_hamiltonian, q_hat_t, p_hat_t, self.grid.flip(0), create_graph=True,
                **self.flow_kwargs,
            )  # fmt: skip
        x_hat = torch.cat([back.q[:, -1], back.p[:, -1]], 1)
        y_hat = torch.cat([q_hat_t, p_hat_t], 1)
        kind = cfg.loss_type
        terms = {
            "recon_start": regression_loss(x_hat / scale, x / scale, kind),
            "recon_end": regression_loss(y_hat / scale, y / scale, kind),
            "kl": (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1)).mean(),
        }
        loss = terms["recon_start"] + terms["recon_end"] + cfg.beta2 * terms["kl"]
        self.check_finite("the phase-2 (VAE) loss", loss)
        pol.optimizer_backward.zero_grad()
        loss.backward()
        pol.optimizer_backward.step()
        for name, value in terms.items():
            key = "train/kl" if name == "kl" else f"train/loss_{name}"
            self.record(key, float(value.detach()))
