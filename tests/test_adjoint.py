"""The discrete adjoint of the rollout (``pmp_agents.envs.adjoint``): the same ``J`` as
``rollout`` and the same ``∂J/∂u`` as autograd through it, on every registered id, on the
learned model of the direct planner, and in the oracle that uses it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pmp_agents.baselines import oracle
from pmp_agents.direct import model_problem
from pmp_agents.envs import ENV_IDS, ControlProblem, adjoint, get_problem, rollout
from pmp_agents.nets import ControlAffineHamiltonianNet, mlp


def _random_controls(problem, b: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    low = torch.as_tensor(problem._low_np, dtype=torch.float64)
    high = torch.as_tensor(problem._high_np, dtype=torch.float64)
    shape = (b, problem.num_steps, problem.control_dim)
    return low + (high - low) * torch.rand(shape, generator=gen, dtype=torch.float64)


def _autograd(problem, q0, u):
    uu = u.clone().requires_grad_(True)
    cost = rollout(problem, q0, controls=uu, compute_eval=False).total_cost
    (grad,) = torch.autograd.grad(cost.sum(), uu)
    return cost.detach(), grad


def _assert_matches(problem, q0, u):
    cost, grad = _autograd(problem, q0, u)
    fast_cost, fast_grad = adjoint.cost_and_grad(problem, q0, u)
    torch.testing.assert_close(fast_cost, cost, rtol=1e-13, atol=0)
    torch.testing.assert_close(adjoint.total_cost(problem, q0, u), cost, rtol=1e-13, atol=0)
    scale = float(grad.abs().max())
    assert scale > 0
    torch.testing.assert_close(fast_grad, grad, rtol=0, atol=1e-11 * scale)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_adjoint_gives_the_rollout_cost_and_the_autograd_gradient(env_id):
    """Random controls in the box (RK4 substeps, Euler on the uneven LQR grid)."""
    problem = get_problem(env_id)
    if problem.state_dim > adjoint.MAX_STATE_DIM:
        assert not adjoint.supports_adjoint(problem)
        return
    assert adjoint.supports_adjoint(problem)
    q0 = problem.sample_initial_states(3, "test", np.random.default_rng(1))
    _assert_matches(problem, q0, _random_controls(problem, 3, seed=2))


def test_adjoint_on_the_learned_model_and_in_blocks(monkeypatch):
    """The direct planner's model (a random control-affine net with its skip path), with the
    backward pass forced into blocks of one interval."""
    torch.manual_seed(0)
    problem = get_problem("CartPoleSwingUp-cont")
    net = ControlAffineHamiltonianNet(
        4, 1, (16, 16), control_low=(-10.0,), control_high=(10.0,), linear_skip=True
    ).double()
    with torch.no_grad():
        net.skip.weight.normal_(0.0, 0.3)
    learned = model_problem(problem, net)
    q0 = problem.sample_initial_states(4, "test", np.random.default_rng(0))
    u = _random_controls(problem, 4, seed=1)
    _assert_matches(learned, q0, u)
    whole = adjoint.cost_and_grad(learned, q0, u)
    monkeypatch.setattr(adjoint, "_BLOCK_ENTRIES", 1)
    blocks = adjoint.cost_and_grad(learned, q0, u)
    assert torch.equal(blocks[0], whole[0]) and torch.equal(blocks[1], whole[1])


class _OwnIntegrator(ControlProblem):
    """A user's problem that overrides ``integrate_interval`` (explicit Euler, ``ẋ = u``)."""

    state_dim, control_dim = 1, 1
    control_low, control_high = (-1.0,), (1.0,)
    default_horizon, default_dt = 1.0, 0.1

    def dynamics(self, q, u):
        return u

    def running_cost(self, q, u):
        return (q**2).sum(1) + (u**2).sum(1)

    def terminal_cost(self, q):
        return (q**2).sum(1)

    def integrate_interval(self, q, u, duration):
        return q + duration * u, duration * self.running_cost(q, u)


def test_problems_the_adjoint_does_not_cover_are_refused_clearly():
    own = _OwnIntegrator()
    assert not adjoint.supports_adjoint(own)
    q0, u = torch.zeros(2, 1, dtype=torch.float64), torch.zeros(2, own.num_steps, 1)
    with pytest.raises(ValueError, match="overrides integrate_interval"):
        adjoint.cost_and_grad(own, q0, u.double())
    big = get_problem("LQR-n32")
    with pytest.raises(ValueError, match="state_dim 32"):
        adjoint.total_cost(big, torch.zeros(1, 32, dtype=torch.float64), torch.zeros(1, 1, 16))
    pendulum = get_problem("Pendulum-cont")
    with pytest.raises(ValueError, match=r"controls \[B, N=.*received"):
        adjoint.cost_and_grad(
            pendulum, torch.zeros(2, 2, dtype=torch.float64), torch.zeros(2, 3, 1)
        )
    # the oracle falls back to autograd for both
    assert not oracle._Objective(own, q0).adjoint


def test_oracle_with_the_adjoint_solves_as_with_autograd(monkeypatch):
    problem = get_problem("Pendulum-cont")
    q0 = problem.sample_initial_states(6, "test", np.random.default_rng(4))
    assert oracle._Objective(problem, q0).adjoint
    fast = oracle.solve_oracle(problem, q0, restarts=["zero"])
    monkeypatch.setattr(oracle.adjoint, "supports_adjoint", lambda problem: False)
    assert not oracle._Objective(problem, q0).adjoint
    slow = oracle.solve_oracle(problem, q0, restarts=["zero"])
    torch.testing.assert_close(fast.total_cost, slow.total_cost, rtol=1e-9, atol=0)
    torch.testing.assert_close(fast.controls, slow.controls, rtol=0, atol=1e-5)


def test_mlp_forward_is_bitwise_the_sequential_one():
    torch.manual_seed(1)
    net = mlp(3, (8, 8), 2, "tanh").double()
    x = torch.randn(5, 3, dtype=torch.float64)
    assert isinstance(net, torch.nn.Sequential)
    assert torch.equal(net(x), torch.nn.Sequential.forward(net, x))
