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


class _MLP(nn.Sequential):
    """An ``nn.Sequential`` of linear layers and activations whose forward calls each
    layer's function directly (``F.linear``, the activation's ``forward``): the same values
    bitwise, without the per-module call overhead that dominates tiny nets evaluated once
    per integration stage (module hooks of the layers are not run)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self:
            if isinstance(layer, nn.Linear):
                x = nn.functional.linear(x, layer.weight, layer.bias)
            else:
                x = layer.forward(x)
        return x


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
    return _MLP(*layers)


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


def _autograd_grad_hess(
    fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(∇fn [P, d], ∇²fn [P, d, d])`` at ``x [P, d]`` for a row-wise ``fn: [P, d] -> [P]``
    by autograd (detached): one backward pass per Hessian row serves the whole batch, and
    an ``fn`` affine in ``x`` has a zero Hessian."""
    d = x.shape[1]
    with torch.enable_grad():
        xx = x.detach().requires_grad_(True)
        val = fn(xx)
        if not val.requires_grad:  # fn does not depend on x
            return torch.zeros_like(x), torch.zeros(*x.shape, d, dtype=x.dtype)
        (grad,) = torch.autograd.grad(val.sum(), xx, create_graph=True, allow_unused=True)
        if grad is None:
            return torch.zeros_like(x), torch.zeros(*x.shape, d, dtype=x.dtype)
        rows = []
        for i in range(d):
            row = None
            if grad.requires_grad:
                (row,) = torch.autograd.grad(
                    grad[:, i].sum(), xx, retain_graph=i < d - 1, allow_unused=True
                )
            rows.append(torch.zeros_like(xx) if row is None else row)
    return grad.detach(), torch.stack(rows, 1).detach()


def _activation_second_derivative(act: nn.Module, a: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``act''(a)`` given the pre-activation ``a`` and ``z = act(a)``."""
    if isinstance(act, nn.Tanh):
        return -2.0 * z * (1.0 - z * z)
    if isinstance(act, nn.Softplus):
        s = torch.sigmoid(a * act.beta)
        return act.beta * s * (1.0 - s)
    if isinstance(act, nn.ELU):
        return torch.where(a > 0, torch.zeros_like(a), z + act.alpha)
    if isinstance(act, nn.ReLU):
        return torch.zeros_like(a)
    raise TypeError(f"no second derivative known for activation {type(act).__name__}.")


def _jacobian_pass(seq: nn.Sequential, x: torch.Tensor, in_scale: torch.Tensor):
    """Run an :func:`mlp` up to its last linear layer with forward-mode Jacobians.

    The net's input is ``x``, with ``∂x/∂y = diag(in_scale)`` (``in_scale [d]``) or
    ``∂x/∂y = in_scale`` (``[B, d_x, d]``, one Jacobian per row) for the caller's ``y``.

    :return: ``(linears, d1, d2, jac_pre, z, jac_z)``: the linear layers; ``act'`` and
        ``act''`` of each hidden layer ``[B, H_l]``; ``∂a_l/∂y`` of each hidden
        pre-activation (``[H_1, d]`` for the first, the same for every row, then
        ``[B, H_l, d]``); the last hidden activation ``z [B, H]`` (the input of
        ``linears[-1]``) and ``∂z/∂y [B, H, d]``.
    """
    layers = list(seq)
    linears = [mod for mod in layers if isinstance(mod, nn.Linear)]
    acts = [mod for mod in layers if not isinstance(mod, nn.Linear)]
    d1, d2, jac_pre = [], [], []
    z, jac_z = x, None
    for lin, act in zip(linears[:-1], acts):
        pre = torch.nn.functional.linear(z, lin.weight, lin.bias)
        if jac_z is not None:
            jac = lin.weight @ jac_z
        else:
            jac = lin.weight * in_scale if in_scale.ndim == 1 else lin.weight @ in_scale
        z = act(pre)
        d1.append(_activation_derivative(act, pre, z))
        d2.append(_activation_second_derivative(act, pre, z))
        jac_pre.append(jac)
        jac_z = d1[-1][..., None] * jac
    if jac_z is None:  # no hidden layer
        jac_z = torch.diag(in_scale).expand(x.shape[0], -1, -1) if in_scale.ndim == 1 else in_scale
    return linears, d1, d2, jac_pre, z, jac_z


def _weighted_hessian(linears, d1, d2, jac_pre, w: torch.Tensor, dim: int) -> torch.Tensor:
    """``∇²_y (w · MLP) [B, d, d]`` for a cotangent ``w [B, k]`` held fixed at the output.

    The linear layers have no curvature, so the Hessian is
    ``Σ_l (∂a_l/∂y)ᵀ diag(act''(a_l) ⊙ δ_l) ∂a_l/∂y``, ``δ_l`` the cotangent at the
    activation ``z_l`` (backpropagated from ``w``).
    """
    delta = w @ linears[-1].weight
    hess = torch.zeros(w.shape[0], dim, dim, dtype=w.dtype)
    for lin, a1, a2, jac in zip(
        reversed(linears[:-1]), reversed(d1), reversed(d2), reversed(jac_pre)
    ):
        c = a2 * delta  # [B, H]
        if jac.ndim == 2:  # the first layer: the same Jacobian for every row
            hess = hess + (jac.T * c[:, None, :]) @ jac
        else:
            hess = hess + jac.transpose(1, 2) @ (c[..., None] * jac)
        delta = (delta * a1) @ lin.weight
    return hess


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

    @torch.no_grad()
    def grad_hess(self, q: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(∇h [B, 2n], ∇²h [B, 2n, 2n])`` in ``z = (q, p)``, in closed form (no graph).

        Equal to autograd's Hessian of :meth:`forward` (tested) at the cost of one
        forward-mode pass instead of ``2n`` backward passes; the Newton sweep of
        :mod:`pmp_agents.sweep` uses it.
        """
        x = torch.cat([(q - self.q_shift) / self.q_scale, p / self.p_scale], dim=-1)
        in_scale = torch.cat([1.0 / self.q_scale, 1.0 / self.p_scale]).to(x.dtype)
        linears, d1, d2, jac_pre, _, _ = _jacobian_pass(self.net, x, in_scale)
        w = self.h_scale.to(x.dtype).expand(x.shape[0], 1)
        grad = _pull_back(linears, d1, w @ linears[-1].weight) * in_scale
        return grad, _weighted_hessian(linears, d1, d2, jac_pre, w, x.shape[1])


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
    :param angle_dims: coordinates that are angles (``f`` is 2π-periodic in each, as the
        problem declares in :attr:`~pmp_agents.envs.ControlProblem.angle_dims`): the MLP
        sees ``(sin qᵢ, cos qᵢ)`` in place of the normalised ``qᵢ`` and the linear skip
        leaves them out, so ``a``, ``B`` (and a learned ``l₀``) are 2π-periodic in them and
        a swing that winds a joint once more meets a model already trained there.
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
        angle_dims: Sequence[int] = (),
    ) -> None:
        super().__init__(state_dim)
        n, m = state_dim, control_dim
        self.control_dim = m
        self.declared_cost = bool(declared_cost)
        self._declared_l0: Callable[[torch.Tensor], torch.Tensor] | None = None
        angles = sorted({int(i) for i in angle_dims})
        if any(i < 0 or i >= n for i in angles) or len(angles) != len(list(angle_dims)):
            raise ValueError(
                f"angle_dims must be distinct state indices in [0, {n}); received "
                f"{list(angle_dims)}."
            )
        self.angle_dims = tuple(angles)
        # not saved (state_dict unchanged); moves with the net, so no tensor per call
        self.register_buffer("_angles", torch.tensor(angles, dtype=torch.long), persistent=False)
        # one MLP of q with heads a(q) [n], B(q) [n·m] and (unless declared) l₀(q) [1]
        width = n + n * m + (0 if self.declared_cost else 1)
        self.body = mlp(n + len(angles), hidden, width, activation)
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

    def _angle_index(self, q: torch.Tensor) -> torch.Tensor:
        return self._angles.to(q.device)  # the buffer itself where q is on its device

    def _features(self, q: torch.Tensor) -> torch.Tensor:
        """The MLP's input ``[B, n + k]``: ``(q − q_shift)/q_scale`` with each of the ``k``
        angles ``qᵢ`` replaced by ``sin qᵢ`` and ``cos qᵢ`` appended."""
        x = (q - self.q_shift) / self.q_scale
        if not self.angle_dims:
            return x
        idx = self._angle_index(q)
        qa = q.index_select(1, idx)
        return torch.cat([x.index_copy(1, idx, torch.sin(qa)), torch.cos(qa)], 1)

    def _features_jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """``∂features/∂q``: ``[n]`` (diagonal) without angles, else ``[B, n + k, n]``."""
        inv = (1.0 / self.q_scale).to(q.dtype)
        if not self.angle_dims:
            return inv
        n, idx = self.state_dim, self._angle_index(q)
        qa = q.index_select(1, idx)
        diag = inv.expand(q.shape[0], n).index_copy(1, idx, torch.cos(qa))
        rows = torch.zeros(q.shape[0], len(self.angle_dims), n, dtype=q.dtype, device=q.device)
        rows[:, torch.arange(len(self.angle_dims), device=q.device), idx] = -torch.sin(qa)
        return torch.cat([torch.diag_embed(diag), rows], 1)

    def _features_vjp(self, g: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """The cotangent ``g [B, n + k]`` of the features pulled back to ``q [B, n]``."""
        n = self.state_dim
        gq = g[:, :n] / self.q_scale
        if not self.angle_dims:
            return gq
        idx = self._angle_index(q)
        qa = q.index_select(1, idx)
        ga = g.index_select(1, idx) * torch.cos(qa) - g[:, n:] * torch.sin(qa)
        return gq.index_copy(1, idx, ga)

    def _features_curvature(self, g: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """``Σ_c g_c ∇²features_c [B, n, n]`` (diagonal, non-zero on the angles only)."""
        n = self.state_dim
        out = torch.zeros(q.shape[0], n, n, dtype=q.dtype, device=q.device)
        if self.angle_dims:
            idx = self._angle_index(q)
            qa = q.index_select(1, idx)
            out[:, idx, idx] = -g.index_select(1, idx) * torch.sin(qa) - g[:, n:] * torch.cos(qa)
        return out

    def _skip_weight(self) -> torch.Tensor:
        """``W / s [width, n]`` of the linear skip, zero on the angles (they stay periodic)."""
        w = self.skip.weight / self.skip_scale
        if self.angle_dims:
            w = w.index_fill(1, self._angle_index(w), 0.0)
        return w

    def _skip_term(self, q: torch.Tensor) -> torch.Tensor:
        """The linear path ``W (q − q_shift)/s + c`` of ``linear_skip`` (``[B, width]``)."""
        skip = self.skip
        if self.angle_dims:
            return nn.functional.linear(q - self.q_shift, self._skip_weight(), skip.bias)
        return nn.functional.linear((q - self.q_shift) / self.skip_scale, skip.weight, skip.bias)

    def _skip_pullback(self, co: torch.Tensor) -> torch.Tensor:
        """The cotangent ``co [B, width]`` of the skip's output pulled back to ``q``."""
        if self.angle_dims:
            return co @ self._skip_weight()
        return (co @ self.skip.weight) / self.skip_scale

    def _body_out(self, q: torch.Tensor) -> torch.Tensor:
        out = self.body(self._features(q))
        if self.skip is not None:
            out = out + self._skip_term(q)
        return out

    def parts(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(a(q) [B, n], B(q) [B, n, m], l₀(q) [B])``."""
        return self._heads(self._body_out(q), q)

    def dynamics_parts(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(a(q) [B, n], B(q) [B, n, m])`` of ``f̂(q, u) = a + B u`` (no ``l₀``: the
        direct planner's model evaluates the declared cost itself)."""
        return self._dynamics_heads(self._body_out(q))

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

    def _cotangent(self, p: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``∂h/∂out [B, k]`` of the MLP output at fixed ``(p, u)`` (envelope theorem): ``p``
        on the ``a`` head, ``p uᵀ`` on the ``B`` head, ``1`` on a learned ``l₀`` head."""
        n, m = self.state_dim, self.control_dim
        co_a = p * self.drift_scale
        co_b = (p[:, :, None] * u[:, None, :]) * self.input_scale[:, None]
        parts = [co_a, co_b.reshape(-1, n * m)]
        if not self.declared_cost:
            parts.append(self.cost_scale.to(p.dtype).expand(p.shape[0], 1))
        return torch.cat(parts, 1)

    def gradients(self, q: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(∂h/∂q, ∂h/∂p)`` with ordinary differentiable ops (one autograd level).

        ``∂h/∂p = a + B u`` and ``∂h/∂q = J_aᵀp + ∇l₀ + Σᵢⱼ pᵢ uⱼ ∇Bᵢⱼ`` (envelope theorem:
        the inner minimum's derivative in ``b`` is ``u``), the q-Jacobians by explicit
        backpropagation through the MLP. Equal to autograd of :meth:`forward` (tested).
        """
        h_q, h_p, _ = self.gradients_and_control(q, p)
        return h_q, h_p

    def gradients_and_control(
        self, q: torch.Tensor, p: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(∂h/∂q [B, n], ∂h/∂p [B, n], u [B, m])``: :meth:`gradients` and the
        :meth:`control` that the same pass computes."""
        linears, derivs, z = _hidden_pass(self.body, self._features(q))
        out = torch.nn.functional.linear(z, linears[-1].weight, linears[-1].bias)
        if self.skip is not None:
            out = out + self._skip_term(q)
        a, b_mat = self._dynamics_heads(out)
        b = torch.einsum("bnm,bn->bm", b_mat, p)
        u = self._control(b)
        h_p = a + torch.einsum("bnm,bm->bn", b_mat, u)
        co = self._cotangent(p, u)
        g = self._features_vjp(_pull_back(linears, derivs, co @ linears[-1].weight), q)
        if self.skip is not None:
            g = g + self._skip_pullback(co)
        if self.declared_cost:
            g = g + self._l0_grad(q)
        return g, h_p, u

    @torch.no_grad()
    def grad_hess(self, q: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(∇h [B, 2n], ∇²h [B, 2n, 2n])`` in ``z = (q, p)``, in closed form (no graph).

        With ``b = B(q)ᵀp``, ``u = clip(−b/2R)`` and ``d = ∂u/∂b`` (``−1/2R`` inside the box,
        ``0`` where clipped), ``C = ∂b/∂q [B, m, n]`` and ``U = Σⱼ uⱼ ∂B₍:ⱼ₎/∂q``:

            h_pp = B diag(d) Bᵀ,   ∂h_p/∂q = J_a + U + B diag(d) C,
            h_qq = ∇²(pᵀa + Σᵢⱼ pᵢuⱼBᵢⱼ + l₀)|_{p,u fixed} + Cᵀ diag(d) C.

        Equal to autograd's Hessian of :meth:`forward` (tested) away from the box's edges,
        at the cost of one forward-mode pass instead of ``2n`` backward passes; the Newton
        sweep of :mod:`pmp_agents.sweep` uses it. The declared ``l₀`` (a user's formula)
        is differentiated by autograd.
        """
        n, m = self.state_dim, self.control_dim
        dtype = q.dtype
        x, in_jac = self._features(q), self._features_jacobian(q).to(dtype)
        linears, d1, d2, jac_pre, z, jac_z = _jacobian_pass(self.body, x, in_jac)
        w_last = linears[-1].weight
        out = torch.nn.functional.linear(z, w_last, linears[-1].bias)
        if self.skip is not None:
            out = out + self._skip_term(q)
        a, b_mat = self._dynamics_heads(out)
        b = torch.einsum("bnm,bn->bm", b_mat, p)
        u_free = -0.5 * b / self.control_weights
        u = torch.maximum(torch.minimum(u_free, self.control_high), self.control_low)
        inside = (u_free > self.control_low) & (u_free < self.control_high)
        d = torch.where(inside, -0.5 / self.control_weights, torch.zeros_like(u_free))
        # Jacobians of the heads in q, contracted through the last layer (never [B, n, m, n])
        w_a = w_last[:n] * self.drift_scale[:, None]  # [n, H]
        w_b = w_last[n : n + n * m].reshape(n, m, -1) * self.input_scale[:, None, None]
        jac_a = w_a @ jac_z  # [B, n, n]
        c_mat = torch.einsum("bi,ijh->bjh", p, w_b) @ jac_z  # ∂b/∂q [B, m, n]
        u_mat = torch.einsum("bj,ijh->bih", u, w_b) @ jac_z  # [B, n, n]
        if self.skip is not None:
            w_s = self._skip_weight()  # [k, n]
            s_b = w_s[n : n + n * m].reshape(n, m, n) * self.input_scale[:, None, None]
            jac_a = jac_a + w_s[:n] * self.drift_scale[:, None]
            c_mat = c_mat + torch.einsum("bi,ijk->bjk", p, s_b)
            u_mat = u_mat + torch.einsum("bj,ijk->bik", u, s_b)
        co = self._cotangent(p, u)  # the heads' curvature is taken with p, u held fixed
        g_x = _pull_back(linears, d1, co @ w_last)
        h_q = self._features_vjp(g_x, q)
        if self.skip is not None:
            h_q = h_q + co @ w_s
        h_qq = _weighted_hessian(linears, d1, d2, jac_pre, co, n)
        if self.angle_dims:
            h_qq = h_qq + self._features_curvature(g_x, q)
        if self.declared_cost:
            l0_grad, l0_hess = _autograd_grad_hess(self._l0, q)
            h_q, h_qq = h_q + l0_grad, h_qq + l0_hess
        h_p = a + torch.einsum("bnm,bm->bn", b_mat, u)
        bd = b_mat * d[:, None, :]  # B diag(d) [B, n, m]
        h_pp = bd @ b_mat.transpose(1, 2)
        h_pq = jac_a + u_mat + bd @ c_mat  # ∂h_p/∂q [B, n, n]
        h_qq = h_qq + c_mat.transpose(1, 2) @ (d[:, :, None] * c_mat)
        hess = torch.cat(
            [torch.cat([h_qq, h_pq.transpose(1, 2)], 2), torch.cat([h_pq, h_pp], 2)], 1
        )
        return torch.cat([h_q, h_p], 1), hess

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
