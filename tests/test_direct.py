"""The direct plan on the learned model and its time-varying LQR (``control_mode="direct_lqr"``),
checked against the exact zero-order-hold Riccati solution of ``LQR-n4``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pmp_agents import NeuralPMP
from pmp_agents.config import PRESETS, NeuralPMPConfig
from pmp_agents.direct import (
    DP_SCALES,
    direct_plan,
    dp_bounds,
    dp_plan,
    long_search_plan,
    lower_plan,
    lqr_gains,
    model_problem,
    restart_controls,
    search_controls,
)
from pmp_agents.envs import ControlProblem, get_problem
from pmp_agents.envs.rollout import rollout
from pmp_agents.nets import HamiltonianNet


class _ExactParts(torch.nn.Module):
    """A stand-in for the control-affine net whose ``a(q) + B(q) u`` is the true linear ``f``."""

    def __init__(self, problem) -> None:
        super().__init__()
        self.problem = problem
        self.unused = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))

    def dynamics_parts(self, q):
        zero = torch.zeros(q.shape[0], self.problem.control_dim, dtype=q.dtype)
        return self.problem.dynamics(q, zero), self.problem.dynamics_jacobian_u(q, zero)

    def parts(self, q):
        return *self.dynamics_parts(q), torch.zeros(q.shape[0], dtype=q.dtype)


@pytest.fixture(scope="module")
def lqr():
    problem = get_problem("LQR-n4")
    q0 = problem.sample_initial_states(4, "test", np.random.default_rng(3))
    return problem, model_problem(problem, _ExactParts(problem)), q0


def test_direct_plan_on_an_exact_model_reaches_the_riccati_optimum(lqr):
    problem, learned, q0 = lqr
    states, controls, cost = direct_plan(learned, q0, iterations=300)
    exact = problem.riccati_optimum(q0)
    assert states.shape == (4, problem.num_steps + 1, 4) and controls.shape == (
        4,
        problem.num_steps,
        2,
    )
    torch.testing.assert_close(cost, exact.cost, rtol=1e-5, atol=0)
    torch.testing.assert_close(controls, exact.controls, rtol=0, atol=1e-3)


def test_the_search_start_is_the_cheapest_schedule_and_lowers_no_plan():
    """``search_controls``: bang-bang at 0.9 of the box, one seeded set of schedules for every
    state (a state's start does not depend on its batch), the cheapest of them (the first 8
    of 64 are the 8 drawn alone, so 64 never cost more); a plan with the search start beside
    ``u = 0`` never ends higher on the model than from ``u = 0`` alone."""
    problem = get_problem("Pendulum-cont")
    learned = model_problem(problem, _ExactParts(problem))
    q0 = problem.sample_initial_states(6, "test", np.random.default_rng(5))
    u64 = search_controls(learned, q0, 64)
    assert u64.shape == (6, problem.num_steps, 1)
    low, high = float(problem._low_np[0]), float(problem._high_np[0])
    bang = 0.5 * (low + high) + 0.45 * (high - low) * torch.tensor([-1.0, 1.0], dtype=u64.dtype)
    assert torch.isin(u64, bang).all()
    torch.testing.assert_close(search_controls(learned, q0[2:4], 64), u64[2:4], rtol=0, atol=0)

    def cost(u):
        with torch.no_grad():
            return rollout(problem, q0, controls=u).total_cost

    assert bool((cost(u64) <= cost(search_controls(learned, q0, 8))).all())
    plain = direct_plan(learned, q0, iterations=4)[2]
    assert bool((direct_plan(learned, q0, iterations=4, search=64)[2] <= plain).all())
    # with no iterations the plan is the cheaper start: the search's, where it beats u = 0
    zero = cost(torch.full_like(u64, 0.5 * (low + high)))
    torch.testing.assert_close(
        direct_plan(learned, q0, iterations=0, search=64)[2], torch.minimum(zero, cost(u64))
    )
    assert bool((cost(u64) < zero).any())


def test_the_newton_polish_finishes_a_short_plan(lqr):
    """5 L-BFGS iterations stop far from the optimum; the polish after them reaches it (the
    acting plan's ``act_direct_polish``)."""
    problem, learned, q0 = lqr
    exact = problem.riccati_optimum(q0)
    short = direct_plan(learned, q0, iterations=5)[2]
    polished = direct_plan(learned, q0, iterations=5, polish_iters=5)[2]
    assert float(((short - exact.cost) / exact.cost).min()) > 1e-3
    torch.testing.assert_close(polished, exact.cost, rtol=1e-5, atol=0)  # RK4 vs exact ZOH


@pytest.mark.slow
def test_the_default_plan_beats_twenty_times_the_lbfgs_where_controls_sit_on_the_box():
    """The cart-pole swing-up (its true dynamics as the "model"): the optimal controls sit on
    the force box, where the sine-parameterised L-BFGS creeps. The default acting plan (a
    short L-BFGS start, then the Newton polish) ends lower than L-BFGS alone with 20× its
    iterations (session 27: 0.0193 against 0.0534 on this state)."""
    problem = get_problem("CartPoleSwingUp-cont")
    q0 = problem.sample_initial_states(1, "test", np.random.default_rng(0))
    cfg = NeuralPMPConfig()
    j = direct_plan(
        problem, q0, cfg.act_direct_iterations, cfg.act_direct_polish,
        gauss_newton=cfg.act_direct_gauss_newton,
    )[2]  # fmt: skip
    j_lbfgs = direct_plan(problem, q0, 20 * cfg.act_direct_iterations)[2]
    assert float(j) < 0.5 * float(j_lbfgs)


class _DoubleWell(ControlProblem):
    """``ẋ = u``, ``l = 0.01 u²``, ``g = (x² − 1)²``: from ``x0 = 0`` the plan ``u = 0`` is a
    stationary point (``∇_u J = 0``, ``J = 1``) and either well (``x_N = ±1``) costs about 0."""

    state_dim, control_dim = 1, 1
    control_low, control_high = (-1.0,), (1.0,)
    control_weights = (0.01,)
    default_horizon, default_dt = 2.0, 0.1

    def dynamics(self, q, u):
        return self.clip_control(u)

    def running_cost(self, q, u):
        return 0.01 * (self.clip_control(u) ** 2).sum(1)

    def terminal_cost(self, q):
        return ((q**2 - 1.0) ** 2).sum(1)

    def sample_initial_states(self, n, split="train", rng=None):
        rng = np.random.default_rng() if rng is None else rng
        return torch.as_tensor(rng.uniform(-0.5, 0.5, size=(n, 1)))


def test_restarts_leave_a_stationary_plan_and_never_raise_the_model_cost():
    """One start from ``u = 0`` stays on the stationary plan of the double well; fixed random
    starts reach a well. Each state keeps its lowest ``Ĵ`` (never above the single start's),
    and its plan does not depend on the batch it is planned in."""
    problem = _DoubleWell()
    rest = problem.sample_initial_states(5, "test", np.random.default_rng(1))
    q0 = torch.cat([torch.zeros(1, 1, dtype=torch.float64), rest])
    single = direct_plan(problem, q0, iterations=50)[2]
    states, controls, cost = direct_plan(problem, q0, iterations=50, restarts=3)
    assert float(single[0]) == pytest.approx(1.0, abs=1e-9) and float(cost[0]) < 0.05
    assert bool((cost <= single + 1e-12).all())
    alone = direct_plan(problem, q0[3:4], iterations=50, restarts=3)
    torch.testing.assert_close(alone[1][0], controls[3], rtol=0, atol=1e-9)
    starts = restart_controls(problem, 3)
    assert starts.shape == (2, problem.num_steps, 1)
    assert float(starts.abs().max()) <= 0.9 and bool((starts[0] != starts[1]).any())
    torch.testing.assert_close(restart_controls(problem, 3), starts, rtol=0, atol=0)


def test_the_long_search_starts_from_seeded_sets_and_the_lower_plan_is_kept_per_state():
    """``long_search_plan``: one start per seeded set of schedules (seeds 1, 2, …: not the
    short plan's search start, seed 0), independent of the batch; on the double well from
    ``x0 = 0`` it reaches a well where the short plan from ``u = 0`` stays at the stationary
    ``J = 1``. ``lower_plan`` keeps per state the plan with the lower ``Ĵ``, and the first
    where the second is NaN."""
    problem = _DoubleWell()
    rest = problem.sample_initial_states(4, "test", np.random.default_rng(2))
    q0 = torch.cat([torch.zeros(1, 1, dtype=torch.float64), rest])
    torch.testing.assert_close(
        search_controls(problem, q0, 16, seed=0), search_controls(problem, q0, 16), rtol=0, atol=0
    )
    assert bool(
        (search_controls(problem, q0, 16, seed=1) != search_controls(problem, q0, 16)).any()
    )
    with torch.no_grad():  # with no iterations the start itself: the set of seed 1
        first = rollout(problem, q0, controls=search_controls(problem, q0, 16, seed=1))
    torch.testing.assert_close(long_search_plan(problem, q0, 16, 1, 0)[2], first.total_cost)
    short = direct_plan(problem, q0, iterations=30)
    long = long_search_plan(problem, q0, samples=16, sets=2, iterations=30)
    assert float(short[2][0]) == pytest.approx(1.0, abs=1e-9) and float(long[2][0]) < 0.05
    alone = long_search_plan(problem, q0[2:3], samples=16, sets=2, iterations=30)
    torch.testing.assert_close(alone[1][0], long[1][2], rtol=0, atol=1e-9)
    states, controls, cost = lower_plan(short, long)
    torch.testing.assert_close(cost, torch.minimum(short[2], long[2]), rtol=0, atol=0)
    take = long[2] < short[2]
    assert bool(take[0])
    for got, a, b in zip((states, controls), short, long):
        torch.testing.assert_close(got[take], b[take], rtol=0, atol=0)
        torch.testing.assert_close(got[~take], a[~take], rtol=0, atol=0)
    nan = (long[0], long[1], torch.full_like(long[2], float("nan")))
    torch.testing.assert_close(lower_plan(short, nan)[2], short[2], rtol=0, atol=0)


def test_the_long_search_acts_only_and_needs_the_search(monkeypatch):
    """``act_direct_search_sets``: ``predict``'s plan runs the long search (the search's
    schedules, the sets, ``act_direct_search_iterations``, the acting polish), ``learn``'s
    plans never do, so the trained weights are those without it; without
    ``act_direct_search`` it is refused with the fix."""
    import pmp_agents.controllers as controllers

    calls = []

    def recording(learned, q0, samples, sets, iterations, polish_iters=0, gauss_newton=0):
        calls.append(
            (int(samples), int(sets), int(iterations), int(polish_iters), int(gauss_newton))
        )
        return long_search_plan(learned, q0, samples, sets, iterations, polish_iters, gauss_newton)

    monkeypatch.setattr(controllers, "long_search_plan", recording)
    option = {"act_direct_search_sets": 2, "act_direct_search_iterations": 7}
    action = _acting_only_option({"act_direct_search": 4}, option, calls)
    assert calls == [(4, 2, 7, 3, 2)]
    assert np.all(np.isfinite(action))
    with pytest.raises(ValueError, match="act_direct_search_sets=2 draws its starts"):
        _tiny_direct(1, 0, act_direct_search_sets=2)


class _DoubleWell2(ControlProblem):
    """``ẋ = v, v̇ = u``, ``l = 0.01 u²``, ``g = (x² − 1)² + v²``: from rest at ``x = 0`` the
    plan ``u = 0`` is stationary (``J = 1``); either well costs about 0.01."""

    state_dim, control_dim = 2, 1
    control_low, control_high = (-2.0,), (2.0,)
    control_weights = (0.01,)
    default_horizon, default_dt = 2.0, 0.1

    def dynamics(self, q, u):
        return torch.stack([q[:, 1], self.clip_control(u)[:, 0]], -1)

    def running_cost(self, q, u):
        return 0.01 * (self.clip_control(u) ** 2).sum(1)

    def terminal_cost(self, q):
        return (q[:, 0] ** 2 - 1.0) ** 2 + q[:, 1] ** 2

    def sample_initial_states(self, n, split="train", rng=None):
        rng = np.random.default_rng() if rng is None else rng
        return torch.as_tensor(rng.uniform(-0.3, 0.3, size=(n, 2)))


def test_the_dp_start_leaves_the_stationary_plan_and_its_box_is_the_models_scales():
    """``dp_plan``: from rest at ``x = 0`` of the 2-D double well, where the plan from ``u = 0``
    stays at the stationary ``J = 1``, the grid DP start reaches a well; its plan does not
    depend on the batch, and ``lower_plan`` of the two keeps it there. ``dp_bounds`` is the
    net's ``q_shift ± DP_SCALES · q_scale``."""
    problem = _DoubleWell2()
    rest = problem.sample_initial_states(3, "test", np.random.default_rng(4))
    q0 = torch.cat([torch.zeros(1, 2, dtype=torch.float64), rest])
    bounds = [[-3.0, 3.0], [-3.0, 3.0]]
    short = direct_plan(problem, q0, iterations=30)
    dp = dp_plan(problem, q0, bounds, iterations=30)
    assert float(short[2][0]) == pytest.approx(1.0, abs=1e-9)
    assert float(dp[2][0]) < 0.05 and bool(torch.isfinite(dp[2]).all())
    alone = dp_plan(problem, q0[2:3], bounds, iterations=30)
    torch.testing.assert_close(alone[1][0], dp[1][2], rtol=0, atol=1e-9)
    assert bool((lower_plan(short, dp)[2] <= short[2]).all())
    net = HamiltonianNet(2)
    net.set_scales(q_shift=torch.tensor([0.5, -1.0]), q_scale=torch.tensor([2.0, 0.1]))
    want = [[0.5 - DP_SCALES * 2.0, 0.5 + DP_SCALES * 2.0]]
    want.append([-1.0 - DP_SCALES * 0.1, -1.0 + DP_SCALES * 0.1])
    np.testing.assert_allclose(dp_bounds(net), want, rtol=1e-6)


def test_the_dp_grid_runs_the_net_in_float32_and_the_plan_is_solved_on_the_model():
    """``dp_plan``'s grid DP and its greedy rollout evaluate a float32 copy of the net (about
    2.5× faster there): its ``f̂`` is the model's to float32 rounding, the model's own net stays
    float64, a problem without a net is used as it is, and the plan's ``Ĵ`` is the cost of its
    controls on the float64 model."""
    from pmp_agents.direct import _float32_model

    model = NeuralPMP("LQR-n2", seed=0, control_mode="direct_lqr")
    h = model.policy.acting_hamiltonian
    assert next(h.parameters()).dtype == torch.float64
    learned = model_problem(model._problem, h)
    coarse = _float32_model(learned)
    assert next(coarse._net.parameters()).dtype == torch.float32
    assert learned._net is h and next(h.parameters()).dtype == torch.float64
    q = torch.randn(64, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    u = torch.rand(64, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        exact, fast = learned.dynamics(q, u), coarse.dynamics(q, u)
    assert fast.dtype == torch.float64
    torch.testing.assert_close(fast, exact, rtol=1e-5, atol=1e-6)
    assert (fast - exact).abs().max() > 0  # it is the float32 net
    plain = _DoubleWell2()
    assert _float32_model(plain) is plain and _float32_model(coarse) is coarse
    q0 = q[:3] * 0.3
    states, controls, cost = dp_plan(learned, q0, dp_bounds(h), iterations=5)
    with torch.no_grad():
        again = rollout(learned, q0, controls=controls)
    torch.testing.assert_close(cost, again.total_cost, rtol=1e-10, atol=1e-12)


def test_the_dp_start_acts_only_and_needs_a_2d_state_and_a_scalar_control(monkeypatch):
    """``act_direct_dp``: ``predict``'s plan adds the DP start (over the model's scales, the
    acting iterations and polish), ``learn``'s plans never do, so the trained weights are
    those without it; on a problem without a 2-D state and a scalar control it is refused
    with the fix, and a non-bool is refused."""
    import pmp_agents.controllers as controllers

    calls = []

    def recording(learned, q0, bounds, iterations, polish_iters=0, gauss_newton=0):
        calls.append((len(bounds), int(iterations), int(polish_iters), int(gauss_newton)))
        return dp_plan(learned, q0, bounds, iterations, polish_iters, gauss_newton)

    monkeypatch.setattr(controllers, "dp_plan", recording)
    action = _acting_only_option({}, {"act_direct_dp": True}, calls)
    assert calls == [(2, 10, 3, 2)] and np.all(np.isfinite(action))
    with pytest.raises(ValueError, match="act_direct_dp plans on a grid of a 2-D state"):
        NeuralPMP("LQR-n4", seed=0, control_mode="direct_lqr", act_direct_dp=True)
    with pytest.raises(ValueError, match="act_direct_dp must be True or False"):
        NeuralPMP("LQR-n2", seed=0, control_mode="direct_lqr", act_direct_dp=1)


def test_beside_the_dp_start_the_acting_plan_runs_no_short_plan_unless_asked(monkeypatch, tmp_path):
    """``act_direct_restarts=None`` (the default) is 6 starts, or 0 with ``act_direct_dp``: the
    acting plan is then the DP start's alone (``predict`` and the refine rounds' acting plans
    call no ``direct_plan``; chosen on MountainCarLong-cont's validation states, session 37),
    an explicit count keeps the short plan beside it, and 0 without the DP start is refused
    with the fix. The plans ``learn`` validates with from ``u = 0`` keep their one start."""
    import pmp_agents.controllers as controllers
    import pmp_agents.neural_pmp as neural_pmp

    assert NeuralPMPConfig().direct_restarts() == 6
    assert NeuralPMPConfig(act_direct_dp=True).direct_restarts() == 0
    assert NeuralPMPConfig(act_direct_dp=True, act_direct_restarts=2).direct_restarts() == 2
    with pytest.raises(ValueError, match="act_direct_restarts=0 leaves the acting plan only"):
        NeuralPMPConfig(act_direct_restarts=0).validate()
    short, grid = [], []

    def short_rec(learned, q0, iterations, polish_iters=0, restarts=1, gauss_newton=0, search=0):
        short.append(int(restarts))
        return direct_plan(learned, q0, iterations, polish_iters, restarts, gauss_newton, search)

    def grid_rec(learned, q0, bounds, iterations, polish_iters=0, gauss_newton=0):
        grid.append(q0.shape[0])
        return dp_plan(learned, q0, bounds, iterations, polish_iters, gauss_newton)

    for module in (controllers, neural_pmp):
        monkeypatch.setattr(module, "direct_plan", short_rec)
        monkeypatch.setattr(module, "dp_plan", grid_rec)
    model = _tiny_direct(None, 2, act_direct_dp=True).learn()
    assert model._controller.restarts == 0 and short and set(short) == {1} and grid == []
    short.clear()
    obs = np.array([[0.5, -0.3], [0.1, 0.2]], dtype=np.float32)
    action, _ = model.predict(obs, episode_start=np.ones(2, dtype=bool), deterministic=True)
    assert short == [] and grid == [2]
    h = model.policy.acting_hamiltonian
    learned = model_problem(model._problem, h)
    q0 = torch.as_tensor(obs, dtype=torch.float64)
    want = dp_plan(learned, q0, dp_bounds(h), 10, 3, 2)[1][:, 0]
    np.testing.assert_allclose(action, model._problem.clip_control(want).numpy(), atol=1e-6)
    grid.clear()
    model._plan_nodes(q0, acting=True, dp=True)  # a refine round's plans under refine_dp
    assert short == [] and grid == [2]
    model._plan_nodes(q0, acting=True, dp=False)  # under refine_search: u = 0 at least
    assert short == [1] and grid == [2]
    model.save(tmp_path / "m.zip")
    both = NeuralPMP.load(tmp_path / "m.zip", act_direct_restarts=2)
    short.clear(), grid.clear()
    both.predict(obs, episode_start=np.ones(2, dtype=bool), deterministic=True)
    assert short == [2] and grid == [2]


def test_under_refine_dp_a_budget_that_ends_inside_the_warm_up_does_not_warn(monkeypatch):
    """The warm-up warning says ``P_φ`` was not trained; the direct plans use ``h_θ`` alone and
    ``refine_dp`` queries ``f`` where they plan (``learn(160_000)`` on MountainCarLong-cont
    validated as the default budget, session 37), so under it the warning is not given."""
    import warnings

    import pmp_agents.direct as direct
    import pmp_agents.neural_pmp as neural_pmp

    cells = (21, 11)
    monkeypatch.setattr(direct, "DP_CELLS", cells)
    monkeypatch.setattr(neural_pmp, "DP_CELLS", cells)
    kw = dict(
        seed=0, control_mode="direct_lqr", forward_iterations=10_000, warmup_iterations=3,
        eval_interval=2, backward_iterations=0, plan_queries=4, act_direct_iterations=5,
        act_direct_polish=2, final_fit_steps=20, refine_rounds=0, act_direct_dp=True,
    )  # fmt: skip
    plain = NeuralPMP("LQR-n2", **kw)
    with pytest.warns(UserWarning, match="inside the 3-iteration warm-up"):
        plain.learn(plain._forward_estimate(2), phase="forward")
    model = NeuralPMP("LQR-n2", refine_dp=True, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        model.learn(model._forward_estimate(2), phase="forward")
    assert model._iterations["forward"] <= 3 and model.num_timesteps > 2 * cells[0] * cells[1]


def test_refine_dp_queries_the_dp_box_plans_the_rounds_with_the_dp_start_and_counts_it(
    monkeypatch, tmp_path
):
    """``refine_dp``: before the final fit ``f`` at ``161 · 61`` states uniform in the DP
    start's box, two controls each (counted, kept in the local memory); the refine round's
    plan adds the DP start (the acting iterations and polish); the kept model is validated
    once more by the acting planner. So ``2 · 161 · 61`` evaluations and one validation more
    than with ``act_direct_dp`` alone, as the budget estimate says. Refused outside
    ``direct_lqr``, on other dimensions and for a non-bool; a saved model loads with
    ``act_direct_dp=False``."""
    import pmp_agents.direct as direct
    import pmp_agents.neural_pmp as neural_pmp
    import pmp_agents.training.tuples as tuples

    cells = (21, 11)  # a coarser grid than DP_CELLS, for the test's time
    monkeypatch.setattr(direct, "DP_CELLS", cells)
    monkeypatch.setattr(neural_pmp, "DP_CELLS", cells)
    planned, boxes = [], []

    def recording(learned, q0, bounds, iterations, polish_iters=0, gauss_newton=0):
        planned.append((q0.shape[0], int(iterations), int(polish_iters), int(gauss_newton)))
        return dp_plan(learned, q0, bounds, iterations, polish_iters, gauss_newton)

    original = tuples.TupleData.push_local

    def pushing(self, q, keep=False):
        if keep:
            boxes.append((q.detach().clone(), dp_bounds(self.policy.acting_hamiltonian)))
        return original(self, q, keep)

    monkeypatch.setattr(neural_pmp, "dp_plan", recording)
    monkeypatch.setattr(tuples.TupleData, "push_local", pushing)
    plain = _tiny_direct(1, 0, act_direct_dp=True)
    plain_estimate = plain._forward_estimate(plain.config.forward_iterations)
    plain.learn()
    assert planned == [] and boxes == []
    model = _tiny_direct(1, 0, act_direct_dp=True, refine_dp=True)
    estimate = model._forward_estimate(model.config.forward_iterations)
    model.learn()
    assert planned == [(model.config.plan_queries, 10, 3, 0)]
    ((states, bounds),) = boxes
    assert states.shape == (cells[0] * cells[1], 2)
    for k, (lo, hi) in enumerate(bounds):
        assert lo < float(states[:, k].min()) and float(states[:, k].max()) < hi
    assert len(model._forward.data.local) >= 2 * states.shape[0]
    extra = 2 * states.shape[0] + model._evaluation_cost()
    assert model.num_timesteps == plain.num_timesteps + extra
    assert estimate - plain_estimate == extra and model.num_timesteps <= estimate
    with pytest.raises(ValueError, match="refine_dp fits the model where the grid DP start"):
        NeuralPMP("LQR-n2", seed=0, refine_dp=True)  # the sweep
    with pytest.raises(ValueError, match="LQRn4Problem with state_dim 4 and control_dim 2"):
        NeuralPMP("LQR-n4", seed=0, control_mode="direct_lqr", refine_dp=True)
    with pytest.raises(ValueError, match="refine_dp must be True or False"):
        NeuralPMP("LQR-n2", seed=0, control_mode="direct_lqr", refine_dp=1)
    path = tmp_path / "refine_dp.zip"
    model.save(path)
    quick = NeuralPMP.load(path, act_direct_dp=False)  # acting without the DP start
    assert quick.config.refine_dp and not quick._controller.dp


def test_lqr_gains_of_an_exact_linear_model_are_the_riccati_gains(lqr):
    """For a linear-quadratic problem the gains do not depend on the plan, and the RK4 map's
    linearisation and cost Hessians give the zero-order-hold Riccati gains to RK4 accuracy."""
    problem, learned, q0 = lqr
    exact = problem.riccati_optimum(q0)
    gains = lqr_gains(learned, exact.states, exact.controls)
    assert gains.shape == (4, problem.num_steps, 2, 4)
    for b in range(4):
        torch.testing.assert_close(gains[b], exact.gains, rtol=1e-5, atol=1e-6)


def test_the_feedback_around_one_plan_is_optimal_from_a_perturbed_start(lqr):
    """LQ: the optimal control is affine in the state, so ``û − K (q − x̂)`` around the plan
    of ``q0`` is the optimal feedback from any other start."""
    problem, learned, q0 = lqr
    exact = problem.riccati_optimum(q0)
    gains = lqr_gains(learned, exact.states, exact.controls)
    q1 = q0 + 0.3 * torch.tensor([1.0, -1.0, 0.5, 0.0], dtype=torch.float64)
    grid = problem.time_grid
    q, cost = q1.clone(), torch.zeros(4, dtype=torch.float64)
    for k in range(problem.num_steps):
        dx = (q - exact.states[:, k])[..., None]
        u = exact.controls[:, k] - (gains[:, k] @ dx)[..., 0]
        q, c = problem.integrate_interval(q, u, float(grid[k + 1] - grid[k]))
        cost = cost + c
    cost = cost + problem.terminal_cost(q)
    torch.testing.assert_close(cost, problem.riccati_optimum(q1).cost, rtol=1e-5, atol=0)


def test_model_problem_never_calls_the_true_dynamics_and_keeps_the_declared_costs(monkeypatch):
    problem = get_problem("Pendulum-cont")
    calls = []
    for name in ("dynamics", "dynamics_jacobian_u"):
        monkeypatch.setattr(type(problem), name, lambda self, q, u: calls.append(1) or q)
    lqr = get_problem("LQR-n2")
    learned = model_problem(problem, _ExactParts(lqr), k0=5)
    q, u = torch.ones(3, 2, dtype=torch.float64), torch.full((3, 1), 0.5, dtype=torch.float64)
    learned.integrate_interval(q, u, 0.05)
    torch.testing.assert_close(learned.dynamics_jacobian_u(q, u), lqr.dynamics_jacobian_u(q, u))
    assert calls == []
    assert learned.num_steps == problem.num_steps - 5 and learned.time_grid[0] == 0.0
    torch.testing.assert_close(learned.running_cost(q, u), problem.running_cost(q, u))
    assert problem.num_steps == 20  # the original is untouched


def test_model_problem_refuses_a_net_without_learned_dynamics():
    problem = get_problem("Pendulum-cont")
    with pytest.raises(TypeError, match="control_affine"):
        model_problem(problem, HamiltonianNet(2))
    with pytest.raises(TypeError, match="defines no"):
        NeuralPMP("Pendulum-cont", preset="paper", control_mode="direct_lqr")
    paper = NeuralPMP("Pendulum-cont", preset="paper")
    with pytest.raises(TypeError, match="defines no"):
        paper.control_mode = "direct_lqr"
    assert paper.control_mode == "open_loop"  # unchanged
    with pytest.raises(ValueError, match="k0 must be in 0..19"):
        model_problem(problem, _ExactParts(problem), k0=20)


def test_direct_lqr_predicts_from_its_plan_and_survives_save_load(tmp_path):
    model = NeuralPMP(
        "LQR-n2", seed=0, control_mode="direct_lqr", forward_iterations=3, warmup_iterations=1,
        backward_iterations=0, act_direct_iterations=10, final_fit_steps=5,
    )  # fmt: skip
    model.learn()
    problem = model._problem
    n, m, steps = problem.state_dim, problem.control_dim, problem.num_steps
    obs = problem.sample_initial_states(3, "test", np.random.default_rng(0)).numpy()
    a1, st = model.predict(obs)
    assert a1.shape == (3, m) and st.shape == (3, 1 + steps * (n + m + m * n))
    a2, st2 = model.predict(obs + 0.1, state=st)  # the plan is kept: û_1 − K_1 (q − x̂_1)
    node = st[:, 1:].reshape(3, steps, n + m + m * n)[:, 1]
    expected = node[:, n : n + m] - np.einsum(
        "bmn,bn->bm", node[:, n + m :].reshape(3, m, n), obs + 0.1 - node[:, :n]
    )
    np.testing.assert_allclose(a2, np.clip(expected, problem.control_low, problem.control_high),
                               rtol=1e-6, atol=1e-6)  # fmt: skip
    np.testing.assert_array_equal(st2[:, 1:], st[:, 1:])
    model.save(tmp_path / "m.zip")
    loaded = NeuralPMP.load(tmp_path / "m.zip")
    b1, _ = loaded.predict(obs)
    np.testing.assert_allclose(b1, a1, rtol=0, atol=1e-12)
    assert loaded._controller.restarts == 6  # the default act_direct_restarts
    one = NeuralPMP.load(tmp_path / "m.zip", act_direct_restarts=1)
    assert one._controller.restarts == 1 and one.predict(obs)[0].shape == (3, m)
    with pytest.raises(ValueError, match="act_direct_restarts must be an integer >= 0 or None"):
        NeuralPMP.load(tmp_path / "m.zip", act_direct_restarts=-1)
    with pytest.raises(ValueError, match="act_direct_restarts=0 leaves the acting plan only"):
        NeuralPMP.load(tmp_path / "m.zip", act_direct_restarts=0)
    assert loaded._controller.gauss_newton == 20  # the default act_direct_gauss_newton
    with pytest.raises(ValueError, match="act_direct_gauss_newton must be an integer >= 0"):
        NeuralPMP.load(tmp_path / "m.zip", act_direct_gauss_newton=-1)
    sweep = NeuralPMP.load(tmp_path / "m.zip", control_mode="sweep_feedback")
    assert sweep.predict(obs)[1].shape == (3, 1 + steps * (2 * n + n * n))


def test_final_fit_steps_default_to_25_per_iteration_up_to_10000_in_every_mode():
    assert NeuralPMPConfig(control_mode="direct_lqr").final_fit(400) == 10_000
    assert NeuralPMPConfig().final_fit(400) == 10_000
    assert NeuralPMPConfig().final_fit(1000) == 10_000
    assert NeuralPMPConfig().final_fit(4) == 100
    assert NeuralPMPConfig(control_mode="direct_lqr", final_fit_steps=0).final_fit(400) == 0
    assert NeuralPMPConfig(final_fit_steps=7).final_fit(400) == 7
    assert PRESETS["paper"].final_fit(400) == 0
    with pytest.raises(ValueError, match="final_fit_steps must be an integer >= 0 or None"):
        NeuralPMPConfig(final_fit_steps=-1).validate()


def test_final_fit_lowers_the_tuple_error_without_new_evaluations():
    model = NeuralPMP(
        "Pendulum-cont", seed=0, forward_iterations=2, warmup_iterations=1, final_fit_steps=0
    )
    model.learn(phase="forward")
    data = model._forward.data
    net = model.policy.hamiltonian
    pool = {c: data.local.column(c) for c in "qufl"}

    def error():
        with torch.no_grad():
            a, b, _ = net.parts(pool["q"])
            f_hat = a + torch.einsum("bnm,bm->bn", b, pool["u"])
        return float(((f_hat - pool["f"]) / pool["f"].std(0)).pow(2).mean())

    before, evals = error(), model._counts.total
    data.final_fit(net, 300)
    assert error() < 0.5 * before
    assert model._counts.total == evals


def test_final_fit_is_kept_only_if_it_lowers_the_validation_cost(monkeypatch):
    """With keep_best, the fitted model is validated once more (counted) and rolled back when
    its J is not lower than the kept checkpoint's."""
    from pmp_agents.training.tuples import TupleData

    def ruin(self, net, steps, batch_size=512):  # a "fit" that makes the model useless
        with torch.no_grad():
            for p in net.parameters():
                p.mul_(-3.0)
        return 0.0

    def settings(**kw):
        base = dict(seed=0, forward_iterations=4, warmup_iterations=1, eval_interval=2,
                    backward_iterations=0, final_fit_steps=50)  # fmt: skip
        return {**base, **kw}

    off = NeuralPMP("Pendulum-cont", **settings(keep_best=False))
    off.learn()
    monkeypatch.setattr(TupleData, "final_fit", ruin)
    model = NeuralPMP("Pendulum-cont", **settings())
    model.learn()
    kept = NeuralPMP("Pendulum-cont", **settings(final_fit_steps=0))
    kept.learn()
    for a, b in zip(model.policy.hamiltonian.parameters(), kept.policy.hamiltonian.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)  # rolled back to the checkpoint
    one = model._evaluation_cost()
    assert model.num_timesteps == kept.num_timesteps + one  # the final validation is counted
    assert model._forward_estimate(4) == kept._forward_estimate(4) + one
    assert off._forward_estimate(4) == kept._forward_estimate(4)  # no final validation


def test_refine_rounds_default_to_twelve_under_direct_lqr_and_zero_elsewhere():
    assert NeuralPMPConfig(control_mode="direct_lqr").refine() == 12
    assert NeuralPMPConfig().refine() == 0
    assert NeuralPMPConfig(refine_rounds=3).refine() == 3
    assert NeuralPMPConfig(control_mode="direct_lqr", refine_rounds=0).refine() == 0
    assert PRESETS["paper"].refine() == 0
    with pytest.raises(ValueError, match="refine_rounds must be an integer >= 0 or None"):
        NeuralPMPConfig(refine_rounds=-1).validate()


def test_refine_rounds_count_their_plan_nodes_and_validations_and_never_raise_the_kept_j():
    """Each round queries ``f`` at the acting plans' nodes from ``plan_queries`` train states
    and validates the refitted model (both counted, both in the budget's estimate); the kept
    model's validation J is never above the model without rounds."""

    def make(rounds):
        return NeuralPMP(
            "LQR-n2", seed=0, control_mode="direct_lqr", forward_iterations=4,
            warmup_iterations=1, eval_interval=2, backward_iterations=0, plan_queries=4,
            act_direct_iterations=10, act_direct_polish=3, final_fit_steps=50,
            refine_rounds=rounds,
        )  # fmt: skip

    base, refined = make(0), make(2)
    estimates = base._forward_estimate(4), refined._forward_estimate(4)
    base.learn()
    refined.learn()
    nodes = 4 * base._problem.num_steps
    one = base._evaluation_cost()
    assert refined.num_timesteps == base.num_timesteps + 2 * (nodes + one)
    assert estimates[1] == estimates[0] + 2 * (nodes + one)
    assert estimates[1] >= refined.num_timesteps
    assert refined._validation_cost() <= base._validation_cost() + 1e-12


def test_refine_rounds_plan_from_the_latest_refit_keep_their_nodes_and_stop_after_misses(
    monkeypatch,
):
    """Each round plans with the previous round's refit whether or not its validation J was
    lower, the local memory keeps every node (none of its rows is dropped, even when full),
    the rounds stop after ``_REFINE_PATIENCE`` in a row without a lower J, and the model with
    the lowest J is loaded at the end, also when a callback stops them."""
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    from pmp_agents.neural_pmp import _REFINE_PATIENCE as patience

    model = NeuralPMP(
        "LQR-n2", seed=0, control_mode="direct_lqr", forward_iterations=4,
        warmup_iterations=1, eval_interval=2, backward_iterations=0, plan_queries=4,
        act_direct_iterations=10, act_direct_polish=3, final_fit_steps=50, refine_rounds=0,
    ).learn()  # fmt: skip
    model.config = model.config.replace(refine_rounds=patience + 4)
    h, data = model.policy.hamiltonian, model._forward.data
    data.local.capacity = len(data.local)  # full: a FIFO push would drop its oldest rows
    before = {c: data.local.column(c).clone() for c in ("q", "u", "f")}

    def snapshot():
        return {k: v.clone() for k, v in h.state_dict().items()}

    validated, planned, stored = [], [], []
    costs = iter([3.0, 1.0] + [1.5] * patience + [0.5])  # against the kept 2.5: miss, lower, misses

    def validation(acting=False):
        assert not acting  # without refine_search the rounds validate as learn plans
        validated.append(snapshot())
        return next(costs)

    plan_nodes, push_plan = model._plan_nodes, data.push_plan
    monkeypatch.setattr(model, "_validation_cost", validation)
    monkeypatch.setattr(
        model,
        "_plan_nodes",
        lambda q0, acting=False, dp=False: planned.append(snapshot()) or plan_nodes(q0, acting, dp),
    )
    monkeypatch.setattr(
        data, "push_plan", lambda q, u, keep=False: stored.append(keep) or push_plan(q, u, keep)
    )
    callback = CallbackList([])
    callback.init_callback(model)
    assert model._refine(data, 20, 2.5, callback)

    rounds = 2 + patience  # stopped after `patience` misses in a row
    assert len(validated) == rounds and stored == [True] * rounds
    for k in range(1, rounds):  # round k + 1 planned with round k's refit, kept or not
        for name, value in validated[k - 1].items():
            torch.testing.assert_close(planned[k][name], value, rtol=0, atol=0)
    for name, value in validated[1].items():  # the lowest J's model is loaded
        torch.testing.assert_close(h.state_dict()[name], value, rtol=0, atol=0)
    rows = len(before["q"])
    assert len(data.local) == rows + rounds * 4 * model._problem.num_steps
    for c, value in before.items():
        torch.testing.assert_close(data.local.column(c)[:rows], value, rtol=0, atol=0)

    class StopAfter(BaseCallback):
        def __init__(self, calls: int) -> None:
            super().__init__()
            self.calls = calls

        def _on_step(self) -> bool:
            return self.n_calls <= self.calls

    start = snapshot()
    costs = iter([9.0])  # round 1's refit is worse than the kept 2.5
    stop = StopAfter(4 * model._problem.num_steps)  # round 2's plan stops it
    stop.init_callback(model)
    assert not model._refine(data, 20, 2.5, stop)
    for name, value in start.items():  # the kept model, not round 1's refit
        torch.testing.assert_close(h.state_dict()[name], value, rtol=0, atol=0)


def test_learn_plans_from_one_start_and_predict_with_act_direct_restarts(monkeypatch):
    """The validations and the refine rounds plan from ``u = 0`` alone, polish with Newton
    from the start and search no schedules, so ``act_direct_restarts``,
    ``act_direct_gauss_newton`` and ``act_direct_search`` change acting only: the same
    trained weights and counts with 1 start, no Gauss-Newton steps and no search or 3
    starts, 2 of them and a search of 4, and ``predict`` afterwards plans with those."""
    import pmp_agents.controllers as controllers
    import pmp_agents.neural_pmp as neural_pmp

    calls = []

    def recording(learned, q0, iterations, polish_iters=0, restarts=1, gauss_newton=0, search=0):
        calls.append((int(restarts), int(gauss_newton), int(search)))
        return direct_plan(learned, q0, iterations, polish_iters, restarts, gauss_newton, search)

    monkeypatch.setattr(controllers, "direct_plan", recording)
    monkeypatch.setattr(neural_pmp, "direct_plan", recording)

    one, three = _tiny_direct(1, 0).learn(), _tiny_direct(3, 2, act_direct_search=4)
    calls.clear()
    three.learn()
    assert calls and set(calls) == {(1, 0, 0)}
    assert three.num_timesteps == one.num_timesteps
    for name, value in one.policy.state_dict().items():
        torch.testing.assert_close(three.policy.state_dict()[name], value, rtol=0, atol=0)
    calls.clear()
    three.predict(np.zeros((2, 2), dtype=np.float32), episode_start=np.ones(2, dtype=bool))
    assert calls == [(3, 2, 4)]
    with pytest.raises(ValueError, match="act_direct_search must be an integer >= 0"):
        _tiny_direct(1, 0, act_direct_search=-1)


def _acting_only_option(base: dict, option: dict, calls: list) -> np.ndarray:
    """Train ``_tiny_direct(3, 2, **base)`` with and without the acting ``option``: no call
    is recorded in ``learn`` and the trained weights are the same; return the optioned
    model's first action on two states (``predict``, which makes the recorded calls)."""
    plain = _tiny_direct(3, 2, **base).learn()
    model = _tiny_direct(3, 2, **base, **option).learn()
    assert calls == []
    for name, value in plain.policy.state_dict().items():
        torch.testing.assert_close(model.policy.state_dict()[name], value, rtol=0, atol=0)
    obs = np.array([[0.5, -0.3], [0.1, 0.2]], dtype=np.float32)
    return model.predict(obs, episode_start=np.ones(2, dtype=bool), deterministic=True)[0]


def _tiny_direct(starts, gauss_newton, **kw):
    return NeuralPMP(
        "LQR-n2", seed=0, control_mode="direct_lqr", forward_iterations=4,
        warmup_iterations=1, eval_interval=2, backward_iterations=0, plan_queries=4,
        act_direct_iterations=10, act_direct_polish=3, final_fit_steps=50,
        refine_rounds=1, act_direct_restarts=starts, act_direct_gauss_newton=gauss_newton, **kw,
    )  # fmt: skip


def test_refine_search_rolls_out_the_true_system_along_the_search_and_counts_it(monkeypatch):
    """``refine_search``: each refine round also rolls out the true system from
    ``plan_queries`` train states along the search's schedule and the plan from it (counted,
    ``N ·`` evaluations per step each), and queries ``f`` at those nodes (kept in the local
    memory): per round ``plan_queries · N · (2 + 2 · evaluations per step)`` more counted
    evaluations than without, and one validation more, as the budget estimate says; the
    stored rows are the true rollouts' states."""
    import pmp_agents.training.tuples as tuples

    pushed = []
    original = tuples.TupleData.push_plan

    def recording(self, q, u, keep=False):
        pushed.append((q.detach().clone(), u.detach().clone(), keep))
        return original(self, q, u, keep)

    monkeypatch.setattr(tuples.TupleData, "push_plan", recording)
    plain = _tiny_direct(1, 0)
    plain_estimate = plain._forward_estimate(plain.config.forward_iterations)
    plain.learn()
    pushed.clear()
    searched = _tiny_direct(1, 0, refine_search=8)
    estimate = searched._forward_estimate(searched.config.forward_iterations)
    searched.learn()
    acc, n_q = searched._access, searched.config.plan_queries
    # and the kept phase-1 model's validation once more, by the acting planner
    extra = n_q * acc.num_steps * (2 + 2 * acc.evaluations_per_step) + searched._evaluation_cost()
    assert searched.num_timesteps == plain.num_timesteps + extra
    assert estimate == plain_estimate + extra
    assert searched.num_timesteps <= estimate
    search_rows = [(q, u) for q, u, keep in pushed if keep][-2:]
    problem = get_problem("LQR-n2")
    for q, u in search_rows:
        truth = rollout(problem, q[:, 0], controls=u).states[:, :-1]
        torch.testing.assert_close(q, truth)
    with pytest.raises(ValueError, match="refine_search must be an integer >= 0"):
        _tiny_direct(1, 0, refine_search=-1)


def test_refine_search_validates_the_final_fit_and_the_rounds_with_the_acting_planner(monkeypatch):
    """Under ``refine_search`` phase 1's validations plan from ``u = 0`` alone, and the kept
    phase-1 model, the final fit and each refine round are validated with the acting
    planner's starts, Gauss-Newton steps and search: three such validations here (one
    round), each one episode-start plan."""
    import pmp_agents.controllers as controllers

    calls = []

    def recording(learned, q0, iterations, polish_iters=0, restarts=1, gauss_newton=0, search=0):
        calls.append((int(restarts), int(gauss_newton), int(search)))
        return direct_plan(learned, q0, iterations, polish_iters, restarts, gauss_newton, search)

    monkeypatch.setattr(controllers, "direct_plan", recording)
    _tiny_direct(3, 2, act_direct_search=4, refine_search=8).learn()
    first = len(calls) - 3
    assert first >= 1
    assert calls == [(1, 0, 0)] * first + [(3, 2, 4)] * 3
