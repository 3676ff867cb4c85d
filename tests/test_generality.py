"""Problems a new user brings (issue 12): the double integrator with a wide box, and the
scale-free control span NeuralPMP fits from data instead of the declared box."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import pmp_agents  # noqa: F401  (registers the ids)
from pmp_agents import NeuralPMP
from pmp_agents.baselines import solve_oracle
from pmp_agents.envs import ControlEnv, DoubleIntegratorProblem, PendulumProblem, get_problem
from pmp_agents.envs.access import SystemAccess
from pmp_agents.envs.lqr_n import zoh_discretise
from pmp_agents.evaluation import rollout_model
from pmp_agents.training.scales import control_span, fit_scales, scale_cost
from pmp_agents.training.tuples import TupleData, local_capacity


def _zoh_riccati_cost(pb: DoubleIntegratorProblem, q0: torch.Tensor) -> np.ndarray:
    """Independent optimum: ``l = ½(qᵀQq + uᵀRu)`` with ``Q = 2I, R = 1``, ``g = ½ qᵀSq``
    with ``S = 2I``, exact ZOH discretisation and the discrete Riccati recursion."""
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    b = np.array([[0.0], [1.0]])
    _, m_cost, ab = zoh_discretise(a, b, 2 * np.eye(2), np.eye(1), pb.dt)
    ad, bd = ab[:, :2], ab[:, 2:]
    mxx, mxu, muu = m_cost[:2, :2], m_cost[:2, 2:], m_cost[2:, 2:]
    p_mat = 2.0 * np.eye(2)
    for _ in range(pb.num_steps):
        g_mat, h_mat = muu + bd.T @ p_mat @ bd, mxu.T + bd.T @ p_mat @ ad
        p_mat = mxx + ad.T @ p_mat @ ad - h_mat.T @ np.linalg.solve(g_mat, h_mat)
    x = q0.numpy()
    return 0.5 * np.einsum("bi,ij,bj->b", x, p_mat, x)


def test_double_integrator_oracle_matches_the_riccati_optimum_and_the_box_never_binds():
    pb = get_problem("DoubleIntegrator-cont")
    q0 = pb.sample_initial_states(64, "test", np.random.default_rng(0))
    exact = _zoh_riccati_cost(pb, q0)
    res = solve_oracle(pb, q0)
    np.testing.assert_allclose(res.total_cost.numpy(), exact, rtol=1e-5)
    assert float(res.rollout.controls.abs().max()) < 0.25 * pb.u_max


def test_double_integrator_formulas():
    pb = DoubleIntegratorProblem(u_max=3.0)
    q = torch.tensor([[0.5, -2.0]], dtype=torch.float64)
    u = torch.tensor([[7.0]], dtype=torch.float64)  # clipped to 3
    torch.testing.assert_close(pb.dynamics(q, u), torch.tensor([[-2.0, 3.0]], dtype=q.dtype))
    torch.testing.assert_close(pb.running_cost(q, u), torch.tensor([0.25 + 4.0 + 4.5]).double())
    torch.testing.assert_close(pb.terminal_cost(q), torch.tensor([4.25]).double())
    assert DoubleIntegratorProblem(**pb.config()).u_max == 3.0
    with pytest.raises(ValueError, match="u_max must be > 0"):
        DoubleIntegratorProblem(u_max=0)


@pytest.mark.parametrize("declare_weights", [True, False])
def test_control_span_is_what_the_zero_control_cost_can_pay_for(declare_weights):
    """``span = min(half box, √(J₀/(T·R)))``; without declared weights, ``R`` is measured
    on the declared running cost."""
    pb = DoubleIntegratorProblem()  # T = 2, R = 0.5, box ±20
    if not declare_weights:
        pb.control_weights = None
    access = SystemAccess(pb)
    starts = pb.sample_initial_states(8, "train", np.random.default_rng(0))
    centre = torch.zeros(1, dtype=torch.float64)
    span = control_span(access, 4.0, centre, starts)
    torch.testing.assert_close(span, torch.tensor([2.0], dtype=torch.float64))
    huge = control_span(access, 1e6, centre, starts)
    torch.testing.assert_close(huge, torch.tensor([20.0], dtype=torch.float64))
    assert access.counts.total == 0  # only the declared costs were used


def test_span_keeps_the_box_on_the_tuned_envs_and_shrinks_it_on_a_wide_box():
    """On Pendulum-cont the zero-control cost pays for the whole box (its scales are those
    of v0.2); on the double integrator the fitted span is a small part of the ±20 box, and
    the local samples stay inside it."""
    wide = NeuralPMP(ControlEnv(DoubleIntegratorProblem()), seed=0)
    wide.learn(20_000, phase="forward")
    span = float(wide.policy.control_span)
    assert 1.0 < span < 5.0
    u = wide._forward_trainer().data.local.column("u")
    assert u.shape[0] > 0
    assert float(u.abs().max()) <= span + 1e-12
    pend = NeuralPMP(ControlEnv(PendulumProblem()), seed=0)
    pend.learn(20_000, phase="forward")
    torch.testing.assert_close(pend.policy.control_span, torch.tensor([2.0]).double())


@pytest.mark.slow
def test_defaults_control_the_wide_box_double_integrator():
    """The default NeuralPMP within 3 % of the optimum on the double integrator (before the
    span, scales taken from the ±20 box gave +30 %); 128 validation-like states."""
    pb = DoubleIntegratorProblem()
    model = NeuralPMP(ControlEnv(pb), seed=1).learn()
    q0 = pb.sample_initial_states(128, "test", np.random.default_rng(99))
    j = float(rollout_model(model, pb, q0).total_cost.mean())
    j_star = float(_zoh_riccati_cost(pb, q0).mean())
    assert j / j_star - 1 < 0.03, (j, j_star)


def test_declared_state_cost_is_the_state_part_of_l_even_when_the_box_excludes_zero():
    """``h_θ``'s ``l₀`` is the declared ``l(q, c) − Σ R c²`` (``c`` the box point nearest 0),
    so ``l₀ + R u² = l`` exactly; NeuralPMP attaches it to both Hamiltonians."""
    from pmp_agents.neural_pmp import _declared_state_cost

    pb = DoubleIntegratorProblem()
    pb._low_np, pb._high_np = np.array([1.0]), np.array([3.0])  # box [1, 3]: c = 1
    pb.__dict__.pop("_bounds_cache", None)
    q = torch.randn(5, 2, dtype=torch.float64)
    torch.testing.assert_close(_declared_state_cost(pb)(q), (q * q).sum(1))
    model = NeuralPMP(ControlEnv(DoubleIntegratorProblem()), seed=0)
    for net in (model.policy.hamiltonian, model.policy.decoder_hamiltonian):
        assert net.declared_cost
        torch.testing.assert_close(net.parts(q)[2], (q * q).sum(1))


# ---------------------------------------------------------------- exploration options
_TINY_PLAN = dict(
    seed=0, forward_iterations=6, backward_iterations=0, warmup_iterations=2, search_interval=2,
    n_train_states=32, batch_size=4, local_samples=4, n_validation_states=4, eval_interval=3,
    gradient_steps=1, act_sweep_iterations=3,
)  # fmt: skip


def test_plan_queries_store_the_true_f_at_the_planned_nodes_and_are_counted():
    pb = get_problem("Pendulum-cont")
    model = NeuralPMP(ControlEnv(pb), plan_queries=3, **_TINY_PLAN)
    estimate = model._forward_estimate(6)
    model.learn(phase="forward")
    assert model.num_timesteps == model.access_counts["total"] <= estimate
    mem = model._forward.data.local
    planned = mem.column("anchor")[:, 0] < -0.5
    local_rows = 2 * 4 * 6  # push_local: 2 queries per local sample, every iteration
    # rounds at iterations 2 and 4 (after the warm-up, every 2): ≤ 3 plans of N nodes each
    assert 0 < int(planned.sum()) == len(mem) - local_rows <= 2 * 3 * pb.num_steps
    q, u, f = mem.column("q")[planned], mem.column("u")[planned], mem.column("f")[planned]
    torch.testing.assert_close(f, pb.dynamics(q, u))
    assert (u.abs() <= float(pb._high_np[0]) + 1e-9).all()  # controls within the box
    off = NeuralPMP(ControlEnv(pb), plan_queries=0, **_TINY_PLAN).learn(phase="forward")
    assert model.num_timesteps - off.num_timesteps == int(planned.sum())


class _TrueAffineNet:
    """``parts(q)`` of the true control-affine ``f`` plus a constant error ``offset [n]``."""

    declared_cost = True

    def __init__(self, problem, offset: torch.Tensor) -> None:
        self.problem, self.offset = problem, offset

    def parts(self, q):
        zero = torch.zeros(q.shape[0], self.problem.control_dim, dtype=q.dtype)
        a = self.problem.dynamics(q, zero)
        cols = [self.problem.dynamics(q, zero + e) - a for e in torch.eye(zero.shape[1]).to(q)]
        return a + self.offset, torch.stack(cols, -1), torch.zeros(q.shape[0], dtype=q.dtype)


def test_local_fit_scales_a_component_that_does_not_move_at_the_box_centre_by_its_controls():
    """The quadrotor's ``φ̈`` is exactly 0 at hover thrust (the box centre). Scaled by its
    spread there (v0.5), ``_floor`` gave it about 1e-3 of the largest spread, a weight about
    1e4–1e6 times the other components', and the drift of ``ẍ``, ``z̈`` was barely fitted.
    Now the components that move at the centre keep their spread there, and ``φ̈`` takes its
    spread over all local samples: an error of 10 % of each component's scale costs the same."""
    pb = get_problem("Quadrotor2D-cont")
    model = NeuralPMP(ControlEnv(pb), **_TINY_PLAN)
    model.learn(phase="forward")
    data = model._forward.data
    mem = data.local
    f, anchor = mem.column("f"), mem.column("anchor")[:, 0]
    centre, local = anchor > 0.5, anchor > -0.5  # plan rows (anchor -1) set no scale
    assert bool((f[centre][:, 5] == 0).all()) and bool((f[centre][:, :5].std(0) > 0).all())
    assert bool((~local).any())  # the default plan queries stored rows too
    scale = torch.cat([f[centre][:, :5].std(0), f[local][:, 5:].std(0)])
    assert float(scale[5]) > float(scale[:5].max())  # φ̈ moves most, with controls
    for i in range(pb.state_dim):
        offset = torch.zeros(pb.state_dim, dtype=torch.float64)
        offset[i] = 0.1 * scale[i]
        loss = data.local_fit(_TrueAffineNet(pb, offset))
        # rel 1e-6: the plan rows' f reaches 100 m/s², where the exact affine parts of
        # f(q, 0) + B u round to ~1e-7 of a scale (the zero-offset loss is ~1e-14)
        assert float(loss) == pytest.approx(0.01, rel=1e-6), (i, float(loss))


def test_structured_hamiltonian_rate_shrinks_with_its_output_width():
    """``h_θ``'s Adam rate is the configured one up to ``k = n(1+m) = 8`` outputs and
    ``× √(8/k)`` beyond (``LQR-n32``: k = 544); the paper's MLP ``h_θ`` is not scaled."""

    def rate(model):
        return model.policy.optimizer_hamiltonian.param_groups[0]["lr"]

    assert rate(NeuralPMP("CartPole-cont")) == pytest.approx(3e-3)
    assert rate(NeuralPMP("LQR-n32")) == pytest.approx(3e-3 * (8 / 544) ** 0.5)
    assert rate(NeuralPMP("LQR-n32", hamiltonian_lr_outputs=0)) == pytest.approx(3e-3)
    assert rate(NeuralPMP("LQR-n32", preset="paper")) == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="hamiltonian_lr_outputs must be an integer >= 0"):
        NeuralPMP("LQR-n32", hamiltonian_lr_outputs=-1)


# ---------------------------------------------------------------- costs that grow with N
def test_one_round_of_plan_queries_keeps_the_local_samples_at_long_horizons():
    """At ``N = 200`` (``MountainCarLong-cont``) one round of plan queries is 6,400 nodes;
    v0.7's local memory held ``buffer_size / 4 = 5,000`` rows, so each round evicted every
    local sample. Now it holds a round of plans and a search interval of local samples; at
    ``N ≤ 106`` (every other registered id) the capacity is the old one."""
    cfg = NeuralPMP("Pendulum-cont").config
    assert local_capacity(cfg, 20) == local_capacity(cfg, 106) == cfg.buffer_size // 4
    assert local_capacity(cfg, 200) == 32 * 200 + 2 * 32 * 25
    model = NeuralPMP("MountainCarLong-cont", seed=0)
    data = TupleData(model.config, model.policy, model._access)
    data.push_local(model._pool[:32])  # 64 rows: a random control and the box centre each
    q = model._pool[:32, None, :].expand(-1, 200, -1).contiguous()
    assert data.push_plan(q, torch.zeros(32, 200, 1, dtype=q.dtype)) == 6400
    anchor = data.local.column("anchor")[:, 0]
    assert int((anchor > -0.5).sum()) == 64 and int((anchor < -0.5).sum()) == 6400


def test_validation_and_scale_rollouts_cost_state_steps_not_states_times_the_horizon():
    """``n_validation_states=None`` is 32 states up to ``N = 64`` control steps and
    ``2048 // N`` beyond (at least 8); the scale fit rolls out 16 states up to ``N = 64``
    and ``1024 // N`` beyond (at least 2). Both are what ``learn`` counts."""
    cfg = NeuralPMP("Pendulum-cont").config
    assert cfg.n_validation_states is None
    assert [cfg.validation_states(n) for n in (20, 64, 100, 200, 1000)] == [32, 32, 20, 10, 8]
    assert cfg.replace(n_validation_states=50).validation_states(200) == 50
    for bad in (0, True, 1.5):
        with pytest.raises(ValueError, match="n_validation_states must be a positive integer"):
            cfg.replace(n_validation_states=bad)
    for env_id, states, validation in (("Pendulum-cont", 16, 32), ("MountainCarLong-cont", 5, 10)):
        model = NeuralPMP(env_id, seed=0)
        acc = model._access
        assert model._validation_states.shape[0] == validation
        per_state = acc.num_steps * acc.evaluations_per_step
        assert model._evaluation_cost() == validation * per_state
        before = dict(model.access_counts)
        fit_scales(acc, model._pool, model.policy, torch.Generator().manual_seed(0), 32)
        spent = {k: v - before[k] for k, v in model.access_counts.items()}
        assert spent["rollout_evaluations"] == 3 * states * per_state  # three constant controls
        assert spent["total"] <= scale_cost(acc, 640, 32)


@pytest.mark.parametrize("env_id", ["Pendulum-cont", "MountainCarLong-cont"])
def test_state_scales_come_from_the_first_64_steps_of_the_scale_rollouts(env_id):
    """The state scale is the spread of the scale rollouts' states over their first 64
    control steps: all of them on Pendulum-cont (``N = 20``, as before); at ``N = 200`` a
    position scale near the optimal paths' span (``x ∈ [−1.44, 2.18]``), where all 200 steps
    of a constant control give 9.3 (it drifts over the periodic hills)."""
    model = NeuralPMP(env_id, seed=0)
    acc, real, seen = model._access, model._access.rollout, []

    def spy(q0, **kwargs):
        seen.append(real(q0, **kwargs))
        return seen[-1]

    acc.rollout = spy
    fit_scales(acc, model._pool, model.policy, torch.Generator().manual_seed(0), 32)
    states = torch.cat([r.states for r in seen], 0)  # [3·B, N + 1, n]
    window = states[:, :65].reshape(-1, states.shape[-1])
    every = states.reshape(-1, states.shape[-1])
    scale = model.policy.hamiltonian.q_scale
    torch.testing.assert_close(scale, window.std(0))
    if acc.num_steps <= 64:
        torch.testing.assert_close(scale, every.std(0))
    else:
        assert float(every.std(0)[0]) > 5.0 and 0.5 < float(scale[0]) < 2.0


def test_default_replan_interval_is_off_up_to_64_steps_and_five_beyond():
    """``act_replan_interval=None`` (the default) keeps the episode start's plan up to
    ``N = 64`` and re-plans every 5 intervals beyond; an explicit value is used as given,
    and the acting controller gets the interval of its own grid."""
    cfg = NeuralPMP("Pendulum-cont").config
    assert cfg.act_replan_interval is None
    assert [cfg.replan_interval(n) for n in (20, 64, 65, 200)] == [0, 0, 5, 5]
    assert cfg.replace(act_replan_interval=0).replan_interval(200) == 0
    assert cfg.replace(act_replan_interval=3).replan_interval(20) == 3
    for bad in (-1, True, 2.0):
        with pytest.raises(ValueError, match="act_replan_interval must be an integer >= 0 or None"):
            cfg.replace(act_replan_interval=bad)
    assert NeuralPMP("Pendulum-cont", seed=0)._controller.replan_interval == 0
    assert NeuralPMP("MountainCarLong-cont", seed=0)._controller.replan_interval == 5
