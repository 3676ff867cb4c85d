"""``HamiltonianPolicy``: every network of NeuralPMP in one SB3 ``BasePolicy``.

Holding all nets in one module lets SB3's save hooks (``state_dict``) see them. Acting
(the recurrent state, the acting rules) lives in :mod:`pmp_agents.controllers`; the policy
supplies the model's own minimising control :meth:`HamiltonianPolicy.control`.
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
    InputGainNet,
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
    "hamiltonian_declared_cost",
    "hamiltonian_angle_dims",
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
    ``input_gain`` (``B̂(q)``, only with the MLP ``h_θ``: the source of its ``u*``),
    ``encoder``/``decoder``/``decoder_hamiltonian`` (phase 2: ``E``, ``D``, ``h_λ``).

    :param observation_space: the env's observation space (``[n]`` or ``[n + 1]``).
    :param action_space: the env's action box ``[m]``.
    :param lr_schedule: SB3 schedule (unused; optimizers are built by the algorithm).
    :param state_dim: ``n``.
    :param hamiltonian_hidden: hidden widths of ``h_θ`` and ``h_λ``.
    :param adjoint_hidden: hidden widths of ``P_φ``.
    :param latent_dim: phase-2 latent size ``d``.
    :param decoder_hidden: hidden widths of ``D``.
    :param encoder_shared: shared hidden widths of ``E``.
    :param encoder_mean_hidden: hidden widths of the mean head.
    :param encoder_logvar_hidden: hidden widths of the log-variance head.
    :param activation: activation of every net (smooth: ``"tanh"`` default).
    :param hamiltonian_structure: ``"mlp"`` or ``"control_affine"``.
    :param hamiltonian_linear_skip: give the control-affine ``h_θ``/``h_λ`` a linear skip
        path of ``q`` (see :class:`~pmp_agents.nets.ControlAffineHamiltonianNet`).
    :param hamiltonian_declared_cost: the control-affine ``h_θ``/``h_λ`` take ``l₀(q)``
        from the declared running cost (:meth:`attach_running_cost`) instead of learning it.
    :param hamiltonian_angle_dims: state indices the control-affine ``h_θ``/``h_λ`` see
        as angles (``sin``, ``cos``; see :class:`~pmp_agents.nets.ControlAffineHamiltonianNet`).
    :param control_weights: the problem's declared ``R`` (length ``m``, all > 0).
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
        hamiltonian_declared_cost: bool = False,
        hamiltonian_angle_dims: Sequence[int] = (),
        control_weights: Sequence[float] | None = None,
        **unused: Any,
    ) -> None:
        super().__init__(observation_space, action_space)
        if unused:
            raise TypeError(
                f"unknown policy_kwargs {sorted(unused)}; valid keys: {', '.join(_ARCH_KEYS)}."
            )
        n = int(state_dim if state_dim is not None else observation_space.shape[0])
        m = int(action_space.shape[0])
        self.state_dim = n
        if hamiltonian_structure not in HAMILTONIAN_STRUCTURES:
            raise ValueError(
                f"unknown hamiltonian_structure {hamiltonian_structure!r}; valid: "
                f"{', '.join(HAMILTONIAN_STRUCTURES)}."
            )
        if control_weights is None:
            raise ValueError(
                "HamiltonianPolicy needs the problem's control_weights R (a control-affine "
                "problem with quadratic control cost): its u* = clip(−½ R⁻¹ B̂ᵀp) comes from "
                "the learned model."
            )
        if hamiltonian_structure == "mlp" and len(hamiltonian_angle_dims) > 0:
            raise ValueError(
                f"hamiltonian_angle_dims={list(hamiltonian_angle_dims)} needs the control-affine "
                "h_θ (hamiltonian_structure='control_affine'); the plain MLP h_θ(q, p) sees q "
                "as it is. To fix, drop hamiltonian_angle_dims or use the control-affine h_θ."
            )
        low = action_space.low.astype(float).tolist()
        high = action_space.high.astype(float).tolist()

        def make_h():
            if hamiltonian_structure == "mlp":
                return HamiltonianNet(n, hamiltonian_hidden, activation)
            return ControlAffineHamiltonianNet(
                n, m, hamiltonian_hidden, activation, control_weights, low, high,
                linear_skip=hamiltonian_linear_skip,
                declared_cost=hamiltonian_declared_cost,
                angle_dims=hamiltonian_angle_dims,
            )  # fmt: skip

        self.hamiltonian = make_h()
        self.adjoint = AdjointNet(n, adjoint_hidden, activation)
        self.input_gain = (
            InputGainNet(n, m, (32, 32), activation) if hamiltonian_structure == "mlp" else None
        )
        self.encoder = HamiltonianEncoder(
            n, latent_dim, encoder_shared, encoder_mean_hidden, encoder_logvar_hidden, activation
        )
        self.decoder = HamiltonianDecoder(n, latent_dim, decoder_hidden, activation)
        self.decoder_hamiltonian = make_h()
        self.register_buffer("control_weights", torch.as_tensor(control_weights).double())
        self.register_buffer("control_low", torch.as_tensor(low).double())
        self.register_buffer("control_high", torch.as_tensor(high).double())
        # half-width of the controls that can matter (set from data by fit_scales)
        self.register_buffer(
            "control_span", 0.5 * (self.control_high - self.control_low).reshape(-1)
        )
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
            "hamiltonian_declared_cost": bool(hamiltonian_declared_cost),
            "hamiltonian_angle_dims": [int(i) for i in hamiltonian_angle_dims],
            "control_weights": list(control_weights),
        }
        # set by the algorithm: the acting Hamiltonian (False -> h_θ, True -> h_λ)
        self.use_decoder_hamiltonian = False
        self.optimizer_hamiltonian: torch.optim.Optimizer | None = None
        self.optimizer_adjoint: torch.optim.Optimizer | None = None
        self.optimizer_backward: torch.optim.Optimizer | None = None

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(state_dim=self.state_dim, **self.arch)
        return data

    # ------------------------------------------------------------------ nets
    def attach_running_cost(self, l0) -> None:
        """Give the control-affine Hamiltonians with ``declared_cost`` the declared
        ``l₀(q [B, n]) -> [B]`` (a callable; not saved, re-attached on load)."""
        for net in (self.hamiltonian, self.decoder_hamiltonian):
            if getattr(net, "declared_cost", False):
                net.attach_running_cost(l0)

    def set_scales(self, q_shift, q_scale, p_scale) -> None:
        """Set the fixed input/output normalisation of every net (``[n]`` tensors)."""
        for net in (
            self.hamiltonian,
            self.adjoint,
            self.input_gain,
            self.encoder,
            self.decoder,
            self.decoder_hamiltonian,
        ):
            if net is not None:
                net.set_scales(q_shift, q_scale, p_scale)

    @property
    def acting_hamiltonian(self) -> HamiltonianNet:
        """``h_λ`` after phase 2, else ``h_θ``."""
        return self.decoder_hamiltonian if self.use_decoder_hamiltonian else self.hamiltonian

    @property
    def dtype(self) -> torch.dtype:
        return self.hamiltonian.q_scale.dtype

    def control(self, q: torch.Tensor, p: torch.Tensor, h: Any = None) -> torch.Tensor:
        """The model's own ``u*(q, p) = argmin_{u ∈ box} (p·f̂(q, u) + R u²)`` ``[B, m]``.

        The structured ``h`` minimises over its own ``B(q)``; with the MLP ``h`` the input
        matrix is ``B̂(q)`` of :attr:`input_gain`. Never the true ``f_u`` (SPEC §8).

        :param h: the Hamiltonian net whose model is used (default: the acting one).
        """
        h = self.acting_hamiltonian if h is None else h
        if hasattr(h, "control"):
            return h.control(q, p)
        b = torch.einsum("bnm,bn->bm", self.input_gain(q), p)
        u = -0.5 * b / self.control_weights
        return torch.maximum(torch.minimum(u, self.control_high), self.control_low)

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

    def _predict(self, observation: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        raise NotImplementedError(
            "HamiltonianPolicy acts through NeuralPMP.predict (it needs the recurrent plan "
            "state of its controller); call model.predict(obs, state, episode_start)."
        )
