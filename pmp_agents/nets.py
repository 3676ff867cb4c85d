"""Networks of NeuralPMP (paper §4, appendix A).

* :class:`HamiltonianNet` ``h_θ(q, p) -> [B]`` (also the phase-2 decoder Hamiltonian ``h_λ``),
* :class:`AdjointNet` ``P_φ(q0) -> p0`` (optionally time-conditioned, ``P(q, t)``),
* :class:`HamiltonianEncoder` ``E(q_T, p_T) -> (μ, log σ²)`` and
  :class:`HamiltonianDecoder` ``D(z) -> (q̂_T, p̂_T)``.

Architecture lists are hidden widths; a final linear layer maps to the output size. The
Hamiltonian nets use a smooth activation (tanh by default; ReLU would make the flow's
Jacobian vanish almost everywhere). Every net carries fixed input/output scales as buffers
(saved with the weights): ``h(q, p) = h_scale · MLP((q − q_shift)/q_scale, p/p_scale)``.
With unit scales (the paper preset) this is the plain MLP of the paper.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

__all__ = [
    "ACTIVATIONS",
    "mlp",
    "HamiltonianNet",
    "ControlAffineHamiltonianNet",
    "AdjointNet",
    "InputGainNet",
    "HamiltonianEncoder",
    "HamiltonianDecoder",
]

#: activation names accepted by the nets
ACTIVATIONS = {"tanh": nn.Tanh, "softplus": nn.Softplus, "elu": nn.ELU, "relu": nn.ReLU}


def _activation(name: str) -> type[nn.Module]:
    if name not in ACTIVATIONS:
        raise ValueError(
            f"unknown activation {name!r}; valid activations: {', '.join(ACTIVATIONS)}."
        )
    return ACTIVATIONS[name]


def mlp(
    in_dim: int, hidden: Sequence[int], out_dim: int, activation: str = "tanh"
) -> nn.Sequential:
    """Linear → activation → ... → Linear(out_dim); ``hidden`` are the hidden widths."""
    act = _activation(activation)
    layers: list[nn.Module] = []
    last = in_dim
    for width in hidden:
        if int(width) != width or width < 1:
            raise ValueError(f"hidden widths must be positive integers; received {list(hidden)}.")
        layers += [nn.Linear(last, int(width)), act()]
        last = int(width)
    layers.append(nn.Linear(last, out_dim))
    return nn.Sequential(*layers)


def _activation_derivative(act: nn.Module, a: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``act'(a)`` given the pre-activation ``a`` and ``z = act(a)``."""
    if isinstance(act, nn.Tanh):
        return 1.0 - z * z
    if isinstance(act, nn.Softplus):
        return torch.sigmoid(a * act.beta)
    if isinstance(act, nn.ELU):
        return torch.where(a > 0, torch.ones_like(a), z + act.alpha)
    if isinstance(act, nn.ReLU):
        return (a > 0).to(a.dtype)
    raise TypeError(f"no derivative known for activation {type(act).__name__}.")


def _hidden_pass(seq: nn.Sequential, x: torch.Tensor):
    """Run an :func:`mlp` up to its last linear layer, keeping every activation derivative.

    :return: ``(linears, derivs, z)``: the linear layers, ``act'(a)`` of each hidden layer,
        and the last hidden activation ``z`` (the input of ``linears[-1]``).
    """
    layers = list(seq)
    linears = [mod for mod in layers if isinstance(mod, nn.Linear)]
    acts = [mod for mod in layers if not isinstance(mod, nn.Linear)]
    derivs = []
    z = x
    for lin, act in zip(linears[:-1], acts):
        pre = torch.nn.functional.linear(z, lin.weight, lin.bias)
        z = act(pre)
        derivs.append(_activation_derivative(act, pre, z))
    return linears, derivs, z


def _pull_back(linears, derivs, g: torch.Tensor) -> torch.Tensor:
    """Cotangent ``g [B, d_L]`` at the last hidden activation -> cotangent of the input."""
    for lin, d in zip(reversed(linears[:-1]), reversed(derivs)):
        g = (g * d) @ lin.weight
    return g


class _Scaled(nn.Module):
    """Holds the fixed normalisation buffers of a net."""

    def __init__(self, state_dim: int) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.register_buffer("q_shift", torch.zeros(state_dim))
        self.register_buffer("q_scale", torch.ones(state_dim))
        self.register_buffer("p_scale", torch.ones(state_dim))

    def set_scales(
        self,
        q_shift: torch.Tensor | None = None,
        q_scale: torch.Tensor | None = None,
        p_scale: torch.Tensor | None = None,
    ) -> None:
        """Set the normalisation (``[n]`` tensors; scales must be positive)."""
        for name, value in (("q_shift", q_shift), ("q_scale", q_scale), ("p_scale", p_scale)):
            if value is None:
                continue
            value = torch.as_tensor(value, dtype=self.q_scale.dtype).reshape(self.state_dim)
            if name != "q_shift" and not bool((value > 0).all()):
                raise ValueError(f"{name} must be positive; received {value.tolist()}.")
            getattr(self, name).copy_(value)


class HamiltonianNet(_Scaled):
    """Reduced Hamiltonian ``h(q, p) -> [B]``: an MLP on ``(q, p)`` with fixed scaling.

    :param state_dim: ``n``.
    :param hidden: hidden widths (paper: Pendulum/MountainCar ``[8, 16, 32]``, CartPole
        ``[16, 32, 64, 8]``).
    :param activation: smooth activation name (default ``"tanh"``).
    """

    def __init__(
        self, state_dim: int, hidden: Sequence[int] = (8, 16, 32), activation: str = "tanh"
    ) -> None:
        super().__init__(state_dim)
        self.net = mlp(2 * state_dim, hidden, 1, activation)
        self.register_buffer("h_scale", torch.ones(()))

    def forward(self, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``q [B, n]``, ``p [B, n]`` → ``h [B]``."""
        x = torch.cat([(q - self.q_shift) / self.q_scale, p / self.p_scale], dim=-1)
        return self.h_scale * self.net(x).squeeze(-1)

    def gradients(self, q: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(∂h/∂q, ∂h/∂p)``, each ``[B, n]``, by explicit backpropagation through the MLP.

        The same numbers as :func:`torch.autograd.grad` of :meth:`forward` (tested), but
        written with ordinary differentiable ops, so a flow built on it backpropagates with
        one autograd level instead of double backward: about 3x faster for the paper's
        tiny nets (see ``pmp_agents/benchmark/neural_pmp_speed.py``).
        """
        x = torch.cat([(q - self.q_shift) / self.q_scale, p / self.p_scale], dim=-1)
        linears, derivs, _ = _hidden_pass(self.net, x)
        g = _pull_back(linears, derivs, linears[-1].weight.expand(x.shape[0], -1))
        n = self.state_dim
        return self.h_scale * g[:, :n] / self.q_scale, self.h_scale * g[:, n:] / self.p_scale


class AdjointNet(_Scaled):
    """Adjoint net ``P(q) -> p [B, n]`` (``time_input=True``: ``P(q, t)`` with ``t/T``).

    :param state_dim: ``n``.
    :param hidden: hidden widths (paper: Pendulum/MountainCar ``[8, 16, 32]``, CartPole
        ``[16, 32, 32]``).
    :param time_input: condition on the time fraction ``t/T ∈ [0, 1]`` (an extra input).
    """

    def __init__(
        self,
        state_dim: int,
        hidden: Sequence[int] = (8, 16, 32),
        activation: str = "tanh",
        time_input: bool = False,
    ) -> None:
        super().__init__(state_dim)
        self.time_input = bool(time_input)
        self.net = mlp(state_dim + int(self.time_input), hidden, state_dim, activation)

    def forward(self, q: torch.Tensor, t_frac: torch.Tensor | float | None = None) -> torch.Tensor:
        """``q [B, n]`` (and ``t/T`` as ``[B]`` or a float) → ``p [B, n]``."""
        x = (q - self.q_shift) / self.q_scale
        if self.time_input:
            if t_frac is None:
                raise ValueError("this AdjointNet is time-conditioned: pass t_frac = t/T.")
            tt = torch.as_tensor(t_frac, dtype=q.dtype, device=q.device)
            tt = tt.reshape(-1, 1).expand(q.shape[0], 1)
            x = torch.cat([x, tt], dim=-1)
        return self.p_scale * self.net(x)


class InputGainNet(_Scaled):
    """The learned input matrix ``B̂(q) ≈ f_u(q) [B, n, m]`` of a control-affine problem,
    the paper preset's source of ``u* = clip(−½ R⁻¹ B̂ᵀ p)`` (its MLP ``h_θ`` carries no
    ``f_u``; acting must not ask the true system for one, SPEC §8). Trained on ``f_u``
    labels from counted differences of ``f`` in ``u``.

    :param state_dim: ``n``.
    :param control_dim: ``m``.
    :param hidden: hidden widths.
    """

    def __init__(
        self,
        state_dim: int,
        control_dim: int,
        hidden: Sequence[int] = (32, 32),
        activation: str = "tanh",
    ) -> None:
        super().__init__(state_dim)
        self.control_dim = int(control_dim)
        self.net = mlp(state_dim, hidden, state_dim * control_dim, activation)
        self.register_buffer("output_scale", torch.ones(state_dim))

    def set_output_scale(self, scale: torch.Tensor) -> None:
        """Typical ``|f_u|`` per state component ``[n]`` (positive)."""
        self.output_scale.copy_(torch.as_tensor(scale, dtype=self.output_scale.dtype))

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """``q [B, n]`` → ``B̂(q) [B, n, m]``."""
        out = self.net((q - self.q_shift) / self.q_scale)
        return out.reshape(-1, self.state_dim, self.control_dim) * self.output_scale[:, None]


class HamiltonianEncoder(_Scaled):
    """Phase-2 encoder ``E(q, p) -> (μ [B, d], log σ² [B, d])``.

    Shared layers, then separate mean and log-variance heads (paper: Pendulum/MountainCar
    shared ``[32]``, heads ``[8]``; CartPole shared ``[64]``, heads ``[16]``).
    """

    def __init__(
        self,
        state_dim: int,
        latent_dim: int = 2,
        shared: Sequence[int] = (32,),
        mean_hidden: Sequence[int] = (8,),
        logvar_hidden: Sequence[int] = (8,),
        activation: str = "tanh",
    ) -> None:
        super().__init__(state_dim)
        if not shared:
            raise ValueError("the encoder needs at least one shared layer.")
        act = _activation(activation)
        body = mlp(2 * state_dim, list(shared)[:-1], int(shared[-1]), activation)
        self.shared = nn.Sequential(*body, act())
        self.mean_head = mlp(int(shared[-1]), mean_hidden, latent_dim, activation)
        self.logvar_head = mlp(int(shared[-1]), logvar_hidden, latent_dim, activation)

    def forward(self, q: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([(q - self.q_shift) / self.q_scale, p / self.p_scale], dim=-1)
        hidden = self.shared(x)
        return self.mean_head(hidden), self.logvar_head(hidden)


class HamiltonianDecoder(_Scaled):
    """Phase-2 decoder ``D(z [B, d]) -> (q̂ [B, n], p̂ [B, n])`` (paper hidden ``[8, 32]``)."""

    def __init__(
        self,
        state_dim: int,
        latent_dim: int = 2,
        hidden: Sequence[int] = (8, 32),
        activation: str = "tanh",
    ) -> None:
        super().__init__(state_dim)
        self.net = mlp(latent_dim, hidden, 2 * state_dim, activation)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.net(z)
        n = self.state_dim
        return y[..., :n] * self.q_scale + self.q_shift, y[..., n:] * self.p_scale


class ControlAffineHamiltonianNet(_Scaled):
    """A reduced Hamiltonian with the structure of control-affine problems (ours).

    For ``f(q, u) = a(q) + B(q) u`` and ``l(q, u) = l₀(q) + Σᵢ Rᵢ uᵢ²`` on a control box
    (problems that declare ``control_weights``), the reduced Hamiltonian is exactly

        h(q, p) = p·a(q) + l₀(q) + Σᵢ min_{uᵢ ∈ [lowᵢ, highᵢ]} (bᵢ uᵢ + Rᵢ uᵢ²),  b = B(q)ᵀp,

    with the inner minimum in closed form (``uᵢ = clip(−bᵢ / 2Rᵢ)``). Here ``a``, ``B`` and
    ``l₀`` are MLPs of ``q`` alone, learned from the same black-box targets as the plain
    :class:`HamiltonianNet` (values of ``h`` and, by the envelope theorem, its gradients).
    ``R`` and the box are the problem's declared ``control_weights`` and control bounds;
    nothing else about ``f``, ``l`` or ``g`` is assumed. It is still a function
    ``h_θ(q, p) -> [B]`` whose flow is integrated by :mod:`pmp_agents.flows`.

    :param state_dim: ``n``.
    :param control_dim: ``m``.
    :param hidden: hidden widths of each of the three MLPs.
    :param control_weights: ``R`` (length ``m``, all > 0).
    :param control_low: box lower bounds (length ``m``).
    :param control_high: box upper bounds (length ``m``).
    :param linear_skip: add a linear path of the normalised ``q`` to the three heads
        (``a(q) = W (q − q_shift)/s + c + MLP(x)``, likewise ``B``, ``l₀``; ``W``, ``c``
        start at zero, ``s = skip_scale``), so that a local linearisation is learned with
        O(1) weights (option; off by default).
    :param declared_cost: take ``l₀(q)`` from the problem's declared running cost (the
        user's own formula, free under SPEC §8) instead of learning it: the net then has
        no ``l₀`` head and needs :meth:`attach_running_cost` before use.
    """

    def __init__(
        self,
        state_dim: int,
        control_dim: int,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        control_weights: Sequence[float] = (1.0,),
        control_low: Sequence[float] = (-1.0,),
        control_high: Sequence[float] = (1.0,),
        linear_skip: bool = False,
        declared_cost: bool = False,
    ) -> None:
        super().__init__(state_dim)
        n, m = state_dim, control_dim
        self.control_dim = m
        self.declared_cost = bool(declared_cost)
        self._declared_l0: Callable[[torch.Tensor], torch.Tensor] | None = None
        # one MLP of q with heads a(q) [n], B(q) [n·m] and (unless declared) l₀(q) [1]
        width = n + n * m + (0 if self.declared_cost else 1)
        self.body = mlp(n, hidden, width, activation)
        self.skip = nn.Linear(n, width) if linear_skip else None
        if self.skip is not None:
            # starts at zero; its input is scaled by ``skip_scale`` (the algorithm sets it to
            # the spread of the train states, so that the local slopes are O(1) weights)
            nn.init.zeros_(self.skip.weight)
            nn.init.zeros_(self.skip.bias)
            self.register_buffer("skip_scale", torch.ones(n))
        r = torch.as_tensor(control_weights, dtype=torch.float32).reshape(m)
        if not bool((r > 0).all()):
            raise ValueError(f"control_weights must be > 0; received {r.tolist()}.")
        self.register_buffer("control_weights", r)
        self.register_buffer("control_low", torch.as_tensor(control_low).float().reshape(m))
        self.register_buffer("control_high", torch.as_tensor(control_high).float().reshape(m))
        self.register_buffer("h_scale", torch.ones(()))
        self.register_buffer("drift_scale", torch.ones(n))
        self.register_buffer("input_scale", torch.ones(n))
        self.register_buffer("cost_scale", torch.ones(()))

    def attach_running_cost(self, l0: Callable[[torch.Tensor], torch.Tensor]) -> None:
        """Use the declared ``l₀(q [B, n]) -> [B]`` (twice differentiable in ``q``)."""
        self._declared_l0 = l0

    def _l0(self, q: torch.Tensor) -> torch.Tensor:
        if self._declared_l0 is None:
            raise RuntimeError(
                "this control-affine Hamiltonian takes l₀ from the declared running cost, but "
                "none is attached. To fix, call attach_running_cost(fn) (NeuralPMP does it "
                "when it builds or loads its policy)."
            )
        return self._declared_l0(q).to(q.dtype)

    def _dynamics_heads(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(a [B, n], B [B, n, m])`` from the MLP output."""
        n, m = self.state_dim, self.control_dim
        a = out[:, :n] * self.drift_scale
        b_mat = out[:, n : n + n * m].reshape(-1, n, m) * self.input_scale[:, None]
        return a, b_mat

    def _heads(
        self, out: torch.Tensor, q: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        a, b_mat = self._dynamics_heads(out)
        n_out = self.state_dim * (1 + self.control_dim)
        l0 = self._l0(q) if self.declared_cost else out[:, n_out] * self.cost_scale
        return a, b_mat, l0

    def parts(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(a(q) [B, n], B(q) [B, n, m], l₀(q) [B])``."""
        out = self.body((q - self.q_shift) / self.q_scale)
        if self.skip is not None:
            out = out + self.skip((q - self.q_shift) / self.skip_scale)
        return self._heads(out, q)

    def _control(self, b: torch.Tensor) -> torch.Tensor:
        u = -0.5 * b / self.control_weights
        return torch.maximum(torch.minimum(u, self.control_high), self.control_low)

    def _value(self, q: torch.Tensor, p: torch.Tensor):
        a, b_mat, l0 = self.parts(q)
        b = torch.einsum("bnm,bn->bm", b_mat, p)
        u = self._control(b)
        h = (p * a).sum(-1) + l0 + (b * u + self.control_weights * u * u).sum(-1)
        return h, a, b_mat, u

    def forward(self, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``q [B, n]``, ``p [B, n]`` → ``h [B]``."""
        return self._value(q, p)[0]

    def control(self, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The model's own minimiser ``u(q, p) [B, m]``."""
        return self._value(q, p)[3]

    def gradients(self, q: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(∂h/∂q, ∂h/∂p)`` with ordinary differentiable ops (one autograd level).

        ``∂h/∂p = a + B u`` and ``∂h/∂q = J_aᵀp + ∇l₀ + Σᵢⱼ pᵢ uⱼ ∇Bᵢⱼ`` (envelope theorem:
        the inner minimum's derivative in ``b`` is ``u``), the q-Jacobians by explicit
        backpropagation through the MLP. Equal to autograd of :meth:`forward` (tested).
        """
        n, m = self.state_dim, self.control_dim
        x = (q - self.q_shift) / self.q_scale
        linears, derivs, z = _hidden_pass(self.body, x)
        out = torch.nn.functional.linear(z, linears[-1].weight, linears[-1].bias)
        if self.skip is not None:
            out = out + self.skip((q - self.q_shift) / self.skip_scale)
        a, b_mat = self._dynamics_heads(out)
        b = torch.einsum("bnm,bn->bm", b_mat, p)
        u = self._control(b)
        h_p = a + torch.einsum("bnm,bm->bn", b_mat, u)
        # cotangent of the MLP output for ∂h/∂q
        co_a = p * self.drift_scale
        co_b = (p[:, :, None] * u[:, None, :]) * self.input_scale[:, None]
        parts = [co_a, co_b.reshape(-1, n * m)]
        if not self.declared_cost:
            parts.append(self.cost_scale.expand(q.shape[0], 1))
        co = torch.cat(parts, 1)
        g = _pull_back(linears, derivs, co @ linears[-1].weight) / self.q_scale
        if self.skip is not None:
            g = g + (co @ self.skip.weight) / self.skip_scale
        if self.declared_cost:
            g = g + self._l0_grad(q)
        return g, h_p

    def _l0_grad(self, q: torch.Tensor) -> torch.Tensor:
        """``∇l₀(q) [B, n]`` of the declared cost, differentiable where ``q`` carries a
        graph (training flows backpropagate through it)."""
        if q.requires_grad and torch.is_grad_enabled():
            qq, graph = q, True
        else:
            qq, graph = q.detach().requires_grad_(True), False
        with torch.enable_grad():
            l0 = self._l0(qq)
            if not l0.requires_grad:  # a cost without a state part: ∇l₀ = 0
                return torch.zeros_like(q)
            (grad,) = torch.autograd.grad(l0.sum(), qq, create_graph=graph, allow_unused=True)
        return torch.zeros_like(q) if grad is None else grad
