"""The one Hamiltonian flow integrator of the package.

For a (learned or exact) reduced Hamiltonian ``h(q, p) -> [B]`` the flow is

    dq/dt = ∂h/∂p,    dp/dt = −∂h/∂q,

with both partial derivatives taken by :func:`torch.autograd.grad` (``create_graph=True``
when a gradient through the flow is needed, so the flow itself is differentiable in the
initial state and in the parameters of ``h``).

Solvers (:data:`SOLVERS`):

* ``"rk4"`` (default): fixed-step classical Runge-Kutta with ``substeps`` equal steps per
  interval of ``times`` and direct backpropagation through the steps. For the paper's tiny
  networks and ``T = 1`` this is by far the fastest path (see
  ``pmp_agents/benchmark/neural_pmp_speed.py``).
* ``"odeint"``: :func:`torchdiffeq.odeint` with any torchdiffeq ``method`` (``"dopri5"``,
  ``"rk4"``, ...), backpropagation through the solver's operations.
* ``"odeint_adjoint"``: :func:`torchdiffeq.odeint_adjoint` (constant memory, slower).

``times`` may decrease: the flow then runs backwards in time (the true time reversal of the
same vector field, so forward then backward returns the start up to solver error).
Optionally a running cost ``c(q, p) -> [B]`` is integrated along the flow with the same
solver (augmented state), e.g. the cost ``∫ l(q, u*(q, p)) dt`` predicted along the model's
own flow.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

__all__ = [
    "SOLVERS",
    "ODE_METHODS",
    "FlowResult",
    "ControlRunningCost",
    "GRADIENT_METHODS",
    "hamiltonian_vector_field",
    "hamiltonian_flow",
    "validate_solver",
]

#: solver names accepted by :func:`hamiltonian_flow`
SOLVERS = ("rk4", "odeint", "odeint_adjoint")

#: ``h(q [B, n], p [B, n]) -> [B]``
Hamiltonian = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
#: ``c(q [B, n], p [B, n]) -> [B]``: a running cost integrated along the flow
RunningCost = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class ControlRunningCost:
    """The running cost ``c(q, p) = l(q, u(q, p))`` of a control rule ``u``.

    A :data:`RunningCost` like any other. When ``control`` is the flow's own net's
    ``h.control`` and the net has ``gradients_and_control`` (the structured NeuralPMP net),
    the flow takes ``u`` from the pass that computes the vector field instead of running
    the net a second time (same numbers).

    :param cost: ``l(q [B, n], u [B, m]) -> [B]``.
    :param control: ``u(q [B, n], p [B, n]) -> [B, m]``.
    """

    cost: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    control: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

    def __call__(self, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        return self.cost(q, self.control(q, p))


def _torchdiffeq_methods() -> tuple[str, ...]:
    try:
        from torchdiffeq._impl.odeint import SOLVERS as _TDE
    except Exception:  # pragma: no cover - torchdiffeq layout changed
        return ("dopri5", "rk4", "euler", "midpoint", "dopri8", "bosh3", "adaptive_heun")
    return tuple(_TDE)


#: torchdiffeq methods accepted with ``solver="odeint"`` / ``"odeint_adjoint"``
ODE_METHODS = _torchdiffeq_methods()


def validate_solver(solver: str, method: str | None = None) -> tuple[str, str | None]:
    """Check a ``(solver, method)`` pair; return it with the default method filled in.

    :raises ValueError: naming the valid solvers / torchdiffeq methods.
    """
    if solver not in SOLVERS:
        raise ValueError(
            f"unknown flow solver {solver!r}; valid solvers: {', '.join(SOLVERS)} "
            "('rk4' = fixed-step RK4 with direct backprop, 'odeint'/'odeint_adjoint' = "
            "torchdiffeq with any of its methods via method=...)."
        )
    if solver == "rk4":
        if method not in (None, "rk4"):
            raise ValueError(
                f"solver='rk4' takes no method (received method={method!r}); to use torchdiffeq's "
                f"{method!r}, pass solver='odeint' or 'odeint_adjoint'."
            )
        return solver, None
    method = "dopri5" if method is None else method
    if method not in ODE_METHODS:
        raise ValueError(
            f"unknown torchdiffeq method {method!r} for solver={solver!r}; valid methods: "
            f"{', '.join(ODE_METHODS)}."
        )
    return solver, method


@dataclass
class FlowResult:
    """Result of :func:`hamiltonian_flow` at the requested ``times [K]``.

    ``q [B, K, n]``, ``p [B, K, n]``; ``cost [B, K]`` the running-cost integral from
    ``times[0]`` to each time (zero at ``times[0]``; ``None`` without a running cost).
    """

    q: torch.Tensor
    p: torch.Tensor
    cost: torch.Tensor | None = None


#: how the vector field's derivatives are taken
GRADIENT_METHODS = ("auto", "autograd", "analytic")


def hamiltonian_vector_field(
    h: Hamiltonian,
    q: torch.Tensor,
    p: torch.Tensor,
    create_graph: bool = True,
    gradient: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(∂h/∂p, −∂h/∂q)`` at ``(q [B, n], p [B, n])``.

    :param create_graph: keep the graph of the derivatives (needed to backpropagate through
        the flow). With ``False`` the result is detached (acting, evaluation).
    :param gradient: ``"autograd"`` (:func:`torch.autograd.grad`, any callable ``h``),
        ``"analytic"`` (``h.gradients(q, p)``, e.g. :meth:`HamiltonianNet.gradients`, the
        same numbers with one autograd level) or ``"auto"`` (analytic when ``h`` has
        ``gradients``).
    """
    if gradient not in GRADIENT_METHODS:
        raise ValueError(
            f"unknown gradient method {gradient!r}; valid: {', '.join(GRADIENT_METHODS)}."
        )
    if gradient != "autograd" and hasattr(h, "gradients"):
        if create_graph:
            hq, hp = h.gradients(q, p)
        else:
            with torch.no_grad():
                hq, hp = h.gradients(q.detach(), p.detach())
        return hp, -hq
    if gradient == "analytic":
        raise TypeError(
            f"gradient='analytic' needs h.gradients(q, p); {type(h).__name__} has none. "
            "Use gradient='autograd'."
        )
    n = q.shape[-1]
    with torch.enable_grad():
        x = torch.cat([q, p], dim=-1)
        if not x.requires_grad:
            x = x.detach().requires_grad_(True)
        value = h(x[..., :n], x[..., n:])
        (grad,) = torch.autograd.grad(value.sum(), x, create_graph=create_graph)
    if not create_graph:
        grad = grad.detach()
    return grad[..., n:], -grad[..., :n]


class _FlowField(nn.Module):
    """torchdiffeq right-hand side on the packed state ``[q, p(, c)]`` (time sign ``sign``)."""

    def __init__(
        self,
        h: Hamiltonian,
        n: int,
        running_cost: RunningCost | None,
        create_graph: bool,
        gradient: str = "auto",
    ):
        super().__init__()
        # keep a module reference when h is one, so odeint_adjoint sees its parameters
        self.h_module = h if isinstance(h, nn.Module) else None
        self._h = h
        self.n = n
        self.running_cost = running_cost
        self.create_graph = create_graph
        self.gradient = gradient

    def _fused(self) -> bool:
        """The running cost's control is ``h``'s own and ``h`` returns it with its field."""
        rc, h = self.running_cost, self._h
        return (
            isinstance(rc, ControlRunningCost)
            and self.gradient != "autograd"
            and hasattr(h, "gradients_and_control")
            and rc.control == getattr(h, "control", None)
        )

    def forward(self, t: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        n = self.n
        create = self.create_graph and torch.is_grad_enabled()
        q, p = y[..., :n], y[..., n : 2 * n]
        if self.running_cost is not None and self._fused():
            if create:
                hq, hp, u = self._h.gradients_and_control(q, p)
            else:
                with torch.no_grad():
                    hq, hp, u = self._h.gradients_and_control(q.detach(), p.detach())
            return torch.cat([hp, -hq, self.running_cost.cost(q, u).unsqueeze(-1)], dim=-1)
        dq, dp = hamiltonian_vector_field(self._h, q, p, create, self.gradient)
        parts = [dq, dp]
        if self.running_cost is not None:
            parts.append(self.running_cost(q, p).unsqueeze(-1))
        return torch.cat(parts, dim=-1)


def hamiltonian_flow(
    h: Hamiltonian,
    q0: torch.Tensor,
    p0: torch.Tensor,
    times: torch.Tensor | Sequence[float],
    solver: str = "rk4",
    method: str | None = None,
    substeps: int = 1,
    create_graph: bool = True,
    running_cost: RunningCost | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    adjoint_params: Sequence[torch.Tensor] | None = None,
    gradient: str = "auto",
) -> FlowResult:
    """Integrate the Hamiltonian flow of ``h`` from ``(q0, p0)`` through ``times``.

    :param h: reduced Hamiltonian ``h(q [B, n], p [B, n]) -> [B]`` (a module or a callable).
    :param q0: initial states ``[B, n]``.
    :param p0: initial costates ``[B, n]``.
    :param times: ``[K]`` strictly monotone times (time units of the problem); decreasing
        times integrate backwards. ``times[0]`` is the time of ``(q0, p0)``.
    :param solver: one of :data:`SOLVERS`.
    :param method: torchdiffeq method for ``odeint``/``odeint_adjoint`` (default
        ``"dopri5"``); must be ``None`` for ``"rk4"``.
    :param substeps: RK4 steps per interval of ``times`` (``solver="rk4"``; for
        torchdiffeq's fixed-step methods it sets ``step_size`` to the smallest interval
        divided by ``substeps``).
    :param create_graph: differentiable flow (training). ``False`` detaches (acting).
    :param running_cost: optional ``c(q, p) -> [B]`` integrated along the flow.
    :param rtol: relative tolerance (adaptive torchdiffeq methods).
    :param atol: absolute tolerance (adaptive torchdiffeq methods).
    :param adjoint_params: parameters for ``odeint_adjoint`` (default: those of ``h`` if it
        is a module).
    :param gradient: see :func:`hamiltonian_vector_field`.
    :return: :class:`FlowResult` with ``q, p [B, K, n]``.
    """
    solver, method = validate_solver(solver, method)
    if q0.shape != p0.shape or q0.ndim != 2:
        raise ValueError(
            f"q0 and p0 must both have shape [B, n]; received {tuple(q0.shape)} and "
            f"{tuple(p0.shape)}."
        )
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer; received {substeps!r}.")
    times_t = torch.as_tensor(times, dtype=q0.dtype, device=q0.device).reshape(-1)
    if times_t.numel() < 2:
        raise ValueError(f"times needs at least 2 entries; received {times_t.tolist()}.")
    steps = times_t[1:] - times_t[:-1]
    if not (bool((steps > 0).all()) or bool((steps < 0).all())):
        raise ValueError(f"times must be strictly monotone; received {times_t.tolist()}.")
    n = q0.shape[1]
    field = _FlowField(h, n, running_cost, create_graph, gradient)
    y0 = torch.cat([q0, p0], dim=-1)
    if running_cost is not None:
        y0 = torch.cat([y0, torch.zeros_like(q0[:, :1])], dim=-1)

    if solver == "rk4":
        dts = [float(s) / substeps for s in steps.tolist()]
        y = y0
        out = [y0]
        for dt in dts:
            for _ in range(substeps):
                k1 = field(None, y)
                k2 = field(None, y + 0.5 * dt * k1)
                k3 = field(None, y + 0.5 * dt * k2)
                k4 = field(None, y + dt * k3)
                y = y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            out.append(y)
        ys = torch.stack(out, dim=1)  # [B, K, 2n(+1)]
    else:
        import torchdiffeq

        options = None
        if method in ("euler", "midpoint", "rk4", "heun2", "heun3", "explicit_adams"):
            options = {"step_size": float(steps.abs().min()) / substeps}
        if solver == "odeint":
            ys = torchdiffeq.odeint(
                field, y0, times_t, method=method, rtol=rtol, atol=atol, options=options
            )
        else:
            params = adjoint_params
            if params is None:
                params = tuple(field.parameters())
            ys = torchdiffeq.odeint_adjoint(
                field,
                y0,
                times_t,
                method=method,
                rtol=rtol,
                atol=atol,
                options=options,
                adjoint_params=tuple(params),
            )
        ys = ys.transpose(0, 1)
        if not create_graph:
            ys = ys.detach()
    q = ys[..., :n]
    p = ys[..., n : 2 * n]
    cost = ys[..., 2 * n] if running_cost is not None else None
    if times_t[-1] < times_t[0] and cost is not None:
        cost = -cost  # a cost integral is reported forward in time
    return FlowResult(q=q, p=p, cost=cost)
