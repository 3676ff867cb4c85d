"""The counted access layer (SPEC §8): counts, levels, and a strict proxy of the true system."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pmp_agents import DiscretePMP, NeuralPMP
from pmp_agents.envs import CartPoleProblem, ControlEnv, PendulumProblem
from pmp_agents.envs.access import SystemAccess, evaluations_per_step
from tests.test_neural_pmp import TINY as TINY_TRAINING

#: the tiny NeuralPMP of the training tests, with a single cost search
TINY = dict(TINY_TRAINING, search_interval=10, n_train_states=32, batch_size=4, local_samples=4)


class _Recording:
    """Records every row through ``f`` and refuses what the access layer must never call."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.rows = 0
        self.rows_with_graph = 0

    def dynamics(self, q, u):
        self.rows += int(q.shape[0])
        if q.requires_grad or u.requires_grad:
            self.rows_with_graph += int(q.shape[0])
        return super().dynamics(q, u)

    def _refuse(self, name):
        raise AssertionError(f"{name} was called: outside the access layer")

    def dynamics_jacobian_u(self, q, u):
        self._refuse("dynamics_jacobian_u")

    def optimal_control(self, q, p):
        self._refuse("optimal_control")

    def reduced_hamiltonian(self, q, p):
        self._refuse("reduced_hamiltonian")

    def hamiltonian(self, q, p, u):
        self._refuse("hamiltonian")


class RecordingPendulum(_Recording, PendulumProblem):
    pass


class RecordingCartPole(_Recording, CartPoleProblem):  # l = ½u²: no q in the running cost
    pass


def test_counts_of_each_kind():
    pb = PendulumProblem()
    acc = SystemAccess(pb)
    q = pb.sample_initial_states(5, "train", np.random.default_rng(0))
    u = torch.zeros(5, 1, dtype=q.dtype)
    f = acc.dynamics(q.requires_grad_(True), u)
    assert not f.requires_grad  # values are detached: no autograd through f
    assert acc.counts.dynamics_values == 5 and acc.counts.total == 5
    _, f_u = acc.control_jacobian_fd(q.detach())
    assert torch.allclose(f_u, pb.dynamics_jacobian_u(q.detach(), u))  # exact: control-affine
    assert acc.counts.total == 5 + 5 * 2
    acc.rollout(q.detach(), controls=torch.zeros(5, pb.num_steps, 1, dtype=q.dtype))
    assert evaluations_per_step(pb) == 4 * pb.substeps
    assert acc.counts.rollout_evaluations == 5 * pb.num_steps * 4 * pb.substeps
    assert acc.counts.total == 15 + acc.counts.rollout_evaluations
    before = acc.counts.total
    acc.running_cost(q, u), acc.terminal_cost(q), acc.terminal_cost_grad(q.detach())
    assert acc.counts.total == before and acc.counts.cost_evaluations == 15  # free, logged


def test_levels_and_splits():
    pb = PendulumProblem()
    q = pb.sample_initial_states(3, "train", np.random.default_rng(0))
    u = torch.ones(3, 1, dtype=q.dtype)
    with pytest.raises(PermissionError, match="access='jacobians'"):
        SystemAccess(pb).jacobians(q, u)
    with pytest.raises(ValueError, match="valid levels"):
        SystemAccess(pb, "oracle")
    acc = SystemAccess(pb, "jacobians")
    f, f_q, f_u = acc.jacobians(q, u)
    assert f_q.shape == (3, 2, 2) and f_u.shape == (3, 2, 1)
    assert torch.allclose(f_u, pb.dynamics_jacobian_u(q, u))
    assert torch.allclose(f_q[:, 1, 0], 1.5 * 9.8 * torch.cos(q[:, 0]))
    assert acc.counts.jacobians == 3 and acc.counts.total == 3 * (1 + 2 + 1)
    with pytest.raises(ValueError, match="'test' split is the benchmark's"):
        acc.initial_states(4, "test")
    val = acc.initial_states(4, "validation", np.random.default_rng(1))
    assert torch.equal(val, pb.sample_initial_states(4, "test", np.random.default_rng(1)))
    with pytest.raises(AttributeError, match="declared problem and counted calls"):
        acc.dynamics_jacobian_u  # noqa: B018


@pytest.mark.parametrize(
    "preset, extra, problem",
    [
        ("ours", {}, RecordingPendulum),
        ("paper", {}, RecordingPendulum),
        ("ours", {"access": "jacobians", "gradient_matching": 1.0}, RecordingPendulum),
        ("ours", {"access": "jacobians", "gradient_matching": 1.0}, RecordingCartPole),
    ],
)
def test_model_counts_equal_what_the_true_system_saw(preset, extra, problem):
    pb = problem()
    kw = dict(TINY, warmup_iterations=0) if preset == "paper" else dict(TINY)
    model = NeuralPMP(ControlEnv(pb), preset=preset, **kw, **extra)
    pb.rows = pb.rows_with_graph = 0
    model.learn()
    counts = model.access_counts
    assert counts["total"] == model.num_timesteps > 0
    assert pb.rows == counts["dynamics_values"] + counts["rollout_evaluations"]
    assert pb.rows_with_graph == counts["jacobians"]
    n, m = pb.state_dim, pb.control_dim
    assert counts["total"] == (
        counts["dynamics_values"] + counts["rollout_evaluations"] + (n + m) * counts["jacobians"]
    )
    if model.access_level == "values":
        assert counts["jacobians"] == 0 and pb.rows_with_graph == 0


def test_discrete_pmp_counts_its_jacobians():
    pb = RecordingPendulum()
    model = DiscretePMP(ControlEnv(pb), batch_size=8, n_iterations=2, n_eval_states=4, seed=0)
    pb.rows = pb.rows_with_graph = 0
    model.learn()
    counts = model.access_counts
    assert model.access_level == "jacobians"
    assert pb.rows == counts["dynamics_values"] + counts["rollout_evaluations"]
    assert pb.rows_with_graph == counts["jacobians"] > 0
    assert counts["total"] == model.num_timesteps


class NoDynamicsPendulum(PendulumProblem):
    """Only the declared problem is left: the costs ``l``, ``g`` (the user's own formulas,
    SPEC §8) work; everything that reveals ``f`` raises."""

    def _refuse(self, *args, **kwargs):
        raise AssertionError("predict touched the true system")

    dynamics = dynamics_jacobian_u = optimal_control = _refuse
    reduced_hamiltonian = hamiltonian = integrate_interval = _refuse


def test_predict_never_touches_the_true_dynamics(tmp_path):
    model = NeuralPMP("Pendulum-cont", **TINY).learn()
    model.save(tmp_path / "m.zip")
    blind = NeuralPMP.load(tmp_path / "m.zip")  # rebuilt problem, then blinded
    blind._problem.__class__ = NoDynamicsPendulum
    obs = np.random.default_rng(0).uniform(-0.1, 0.1, size=(3, 2)).astype(np.float32)
    for mode in ("sweep_feedback_midpoint", "open_loop"):
        blind.control_mode = mode
        state = None
        for k in range(blind.problem.num_steps):
            actions, state = blind.predict(obs, state=state, episode_start=np.full(3, k == 0))
            assert actions.shape == (3, 1) and np.all(np.isfinite(actions))
