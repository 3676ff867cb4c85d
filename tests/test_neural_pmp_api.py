"""NeuralPMP's Stable-Baselines3 API: construction, predict, save/load, callbacks, logging."""

from __future__ import annotations

import json
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import pmp_agents
from pmp_agents.neural_pmp import NeuralPMP
from tests.test_neural_pmp import TINY


@pytest.fixture(scope="module")
def model() -> NeuralPMP:
    m = NeuralPMP("Pendulum-cont", **TINY)
    m.learn()
    return m


def test_construction_variants():
    env = gym.make("Pendulum-cont")
    for m in (
        NeuralPMP(env, **TINY),
        NeuralPMP(policy="HamiltonianPolicy", env=env, **TINY),
        NeuralPMP("HamiltonianPolicy", "Pendulum-cont", **TINY),
        NeuralPMP(DummyVecEnv([lambda: gym.make("Pendulum-cont")] * 2), **TINY),
        pmp_agents.NeuralPMP("CartPole-cont", **TINY),
    ):
        assert m.problem.horizon == 1.0 and m.get_env() is not None
    assert m.problem.state_dim == 4


def test_bad_envs_are_rejected_with_clear_errors():
    with pytest.raises(ValueError, match="unknown env id 'Nope-v0'; valid ids: Pendulum-cont"):
        NeuralPMP("Nope-v0")
    with pytest.raises(TypeError, match="no control problem.*missing"):
        NeuralPMP(gym.make("Pendulum-v1"))
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-cont")]))
    with pytest.raises(ValueError, match="VecNormalize"):
        NeuralPMP(venv)
    stacked = gym.wrappers.FrameStackObservation(gym.make("Pendulum-cont"), 2)
    with pytest.raises(ValueError, match="FrameStack"):
        NeuralPMP(stacked)

    class Half:
        state_dim = 2

    env = gym.make("Pendulum-cont")
    env.unwrapped.problem = Half()
    with pytest.raises(TypeError, match=r"lacks the control-problem members \['control_dim'"):
        NeuralPMP(env)
    with pytest.raises(ValueError, match="unknown preset"):
        NeuralPMP("Pendulum-cont", preset="nope")
    with pytest.raises(ValueError, match="unknown solver 'leapfrog'; valid: rk4"):
        NeuralPMP("Pendulum-cont", solver="leapfrog")
    with pytest.raises(TypeError, match=r"unknown NeuralPMP argument\(s\) \['nodes'\]; valid"):
        NeuralPMP("Pendulum-cont", nodes=3)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1; received 0"):
        NeuralPMP("Pendulum-cont", batch_size=0)
    with pytest.raises(ValueError, match="gradient_matching=1.0 differentiates the true"):
        NeuralPMP("Pendulum-cont", gradient_matching=1.0)

    class NoWeights(pmp_agents.envs.PendulumProblem):
        control_weights = None

    with pytest.raises(ValueError, match="declares control_weights R > 0"):
        NeuralPMP(pmp_agents.ControlEnv(NoWeights()))


@pytest.mark.parametrize("mode", ["sweep_feedback_midpoint", "open_loop"])
def test_predict_shapes_single_and_vectorised(model, mode):
    n, m = 2, 1
    default = model.control_mode
    model.control_mode = mode
    try:
        _check_predict_shapes(model, mode, n, m)
    finally:
        model.control_mode = default


def _check_predict_shapes(model, mode, n, m):
    # sweep modes carry the plan (q̂_k, p̂_k, S_k) of all N = 20 intervals; others (q̂, p̂)
    width = 1 + 20 * (2 * n + n * n) if mode.startswith("sweep") else 1 + 2 * n
    action, state = model.predict(np.zeros(n, dtype=np.float32))
    assert action.shape == (m,) and state.shape == (1, width)
    obs = np.zeros((3, n), dtype=np.float32)
    actions, state = model.predict(obs)
    assert actions.shape == (3, m) and actions.dtype == np.float32
    assert state.shape == (3, width) and np.all(state[:, 0] == 1)
    actions2, state2 = model.predict(obs, state=state, episode_start=np.zeros(3, bool))
    assert np.all(state2[:, 0] == 2)
    # episode_start resets a row to k = 0
    _, state3 = model.predict(obs, state=state2, episode_start=np.array([True, False, False]))
    assert state3[:, 0].tolist() == [1, 3, 3]
    with pytest.raises(ValueError, match="observation must have shape"):
        model.predict(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="state must have shape"):
        model.predict(obs, state=np.zeros((3, 2)))
    end = state.copy()
    end[:, 0] = 20
    with pytest.raises(ValueError, match="the episode of N=20 steps has ended"):
        model.predict(obs, state=end, episode_start=np.zeros(3, bool))


def test_predict_reads_time_from_observe_time_observations(model):
    env = gym.make("Pendulum-cont", observe_time=True)
    m2 = NeuralPMP(env, **TINY)
    m2.policy.load_state_dict(model.policy.state_dict())
    m2._completed = list(model._completed)
    m2.policy.use_decoder_hamiltonian = model.policy.use_decoder_hamiltonian
    obs = np.array([[0.01, 0.0, 0.25]], dtype=np.float32)  # t/T = 0.25 -> k = 5
    m2.control_mode = "open_loop"
    _, state = m2.predict(obs, state=np.zeros((1, 5)), episode_start=np.zeros(1, bool))
    assert state[0, 0] == 6
    # the sweep mode plans from the observed state at t_5 for the remaining 15 intervals
    m2.control_mode = "sweep_feedback_midpoint"
    a, state = m2.predict(obs)
    assert state[0, 0] == 6 and np.isfinite(a).all()
    plan = state[0, 1:].reshape(20, 2 + 2 + 4)
    assert np.all(plan[:5] == 0) and np.allclose(plan[5, :2], obs[0, :2], atol=1e-6)


def test_warns_once_when_state_is_never_passed_back(model):
    model._predict_warned = False
    model._calls_without_state = 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            model.predict(np.zeros((2, 2), dtype=np.float32))
    assert sum("state=None" in str(w.message) for w in caught) == 1


def test_save_load_predict_identical_and_continue(model, tmp_path):
    path = tmp_path / "npmp.zip"
    model.save(path)
    obs = model.problem.sample_initial_states(4, "test", np.random.default_rng(1)).numpy()
    a1, s1 = model.predict(obs.astype(np.float32))
    loaded = NeuralPMP.load(path)  # no env: predict still works
    a2, s2 = loaded.predict(obs.astype(np.float32))
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(s1, s2)
    assert loaded.completed_phases == model.completed_phases
    assert loaded.control_mode == model.control_mode and loaded.preset == model.preset
    for name in ("optimizer_hamiltonian", "optimizer_adjoint", "optimizer_backward"):
        assert getattr(loaded.policy, name).state_dict()["state"], name
    with pytest.raises(RuntimeError, match="no env"):
        loaded.learn(10)
    cont = NeuralPMP.load(path, env=gym.make("Pendulum-cont"))
    steps = cont.num_timesteps
    cont.learn(3_000, reset_num_timesteps=False, phase="forward")
    assert cont.num_timesteps > steps
    assert cont._iterations["forward"] > model._iterations["forward"]


def test_load_replaces_acting_settings_and_refuses_training_ones(model, tmp_path):
    """SB3's ``load(path, **kwargs)``: acting settings reach the config and the controller
    (session 18's ``load(..., act_replan_interval=0)`` had silently kept re-planning);
    a training setting raises and names itself."""
    path = tmp_path / "acting.zip"
    model.save(path)
    loaded = NeuralPMP.load(path, act_replan_interval=3)
    assert loaded.config.act_replan_interval == 3 and loaded._controller.replan_interval == 3
    assert NeuralPMP.load(path, control_mode="open_loop")._controller.width == 4
    with pytest.raises(ValueError, match=r"forward_iterations.*construct NeuralPMP"):
        NeuralPMP.load(path, forward_iterations=5)
    with pytest.raises(ValueError, match="act_replan_interval"):
        NeuralPMP.load(path, act_replan_interval=-1)
    with pytest.raises(ValueError, match="config"):
        NeuralPMP.load(path, config=model.config)


@pytest.mark.parametrize("version", [1, 2])
def test_load_of_an_older_format_fails_with_a_clear_message(model, tmp_path, version):
    """Zips of format 1 (pmp-agents 0.1: true-f_u acting, other nets) and format 2 (no
    control span) are refused with what was found, what is read and how to fix it."""
    path = tmp_path / "new.zip"
    model.save(path)
    old = tmp_path / "old.zip"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(old, "w") as dst:
        for item in src.infolist():
            raw = src.read(item.filename)
            if item.filename == "data":
                data = json.loads(raw)
                data["neural_pmp_format"] = version
                raw = json.dumps(data).encode()
            dst.writestr(item, raw)
    with pytest.raises(ValueError, match=f"format {version}; this version reads format 3.*retrain"):
        NeuralPMP.load(old)


def test_a_zip_saved_before_angle_dims_loads_with_the_nets_it_was_saved_with(tmp_path):
    """Pendulum declares θ an angle, so new models see (sin θ, cos θ); a zip saved before
    ``angle_dims`` existed (no ``_angle_dims`` entry) rebuilds the plain-θ nets it holds."""
    new = NeuralPMP("Pendulum-cont", **TINY)
    assert new.policy.hamiltonian.angle_dims == (0,) and new._angle_dims == [0]
    plain = NeuralPMP("Pendulum-cont", policy_kwargs={"hamiltonian_angle_dims": []}, **TINY)
    path, old = tmp_path / "plain.zip", tmp_path / "old.zip"
    plain.save(path)
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(old, "w") as dst:
        for item in src.infolist():
            raw = src.read(item.filename)
            if item.filename == "data":
                data = json.loads(raw)
                del data["_angle_dims"]
                data["policy_kwargs"] = {}
                raw = json.dumps(data).encode()
            dst.writestr(item, raw)
    loaded = NeuralPMP.load(old)
    assert loaded.policy.hamiltonian.angle_dims == ()
    q0 = new.problem.sample_initial_states(3, "test", np.random.default_rng(0))
    obs = q0.numpy().astype(np.float32)
    assert np.array_equal(loaded.predict(obs)[0], plain.predict(obs)[0])
    assert NeuralPMP.load(path).policy.hamiltonian.angle_dims == ()
    mlp = NeuralPMP("Pendulum-cont", policy_kwargs={"hamiltonian_structure": "mlp"}, **TINY)
    assert mlp._angle_dims == [] and not hasattr(mlp.policy.hamiltonian, "angle_dims")
    with pytest.raises(ValueError, match="needs the control-affine h_θ"):
        NeuralPMP(
            "Pendulum-cont",
            policy_kwargs={"hamiltonian_structure": "mlp", "hamiltonian_angle_dims": [0]},
            **TINY,
        )


def test_sweep_plan_converges_on_the_trained_model(model):
    """The default acting really uses the sweep (not its fallback): finite predicted cost,
    nonzero gains, the plan starts at the observed state."""
    q0 = model.problem.sample_initial_states(8, "test", np.random.default_rng(0))
    q_hat, p_hat, gain, j = model.plan_extremal(q0)
    assert q_hat.shape == (8, 20, 2) and p_hat.shape == (8, 20, 2) and gain.shape == (8, 20, 2, 2)
    assert bool(torch.isfinite(j).all()), j
    assert bool((gain.abs().amax((1, 2, 3)) > 0).all())
    assert torch.allclose(q_hat[:, 0], q0)


def test_held_control_is_the_mean_of_u_star_over_the_interval(model):
    """The ``_midpoint`` modes hold, over an interval, the mean of the model's ``u*`` at the
    midpoints of ``act_control_nodes`` equal parts of the flow of ``(q, p)``; 1 node is the
    midpoint alone (v0.5). A held control that leaves the flow's mean (the quadrotor's
    bang-bang turns, session 10) moved the state far from the plan in one step."""
    from pmp_agents.flows import hamiltonian_flow

    ctrl, pol = model._controller, model.policy
    h = pol.acting_hamiltonian
    q = model.problem.sample_initial_states(6, "test", np.random.default_rng(3)).double()
    p = 3.0 * torch.randn(6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    k = torch.tensor([0, 0, 4, 4, 9, 19])
    assert ctrl.midpoint and ctrl.control_nodes == model.config.act_control_nodes == 2
    held = {}
    for nodes in (1, 2, 5):
        ctrl.control_nodes = nodes
        u, q_next, _ = ctrl._interval(q, p, k)
        held[nodes] = u
        for i in range(6):
            t0, t1 = float(ctrl.grid[k[i]]), float(ctrl.grid[k[i] + 1])
            mids = [t0 + (j + 0.5) * (t1 - t0) / nodes for j in range(nodes)]
            fl = hamiltonian_flow(h, q[i : i + 1], p[i : i + 1], [t0, *mids, t1], substeps=1)
            want = torch.stack(
                [pol.control(fl.q[:, j], fl.p[:, j], h) for j in range(1, nodes + 1)]
            )
            torch.testing.assert_close(u[i : i + 1], want.mean(0), rtol=0, atol=1e-12)
            torch.testing.assert_close(q_next[i : i + 1], fl.q[:, -1], rtol=0, atol=1e-12)
    ctrl.control_nodes = model.config.act_control_nodes
    assert float((held[1] - held[2]).abs().max()) > 1e-6  # the nodes do change the control
    with pytest.raises(ValueError, match="act_control_nodes"):
        NeuralPMP("Pendulum-cont", act_control_nodes=0)


def test_plan_without_convergence_keeps_the_nearest_iterate_and_its_gains(model):
    """Where no Newton start converges (here: no iteration allowed), the plan is the start
    with the smallest residual and the gains of its linearisation, not an open-loop flow
    with zero gain (which lets an unstable mode run away in closed loop)."""
    from pmp_agents.controllers import SweepFeedback
    from pmp_agents.sweep import solve_extremal

    q0 = model.problem.sample_initial_states(6, "test", np.random.default_rng(3))
    ctrl = SweepFeedback(
        model.policy, model._grid, model.problem.terminal_cost, True,
        model._flow_kwargs(), sweep_substeps=1, sweep_iterations=0,
    )  # fmt: skip
    q_hat, p_hat, gain, j = ctrl.plan(q0)
    assert not bool(torch.isfinite(j).any()), j  # nothing converged in 0 iterations
    h = model.policy.acting_hamiltonian
    zero = solve_extremal(h, ctrl.terminal_cost, q0, ctrl._times(), max_iter=0)
    p_init = model.policy.initial_costate(q0, True, ctrl.grid, ctrl.flow_kwargs)
    fl = pmp_agents.flows.hamiltonian_flow(
        h, q0, p_init, ctrl._times(), create_graph=False, **ctrl.flow_kwargs
    )
    flow = solve_extremal(h, ctrl.terminal_cost, q0, ctrl._times(), fl.q, fl.p, max_iter=0)
    for i in range(q0.shape[0]):
        pick = zero if zero.residual[i] <= flow.residual[i] else flow
        assert torch.equal(q_hat[i], pick.q[i, :-1]) and torch.equal(gain[i], pick.gain[i, :-1])
    assert bool((gain.abs().amax((1, 2, 3)) > 0).all())


def test_plan_where_no_start_converges_continues_from_the_goal(model, monkeypatch):
    """Where both Newton starts fail, the plan solves along initial states from a minimiser
    of ``g`` to ``q0``, each solve warm-started by the last, and keeps a converged result."""
    from pmp_agents import controllers

    q0 = model.problem.sample_initial_states(6, "test", np.random.default_rng(3))
    ctrl = controllers.SweepFeedback(
        model.policy, model._grid, model.problem.terminal_cost, True,
        model._flow_kwargs(), sweep_substeps=1, continuation_steps=4,
    )  # fmt: skip
    direct = ctrl.plan(q0)
    assert bool(torch.isfinite(direct[3]).all())  # this model's plans converge directly
    goal = controllers.newton_minimiser(model.problem.terminal_cost, q0)
    g_grad = torch.func.vmap(torch.func.grad(lambda q: model.problem.terminal_cost(q[None])[0]))
    assert float(g_grad(goal).abs().max()) < 1e-8  # a stationary point of the declared g
    starts, real = [], controllers.solve_extremal

    def starts_fail(h, g, start, *args, **kwargs):
        starts.append(start)
        ex = real(h, g, start, *args, **kwargs)
        if len(starts) <= 2:  # the zero-costate and P_φ starts report failure
            ex.converged = torch.zeros_like(ex.converged)
        return ex

    monkeypatch.setattr(controllers, "solve_extremal", starts_fail)
    q_hat, _, gain, j = ctrl.plan(q0)
    assert len(starts) == 2 + 4
    for k, start in enumerate(starts[2:], 1):  # goal + k/4 (q0 − goal)
        assert torch.allclose(start, goal + (k / 4) * (q0 - goal))
    assert bool(torch.isfinite(j).all()) and torch.equal(q_hat[:, 0], q0)
    assert torch.allclose(j, direct[3], rtol=1e-6), (j, direct[3])  # the same extremal here
    assert torch.allclose(q_hat, direct[0], atol=1e-6)
    assert torch.allclose(gain, direct[2], atol=1e-5)


def test_continuation_halves_its_step_where_a_solve_fails(model, monkeypatch):
    """Where a continuation solve fails (here: reported failed at λ = 3/4 for states 0 and 1),
    those rows retry at 5/8 from their last converged solve and then step on by 1/4 again;
    the other rows get exactly the fixed schedule ``k/4``; every row ends converged from
    ``q0`` itself."""
    from pmp_agents import controllers

    q0 = model.problem.sample_initial_states(6, "test", np.random.default_rng(3)).double()
    ctrl = controllers.SweepFeedback(
        model.policy, model._grid, model.problem.terminal_cost, True,
        model._flow_kwargs(), sweep_substeps=1, continuation_steps=4,
    )  # fmt: skip
    direct = ctrl.plan(q0)
    goal = controllers.newton_minimiser(model.problem.terminal_cost, q0)
    calls, real = [], controllers.solve_extremal

    def on_line(start):
        """``(row, λ)`` with ``start = goal + λ (q0 − goal)`` of that row."""
        for i in range(q0.shape[0]):
            d = q0[i] - goal[i]
            lam = float((start - goal[i]) @ d / (d @ d))
            if torch.allclose(start, goal[i] + lam * d, rtol=0, atol=1e-12):
                return i, lam
        raise AssertionError(f"{start} is on no row's line")

    def fail_at_three_quarters(h, g, start, *args, **kwargs):
        ex = real(h, g, start, *args, **kwargs)
        calls.append([] if len(calls) < 2 else [on_line(r) for r in start])
        for j, (i, lam) in enumerate(calls[-1]):
            ex.converged[j] &= not (i < 2 and abs(lam - 0.75) < 1e-12)
        if len(calls) <= 2:  # the zero-costate and P_φ starts report failure
            ex.converged = torch.zeros_like(ex.converged)
        return ex

    monkeypatch.setattr(controllers, "solve_extremal", fail_at_three_quarters)
    q_hat, _, gain, j = ctrl.plan(q0)
    seen = {i: [lam for call in calls for (r, lam) in call if r == i] for i in range(6)}
    for i in range(2, 6):
        assert seen[i] == pytest.approx([0.25, 0.5, 0.75, 1.0], abs=1e-12), seen[i]
    for i in range(2):
        assert seen[i] == pytest.approx([0.25, 0.5, 0.75, 0.625, 0.875, 1.0], abs=1e-12)
    assert bool(torch.isfinite(j).all()) and torch.equal(q_hat[:, 0], q0)
    assert torch.allclose(j, direct[3], rtol=1e-6)  # the same extremals here


def test_load_refuses_other_grid_corrupted_and_foreign_zips(model, tmp_path):
    path = tmp_path / "npmp.zip"
    model.save(path)
    with pytest.raises(ValueError, match="trained with dt=0.05 but the env has dt=0.1"):
        NeuralPMP.load(path, env=gym.make("Pendulum-cont", dt=0.1))
    with pytest.raises(ValueError, match="trained on .*PendulumProblem"):
        NeuralPMP.load(path, env=gym.make("CartPole-cont"))
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"this is not a zip")
    with pytest.raises(ValueError, match="not a valid zip file"):
        NeuralPMP.load(bad)
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as archive:
        archive.writestr("hello.txt", "hi")
    with pytest.raises(ValueError, match="not an SB3 model"):
        NeuralPMP.load(other)
    ppo = tmp_path / "ppo.zip"
    PPO("MlpPolicy", gym.make("Pendulum-cont"), n_steps=64, batch_size=32).save(ppo)
    with pytest.raises(ValueError, match="not saved by NeuralPMP"):
        NeuralPMP.load(ppo)
    with pytest.raises(FileNotFoundError):
        NeuralPMP.load(tmp_path / "missing.zip")


def test_tensorboard_scalars(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    m = NeuralPMP("Pendulum-cont", tensorboard_log=str(tmp_path), **TINY)
    m.learn(tb_log_name="run")
    events = list(tmp_path.rglob("events.out.tfevents.*"))
    assert events
    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in (
        "train/loss_adjoint_prior",
        "train/loss_terminal",
        "train/loss_distill",
        "train/loss_dynamics_fit",
        "train/loss_local_dynamics_fit",
        "train/loss_recon_start",
        "train/loss_recon_end",
        "train/kl",
        "train/hamiltonian_residual",
        "eval/validation_cost",
        "eval/learned_flow_eval_cost",
        "access/total",
        "access/dynamics_values",
        "access/rollout_evaluations",
        "access/jacobians",
        "time/fps",
    ):
        assert tag in tags, tag


def test_verbose_prints_sb3_tables(capsys):
    m = NeuralPMP("Pendulum-cont", verbose=1, **dict(TINY, forward_iterations=2))
    m.learn(phase="forward", log_interval=1)
    out = capsys.readouterr().out
    assert "train/" in out and "time/" in out and "|" in out


def test_set_random_seed_and_get_env(model):
    assert model.get_env() is not None
    model.set_random_seed(3)
    a = torch.rand(1)
    model.set_random_seed(3)
    assert torch.equal(a, torch.rand(1))


def test_replanning_on_the_plan_reproduces_its_tail(model):
    """Principle of optimality of the discrete two-point problem: solved again from the
    plan's own state ``q̂_k`` at ``t_k``, the extremal is the kept plan's tail (same ``q̂``,
    ``p̂`` and gains), and the part before ``k`` is left as it was."""
    ctrl = model._controller
    n, k0 = 2, 7
    q0 = model.problem.sample_initial_states(4, "test", np.random.default_rng(5)).double()
    rows = ctrl.start(q0, 0, True)  # the episode start's plan rows
    plan = rows.reshape(4, 20, 2 * n + n * n)
    new = ctrl.replan(rows, k0, plan[:, k0, :n].clone()).reshape(4, 20, -1)
    assert torch.equal(new[:, :k0], plan[:, :k0])
    torch.testing.assert_close(new[:, k0:], plan[:, k0:], rtol=1e-6, atol=1e-6)


def test_replanning_from_an_observed_state_off_the_plan(model):
    """Off the plan, the new plan starts at the observed state, converges (finite, differs
    from the kept plan) and its first costate differs from the neighbouring extremal's
    ``p̂_k + S_k δ`` by O(δ²)."""
    ctrl = model._controller
    n, k0 = 2, 7
    q0 = model.problem.sample_initial_states(4, "test", np.random.default_rng(5)).double()
    rows = ctrl.start(q0, 0, True)  # the episode start's plan rows
    plan = rows.reshape(4, 20, 2 * n + n * n)
    q_k, p_k, s_k = plan[:, k0, :n], plan[:, k0, n : 2 * n], plan[:, k0, 2 * n :].reshape(4, n, n)
    for eps in (1e-3, 1e-4):
        delta = eps * torch.tensor([1.0, -2.0], dtype=torch.float64).expand(4, n)
        new = ctrl.replan(rows, k0, q_k + delta).reshape(4, 20, -1)
        assert bool(torch.isfinite(new).all())
        torch.testing.assert_close(new[:, k0, :n], q_k + delta)
        linear = p_k + (s_k @ delta[..., None])[..., 0]
        err = (new[:, k0, n : 2 * n] - linear).abs().max().item()
        assert err < 50 * eps**2 + 1e-9, (eps, err)  # second order in δ
        assert not torch.allclose(new[:, k0 + 1 :], plan[:, k0 + 1 :])


def _warm_solve_fails(monkeypatch):
    """Make the next call of the controllers' ``solve_extremal`` (the re-planning's warm
    re-solve) report no convergence; later calls are left as they are."""
    from pmp_agents import controllers

    real, calls = controllers.solve_extremal, []

    def solve(*args, **kwargs):
        ex = real(*args, **kwargs)
        if not calls:
            ex.converged = torch.zeros_like(ex.converged)
        calls.append(1)
        return ex

    monkeypatch.setattr(controllers, "solve_extremal", solve)


def test_replanning_continues_the_kept_plan_where_its_warm_solve_fails(model, monkeypatch):
    """Where the warm re-solve fails, the continuation from the kept plan reaches the
    same extremal from the observed state (the one the warm solve finds when it works),
    and wins over a cold plan of higher ``Ĵ`` (a swing-up is not traded for the hanging
    extremal; docs, session 19); a cold plan of lower ``Ĵ`` wins over it."""
    ctrl = model._controller
    n, k0 = 2, 7
    q0 = model.problem.sample_initial_states(4, "test", np.random.default_rng(5)).double()
    rows = ctrl.start(q0, 0, True)
    q_obs = rows.reshape(4, 20, -1)[:, k0, :n] + 0.05
    warm = ctrl.replan(rows, k0, q_obs).reshape(4, 20, -1)
    plan, continuation, starts = type(ctrl).plan, type(ctrl)._continuation, []

    def spy(self, h, q, times, origin=None, path=None):  # records where it starts from
        starts.append((origin, path))
        return continuation(self, h, q, times, origin, path)

    for cold_j, continued in ((1e6, True), (-1e6, False)):

        def cold(self, q, k=0, deterministic=True, cold_j=cold_j):  # marked by q̂ + 1
            q_hat, p_hat, gain, j = plan(self, q, k, deterministic)
            return q_hat + 1.0, p_hat, gain, torch.full_like(j, cold_j)

        monkeypatch.setattr(type(ctrl), "plan", cold)
        monkeypatch.setattr(type(ctrl), "_continuation", spy)
        _warm_solve_fails(monkeypatch)
        new = ctrl.replan(rows, k0, q_obs).reshape(4, 20, -1)  # the cold plan: k0 > 0
        monkeypatch.undo()
        assert torch.equal(new[:, :k0], rows.reshape(4, 20, -1)[:, :k0])
        kept = rows.reshape(4, 20, -1)[:, k0:, :n]
        origin, path = starts.pop()  # the kept plan's node and its path on the sweep's grid
        assert torch.equal(origin, kept[:, 0]) and torch.equal(path[0][:, 0], kept[:, 0])
        assert torch.equal(path[0][:, :: ctrl.sweep_substeps][:, :-1], kept)
        if continued:
            torch.testing.assert_close(new, warm, rtol=1e-6, atol=1e-6)
        else:
            torch.testing.assert_close(new[:, k0:, :n], warm[:, k0:, :n] + 1.0)


def test_predict_replans_at_the_interval(model, tmp_path):
    """``act_replan_interval = 5``: the plan rows change exactly at k = 5 and 10, and the
    row of step 10 starts at the observation there; saved and loaded, the same actions
    and rows."""
    default = model.config
    try:
        model.config = default.replace(act_replan_interval=5)
        model._build_controller()
        obs = model.problem.sample_initial_states(3, "test", np.random.default_rng(2)).numpy()
        rng, state, changed = np.random.default_rng(0), None, []
        for k in range(12):
            prev = None if state is None else state.copy()
            _, state = model.predict(obs.astype(np.float32), state=state)
            if prev is not None:
                changed.append(k if not np.array_equal(prev[:, 1:], state[:, 1:]) else None)
            if k == 10:
                plan = state[:, 1:].reshape(3, 20, 8)
                np.testing.assert_allclose(plan[:, 10, :2], obs.astype(np.float32), atol=1e-6)
            obs = obs + 0.05 * rng.standard_normal(obs.shape)  # leave the plan
        assert [c for c in changed if c is not None] == [5, 10]
        model.save(tmp_path / "replan.zip")
        loaded = NeuralPMP.load(tmp_path / "replan.zip")
        assert loaded.config.act_replan_interval == 5
        state5 = state.copy()
        state5[:, 0] = 5
        a1, s1 = model.predict(obs.astype(np.float32), state=state5)
        a2, s2 = loaded.predict(obs.astype(np.float32), state=state5)
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_array_equal(s1, s2)
        assert not np.array_equal(s1[:, 1:], state5[:, 1:])  # re-planned at k = 5
        with pytest.raises(ValueError, match="act_replan_interval must be an integer >= 0"):
            default.replace(act_replan_interval=-1)
    finally:
        model.config = default
        model._build_controller()
