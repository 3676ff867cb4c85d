"""NeuralPMP training: phases, loss terms, budgets, determinism, robustness (tiny budgets)."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback

from pmp_agents.baselines import solve_oracle
from pmp_agents.evaluation import rollout_model
from pmp_agents.neural_pmp import NeuralPMP

#: a tiny configuration: every code path, a few iterations
TINY = dict(
    seed=0,
    forward_iterations=6,
    backward_iterations=3,
    warmup_iterations=2,
    search_interval=3,
    n_train_states=64,
    batch_size=8,
    local_samples=8,
    n_validation_states=4,
    eval_interval=3,
    gradient_steps=1,
)

#: the paper preset has no warm-up
TINY_PAPER = dict(TINY, warmup_iterations=0)


class RecordLosses(BaseCallback):
    """Copies the logger's values at every rollout end (before they are dumped)."""

    def __init__(self):
        super().__init__()
        self.rows: list[dict[str, float]] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.rows.append(dict(self.model.logger.name_to_value))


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
    assert model.policy.acting_hamiltonian is model.policy.hamiltonian
    steps = model.num_timesteps
    model.learn(phase="backward", reset_num_timesteps=False)
    assert model.completed_phases == ("forward", "backward")
    assert model.policy.acting_hamiltonian is model.policy.decoder_hamiltonian
    assert model.num_timesteps == steps  # phase 2 evaluates no f: no timesteps


def test_backward_needs_forward():
    model = NeuralPMP("Pendulum-cont", **TINY)
    with pytest.raises(RuntimeError, match="phase='backward' needs a model that completed"):
        model.learn(phase="backward")
    with pytest.raises(ValueError, match="unknown phase"):
        model.learn(phase="sideways")


@pytest.mark.parametrize("preset", ["paper", "ours"])
def test_phase1_lowers_its_losses(preset):
    kw = dict(TINY_PAPER if preset == "paper" else TINY, forward_iterations=40, eval_interval=40)
    kw["search_interval"] = 20
    model = NeuralPMP("Pendulum-cont", preset=preset, **kw)
    rec = RecordLosses()
    model.learn(phase="forward", callback=rec)
    key = "train/loss_hamiltonian" if preset == "paper" else "train/loss_dynamics_fit"
    values = [r[key] for r in rec.rows if key in r]
    assert len(values) > 10
    assert np.mean(values[-5:]) < np.mean(values[:5])


def test_paper_preset_terms_are_logged_and_counted():
    model = NeuralPMP("Pendulum-cont", preset="paper", **TINY_PAPER)
    rec = RecordLosses()
    model.learn(phase="forward", callback=rec)
    row = rec.rows[-1]
    for key in ("loss_adjoint_prior", "loss_terminal", "loss_hamiltonian", "loss_input_gain"):
        assert np.isfinite(row[f"train/{key}"]), key
    counts = model.access_counts
    # every node of the 8 flows per iteration: f_u by differences (m + 1 = 2) and f(q, û)
    per_iteration = 8 * 21 * 3
    evals = model._forward_estimate(0) - 0  # the validation rollouts (no scales in paper)
    assert counts["dynamics_values"] == 6 * per_iteration
    assert counts["rollout_evaluations"] == 2 * evals  # at iterations 3 and 6
    assert counts["jacobians"] == 0 and model.num_timesteps == counts["total"]


def test_budget_is_respected_and_spent():
    model = NeuralPMP("Pendulum-cont", **dict(TINY, forward_iterations=10_000, search_interval=99))
    budget = 15_000
    model.learn(budget, phase="forward")
    per_iteration = model._forward.iteration_cost()
    assert budget - per_iteration - model._evaluation_cost() <= model.num_timesteps <= budget
    assert model.num_timesteps == model.access_counts["total"]
    with pytest.raises(ValueError, match="below one phase-1 iteration"):
        NeuralPMP("Pendulum-cont", **TINY).learn(100)


def test_a_budget_that_ends_inside_the_warm_up_warns_and_names_enough():
    """MountainCarLong-cont at 160k ended inside the warm-up (session 13): no P_φ, no search.
    The warning says so with the rollouts' share and a budget that gets past it, which does."""
    kw = dict(TINY, forward_iterations=10_000, warmup_iterations=20, search_interval=5)
    with pytest.warns(UserWarning, match=r"inside the 20-iteration warm-up") as caught:
        short = NeuralPMP("Pendulum-cont", **kw).learn(8_000, phase="forward")
    assert short._iterations["forward"] <= 20
    (record,) = [w for w in caught if "warm-up" in str(w.message)]
    message = str(record.message)
    assert record.filename == __file__  # points at the caller of learn
    rollouts = f"{short.access_counts['rollout_evaluations']:,} of the {short.num_timesteps:,}"
    assert rollouts in message, message
    needed = int(re.search(r">= about ([\d,]+)", message).group(1).replace(",", ""))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        enough = NeuralPMP("Pendulum-cont", **kw).learn(needed, phase="forward")
    assert enough._iterations["forward"] > 20


def test_same_seed_same_losses_and_weights():
    kw = dict(TINY, forward_iterations=5)
    runs = []
    for _ in range(2):
        model = NeuralPMP("Pendulum-cont", **kw)
        rec = RecordLosses()
        model.learn(callback=rec)
        loss = [r["train/loss_dynamics_fit"] for r in rec.rows if "train/loss_dynamics_fit" in r]
        runs.append((_weights(model), loss[-1], model.num_timesteps))
    assert torch.equal(runs[0][0], runs[1][0])
    assert runs[0][1:] == runs[1][1:]
    other = NeuralPMP("Pendulum-cont", **dict(kw, seed=1)).learn()
    assert not torch.equal(runs[0][0], _weights(other))


def test_nan_in_the_flow_stops_with_a_diagnosis():
    model = NeuralPMP("Pendulum-cont", preset="paper", **TINY_PAPER)
    with torch.no_grad():
        for prm in model.policy.hamiltonian.parameters():
            prm.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="not finite .* phase 'forward'"):
        model.learn(phase="forward")


def test_control_mode_validation():
    with pytest.raises(ValueError, match="unknown control_mode 'nope'; valid: open_loop"):
        NeuralPMP("Pendulum-cont", control_mode="nope", **TINY)
    model = NeuralPMP("Pendulum-cont", **TINY)
    with pytest.raises(ValueError, match="unknown control_mode"):
        model.control_mode = "costate_feedback"


@pytest.fixture(scope="module")
def trained_tiny() -> NeuralPMP:
    return NeuralPMP("Pendulum-cont", **TINY).learn()


def test_every_control_mode_acts_in_closed_loop(trained_tiny):
    q0 = trained_tiny.problem.sample_initial_states(6, "test", np.random.default_rng(0))
    default = trained_tiny.control_mode
    try:
        for mode in NeuralPMP.CONTROL_MODES:
            trained_tiny.control_mode = mode
            j = rollout_model(trained_tiny, trained_tiny.problem, q0).total_cost
            assert j.shape == (6,) and bool(torch.isfinite(j).all()), mode
    finally:
        trained_tiny.control_mode = default


def test_open_loop_follows_the_learned_flow():
    """Open loop with left-end u*: the controls are u*(q̂_k, p̂_k) of the learned flow.

    Without the final fit: the refitted ``h_θ`` with the ``P_φ`` trained for the one before
    it gives, in this 6-iteration run, a flow that leaves the state space (``|q̂|`` 36),
    where the controller's interval-by-interval integration and the one-piece flow part by
    1e-4 (2e-8 without the fit)."""
    model = NeuralPMP("Pendulum-cont", **dict(TINY, final_fit_steps=0)).learn()
    model.control_mode = "open_loop"
    try:
        q0 = model.problem.sample_initial_states(3, "test", np.random.default_rng(0))
        q_hat, p_hat = model.learned_flow(q0)
        res = rollout_model(model, model.problem, q0)
        with torch.no_grad():
            expected = model.policy.control(
                q_hat[:, :-1].reshape(-1, 2), p_hat[:, :-1].reshape(-1, 2)
            )
        np.testing.assert_allclose(
            res.controls.reshape(-1, 1).numpy(), expected.numpy(), rtol=1e-5, atol=1e-5
        )
    finally:
        model.control_mode = "sweep_feedback_midpoint"


def _gap_on_validation_states(env_id: str, seed: int, n: int = 300) -> tuple[float, dict]:
    model = NeuralPMP(env_id, seed=seed).learn()
    pb = model.problem
    q0 = pb.sample_initial_states(n, "test", np.random.default_rng(12345)).double()
    j = float(rollout_model(model, pb, q0).total_cost.mean())
    return j / float(solve_oracle(pb, q0).total_cost.mean()) - 1.0, model.access_counts


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["Pendulum-cont", "CartPole-cont"])
def test_default_training_reaches_the_oracle_with_a_small_budget(env_id):
    """Default NeuralPMP (values of f only), seed 0, 300 validation states (the test
    distribution with another seed than the benchmark's): within 3 % of the oracle on the
    same states with fewer than 200k counted evaluations of f."""
    gap, counts = _gap_on_validation_states(env_id, seed=0)
    assert counts["jacobians"] == 0 and counts["total"] < 200_000, counts
    assert gap < 0.03, gap


#: a recorded short run of this version (torch 2.13.0, CPU): refactors must keep it
RECORDED = {
    # re-recorded for v0.3: scales within the fitted control span, declared l₀ in h_θ;
    # controls re-recorded for v0.6: the held control is the mean of u* at 2 nodes; all
    # re-recorded for v0.7: plan_queries=32 by default (f queried along the planned extremals)
    # re-recorded for v0.10: the final fit (here 150 steps) and its counted validation
    # re-recorded for session 30: Pendulum declares θ an angle, h_θ sees (sin θ, cos θ)
    # (with policy_kwargs={"hamiltonian_angle_dims": []} the v0.10 numbers come back exactly)
    "ours": (-5.391842741040134, 556.2529016133725, 7968, [-0.26979896426, -0.27525478601]),
    "paper": (-16.803199572455306, 613.6872272978458, 4304, [-0.01600826532, -0.01650056988]),
}


@pytest.mark.parametrize("preset", ["ours", "paper"])
def test_same_numbers_as_the_recorded_short_run(preset):
    """Behaviour is unchanged by a refactor: the same seed gives the recorded weights, counts
    and controls (re-record only for a deliberate change of the method, and say so)."""
    model = NeuralPMP("Pendulum-cont", preset=preset, **(TINY if preset == "ours" else TINY_PAPER))
    model.learn()
    w = _weights(model)
    actions, _ = model.predict(np.array([[0.01, -0.02], [0.03, 0.0]], np.float32))
    w_sum, w_abs, steps, expected = RECORDED[preset]
    assert model.num_timesteps == steps
    assert float(w.sum()) == pytest.approx(w_sum, rel=1e-9, abs=1e-9)
    assert float(w.abs().sum()) == pytest.approx(w_abs, rel=1e-9)
    np.testing.assert_allclose(actions.ravel(), expected, rtol=1e-6, atol=1e-7)
