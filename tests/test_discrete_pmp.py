"""DiscretePMP (paper §3): adjoint math against autograd and Riccati, training, SB3 API."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import pmp_agents
from pmp_agents import DiscretePMP
from pmp_agents.discrete_pmp import discrete_adjoint, euler_rollout, pmp_loss
from pmp_agents.envs import ControlEnv, LQRUnevenProblem, PendulumProblem
from pmp_agents.evaluation import rollout_model

torch.set_num_threads(1)


def _test_states(problem, n=2000, seed=0):
    return problem.sample_initial_states(n, "test", np.random.default_rng(seed))


def _gap(model, problem, q0):
    j_star = problem.riccati().cost(q0.numpy()[:, 0]).mean()
    return model.evaluate(q0)["cost"] / j_star - 1.0


# ---------------------------------------------------------------------------- the math
@pytest.mark.parametrize(
    "problem",
    [
        LQRUnevenProblem(r=0.1, s=0.5),
        LQRUnevenProblem(r=0.0, s=0.0, grid=[0.0, 0.5, 2.0, 2.25, 5.0, 8.0]),
        PendulumProblem(horizon=0.5, dt=0.1),
    ],
    ids=["lqr", "lqr-r0-other-grid", "pendulum"],
)
def test_duration_times_hu_equals_autograd_dj_du(problem):
    gen = torch.Generator().manual_seed(0)
    q0 = _test_states(problem, 7)
    u = 0.5 * torch.randn(7, problem.num_steps, problem.control_dim, generator=gen)
    u = u.double().requires_grad_(True)
    traj = euler_rollout(problem, q0, u)
    _, h_u = discrete_adjoint(problem, traj, create_graph=False)
    (dj_du,) = torch.autograd.grad(traj.total_cost.sum(), u)
    expected = traj.durations[None, :, None] * h_u
    torch.testing.assert_close(dj_du, expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("r,s", [(0.1, 0.0), (1.0, 0.7), (0.01, 2.0)])
def test_adjoint_costates_equal_riccati_costates(r, s):
    problem = LQRUnevenProblem(r=r, s=s)
    ric = problem.riccati()
    q0 = _test_states(problem, 50)
    q_star, u_star, p_star = ric.trajectory(q0.numpy()[:, 0])
    traj = euler_rollout(problem, q0, torch.as_tensor(u_star)[..., None])
    p, h_u = discrete_adjoint(problem, traj, create_graph=False)
    np.testing.assert_allclose(traj.states.detach()[..., 0].numpy(), q_star, atol=1e-12)
    np.testing.assert_allclose(p[..., 0].numpy(), p_star, rtol=0, atol=1e-6)
    # H_u = 0 along the Riccati solution (PMP's stationarity condition)
    assert h_u.abs().max().item() < 1e-9
    np.testing.assert_allclose(traj.total_cost.detach().numpy(), ric.cost(q0[:, 0].numpy()))


def test_hu_zero_at_riccati_solution_r0():
    problem = LQRUnevenProblem()  # the paper's r = s = 0
    ric = problem.riccati()
    q0 = _test_states(problem, 20)
    _, u_star, _ = ric.trajectory(q0.numpy()[:, 0])
    np.testing.assert_allclose(u_star[:, 0], -q0[:, 0].numpy())  # u_0 = -q_0 / Δ_1, Δ_1 = 1
    traj = euler_rollout(problem, q0, torch.as_tensor(u_star)[..., None])
    _, h_u = discrete_adjoint(problem, traj)
    assert h_u.abs().max().item() < 1e-12
    # a perturbed plan is not stationary
    u_bad = torch.as_tensor(u_star)[..., None].clone()
    u_bad[:, 0] *= 0.9
    _, h_bad = discrete_adjoint(problem, euler_rollout(problem, q0, u_bad))
    assert h_bad.abs().max().item() > 1e-2


def test_pmp_loss_gradient_flows_through_the_adjoint():
    """With r = 0, H_u = p_{k+1} does not contain u_k: all signal comes via p(q(u))."""
    problem = LQRUnevenProblem(r=0.0)
    q0 = _test_states(problem, 3)
    u = torch.full((3, problem.num_steps, 1), 0.3, dtype=torch.float64, requires_grad=True)
    loss = pmp_loss(discrete_adjoint(problem, euler_rollout(problem, q0, u))[1])
    (grad,) = torch.autograd.grad(loss, u)
    assert torch.isfinite(grad).all()  # H_u,N-1 = p_N = 0 exactly: no NaN from the norm
    eps, fd = 1e-6, torch.zeros_like(u)
    for b in range(3):
        for k in range(problem.num_steps):
            up, um = u.detach().clone(), u.detach().clone()
            up[b, k] += eps
            um[b, k] -= eps
            lp = pmp_loss(discrete_adjoint(problem, euler_rollout(problem, q0, up), False)[1])
            lm = pmp_loss(discrete_adjoint(problem, euler_rollout(problem, q0, um), False)[1])
            fd[b, k] = (lp - lm) / (2 * eps)
    torch.testing.assert_close(grad, fd, rtol=1e-6, atol=1e-7)
    assert grad[:, :3].abs().min() > 0  # u_0..u_2 get a gradient; u_3 has no effect
    assert grad[:, 3].abs().max() == 0


def test_detached_costates_give_no_training_signal_at_r0():
    """The ablation that treats p as a constant cannot train the paper's r = 0 case."""
    detached = DiscretePMP(LQRUnevenProblem(r=0.0), differentiate_costates=False, batch_size=16)
    full = DiscretePMP(LQRUnevenProblem(r=0.0), batch_size=16)
    assert detached.learn(1).training_history[-1]["grad_norm"] == 0.0
    assert full.learn(1).training_history[-1]["grad_norm"] > 0.0


def test_rollout_input_errors():
    problem = LQRUnevenProblem()
    with pytest.raises(ValueError, match=r"q0 must be a tensor \[B, 1\]"):
        euler_rollout(problem, torch.zeros(3), torch.zeros(3, 4, 1))
    with pytest.raises(ValueError, match=r"controls must be a tensor \[B=3, N=4, m=1\]"):
        euler_rollout(problem, torch.zeros(3, 1), torch.zeros(3, 5, 1))


# ---------------------------------------------------------------------------- training
@pytest.mark.parametrize("r", [0.0, 0.1])
def test_short_training_approaches_riccati(r):
    """Fast version of the paper-settings test: 40 iterations × 400 states."""
    problem = LQRUnevenProblem(r=r)
    model = DiscretePMP(problem, batch_size=400, n_iterations=40, n_eval_states=50, seed=0)
    q0 = _test_states(problem, 500)
    before = _gap(model, problem, q0)
    model.learn()
    gap = _gap(model, problem, q0)
    assert before > 1.0  # untrained: > 100 % above the optimum
    assert 0.0 <= gap < 0.03, gap
    # counted (SPEC §8): every Euler point of every gradient step is a value + a Jacobian
    # (1 + n + m = 3), and the validation rollouts every 10 iterations (50 states × 4 steps,
    # plus their Euler-model losses, 3 per point) are counted too
    per_eval = 50 * 4 * 1 + 50 * 4 * 3
    assert model.num_timesteps == 40 * 400 * 4 * 10 * 3 + 4 * per_eval
    counts = model.access_counts
    assert counts["total"] == model.num_timesteps
    assert counts["jacobians"] == 40 * 400 * 4 * 10 + 4 * 50 * 4
    assert len(model.training_history) == 40


@pytest.mark.slow
@pytest.mark.parametrize("r", [0.0, 0.1])
def test_paper_settings_cost_within_one_percent_of_riccati(r):
    problem = LQRUnevenProblem(r=r)
    model = DiscretePMP(problem, seed=0).learn()  # 100 iterations × 1600 states
    q0 = _test_states(problem)
    gap = _gap(model, problem, q0)
    assert 0.0 <= gap < 0.01, gap
    if r > 0:  # controls are unique only for r > 0 (with r = s = 0, u_{N-1} is arbitrary)
        _, u_star, _ = problem.riccati().trajectory(q0.numpy()[:, 0])
        np.testing.assert_allclose(model.plan(q0)[..., 0].numpy(), u_star, atol=0.1)


@pytest.mark.parametrize("loss", ["cost", "pmp"])
def test_other_problem_and_cost_loss_train(loss):
    """Any control problem with a time grid: Pendulum (RK4 env, Euler model)."""
    env = Monitor(pmp_agents.make("Pendulum-cont", horizon=0.5, dt=0.1))
    model = DiscretePMP(env, loss=loss, batch_size=64, n_iterations=10, n_eval_states=20, seed=1)
    start = model.evaluate()["cost"]
    model.learn()
    end = model.evaluate()
    assert np.isfinite(end["cost"]) and end["cost"] < start
    assert end["cost"] != end["cost_euler_model"]  # true RK4 dynamics vs the Euler model
    mean_reward, _ = evaluate_policy(model, env, n_eval_episodes=3)
    assert np.isfinite(mean_reward)


def test_non_finite_costs_are_diagnosed():
    class Exploding(LQRUnevenProblem):
        def running_cost(self, q, u):
            return super().running_cost(q, u) * float("nan")

    model = DiscretePMP(Exploding(), batch_size=8, n_eval_states=4)
    with pytest.raises(FloatingPointError, match="non-finite"):
        model.learn(1)


# ---------------------------------------------------------------------------- SB3 API
def _tiny(seed=0, **kw):
    kw.setdefault("env", LQRUnevenProblem(r=0.1))
    return DiscretePMP(batch_size=32, n_iterations=3, n_eval_states=8, seed=seed, **kw)


def test_same_seed_is_deterministic_and_other_seed_differs():
    a, b, c = _tiny(0).learn(), _tiny(0).learn(), _tiny(1).learn()
    q0 = _test_states(a.problem, 10)
    torch.testing.assert_close(a.plan(q0), b.plan(q0), rtol=0, atol=0)
    assert a.training_history[-1]["loss"] == b.training_history[-1]["loss"]
    assert not torch.equal(a.plan(q0), c.plan(q0))
    # set_random_seed after construction reseeds the training states too (SB3 convention)
    d, e = _tiny(0), _tiny(0)
    d.set_random_seed(5)
    e.set_random_seed(5)
    d.learn()
    e.learn()
    torch.testing.assert_close(d.plan(q0), e.plan(q0), rtol=0, atol=0)
    assert not torch.equal(d.plan(q0), a.plan(q0))


def test_save_load_round_trip(tmp_path):
    model = _tiny().learn()
    obs = _test_states(model.problem, 5).numpy().astype(np.float32)
    actions, state = model.predict(obs)
    path = tmp_path / "dpmp.zip"
    model.save(path)
    loaded = DiscretePMP.load(path)  # no env: the problem is rebuilt from the zip
    assert loaded.problem.config() == model.problem.config()
    loaded_actions, loaded_state = loaded.predict(obs)
    np.testing.assert_array_equal(actions, loaded_actions)
    np.testing.assert_array_equal(state, loaded_state)
    np.testing.assert_array_equal(model.predict(obs, state)[0], loaded.predict(obs, state)[0])
    # optimizer state is restored too: one more identical iteration on both
    model.learn(1, reset_num_timesteps=False)
    loaded.learn(1, reset_num_timesteps=False)
    start = np.ones(5, dtype=bool)
    np.testing.assert_array_equal(
        model.predict(obs, episode_start=start)[0], loaded.predict(obs, episode_start=start)[0]
    )
    assert loaded.num_timesteps == model.num_timesteps
    # SB3's policy-only save/load (BasePolicy.save, Policy.load) round-trips the network
    model.policy.save(tmp_path / "policy.pt")
    policy = type(model.policy).load(tmp_path / "policy.pt")
    q0 = torch.as_tensor(obs, dtype=torch.float64)
    torch.testing.assert_close(policy(q0), model.policy(q0), rtol=0, atol=0)
    # a zip of another algorithm: a clear error, not a missing-env one
    from stable_baselines3 import PPO

    PPO("MlpPolicy", pmp_agents.make("LQR-uneven"), n_steps=8, batch_size=8).save(tmp_path / "p")
    with pytest.raises(TypeError, match="saved by another algorithm"):
        DiscretePMP.load(tmp_path / "p.zip")
    # with an env of another grid: refused
    with pytest.raises(ValueError, match="time grid"):
        DiscretePMP.load(path, env=ControlEnv(LQRUnevenProblem(r=0.1, grid=[0, 1, 2, 3, 8])))


def test_predict_state_and_observe_time_follow_the_plan():
    problem = LQRUnevenProblem(r=0.1)
    model = _tiny(env=problem).learn()
    q0 = _test_states(problem, 6)
    plan = model.plan(q0).numpy()[..., 0]
    # recurrent state
    run = rollout_model(model, problem, q0, observe_time=False)
    np.testing.assert_allclose(run.controls[..., 0].numpy(), plan, rtol=1e-6)
    # observe_time observations give the same controls
    run_t = rollout_model(model, problem, q0, observe_time=True)
    np.testing.assert_allclose(run_t.controls.numpy(), run.controls.numpy())
    assert model.evaluate(q0)["cost"] == pytest.approx(run.total_cost.mean().item(), rel=1e-6)
    # SB3's evaluate_policy on an observe_time env returns -J
    env = Monitor(pmp_agents.make("LQR-uneven", r=0.1, observe_time=True))
    mean_reward, _ = evaluate_policy(model, env, n_eval_episodes=4)
    assert mean_reward < 0


def test_predict_errors_and_warning():
    model = _tiny()
    with pytest.raises(ValueError, match=r"observation must have shape \[n_envs, 1\]"):
        model.predict(np.zeros((2, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="without a recurrent state"):
        model.predict(np.array([[0.5, 0.25]], dtype=np.float32))  # t = 2 > 0, no state
    with pytest.raises(ValueError, match="not on the time grid"):
        model.predict(np.array([[0.5, 0.3]], dtype=np.float32))
    with pytest.raises(ValueError, match=r"outside 0\.\.3"):
        model.predict(np.array([[0.5]], dtype=np.float32), state=np.array([[4.0, 0.5]]))
    with pytest.raises(ValueError, match="state must be"):
        model.predict(np.array([[0.5]], dtype=np.float32), state=np.zeros((1, 5)))
    single, _ = model.predict(np.array([0.5], dtype=np.float32))
    assert single.shape == (1,)
    with pytest.warns(UserWarning, match="without `state`"):
        model.predict(np.array([0.5], dtype=np.float32))


def test_bad_constructor_inputs():
    with pytest.raises(ValueError, match="loss must be one of"):
        DiscretePMP("LQR-uneven", loss="mse")
    with pytest.raises(ValueError, match="batch_size must be a positive integer"):
        DiscretePMP("LQR-uneven", batch_size=0)
    with pytest.raises(ValueError, match="valid ids"):
        DiscretePMP("LQR-unevn")
    with pytest.raises(TypeError, match="control problem"):
        DiscretePMP(gym.make("Pendulum-v1"))
    venv = VecNormalize(DummyVecEnv([lambda: ControlEnv(LQRUnevenProblem())]))
    with pytest.raises(ValueError, match="VecNormalize"):
        DiscretePMP(venv)
    normalised = gym.wrappers.NormalizeObservation(ControlEnv(LQRUnevenProblem()))
    with pytest.raises(ValueError, match="NormalizeObservation"):
        DiscretePMP(normalised)
    with pytest.raises(ValueError, match="NormalizeObservation"):
        DiscretePMP(DummyVecEnv([lambda: normalised]))
    with pytest.raises(ValueError, match="needs an env"):
        DiscretePMP()


def test_construction_forms_and_env_kwargs():
    a = DiscretePMP("LQR-uneven", env_kwargs={"r": 0.1})
    b = DiscretePMP("ControlSequencePolicy", pmp_agents.make("LQR-uneven", r=0.1))
    c = DiscretePMP(policy="MlpPolicy", env=LQRUnevenProblem(r=0.1))
    for m in (a, b, c):
        assert m.problem.r == 0.1 and m.policy.num_steps == 4


def test_callbacks_logging_and_progress_bar(tmp_path):
    class Count(BaseCallback):
        def _on_step(self):  # stop within the second iteration (SB3's schedule: one call
            return self.num_timesteps < 1.5 * self.model.timesteps_per_iteration  # per step)

    model = _tiny(tensorboard_log=str(tmp_path / "tb"))
    model.learn(callback=Count(), progress_bar=True)
    # stopped in iteration 2: both iterations' evaluations are credited, then the last eval
    assert model._iterations == 2
    assert model.num_timesteps == model.access_counts["total"]
    assert list((tmp_path / "tb").rglob("events.out.tfevents*"))
    model = _tiny()
    model.set_logger(configure(str(tmp_path / "csv"), ["csv"]))
    model.learn()
    header = (tmp_path / "csv" / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("train/loss_pmp", "train/cost", "eval/cost", "time/iteration_s"):
        assert key in header


# ---------------------------------------------------------------------------- the study
def test_constant_gain_minus_q_is_optimal_for_r0_but_not_for_r01():
    from pmp_agents.benchmark.lqr_study import best_constant_gain

    for r, optimal in ((0.0, True), (0.1, False)):
        problem = LQRUnevenProblem(r=r)
        q0 = _test_states(problem, 100)
        j_star = problem.riccati().cost(q0.numpy()[:, 0]).mean()
        k, j = best_constant_gain(problem, q0)
        if optimal:  # u = -q/Δ_1 = -q reaches 0 at t = 1 and stays
            assert k == pytest.approx(1.0, abs=1e-6)
            assert j == pytest.approx(j_star, rel=1e-10)
        else:  # K_0 != K_1: no time-invariant gain is optimal
            assert j > j_star * (1 + 1e-5)


@pytest.mark.slow
def test_lqr_study_smoke(tmp_path):
    from pmp_agents.benchmark import lqr_study

    docs = tmp_path / "docs" / "study.md"
    argv = ["--out", str(tmp_path / "out"), "--docs", str(docs), "--r", "0.1", "--n-test", "50"]
    # SAC starts learning after 500 steps: 520 steps = 20 updates, enough for a smoke run
    argv += ["--ppo-steps", "512", "--sac-steps", "520", "--dpmp-iterations", "3"]
    results = lqr_study.main(argv)
    names = [row["name"] for row in results["r"]["0.1"]["rows"]]
    assert any(n.startswith("PPO observing (q, t/T)") for n in names)
    assert any(n.startswith("SAC observing q") for n in names)
    text = docs.read_text()
    assert "## r = 0.1" in text and "Conclusion" in text
    assert (tmp_path / "docs" / "study" / "r0.1.png").exists()
    assert (tmp_path / "out" / "results.json").exists()
    docs.unlink()
    lqr_study.main(["--from-json", str(tmp_path / "out" / "results.json"), "--docs", str(docs)])
    assert docs.read_text() == text  # re-rendered from the JSON without rerunning
