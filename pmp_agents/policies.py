"""``HamiltonianPolicy``: every network of NeuralPMP in one SB3 ``BasePolicy``.

Holding all nets in one module lets SB3's save hooks (``state_dict``) see them. Acting
(control modes, the recurrent ``(k, q̂, p̂)`` state) is implemented by
:meth:`HamiltonianPolicy.control_step`, which :meth:`pmp_agents.neural_pmp.NeuralPMP.predict`
calls; the policy's own stateless ``_predict`` acts with adjoint feedback.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy

from pmp_agents.flows import hamiltonian_flow
from pmp_agents.nets import (
    AdjointNet,
    ControlAffineHamiltonianNet,
    HamiltonianDecoder,
    HamiltonianEncoder,
    HamiltonianNet,
)

__all__ = ["HamiltonianPolicy", "PAPER_ARCHITECTURES", "default_architecture"]

#: the paper's appendix A tables, keyed by problem class name
PAPER_ARCHITECTURES: dict[str, dict[str, Any]] = {
    "PendulumProblem": {
        "hamiltonian_hidden": (8, 16, 32),
        "adjoint_hidden": (8, 16, 32),
        "latent_dim": 2,
        "decoder_hidden": (8, 32),
        "encoder_shared": (32,),
        "encoder_mean_hidden": (8,),
        "encoder_logvar_hidden": (8,),
    },
    "MountainCarProblem": {
        "hamiltonian_hidden": (8, 16, 32),
        "adjoint_hidden": (8, 16, 32),
        "latent_dim": 2,
        "decoder_hidden": (8, 32),
        "encoder_shared": (32,),
        "encoder_mean_hidden": (8,),
        "encoder_logvar_hidden": (8,),
    },
    "CartPoleProblem": {
        "hamiltonian_hidden": (16, 32, 64, 8),
        "adjoint_hidden": (16, 32, 32),
        "latent_dim": 4,
        "decoder_hidden": (16, 64),
        "encoder_shared": (64,),
        "encoder_mean_hidden": (16,),
        "encoder_logvar_hidden": (16,),
    },
}

_ARCH_KEYS = (
    "hamiltonian_hidden",
    "adjoint_hidden",
    "latent_dim",
    "decoder_hidden",
    "encoder_shared",
    "encoder_mean_hidden",
    "encoder_logvar_hidden",
    "activation",
    "hamiltonian_structure",
    "hamiltonian_linear_skip",
)

#: valid ``hamiltonian_structure`` values
HAMILTONIAN_STRUCTURES = ("mlp", "control_affine")


def default_architecture(problem: Any) -> dict[str, Any]:
    """The paper's sizes for its three problems; Pendulum's for any other problem
    (CartPole's when ``state_dim ≥ 4``)."""
    name = type(problem).__name__
    if name in PAPER_ARCHITECTURES:
        arch = PAPER_ARCHITECTURES[name]
    elif problem.state_dim >= 4:
        arch = PAPER_ARCHITECTURES["CartPoleProblem"]
    else:
        arch = PAPER_ARCHITECTURES["PendulumProblem"]
    return {**arch, "activation": "tanh", "hamiltonian_structure": "mlp"}


class HamiltonianPolicy(BasePolicy):
    """All NeuralPMP networks (SB3 ``BasePolicy``).

    Members: ``hamiltonian`` (``h_θ``, phase 1), ``adjoint`` (``P_φ(q0)``),
    ``time_adjoint`` (``P(q, t)``, used by the ``time_adjoint_feedback`` modes),
    ``encoder``/``decoder``/``decoder_hamiltonian`` (phase 2: ``E``, ``D``, ``h_λ``).

    :param observation_space: the env's observation space (``[n]`` or ``[n + 1]``).
    :param action_space: the env's action box ``[m]``.
    :param lr_schedule: SB3 schedule (unused; optimizers are built by the algorithm).
    :param state_dim: ``n``.
    :param hamiltonian_hidden: hidden widths of ``h_θ`` and ``h_λ``.
    :param adjoint_hidden: hidden widths of ``P_φ`` and ``P(q, t)``.
    :param latent_dim: phase-2 latent size ``d``.
    :param decoder_hidden: hidden widths of ``D``.
    :param encoder_shared: shared hidden widths of ``E``.
    :param encoder_mean_hidden: hidden widths of the mean head.
    :param encoder_logvar_hidden: hidden widths of the log-variance head.
    :param activation: activation of every net (smooth: ``"tanh"`` default).
    :param hamiltonian_linear_skip: give the control-affine ``h_θ``/``h_λ`` a linear skip
        path of ``q`` (see :class:`~pmp_agents.nets.ControlAffineHamiltonianNet`).
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Any = None,
        state_dim: int | None = None,
        hamiltonian_hidden: Sequence[int] = (8, 16, 32),
        adjoint_hidden: Sequence[int] = (8, 16, 32),
        latent_dim: int = 2,
        decoder_hidden: Sequence[int] = (8, 32),
        encoder_shared: Sequence[int] = (32,),
        encoder_mean_hidden: Sequence[int] = (8,),
        encoder_logvar_hidden: Sequence[int] = (8,),
        activation: str = "tanh",
        hamiltonian_structure: str = "mlp",
        hamiltonian_linear_skip: bool = False,
        control_weights: Sequence[float] | None = None,
        **unused: Any,
    ) -> None:
        super().__init__(observation_space, action_space)
        if unused:
            raise TypeError(
                f"unknown policy_kwargs {sorted(unused)}; valid keys: {', '.join(_ARCH_KEYS)}."
            )
        n = int(state_dim if state_dim is not None else observation_space.shape[0])
        self.state_dim = n
        if hamiltonian_structure not in HAMILTONIAN_STRUCTURES:
            raise ValueError(
                f"unknown hamiltonian_structure {hamiltonian_structure!r}; valid: "
                f"{', '.join(HAMILTONIAN_STRUCTURES)}."
            )
        if hamiltonian_structure == "control_affine" and control_weights is None:
            raise ValueError(
                "hamiltonian_structure='control_affine' needs the problem's control_weights "
                "(a control-affine problem with quadratic control cost); use 'mlp' otherwise."
            )

        def make_h():
            if hamiltonian_structure == "mlp":
                return HamiltonianNet(n, hamiltonian_hidden, activation)
            return ControlAffineHamiltonianNet(
                n,
                action_space.shape[0],
                hamiltonian_hidden,
                activation,
                control_weights,
                action_space.low.astype(float).tolist(),
                action_space.high.astype(float).tolist(),
                linear_skip=hamiltonian_linear_skip,
            )

        self.hamiltonian = make_h()
        self.adjoint = AdjointNet(n, adjoint_hidden, activation)
        self.time_adjoint = AdjointNet(n, adjoint_hidden, activation, time_input=True)
        self.encoder = HamiltonianEncoder(
            n, latent_dim, encoder_shared, encoder_mean_hidden, encoder_logvar_hidden, activation
        )
        self.decoder = HamiltonianDecoder(n, latent_dim, decoder_hidden, activation)
        self.decoder_hamiltonian = make_h()
        self.arch = {
            "hamiltonian_hidden": tuple(hamiltonian_hidden),
            "adjoint_hidden": tuple(adjoint_hidden),
            "latent_dim": int(latent_dim),
            "decoder_hidden": tuple(decoder_hidden),
            "encoder_shared": tuple(encoder_shared),
            "encoder_mean_hidden": tuple(encoder_mean_hidden),
            "encoder_logvar_hidden": tuple(encoder_logvar_hidden),
            "activation": activation,
            "hamiltonian_structure": hamiltonian_structure,
            "hamiltonian_linear_skip": bool(hamiltonian_linear_skip),
            "control_weights": None if control_weights is None else list(control_weights),
        }
        # set by the algorithm: the acting Hamiltonian ("phase1" -> h_θ, "phase2" -> h_λ)
        self.use_decoder_hamiltonian = False
        self.optimizer_hamiltonian: torch.optim.Optimizer | None = None
        self.optimizer_adjoint: torch.optim.Optimizer | None = None
        self.optimizer_backward: torch.optim.Optimizer | None = None

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(state_dim=self.state_dim, **self.arch)
        return data

    # ------------------------------------------------------------------ nets
    def set_scales(self, q_shift, q_scale, p_scale) -> None:
        """Set the fixed input/output normalisation of every net (``[n]`` tensors)."""
        for net in (
            self.hamiltonian,
            self.adjoint,
            self.time_adjoint,
            self.encoder,
            self.decoder,
            self.decoder_hamiltonian,
        ):
            net.set_scales(q_shift, q_scale, p_scale)

    @property
    def acting_hamiltonian(self) -> HamiltonianNet:
        """``h_λ`` after phase 2, else ``h_θ``."""
        return self.decoder_hamiltonian if self.use_decoder_hamiltonian else self.hamiltonian

    @property
    def dtype(self) -> torch.dtype:
        return self.hamiltonian.q_scale.dtype

    # ------------------------------------------------------------------ acting
    def initial_costate(
        self,
        q0: torch.Tensor,
        deterministic: bool = True,
        grid: torch.Tensor | None = None,
        solver: dict[str, Any] | None = None,
    ) -> torch.Tensor:
        """``p0 = P_φ(q0)``; with ``deterministic=False`` after phase 2, the VAE's sample.

        Stochastic acting (the paper's "exploration"): flow ``(q0, P_φ(q0))`` to
        ``y = (q_T, p_T)`` under the acting Hamiltonian, sample ``z ~ E(y)``, decode ``ŷ``,
        flow it back to ``(q̂0, p̂0)`` and start from ``(q0, p̂0)``.
        """
        with torch.no_grad():
            p0 = self.adjoint(q0)
            if deterministic or not self.use_decoder_hamiltonian or grid is None:
                return p0
            kw = dict(solver or {})
            h = self.acting_hamiltonian
            fwd = hamiltonian_flow(h, q0, p0, grid, create_graph=False, **kw)
            mu, logvar = self.encoder(fwd.q[:, -1], fwd.p[:, -1])
            z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
            q_t, p_t = self.decoder(z)
            back = hamiltonian_flow(h, q_t, p_t, grid.flip(0), create_graph=False, **kw)
            return back.p[:, -1]

    def control_step(
        self,
        problem: Any,
        q_obs: torch.Tensor,
        k: torch.Tensor,
        q_hat: torch.Tensor,
        p_hat: torch.Tensor,
        start: torch.Tensor,
        mode: str,
        deterministic: bool = True,
        solver: dict[str, Any] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One control interval for a batch.

        :param problem: the control problem (grid, ``u*``).
        :param q_obs: observed states ``[B, n]``.
        :param k: control indices ``[B]`` (long), ``0 ≤ k < N``.
        :param q_hat: carried flow states ``[B, n]`` (ignored where ``start``).
        :param p_hat: carried costates ``[B, n]`` (ignored where ``start``).
        :param start: ``[B]`` bool, episode starts (``p̂ ← P_φ(q)``).
        :param mode: a control mode name (see ``NeuralPMP.CONTROL_MODES``).
        :return: ``(u [B, m], q̂_{k+1} [B, n], p̂_{k+1} [B, n])``.
        """
        midpoint = mode.endswith("_midpoint")
        source = mode[: -len("_midpoint")] if midpoint else mode
        grid = torch.as_tensor(problem.time_grid, dtype=q_obs.dtype)
        horizon = float(problem.horizon)
        with torch.no_grad():
            if bool(start.any()):
                p0 = self.initial_costate(q_obs, deterministic, grid, solver)
                p_hat = torch.where(start[:, None], p0, p_hat)
                q_hat = torch.where(start[:, None], q_obs, q_hat)
            if source == "open_loop":
                q_a, p_a = q_hat, p_hat
            elif source == "costate_feedback":
                q_a, p_a = q_obs, p_hat
            elif source == "adjoint_feedback":
                q_a, p_a = q_obs, torch.where(start[:, None], p_hat, self.adjoint(q_obs))
            elif source == "time_adjoint_feedback":
                t_frac = grid[k] / horizon
                p_t = self.time_adjoint(q_obs, t_frac)
                q_a, p_a = q_obs, torch.where(start[:, None] & (k == 0)[:, None], p_hat, p_t)
            else:  # pragma: no cover - validated by the algorithm
                raise ValueError(f"unknown control mode {mode!r}")
            h = self.acting_hamiltonian
            kw = dict(solver or {})
            # intervals may differ per row only through k; group rows by k
            u = torch.empty(q_obs.shape[0], problem.control_dim, dtype=q_obs.dtype)
            q_next = torch.empty_like(q_a)
            p_next = torch.empty_like(p_a)
            for kk in torch.unique(k).tolist():
                rows = k == kk
                t0, t1 = float(grid[kk]), float(grid[kk + 1])
                times = torch.tensor([t0, 0.5 * (t0 + t1), t1], dtype=q_obs.dtype)
                fl = hamiltonian_flow(h, q_a[rows], p_a[rows], times, create_graph=False, **kw)
                if midpoint:
                    u[rows] = problem.optimal_control(fl.q[:, 1], fl.p[:, 1]).to(q_obs.dtype)
                else:
                    u[rows] = problem.optimal_control(q_a[rows], p_a[rows]).to(q_obs.dtype)
                q_next[rows] = fl.q[:, 2]
                p_next[rows] = fl.p[:, 2]
        return problem.clip_control(u), q_next, p_next

    def _predict(self, observation: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        raise NotImplementedError(
            "HamiltonianPolicy acts through NeuralPMP.predict (it needs the control problem "
            "and the recurrent (k, q̂, p̂) state); call model.predict(obs, state, episode_start)."
        )
