"""Typed, validated configuration of :class:`~pmp_agents.NeuralPMP` and its two presets.

``NeuralPMP(env, preset="ours", **overrides)`` starts from :data:`PRESETS` ``[preset]`` and
replaces the fields named in ``overrides``; :meth:`NeuralPMPConfig.validate` checks every
field in one place, and its errors name the field, the value received and what is valid.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

__all__ = ["CONTROL_MODES", "PRESETS", "NeuralPMPConfig", "make_config"]

#: acting rules: the paper's open loop along the learned flow, and ours (the learned
#: extremal planned by a Newton/Riccati sweep plus neighbouring-extremal feedback); each
#: with ``u*`` at the left end of the control interval or at its midpoint(s); and
#: ``direct_lqr`` (ours, an option: L-BFGS on the learned ``f̂`` and a time-varying LQR)
CONTROL_MODES = (
    "open_loop", "open_loop_midpoint", "sweep_feedback", "sweep_feedback_midpoint", "direct_lqr",
)  # fmt: skip
_LOSS_TYPES = ("mse", "smooth_l1")
_STRUCTURES = ("auto", "mlp", "control_affine")
_ACCESS = ("values", "jacobians")
_SOLVERS = ("rk4", "odeint", "odeint_adjoint")
#: beyond this many control steps the defaults re-plan every ``_LONG_REPLAN`` intervals
#: (``act_replan_interval=None``); the same 64 as the scale fit's state window
_LONG_HORIZON = 64
_LONG_REPLAN = 5
#: ``final_fit_steps=None``: 25 steps per phase-1 iteration of the ``learn`` call, at most
#: 10,000 (reached at the default 400 iterations; session 21: on ``CartPoleSwingUp-cont``
#: 3,000 steps gave J 0.51 and 10,000 J 0.074; on CartPole-cont and Pendulum-cont 10,000 was
#: as good as 3,000)
_FINAL_FIT = 10_000
_FINAL_FIT_PER_ITERATION = 25
#: ``refine_rounds=None`` under ``direct_lqr``: at most this many rounds (session 24: 2; on the
#: cart-pole swing-up, seed 1, J 0.0994 after phase 1's final fit, 0.0233 after one round,
#: 0.0224 after two. Session 29: with the rounds' nodes kept, the lowest validation J of 12
#: rounds came at round 9 on the swing-up and round 8 on the acrobot, seed 0)
_REFINE_DIRECT = 12


@dataclass(frozen=True)
class NeuralPMPConfig:
    """Every knob of NeuralPMP (see :class:`~pmp_agents.NeuralPMP` for the method).

    Model and access:

    :param access: what ``learn`` takes from the true system (SPEC §8): ``"values"``
        (values of ``f`` at chosen points and rollouts, counted) or ``"jacobians"`` (also
        ``f_q``, ``f_u``; needed by ``gradient_matching``; rows are labelled white-box).
    :param hamiltonian_structure: ``"mlp"`` (the paper's ``h_θ``), ``"control_affine"``
        (``h = p·a(q) + l₀(q) + min_u(B(q)ᵀp·u + R u²)`` with the declared ``l₀``) or
        ``"auto"`` (control-affine when the problem declares ``control_weights``).
    :param normalize: input/output scales from data (ours) instead of unit scales (paper).

    Phase 1, ``Forward(T)``:

    :param loss_type: ``"mse"`` or ``"smooth_l1"`` (β = 1, the paper's reference code).
    :param alpha1: weight of ``‖P_φ(q0) − ∇g(q0)‖²`` (paper 0.1).
    :param alpha2: weight of the terminal condition ``‖p_T − ∇g(q_T)‖²`` (paper 1).
    :param beta1: weight of Hamiltonian matching ``‖h_θ − (p·f + l)‖²`` (paper 10).
    :param gradient_matching: weight of ``‖∇h_θ − (∂H/∂q, f)‖²`` (needs
        ``access="jacobians"``; 0 by default).
    :param dynamics_fit: weight of the structured net's tuple fit ``a + B u = f(q, u)``
        on the replay and the local memory (values of ``f``).
    :param n_train_states: fixed pool of train states (paper 640).
    :param batch_size: ``q0`` per iteration (paper 32); also the pool states per cost search.
    :param hamiltonian_batch_size: replay tuples per ``h_θ`` step.
    :param gradient_steps: ``h_θ`` steps per iteration.
    :param buffer_size: replay capacity (FIFO; not saved). The local memory (local samples
        and plan nodes) holds ``buffer_size / 4`` rows, or one round of plan queries and
        one search interval of local samples where that is more (``N > 106`` at the
        defaults; :func:`~pmp_agents.training.tuples.local_capacity`).
    :param hamiltonian_learning_rate: Adam rate of ``h_θ`` (None: ``learning_rate``).
    :param hamiltonian_lr_outputs: the structured ``h_θ``'s rate is
        ``hamiltonian_learning_rate × min(1, √(hamiltonian_lr_outputs / k))`` with
        ``k = n(1 + m)`` the outputs of its dynamics heads ``a(q)``, ``B(q)`` (0: no
        scaling). Adam moves every weight of the shared body by about the rate per step, and
        each such move changes all ``k`` outputs: at ``k = 544`` (``LQR-n32``) the fit at
        3e-3 drifts upward on fixed data, at 3e-4 it converges; at ``k ≤ 8`` (Pendulum,
        CartPole, the double integrator) 3e-3 is better than 3e-4.
    :param joint: train ``h_θ`` and ``P_φ`` on the sum of the phase-1 terms (the paper's
        L(θ, φ)); default: β1 trains ``h_θ``, α1/α2 train ``P_φ``.
    :param cost_search: choose costates by the cost predicted along the model's own flow
        (cross-entropy multi-start shooting, distilled into ``P_φ``; ours).
    :param search_interval: iterations between cost searches.
    :param exploration_noise: costate noise (in ``p`` scales) of the data flows.
    :param nodes_per_flow: nodes of each data flow whose tuples are queried (0: every node,
        the paper; ours samples a few per flow, which is what makes it sample-efficient).
    :param local_samples: states per iteration, around the train states (5× their spread),
        queried at a uniform random control and at the box centre (0: off).
    :param local_dynamics_fit: weight of the tuple fit on those local samples.
    :param plan_queries: train states whose planned extremals (the acting sweep's plan of
        the current ``h_θ``) are queried at every cost search: ``f`` at each plan node and
        its planned control, fitted like the local samples; each node is one counted
        evaluation (default 32 since v0.7; 0: off, as the paper preset). The planner's
        trajectories are where an optimistic model is wrong.
    :param keep_best: keep the phase-1 checkpoint with the lowest true-dynamics J on the
        validation states (their rollouts are counted).
    :param final_fit_steps: after phase 1 (and ``keep_best``), this many Adam steps of the
        control-affine ``h_θ``'s dynamics heads on its local memory, with a cosine-decayed
        rate (:meth:`~pmp_agents.training.tuples.TupleData.final_fit`; no new evaluation of
        ``f``; 0: off). With ``keep_best`` the fitted model is validated once more (counted)
        and kept only if its validation J is lower. None (default since v0.10): 25 steps
        per phase-1 iteration of the ``learn`` call, at most 10,000 (the default 400
        iterations reach it), in every control mode (v0.9: 10,000 under ``direct_lqr``, 0
        otherwise).
    :param refine_rounds: after phase 1's final fit, at most this many rounds of: the acting
        plans (the full acting planner: under ``direct_lqr`` ``act_direct_iterations`` L-BFGS
        iterations and the polish from ``u = 0`` alone, not the plan queries' 20) from
        ``plan_queries`` train states, ``f`` at their nodes (counted, ``plan_queries · N`` at
        most; the local memory keeps every round's nodes), and the final fit again, validated
        (counted). Each round plans with the latest refit, kept or not; the rounds stop after
        4 in a row without a lower validation J, and the model with the lowest J is kept
        (:meth:`refine`). The plan queries of phase 1 follow the plans of the model of their
        time; these follow the final model's, which is where the acting goes. None (default):
        12 under ``direct_lqr`` and 0 in the other modes, whose plan queries already use the
        acting planner. Session 24's 2 rounds, whose nodes the local memory's FIFO dropped
        again, left the acrobot at J 11.4 (zero control 20); with the nodes kept and 12
        rounds (session 29, seed 0, 32 validation states) it swings up every state at J
        0.584 (J* 0.4525), and the cart-pole swing-up goes from +0.73 % to +0.31 %. Seeds
        0–3 on 32 test states: the acrobot +25 / +42 / +21 / +194 % (seed 3 stopped at
        round 6), the swing-up +0.22 / +0.49 / +0.27 / +0.21 % (was +0.95 % on average).
    :param n_validation_states: validation states (test distribution, the learner's own
        seed). None (default): ``min(32, max(8, 2048 // N))`` at ``N`` control steps, so
        that one validation rolls out at most about 2,048 state-steps (32 states up to
        ``N = 64``; 10 at ``N = 200``); see :meth:`validation_states`.
    :param eval_interval: iterations between validation evaluations.
    :param forward_iterations: phase-1 iterations of ``learn(None)``.
    :param warmup_iterations: first phase-1 iterations that fit ``h_θ`` only.

    Phase 2, ``Backward(T)`` (the Hamiltonian VAE):

    :param beta2: weight of the KL term (paper 1).
    :param backward_iterations: phase-2 iterations (phase 2 trains on the model's own
        flows and evaluates no ``f``, so they do not depend on ``total_timesteps``).
    :param train_decoder_hamiltonian: train ``h_λ`` (paper); False keeps ``h_λ = h_θ``.

    Acting and flows:

    :param control_mode: one of :data:`CONTROL_MODES`.
    :param act_sweep_substeps: midpoint nodes per interval of the acting sweep (None: the
        env's RK4 substeps).
    :param act_sweep_iterations: Newton iterations of the acting sweep.
    :param act_control_nodes: the ``_midpoint`` modes hold, over each control interval, the
        mean of the model's ``u*`` at the midpoints of this many equal parts of it (1: at
        the interval's midpoint alone, v0.5).
    :param act_continuation_steps: where neither start of the acting sweep converges, solve
        again along this many initial states from a minimiser of the declared ``g`` to the
        state, each warm-started from the last (continuation; 0: off).
    :param act_replan_interval: ``sweep_feedback`` modes: solve the extremal again from the
        observed state every this many control intervals, warm-started from the kept plan
        (0: keep the episode start's plan; costs one solve per re-plan in ``predict``).
        None: :meth:`replan_interval`, 0 up to ``N = 64`` control steps and 5 beyond.
    :param act_direct_iterations: ``direct_lqr``: L-BFGS iterations of the acting plan on
        the learned model (:mod:`pmp_agents.direct`) at the episode start, before the
        polish (the plan queries of phase 1 run 20 and no polish). The L-BFGS of the sine
        parameterisation creeps where the plan's controls sit on the box; the polish's
        Newton steps do not. On the cart-pole swing-up (session 27; five models acting with
        6 starts on 64 validation states) 10 iterations and 120 polish steps give +0.403 %
        against 200 and 60's +0.406 %, in 0.4× the time; five seeds retrained so are +0.69
        to +1.54 % from the best known plans on 64 test states, with ``learn`` in 0.53× the
        time (seed 0, both codes at once).
    :param act_direct_polish: ``direct_lqr``: iterations of the box-constrained DDP
        (:func:`pmp_agents.envs.ilqr.polish`) on the learned model after those L-BFGS
        iterations, at most; a plan leaves them when it converges (0: none; the plan
        queries never polish). On the cart-pole swing-up 60 took the package from J 0.078 /
        0.272 to 0.033 / 0.031 (seeds 0 / 1; session 23).
    :param act_direct_restarts: ``direct_lqr``: starts of each acting plan, ``u = 0`` (the
        box centre) and ``act_direct_restarts − 1`` fixed random control sequences (seeded,
        the same for every state, so a state's plan does not depend on its batch); the plan
        with the lowest cost on the learned model is kept. Acting only: the plans ``learn``
        makes (its validations and refine rounds) start from ``u = 0`` alone, so the trained
        model does not depend on this value, except under ``refine_search``, whose final
        fit and rounds validate with the acting planner (on the swing-up, five seeds trained with 6
        starts were +1.72 % on average and up to +6.0 %, in 2.7× the time; trained with one
        and acting with 6, −0.16 %; both against a reference found 1 % high in session 27,
        against which the latter is +0.94 %). Plan time grows with the starts.
        A non-convex problem's plan from one start ends in a local minimum on some states: on
        the cart-pole swing-up (64 validation states, the session-24 models of seeds 0 / 1)
        1 / 4 / 6 starts give +7.1 / +1.2 / +0.4 % and +8.4 / +1.7 / +1.0 % against the oracle.
        None: 6, or 0 with ``act_direct_dp``; 0 (only with ``act_direct_dp``) runs no short plan
        (``u = 0``, the random and the search starts), the DP start alone. On
        ``MountainCarLong-cont`` (the session-36 models of seeds 0 / 1, 50 validation states)
        the DP start's plan had the lower cost on the model on every state against 6 starts
        and against ``u = 0``, and the 6 starts took 71 / 69 % of the plan time (session 37).
    :param act_direct_search: ``direct_lqr``: bang-bang schedules of the acting plan's search
        start (:func:`~pmp_agents.direct.search_controls`: per state the cheapest of them on
        the learned model, one more start beside the others; 0: none). Acting only, like
        ``act_direct_restarts`` (with its exception). It finds swings the random starts miss
        (the acrobot's plans that wind the elbow), so it pays only on a model that is right
        along them: see ``refine_search``. Measured in sessions 32–33
        (``docs/neural_pmp_generality.md``).
    :param act_direct_search_sets: ``direct_lqr``, with ``act_direct_search``: starts of the
        acting plan's long search (:func:`~pmp_agents.direct.long_search_plan`; 0: none).
        Each is the cheapest on the model of its own seeded set of ``act_direct_search``
        schedules; they run ``act_direct_search_iterations`` L-BFGS iterations and the
        polish apart from the short plan's starts, and per state the plan with the lower
        cost on the model is kept. Acting only, like ``act_direct_restarts`` (with its
        exception). On the acrobot the short plan's starts end in local minima of the model
        that a long solve from other swings leaves: five models trained with
        ``refine_search=256, act_direct_search=2048`` go from +20.6 % to +14.3 % on 32 test
        states against the 16-start oracle with 2 sets, in about 2× the plan time (session
        34, ``docs/neural_pmp_generality.md``).
    :param act_direct_search_iterations: ``direct_lqr``: L-BFGS iterations of the long
        search's starts, before the polish (150: the oracle's on the acrobot).
    :param act_direct_dp: ``direct_lqr``, problems with a 2-D state and a scalar control:
        one more start of the acting plan from grid dynamic programming on the learned model
        (:func:`~pmp_agents.direct.dp_plan`, over the model's state shift ± 3 state scales),
        with the acting iterations and polish; per state the plan with the lower cost on the
        model is kept, and by default (``act_direct_restarts=None``) it is the acting plan's
        only start. Acting only, like ``act_direct_restarts`` (with its exception). On
        ``MountainCarLong-cont`` the acting starts end in local minima of an accurate model:
        on a model refitted to the true ``f`` (a diagnosis) the acting plan is +72 % on 24
        test states and +0.26 % with this start (session 35); with ``refine_dp`` the models
        ``learn`` makes are accurate enough for it (session 36,
        ``docs/neural_pmp_generality.md``).
    :param refine_dp: ``direct_lqr``, problems with a 2-D state and a scalar control
        (use it with ``act_direct_dp=True``): ``learn`` fits the model where the grid DP
        start plans. Before the final fit, ``f`` at ``161 · 61`` states uniform in the DP
        start's box (the model's state shift ± 3 scales), two controls each as the local
        samples (counted, kept in the local memory); the refine rounds' plans take the DP
        start too; and the final fit and the rounds validate with the acting planner (the
        kept phase-1 model once more, counted), as under ``refine_search``. Where the train
        states are narrower than the states to control (``MountainCarLong-cont``: half the
        test states' positions), plans from them alone never query where the far states'
        paths go. There, with ``refine_rounds=2``, seeds 0 / 1 / 2 are at +0.015 / +0.009 /
        +0.070 % on 200 test states (seed 0 was at +167 % without; session 36); at
        ``learn(160_000)`` seeds 0–4 are at −0.04 / +0.11 / +0.18 / +21.4 / +13.1 %, the last
        two still improving at round 2 (session 37, ``docs/neural_pmp_generality.md``).
    :param refine_search: ``direct_lqr``: bang-bang schedules of the refine rounds' search
        (0: none). Each round then also rolls out the true system (counted) from
        ``plan_queries`` more train states along two control sequences per state, the
        cheapest on the model of ``refine_search`` schedules and the 20-iteration plan on the
        model started there, and queries ``f`` at the true rollouts' nodes (counted, kept like
        the plan nodes): data along the swings the search finds, wherever the model puts
        them. Per round ``2 · plan_queries · N`` rollout steps and ``2 · plan_queries · N``
        node queries more. With it the final fit and the rounds validate with the acting
        planner (``act_direct_*``, the kept phase-1 model once more, counted), not from
        ``u = 0`` alone.
    :param act_direct_gauss_newton: ``direct_lqr``: the acting plan's first polish
        iterations that are Gauss-Newton (the convex model), Newton after them
        (``gauss_newton_iters`` of :func:`pmp_agents.envs.ilqr.polish`). Acting only, like
        ``act_direct_restarts`` (with its exception): the plans ``learn`` makes polish with Newton
        from the start. Far from a minimum the Newton model is indefinite and its raised ``μ``
        shortens the steps. On the cart-pole swing-up (session 28): seed 0's model acting with 6
        starts on 32 validation states gives the same J (to 1e-9) in 0.74× the time (both codes at
        once); with one start on its 25 validation states, 20 first converge every plan (KKT < 1e-7)
        in 97 iterations at Ĵ 0.020968, where Newton alone is at 0.021130 with 4 unconverged after
        120. Five seeds trained with it in ``learn``'s plans too were worse on four (+1.2 / +3.0 /
        +1.7 / +4.1 % against +0.7 / +1.5 / +0.9 / +0.9 % on 64 test states) and the same on one
        (+1.09 %), so ``learn`` keeps Newton (0 there).
    :param solver: ``"rk4"``, ``"odeint"`` or ``"odeint_adjoint"`` for training flows.
    :param solver_method: torchdiffeq method of the ``odeint`` solvers.
    :param substeps: RK4 steps per control interval of training flows.
    """

    access: str = "values"
    hamiltonian_structure: str = "auto"
    normalize: bool = True
    loss_type: str = "mse"
    alpha1: float = 0.0
    alpha2: float = 0.0
    beta1: float = 0.0
    gradient_matching: float = 0.0
    dynamics_fit: float = 100.0
    n_train_states: int = 640
    batch_size: int = 32
    hamiltonian_batch_size: int = 256
    gradient_steps: int = 4
    buffer_size: int = 20_000
    hamiltonian_learning_rate: float | None = 3e-3
    hamiltonian_lr_outputs: int = 8
    joint: bool = False
    cost_search: bool = True
    search_interval: int = 25
    exploration_noise: float = 0.3
    nodes_per_flow: int = 2
    local_samples: int = 32
    local_dynamics_fit: float = 1000.0
    plan_queries: int = 32
    keep_best: bool = True
    final_fit_steps: int | None = None
    refine_rounds: int | None = None
    n_validation_states: int | None = None
    eval_interval: int = 100
    forward_iterations: int = 400
    warmup_iterations: int = 100
    beta2: float = 1.0
    backward_iterations: int = 150
    train_decoder_hamiltonian: bool = False
    control_mode: str = "sweep_feedback_midpoint"
    act_sweep_substeps: int | None = None
    act_sweep_iterations: int = 12
    act_control_nodes: int = 2
    act_continuation_steps: int = 8
    act_replan_interval: int | None = None
    act_direct_iterations: int = 10
    act_direct_polish: int = 120
    act_direct_restarts: int | None = None
    act_direct_gauss_newton: int = 20
    act_direct_search: int = 0
    act_direct_search_sets: int = 0
    act_direct_search_iterations: int = 150
    act_direct_dp: bool = False
    refine_dp: bool = False
    refine_search: int = 0
    solver: str = "rk4"
    solver_method: str | None = None
    substeps: int = 1

    def replace(self, **changes: Any) -> NeuralPMPConfig:
        """A copy with ``changes`` (unknown names raise, listing the valid ones)."""
        valid = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - valid)
        if unknown:
            raise TypeError(
                f"unknown NeuralPMP argument(s) {unknown}; valid configuration fields: "
                f"{', '.join(sorted(valid))}."
            )
        return dataclasses.replace(self, **changes).validate()

    def validation_states(self, num_steps: int) -> int:
        """Validation states at ``num_steps`` control steps: ``n_validation_states``, or for
        None ``min(32, max(8, 2048 // num_steps))`` (its rollouts' cost stays about 2,048
        state-steps instead of growing with the horizon)."""
        if self.n_validation_states is not None:
            return self.n_validation_states
        return min(32, max(8, 2048 // max(int(num_steps), 1)))

    def direct_restarts(self) -> int:
        """Starts of the short acting plan under ``direct_lqr``: ``act_direct_restarts``, or for
        None 6, and 0 (the grid DP start alone) with ``act_direct_dp``."""
        if self.act_direct_restarts is not None:
            return self.act_direct_restarts
        return 0 if self.act_direct_dp else 6

    def replan_interval(self, num_steps: int) -> int:
        """Re-planning interval at ``num_steps`` control steps: ``act_replan_interval``, or
        for None 0 up to 64 steps (re-planning changes J by < 1e-4 there, at 1.2–2× the
        evaluation time) and 5 beyond (``MountainCarLong-cont``, ``N = 200``: the closed
        loop leaves the episode start's plan; ``docs/neural_pmp_generality.md``)."""
        if self.act_replan_interval is not None:
            return self.act_replan_interval
        return 0 if int(num_steps) <= _LONG_HORIZON else _LONG_REPLAN

    def final_fit(self, iterations: int) -> int:
        """Steps of the fit after ``iterations`` phase-1 iterations: ``final_fit_steps``, or
        for None ``min(10,000, 25 · iterations)`` (every control mode; only the
        control-affine ``h_θ`` has dynamics heads to fit)."""
        if self.final_fit_steps is not None:
            return self.final_fit_steps
        return min(_FINAL_FIT, _FINAL_FIT_PER_ITERATION * max(int(iterations), 0))

    def refine(self) -> int:
        """Most rounds of :attr:`refine_rounds` (None: ``12`` under ``direct_lqr``, else 0)."""
        if self.refine_rounds is not None:
            return self.refine_rounds
        return _REFINE_DIRECT if self.control_mode == "direct_lqr" else 0

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def validate(self) -> NeuralPMPConfig:
        """Check every field; return ``self`` (errors name the field and the valid values)."""
        choices = {
            "access": _ACCESS,
            "hamiltonian_structure": _STRUCTURES,
            "loss_type": _LOSS_TYPES,
            "control_mode": CONTROL_MODES,
            "solver": _SOLVERS,
        }
        for name, valid in choices.items():
            value = getattr(self, name)
            if value not in valid:
                raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(valid)}.")
        for name in (
            "alpha1", "alpha2", "beta1", "beta2", "gradient_matching", "dynamics_fit",
            "local_dynamics_fit",
        ):  # fmt: skip
            value = getattr(self, name)
            if isinstance(value, bool) or not (
                isinstance(value, (int, float)) and math.isfinite(value) and value >= 0
            ):
                raise ValueError(f"{name} must be a finite weight >= 0; received {value!r}.")
        positive = (
            "n_train_states", "batch_size", "hamiltonian_batch_size", "gradient_steps",
            "buffer_size", "search_interval", "eval_interval",
            "substeps", "act_sweep_iterations", "act_control_nodes", "act_direct_iterations",
        )  # fmt: skip
        non_negative = (
            "nodes_per_flow", "local_samples", "plan_queries", "forward_iterations",
            "warmup_iterations", "backward_iterations", "hamiltonian_lr_outputs",
            "act_direct_polish", "act_direct_gauss_newton", "act_direct_search", "refine_search",
            "act_continuation_steps", "act_direct_search_sets", "act_direct_search_iterations",
        )  # fmt: skip
        for names, low in ((positive, 1), (non_negative, 0)):
            for name in names:
                value = getattr(self, name)
                if isinstance(value, bool) or not isinstance(value, int) or value < low:
                    raise ValueError(f"{name} must be an integer >= {low}; received {value!r}.")
        for name in (
            "final_fit_steps", "refine_rounds", "act_replan_interval", "act_direct_restarts",
        ):  # fmt: skip
            value = getattr(self, name)
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, int) or value < 0
            ):
                raise ValueError(f"{name} must be an integer >= 0 or None; received {value!r}.")
        n_val = self.n_validation_states
        if n_val is not None and (
            isinstance(n_val, bool) or not isinstance(n_val, int) or n_val < 1
        ):
            raise ValueError(
                f"n_validation_states must be a positive integer or None; received {n_val!r}."
            )
        if self.act_sweep_substeps is not None and (
            not isinstance(self.act_sweep_substeps, int) or self.act_sweep_substeps < 1
        ):
            raise ValueError(
                "act_sweep_substeps must be a positive integer or None; received "
                f"{self.act_sweep_substeps!r}."
            )
        for name in ("act_direct_dp", "refine_dp"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False; received {getattr(self, name)!r}.")
        if self.act_direct_restarts == 0 and not self.act_direct_dp:
            raise ValueError(
                "act_direct_restarts=0 leaves the acting plan only the grid DP start, and "
                "act_direct_dp is False. To fix, pass act_direct_restarts >= 1 (or None: 6) or "
                "act_direct_dp=True."
            )
        if self.act_direct_search_sets > 0 and self.act_direct_search == 0:
            raise ValueError(
                f"act_direct_search_sets={self.act_direct_search_sets} draws its starts from "
                "sets of act_direct_search bang-bang schedules, and act_direct_search is 0. To "
                "fix, pass act_direct_search > 0 (e.g. 2048) or act_direct_search_sets=0."
            )
        if not (math.isfinite(self.exploration_noise) and self.exploration_noise >= 0):
            raise ValueError(
                f"exploration_noise must be >= 0; received {self.exploration_noise!r}."
            )
        lr = self.hamiltonian_learning_rate
        if lr is not None and not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"hamiltonian_learning_rate must be > 0 or None; received {lr!r}.")
        if self.gradient_matching > 0 and self.access != "jacobians":
            raise ValueError(
                f"gradient_matching={self.gradient_matching} differentiates the true dynamics "
                f"(∂H/∂q needs f_q), which access={self.access!r} does not allow. To fix, pass "
                "access='jacobians' (a white-box row) or gradient_matching=0."
            )
        return self


#: the paper's method as specified (SPEC §3; the faithful ablation row) and ours (default)
PRESETS: dict[str, NeuralPMPConfig] = {
    "paper": NeuralPMPConfig(
        hamiltonian_structure="mlp",
        normalize=False,
        loss_type="smooth_l1",
        alpha1=0.1,
        alpha2=1.0,
        beta1=10.0,
        dynamics_fit=0.0,
        hamiltonian_batch_size=32,
        gradient_steps=1,
        hamiltonian_learning_rate=None,
        cost_search=False,
        exploration_noise=0.0,
        nodes_per_flow=0,
        local_samples=0,
        local_dynamics_fit=0.0,
        plan_queries=0,
        keep_best=False,
        final_fit_steps=0,
        refine_rounds=0,
        forward_iterations=600,
        warmup_iterations=0,
        backward_iterations=300,
        train_decoder_hamiltonian=True,
        control_mode="open_loop",
    ),
    "ours": NeuralPMPConfig(),
}


def make_config(preset: str, overrides: dict[str, Any]) -> NeuralPMPConfig:
    """``PRESETS[preset]`` with the fields in ``overrides`` replaced (validated)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}.")
    return PRESETS[preset].replace(**overrides)
