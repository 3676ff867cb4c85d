"""The Hamiltonian flow integrator (pmp_agents.flows) and the nets' analytic gradients."""

from __future__ import annotations

import pytest
import torch

from pmp_agents.flows import (
    GRADIENT_METHODS,
    ODE_METHODS,
    SOLVERS,
    ControlRunningCost,
    hamiltonian_flow,
    hamiltonian_vector_field,
    validate_solver,
)
from pmp_agents.nets import ControlAffineHamiltonianNet, HamiltonianNet


@pytest.fixture(autouse=True)
def _float64_default():
    """These tests build tensors in float64; restore the default afterwards (it is global)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def pendulum_h(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """A known Hamiltonian: h = p²/2 + (1 − cos q) (nonlinear pendulum)."""
    return 0.5 * (p * p).sum(-1) + (1.0 - torch.cos(q)).sum(-1)


@pytest.mark.parametrize("solver,method", [("rk4", None), ("odeint", "dopri5"), ("odeint", "rk4")])
def test_flow_conserves_hamiltonian(solver, method):
    q0 = torch.tensor([[0.3], [1.0], [-2.0]])
    p0 = torch.tensor([[0.0], [0.5], [1.0]])
    times = torch.linspace(0.0, 3.0, 31)
    fl = hamiltonian_flow(
        pendulum_h, q0, p0, times, solver=solver, method=method, substeps=4, create_graph=False
    )
    h = pendulum_h(fl.q.reshape(-1, 1), fl.p.reshape(-1, 1)).reshape(3, -1)
    assert fl.q.shape == (3, 31, 1) and fl.p.shape == (3, 31, 1)
    tol = 1e-5 if method == "dopri5" else 1e-7  # dopri5: rtol 1e-6 (adaptive)
    assert (h - h[:, :1]).abs().max() < tol
    # and it really moves
    assert (fl.q[:, -1] - q0).abs().min() > 1e-2


def test_linear_quadratic_flow_matches_closed_form():
    """h = a q p − b p²/2 + c q²/2 gives d(q, p)/dt = M (q, p): exp(M t) is exact."""
    a, b, c = 0.7, 1.5, 2.0

    def h(q, p):
        return (a * q * p - 0.5 * b * p * p + 0.5 * c * q * q).sum(-1)

    mat = torch.tensor([[a, -b], [-c, -a]])
    x0 = torch.tensor([[1.0, -0.3], [-0.5, 0.8]])
    times = torch.linspace(0.0, 1.0, 21)
    fl = hamiltonian_flow(h, x0[:, :1], x0[:, 1:], times, substeps=2, gradient="autograd")
    for j, t in enumerate(times.tolist()):
        exact = x0 @ torch.linalg.matrix_exp(mat * t).T
        assert torch.allclose(fl.q[:, j], exact[:, :1], atol=1e-7)
        assert torch.allclose(fl.p[:, j], exact[:, 1:], atol=1e-7)


def test_forward_then_backward_returns_start():
    torch.manual_seed(0)
    net = HamiltonianNet(2, (8, 16)).double()
    q0, p0 = torch.randn(5, 2), torch.randn(5, 2)
    times = torch.linspace(0.0, 1.0, 11)
    fwd = hamiltonian_flow(net, q0, p0, times, substeps=4, create_graph=False)
    back = hamiltonian_flow(
        net, fwd.q[:, -1], fwd.p[:, -1], times.flip(0), substeps=4, create_graph=False
    )
    assert torch.allclose(back.q[:, -1], q0, atol=1e-8)
    assert torch.allclose(back.p[:, -1], p0, atol=1e-8)


def test_running_cost_is_integrated():
    # q̇ = p = 1 constant, q(0) = 0 -> ∫_0^1 q dt = 1/2
    def h(q, p):
        return 0.5 * (p * p).sum(-1)

    fl = hamiltonian_flow(
        h,
        torch.zeros(1, 1),
        torch.ones(1, 1),
        [0.0, 0.5, 1.0],
        running_cost=lambda q, p: q[:, 0],
        create_graph=False,
    )
    assert fl.cost.shape == (1, 3)
    assert abs(float(fl.cost[0, -1]) - 0.5) < 1e-12


def _nets_with_closed_forms():
    """Every kind of NeuralPMP h net, with non-trivial scales, skips and a declared l₀."""
    torch.manual_seed(1)
    nets = [
        HamiltonianNet(3, (8, 16, 32)).double(),
        HamiltonianNet(2, (8, 8), activation="elu").double(),
        HamiltonianNet(2, (8,), activation="softplus").double(),
        ControlAffineHamiltonianNet(
            4, 1, (16, 16), control_weights=(0.5,), control_low=(-1.0,), control_high=(1.0,)
        ).double(),
        ControlAffineHamiltonianNet(
            4,
            2,
            (16,),
            control_weights=(0.5, 2.0),
            control_low=(-1.0, -2.0),
            control_high=(1.0, 0.5),
            linear_skip=True,
        ).double(),
    ]
    # angles: (sin, cos) features, their own Jacobian and curvature in the closed forms
    angled = [
        ControlAffineHamiltonianNet(
            4, 1, (16, 16), control_weights=(0.5,), control_low=(-1.0,), control_high=(1.0,),
            linear_skip=True, angle_dims=(0, 2),
        ).double(),
        ControlAffineHamiltonianNet(
            3, 2, (16,), control_weights=(0.5, 2.0), control_low=(-1.0, -2.0),
            control_high=(1.0, 0.5), linear_skip=True, declared_cost=True, angle_dims=(1,),
        ).double(),
    ]  # fmt: skip
    angled[1].attach_running_cost(lambda q: q[:, 1].cos() * q[:, 0] + q[:, 2].pow(2))
    with torch.no_grad():
        for net in angled:
            net.skip.weight.normal_()
            net.skip.bias.normal_()
            net.skip_scale.uniform_(0.1, 1.0)
    nets = angled + nets
    declared = ControlAffineHamiltonianNet(
        3, 2, (16,), control_weights=(0.5, 2.0), control_low=(-1.0, -2.0),
        control_high=(1.0, 0.5), linear_skip=True, declared_cost=True,
    ).double()  # fmt: skip
    declared.attach_running_cost(lambda q: (q[:, 0] * q[:, 1]).sin() + q.pow(4).sum(1))
    nets.append(declared)
    with torch.no_grad():  # the skip paths start at zero: give them weights and a scale
        for net in nets[-2:]:
            net.skip.weight.normal_()
            net.skip.bias.normal_()
            net.skip_scale.uniform_(0.1, 1.0)
    for net in nets:
        n = net.state_dim
        net.set_scales(torch.randn(n), torch.rand(n) + 0.5, torch.rand(n) + 0.5)
        if isinstance(net, ControlAffineHamiltonianNet):
            net.drift_scale.uniform_(0.5, 2.0)
            net.input_scale.uniform_(0.5, 2.0)
            net.cost_scale.fill_(1.7)
    return nets


def test_analytic_gradients_equal_autograd():
    for net in _nets_with_closed_forms():
        n = net.state_dim
        q, p = torch.randn(7, n), 3 * torch.randn(7, n)
        x = torch.cat([q, p], 1).requires_grad_(True)
        (g,) = torch.autograd.grad(net(x[:, :n], x[:, n:]).sum(), x)
        h_q, h_p = net.gradients(q, p)
        assert torch.allclose(h_q, g[:, :n], atol=1e-12)
        assert torch.allclose(h_p, g[:, n:], atol=1e-12)
        vq, vp = hamiltonian_vector_field(net, q, p, create_graph=False, gradient="autograd")
        wq, wp = hamiltonian_vector_field(net, q, p, create_graph=False, gradient="analytic")
        assert torch.allclose(vq, wq, atol=1e-12) and torch.allclose(vp, wp, atol=1e-12)


def test_closed_form_hessians_equal_autograd():
    """``grad_hess`` (one forward-mode pass, used by the Newton sweep) is autograd's
    gradient and Hessian, with controls both inside the box and clipped."""
    for net in _nets_with_closed_forms():
        n = net.state_dim
        q, p = torch.randn(40, n), torch.randn(40, n)
        z = torch.cat([q, p], 1).requires_grad_(True)
        (g,) = torch.autograd.grad(net(z[:, :n], z[:, n:]).sum(), z, create_graph=True)
        hess = torch.stack([torch.autograd.grad(g[:, i].sum(), z, retain_graph=True)[0]
                            for i in range(2 * n)], 1)  # fmt: skip
        grad_c, hess_c = net.grad_hess(q, p)
        assert not grad_c.requires_grad and not hess_c.requires_grad
        assert torch.allclose(grad_c, g.detach(), atol=1e-11)
        assert torch.allclose(hess_c, hess, atol=1e-10), float((hess_c - hess).abs().max())
        if isinstance(net, ControlAffineHamiltonianNet):
            u = net.control(q, p)
            at_edge = (u == net.control_low) | (u == net.control_high)
            assert bool(at_edge.any()) and not bool(at_edge.all())  # both branches tested


def test_angle_dims_make_the_learned_dynamics_periodic_and_are_validated():
    """With ``angle_dims`` the learned ``a(q)``, ``B(q)`` (and a learned ``l₀``) repeat after
    2π in each declared angle, skip path included, and not in the other coordinates."""
    net = _nets_with_closed_forms()[0]  # angle_dims (0, 2), learned l₀, skip with weights
    q, p = 3 * torch.randn(9, 4), torch.randn(9, 4)
    a, b = net.dynamics_parts(q)
    for i in (0, 2):
        shift = torch.zeros(4)
        shift[i] = 2 * torch.pi * (1 if i == 0 else -3)
        a2, b2 = net.dynamics_parts(q + shift)
        assert torch.allclose(a, a2, atol=1e-12) and torch.allclose(b, b2, atol=1e-12)
        assert torch.allclose(net(q, p), net(q + shift, p), atol=1e-12)
    a3, _ = net.dynamics_parts(q + torch.tensor([0.0, 2 * torch.pi, 0.0, 0.0]))
    assert not torch.allclose(a, a3, atol=1e-6)
    assert net.body[0].in_features == 4 + 2
    for bad in ((4,), (1, 1), (-1,)):
        with pytest.raises(ValueError, match="angle_dims must be distinct state indices"):
            ControlAffineHamiltonianNet(4, 1, (8,), angle_dims=bad)


def test_running_cost_of_the_nets_own_control_is_fused_with_the_same_numbers():
    """A :class:`ControlRunningCost` of ``h.control`` takes ``u`` from the field's pass;
    the cost integral and the flow equal those of the unfused rule, with and without graph."""
    net = _nets_with_closed_forms()[-1]  # structured, declared l₀, skip path
    n = net.state_dim
    q0, p0 = torch.randn(5, n), torch.randn(5, n)

    def lq(q, u):
        return (q * q).sum(1) + (u * u).sum(1)

    calls = []  # the unfused control runs the net's body a second time; the fused one not
    hook = net.body.register_forward_hook(lambda *_: calls.append(1))
    for graph in (False, True):
        out, runs = [], []
        for control in (net.control, lambda q, p: net.control(q, p)):
            calls.clear()
            cost = ControlRunningCost(lq, control)
            fl = hamiltonian_flow(net, q0, p0, [0.0, 0.1, 0.2], running_cost=cost,
                                  create_graph=graph)  # fmt: skip
            out.append(fl)
            runs.append(len(calls))
        assert runs == [0, 8]  # 2 RK4 steps x 4 stages
        assert torch.equal(out[0].cost, out[1].cost) and torch.equal(out[0].p, out[1].p)
        assert out[0].cost.requires_grad == graph
    hook.remove()
    assert ControlRunningCost(lq, net.control)(q0, p0).shape == (5,)


def test_flow_gradient_gradcheck_and_adjoint_agree():
    torch.manual_seed(2)
    net = HamiltonianNet(1, (6,)).double()
    times = torch.linspace(0.0, 0.5, 3)

    def end_state(q0, p0):
        fl = hamiltonian_flow(net, q0, p0, times, substeps=2)
        return torch.cat([fl.q[:, -1], fl.p[:, -1]], 1)

    q0 = torch.randn(2, 1, requires_grad=True)
    p0 = torch.randn(2, 1, requires_grad=True)
    assert torch.autograd.gradcheck(end_state, (q0, p0))
    # RK4 direct backprop vs torchdiffeq's adjoint: same parameter gradient
    grads = []
    for solver, method in (("rk4", None), ("odeint_adjoint", "rk4")):
        net.zero_grad()
        fl = hamiltonian_flow(
            net, q0.detach(), p0.detach(), times, solver=solver, method=method, substeps=8
        )
        (fl.q[:, -1].sum() + fl.p[:, -1].sum()).backward()
        # (the last bias of h never moves the flow: its gradient is None or 0)
        grads.append(
            torch.cat(
                [
                    torch.zeros(w.numel()) if w.grad is None else w.grad.reshape(-1)
                    for w in net.parameters()
                ]
            )
        )
    assert torch.allclose(grads[0], grads[1], atol=1e-6)


def test_solver_validation_lists_valid_names():
    assert "rk4" in SOLVERS and "dopri5" in ODE_METHODS and "auto" in GRADIENT_METHODS
    with pytest.raises(ValueError, match="valid solvers: rk4, odeint, odeint_adjoint"):
        validate_solver("euler")
    with pytest.raises(ValueError, match="valid methods"):
        validate_solver("odeint", "not_a_method")
    with pytest.raises(ValueError, match="takes no method"):
        validate_solver("rk4", "dopri5")
    with pytest.raises(ValueError, match="strictly monotone"):
        hamiltonian_flow(pendulum_h, torch.zeros(1, 1), torch.zeros(1, 1), [0.0, 1.0, 0.5])
    with pytest.raises(ValueError, match="unknown gradient method"):
        hamiltonian_vector_field(pendulum_h, torch.zeros(1, 1), torch.zeros(1, 1), True, "x")
    assert validate_solver("odeint") == ("odeint", "dopri5")
