"""NeuralPMP training: phases, loss terms, determinism, robustness (tiny budgets)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback

from pmp_agents.evaluation import rollout_model
from pmp_agents.neural_pmp import NeuralPMP

#: a tiny configuration: every code path, a few iterations
TINY = dict(
    seed=0,
    forward_iterations=6,
    backward_iterations=3,
    warmup_iterations=2,
    search_interval=2,
    search_states=4,
    search_samples=8,
    search_rounds=1,
    act_search_rounds=1,
    act_search_samples=4,
    n_eval_states=8,
    eval_interval=3,
    n_train_states=64,
    gradient_steps=1,
    distill_steps=2,
)


#: the paper preset has no warm-up
TINY_PAPER = dict(TINY, warmup_iterations=0)


class RecordLosses(BaseCallback):
    """Copies the logger's values of every iteration (before they are dumped)."""

    def __init__(self):
        super().__init__()
        self.rows: list[dict[str, float]] = []

    def _on_step(self) -> bool:
        self.rows.append(dict(self.model.logger.name_to_value))
        return True


def _weights(model: NeuralPMP) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in model.policy.parameters()])


def test_phases_and_random_hamiltonian():
    model = NeuralPMP("Pendulum-cont", **TINY)
    assert model.completed_phases == ()  # the Random Hamiltonian
    q0 = model.problem.sample_initial_states(5, "test", np.random.default_rng(0))
    q_hat, p_hat = model.learned_flow(q0)
    assert q_hat.shape == (5, 21, 2) and p_hat.shape == (5, 21, 2)
    model.learn(phase="forward")
    assert model.completed_phases == ("forward",)
    assert not model.policy.use_decoder_hamiltonian
    model.learn(phase="backward")
    assert model.completed_phases == ("forward", "backward")
    assert model.policy.use_decoder_hamiltonian  # acting flow is h_λ after phase 2
    with pytest.raises(ValueError, match="valid phases"):
        model.learn(phase="sideways")


def test_cartpole_local_fit_options_learn_the_local_drift():
    """Linear skip + local dynamics loss (ours defaults): the structured net's drift a(q)
    and input matrix B(q) at test states get closer to the true f than without them."""
    torch.set_num_threads(1)
    kw = dict(TINY, forward_iterations=40, warmup_iterations=20, keep_best=False)
    errs = []
    for extra in (
        dict(local_dynamics_fit=0.0, policy_kwargs={"hamiltonian_linear_skip": False}),
        {},
    ):
        model = NeuralPMP("CartPole-cont", **kw, **extra).learn(phase="forward")
        pb = model.problem
        q = pb.sample_initial_states(64, "test", np.random.default_rng(1))
        with torch.no_grad():
            a, b_mat, _ = model.policy.hamiltonian.parts(q)
        zero = torch.zeros(64, 1, dtype=q.dtype)
        err_a = (a - pb.dynamics(q, zero)).pow(2).mean().sqrt()
        err_b = (b_mat - pb.dynamics_jacobian_u(q, zero)).pow(2).mean().sqrt()
        errs.append((float(err_a), float(err_b)))
    assert model.policy.hamiltonian.skip is not None
    assert model._local_memory is not None and model._local_memory.shape[1] == 4 + 1 + 4 + 1
    # tiny budget (40 iterations): drift error 0.50 -> 0.07, B error 7.8 -> 1.1; the full
    # budget reaches 0.8 % / 0.25 % (findings notes)
    assert errs[1][0] < 0.6 * errs[0][0], errs
    assert errs[1][1] < 0.8 * errs[0][1], errs


def test_closed_loop_replay_stores_tuples_of_the_controlled_system():
    """closed_loop_replay (option): extra (f, l) tuples at states the model's own closed
    loop visits, counted as timesteps."""
    torch.set_num_threads(1)
    kw = dict(TINY, forward_iterations=6, warmup_iterations=2, keep_best=False)
    counts = []
    for every in (0, 2):
        model = NeuralPMP("CartPole-cont", closed_loop_replay=every, **kw)
        model.learn(phase="forward")
        counts.append(model.num_timesteps)
    assert counts[1] > counts[0], counts


def test_backward_needs_forward():
    model = NeuralPMP("Pendulum-cont", **TINY)
    with pytest.raises(RuntimeError, match="needs a model that completed phase 1"):
        model.learn(phase="backward")


@pytest.mark.parametrize("preset", ["paper", "ours"])
def test_phase1_lowers_hamiltonian_losses(preset):
    base = TINY_PAPER if preset == "paper" else TINY
    kw = dict(base, forward_iterations=40, eval_interval=1000, keep_best=False)
    model = NeuralPMP("Pendulum-cont", preset=preset, **kw)
    rec = RecordLosses()
    model.learn(phase="forward", callback=rec)
    keys = ["train/loss_hamiltonian"]
    if preset == "ours":
        keys += ["train/loss_gradient_matching"]  # (distillation targets move with the search)
    for key in keys:
        values = [r[key] for r in rec.rows if key in r]
        assert len(values) >= 10, key
        first, last = np.mean(values[:5]), np.mean(values[-5:])
        assert last < first, (key, first, last)


def test_paper_preset_terms_are_logged_and_counted():
    model = NeuralPMP("Pendulum-cont", preset="paper", **TINY_PAPER)
    rec = RecordLosses()
    model.learn(callback=rec)
    seen = set().union(*rec.rows)
    for key in (
        "train/loss_adjoint_prior",
        "train/loss_terminal",
        "train/loss_hamiltonian",
        "train/hamiltonian_residual",
        "train/loss_recon_start",
        "train/loss_recon_end",
        "train/kl",
    ):
        assert key in seen, key
    # phase 1 stores one tuple per flow node (batch 32 x 21 nodes), phase 2 encodes 32 states
    assert model.num_timesteps == 6 * 32 * 21 + 3 * 32
    assert model.control_mode == "open_loop"


def test_same_seed_same_losses_and_weights():
    runs = []
    kw = dict(TINY, forward_iterations=4, backward_iterations=2)
    for _ in range(2):
        model = NeuralPMP("Pendulum-cont", **kw)
        rec = RecordLosses()
        model.learn(callback=rec)
        runs.append((rec.rows, _weights(model)))
    (rows_a, w_a), (rows_b, w_b) = runs
    assert torch.equal(w_a, w_b)
    assert [r.get("train/loss_hamiltonian") for r in rows_a] == [
        r.get("train/loss_hamiltonian") for r in rows_b
    ]
    other = NeuralPMP("Pendulum-cont", **dict(kw, seed=1))
    other.learn()
    assert not torch.equal(w_a, _weights(other))


def test_budget_split_between_phases():
    kw = dict(TINY_PAPER, backward_budget_fraction=0.1)
    model = NeuralPMP("Pendulum-cont", preset="paper", **kw)
    model.learn(total_timesteps=3000)
    assert model.completed_phases == ("forward", "backward")
    assert model.num_timesteps >= 3000
    assert model._iterations["backward"] >= 1


def test_nan_in_the_flow_stops_with_a_diagnosis():
    model = NeuralPMP("Pendulum-cont", preset="paper", **TINY_PAPER)
    with torch.no_grad():
        model.policy.hamiltonian.net[0].weight[0, 0] = float("nan")
    before = _weights(model).clone()
    with pytest.raises(FloatingPointError, match=r"not finite.*iteration 0.*lower the learning"):
        model.learn(phase="forward")
    after = _weights(model)
    same = (before == after) | (torch.isnan(before) & torch.isnan(after))
    assert bool(same.all())  # nothing was trained on the NaN


def test_control_mode_validation():
    model = NeuralPMP("Pendulum-cont", **TINY)
    assert model.control_mode in NeuralPMP.CONTROL_MODES
    model.control_mode = "open_loop_midpoint"
    with pytest.raises(ValueError, match="valid modes"):
        model.control_mode = "telepathy"
    with pytest.raises(ValueError, match="valid modes"):
        NeuralPMP("Pendulum-cont", control_mode="nope", **TINY)


@pytest.fixture(scope="module")
def trained_tiny() -> NeuralPMP:
    model = NeuralPMP("Pendulum-cont", **TINY)
    model.learn()
    return model


def test_every_control_mode_acts_in_closed_loop(trained_tiny):
    model = trained_tiny
    pb = model.problem
    q0 = pb.sample_initial_states(6, "test", np.random.default_rng(0))
    for mode in NeuralPMP.CONTROL_MODES:
        model.control_mode = mode
        res = rollout_model(model, pb, q0)
        u = res.controls
        assert u.shape == (6, 20, 1) and bool(torch.isfinite(res.total_cost).all()), mode
        assert bool((u.abs() <= 2.0 + 1e-9).all()), mode


def test_resolving_refinement_never_raises_the_predicted_cost(trained_tiny):
    model = trained_tiny
    pb = model.problem
    q = pb.sample_initial_states(5, "test", np.random.default_rng(2))
    h = model.policy.acting_hamiltonian
    with torch.no_grad():
        p = model.policy.adjoint(q)
    for k0 in (0, 7):
        j0, _ = model._predicted_cost(h, q, p, False, k0)
        p_new = model._refine_costate(q, p, k0)
        j1, _ = model._predicted_cost(h, q, p_new, False, k0)
        assert bool((j1 <= j0 + 1e-12).all()) and bool((j1 < j0).any()), (j0, j1)
    assert all(prm.requires_grad for prm in h.parameters())


def test_open_loop_follows_the_learned_flow():
    """Open loop acts with u* along exactly the flow that learned_flow returns."""
    model = NeuralPMP("Pendulum-cont", control_mode="open_loop", **TINY)
    model.learn(phase="forward")
    pb = model.problem
    q0 = pb.sample_initial_states(4, "test", np.random.default_rng(0))
    q_hat, p_hat = model.learned_flow(q0)
    res = rollout_model(model, pb, q0)
    expected = pb.optimal_control(q_hat[:, :-1].reshape(-1, 2), p_hat[:, :-1].reshape(-1, 2))
    assert torch.allclose(res.controls.reshape(-1, 1), expected, atol=1e-5)


@pytest.mark.slow
def test_pendulum_true_dynamics_target():
    """Default NeuralPMP ('ours', paper settings) within 10 % of the oracle J* = 1.606."""
    torch.manual_seed(0)
    model = NeuralPMP("Pendulum-cont", seed=0)
    model.learn()
    pb = model.problem
    q0 = pb.sample_initial_states(300, "test", np.random.default_rng(0))
    cost = float(rollout_model(model, pb, q0).total_cost.mean())
    assert cost < 1.1 * 1.606, cost


@pytest.mark.slow
def test_cartpole_true_dynamics_target():
    """Default NeuralPMP ('ours', paper settings) on the unstable CartPole-cont within 10 %
    of the oracle on the same test states (SPEC §6 J* = 2.63e-4 on 2000 states)."""
    from pmp_agents.baselines.oracle import solve_oracle

    torch.manual_seed(0)
    model = NeuralPMP("CartPole-cont", seed=0)
    model.learn()
    pb = model.problem
    q0 = pb.sample_initial_states(300, "test", np.random.default_rng(0))
    cost = float(rollout_model(model, pb, q0).total_cost.mean())
    best = float(solve_oracle(pb, q0).total_cost.mean())
    assert cost < 1.1 * best, (cost, best)
