"""NeuralPMP (paper §4) with the Stable-Baselines3 API: the facade over the model
(:mod:`pmp_agents.policies`), its trainers (:mod:`pmp_agents.training`), its controllers
(:mod:`pmp_agents.controllers`) and the counted access to the true system
(:mod:`pmp_agents.envs.access`). See :class:`NeuralPMP`.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import io
import math
import pathlib
import time
import warnings
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.type_aliases import MaybeCallback

from pmp_agents._checkpoint import (
    FORMAT_KEY,
    FORMAT_VERSION,
    check_compatible,
    problem_spec,
    validate_zip,
)
from pmp_agents._sb3_common import (
    REQUIRED_PROBLEM_MEMBERS,
    advance_timesteps,
    problem_of_env,
    single_threaded,
)
from pmp_agents.config import CONTROL_MODES, PRESETS, NeuralPMPConfig, make_config
from pmp_agents.controllers import make_controller
from pmp_agents.direct import (
    DP_CELLS,
    direct_plan,
    dp_bounds,
    dp_box_states,
    dp_plan,
    lower_plan,
    model_problem,
    search_controls,
)
from pmp_agents.envs import ENV_IDS, ControlProblem, resolve_problem
from pmp_agents.envs.access import AccessCounts, SystemAccess
from pmp_agents.evaluation import closed_loop_policy
from pmp_agents.flows import hamiltonian_flow
from pmp_agents.policies import HamiltonianPolicy, default_architecture
from pmp_agents.training.backward import BackwardTrainer
from pmp_agents.training.forward import ForwardTrainer
from pmp_agents.training.scales import fit_scales, scale_cost

__all__ = ["NeuralPMP", "PRESETS", "REQUIRED_PROBLEM_MEMBERS"]

SelfNeuralPMP = TypeVar("SelfNeuralPMP", bound="NeuralPMP")

_PHASES = ("forward", "backward", "both")
#: seed offsets of the learner's own state draws (never the benchmark's test seed)
_VALIDATION_SEED_OFFSET = 7919


class _declared_state_cost:  # noqa: N801 (used like a function)
    """``l₀(q) = l(q, c) − Σ R_i c_i²``: the state part of ``l = l₀(q) + Σ R_i u_i²`` from
    the declared running cost at the box point ``c`` nearest 0. A picklable callable; free
    under SPEC §8 (the cost is the user's own formula)."""

    def __init__(self, problem) -> None:
        self.problem = problem

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        lo, hi = self.problem.control_bounds(q)
        c = torch.zeros_like(lo).clamp(lo, hi)
        r = torch.as_tensor(self.problem.control_weights, dtype=q.dtype, device=q.device)
        l_c = self.problem.running_cost(q, c.expand(q.shape[0], self.problem.control_dim))
        return l_c - (r * c * c).sum()


#: L-BFGS iterations of the direct plans that the plan queries follow under ``direct_lqr``
#: (fewer than the acting plan's: 20 gave data along the swing on ``CartPoleSwingUp-cont``,
#: ``docs/neural_pmp_generality.md``, session 20)
_QUERY_ITERATIONS = 20
#: refine rounds in a row without a lower validation J that end them (session 29, seed 0, 12
#: rounds: 2 would have stopped at round 5 on the cart-pole swing-up and round 6 on the
#: acrobot, 3 at rounds 6 and 11, 4 at neither, whose lowest J came at rounds 9 and 8)
_REFINE_PATIENCE = 4


def _is_acting(name: str) -> bool:
    """Whether a config field is an acting setting (the controller's). Phase-1 validation
    (``keep_best``) and ``plan_queries`` act with the controller too, so a later ``learn``
    trains with it."""
    return name == "control_mode" or name.startswith("act_")


class NeuralPMP(BaseAlgorithm):
    """NeuralPMP: reduced-Hamiltonian learning with PMP (paper §4), SB3 API.

    Phase 1 (``Forward(T)``) learns the reduced Hamiltonian ``h_θ(q, p)`` and the adjoint
    net ``P_φ(q0)``; phase 2 (``Backward(T)``) a Hamiltonian VAE with a decoder
    Hamiltonian ``h_λ``. An untrained model is the paper's "Random Hamiltonian" (seeded
    nets); :attr:`completed_phases` says which phases ran.

    **What it takes from the true system** (SPEC §8; :attr:`access_counts`). ``learn``
    sees the problem only through :class:`~pmp_agents.envs.access.SystemAccess`: the
    declared problem (sizes, box, ``control_weights``, grid, the costs ``l``, ``g``, train
    states, validation states drawn from the test distribution with the model's own seed)
    for free, and *counted* evaluations of the dynamics ``f``: values at chosen points,
    forward differences in ``u`` (``m + 1`` each) and true rollouts (``4·substeps`` per
    state-step). With ``access="values"`` (default) no Jacobian of ``f`` is ever taken;
    ``access="jacobians"`` (white-box, needed by ``gradient_matching``) counts ``n + m``
    per Jacobian. ``num_timesteps`` is the total of counted evaluations, so
    ``learn(total_timesteps=B)`` is a real budget comparable to PPO/SAC's env steps times
    ``4·substeps``. ``predict`` uses the learned model and the declared problem only
    (SPEC §8): never ``f``, ``f_u`` or the true ``u*``.

    **Presets** (:data:`~pmp_agents.config.PRESETS`, typed
    :class:`~pmp_agents.config.NeuralPMPConfig`; keyword arguments override fields).
    ``"paper"``: the method as specified (losses
    α1‖P_φ(q0) − ∇g(q0)‖² + α2‖p_T − ∇g(q_T)‖² + β1‖h_θ − (p·f(q,û) + l(q,û))‖², smooth-L1,
    replay along the flow, ``û`` the exact box-constrained minimiser from counted
    differences of ``f``, open loop); it acts with the input matrix ``B̂(q)`` it learns
    from those differences. Measured in the true dynamics it controls *worse than zero
    control* (its loss cannot tell PMP extremals apart). ``"ours"`` (default):

    1. ``h_θ`` with the structure of control-affine problems
       (:class:`~pmp_agents.nets.ControlAffineHamiltonianNet`,
       ``h = p·a(q) + l₀(q) + min_u(B(q)ᵀp·u + R u²)``, plus a linear skip path), where
       ``l₀(q) = l(q, 0)`` is the declared running cost (the user's formula, not learned)
       and ``a``, ``B`` are fitted on *values* of ``f``: the tuple fit
       ``a + B û = f(q, û)`` at a few nodes of the model's own flows (``nodes_per_flow``)
       and at random controls around the train states (``local_samples``, within the
       control span the zero-control cost can pay for), normalised by scales from a few
       counted rollouts;
    2. costates chosen by the cost predicted along the model's own flow (a cross-entropy
       multi-start search, distilled into ``P_φ``);
    3. acting solves the PMP boundary-value problem of the learned ``h`` (Newton + Riccati
       sweep, :mod:`pmp_agents.sweep`) and applies the neighbouring-extremal costate
       ``p̂_k + S_k (q − q̂_k)`` at the observed state, holding the mean of ``u*`` at the
       midpoints of the interval's halves (``act_control_nodes``)
       (shooting the learned flow cannot hold CartPole's pole: its unstable mode amplifies
       a costate error like e^{3.9 t});
    4. the phase-1 checkpoint with the lowest true J on validation states is kept (counted
       rollouts); phase 2 keeps ``h_λ = h_θ`` and trains the encoder/decoder only.

    Measured numbers (5 seeds, validation vs test states) are in the README and
    ``docs/neural_pmp_ablation.md``.

    **Control modes** (:data:`~pmp_agents.config.CONTROL_MODES`, settable
    :attr:`control_mode`): ``sweep_feedback`` (ours) and ``open_loop`` (the paper), each with
    ``u*`` at the left end of the interval or (``_midpoint``) the mean of ``u*`` at the midpoints
    of ``act_control_nodes`` equal parts of it. The rules the previous
    version also offered (costate, adjoint and time-adjoint feedback, act-time shooting, a
    per-interval re-solve) were dominated on every env and are gone (their numbers are in
    the ablation page's history).

    **Timesteps and callbacks.** Callbacks follow SB3's schedule: ``on_step`` is called
    once per ``n_envs`` counted evaluations, so ``EvalCallback(eval_freq)`` and
    ``CheckpointCallback(save_freq)`` fire as often as with PPO at the same
    ``total_timesteps``; ``on_rollout_start/end`` bracket each iteration. Phase 2 trains on
    the model's own flows and evaluates no ``f``: it adds no timesteps and runs
    ``backward_iterations`` iterations. ``learn(None)`` runs the preset's iteration counts.
    ``learn`` and ``predict`` run with one torch thread (restored afterwards): the nets are
    tiny, and threads contending with another process were many times slower. Measured
    (``python -m pmp_agents.benchmark.neural_pmp_speed``, Pendulum-cont, default ``learn()``,
    2-core machine, torch's default 2 threads outside): 36.3 s idle and 37.4 s beside a
    CPU-bound process; the same with torch's 2 threads inside, 32.7 s idle but 294 s busy;
    one thread set by hand, 34.7 s / 32.3 s.

    **Departures from the paper's text** (SPEC §3): the terminal term is the PMP condition
    ``‖p_T − ∇g(q_T)‖²``; ``f̂ = f(q, û)``; ``p0* = ∇g(q0)``; by default β1 trains ``h_θ``
    only and α1/α2 train ``P_φ`` only (``joint=True``: the paper's L(θ, φ)).

    :param env: env id (e.g. ``"Pendulum-cont"``), ``gymnasium.Env`` or ``VecEnv`` whose
        ``unwrapped.problem`` is a control problem declaring ``control_weights``.
    :param policy: ``"HamiltonianPolicy"`` (or the class).
    :param preset: ``"ours"`` (default) or ``"paper"``.
    :param learning_rate: Adam learning rate of ``P_φ`` and of phase 2 (paper 1e-3).
    :param config: a full :class:`~pmp_agents.config.NeuralPMPConfig` instead of a preset.
    :param tensorboard_log: TensorBoard log folder (None: no TensorBoard).
    :param policy_kwargs: network sizes (see :class:`HamiltonianPolicy`); defaults per env
        from the paper's appendix A.
    :param verbose: 0 silent, 1 SB3 tables, 2 debug.
    :param seed: seed of torch, numpy and the state draws.
    :param device: torch device (``"cpu"``; the nets are tiny).
    :param overrides: fields of :class:`~pmp_agents.config.NeuralPMPConfig` (e.g.
        ``access="jacobians"``, ``control_mode="open_loop"``, ``forward_iterations=200``).
    """

    policy_aliases: ClassVar[dict[str, type[HamiltonianPolicy]]] = {
        "HamiltonianPolicy": HamiltonianPolicy
    }
    CONTROL_MODES: ClassVar[tuple[str, ...]] = CONTROL_MODES
    PRESETS: ClassVar[dict[str, NeuralPMPConfig]] = PRESETS
    policy: HamiltonianPolicy

    def __init__(
        self,
        env: Any = None,
        policy: str | type[HamiltonianPolicy] = "HamiltonianPolicy",
        preset: str = "ours",
        learning_rate: float = 1e-3,
        config: NeuralPMPConfig | None = None,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        _init_setup_model: bool = True,
        **overrides: Any,
    ) -> None:
        # NeuralPMP("HamiltonianPolicy", env) (SB3's positional order) also works
        if (
            isinstance(env, str)
            and env in self.policy_aliases
            and not (isinstance(policy, str) and policy in self.policy_aliases)
        ):
            env, policy = policy, env
        if isinstance(env, type) and issubclass(env, HamiltonianPolicy):
            env, policy = policy, env
        base = config.validate() if config is not None else None
        self.config = base.replace(**overrides) if base else make_config(preset, overrides)
        self.preset = preset if config is None else "custom"
        self._env_problem: ControlProblem | None = None
        if isinstance(env, str):
            if env not in ENV_IDS and env not in gym.registry:
                raise ValueError(
                    f"unknown env id {env!r}; valid ids: {', '.join(ENV_IDS)} (or any registered "
                    "Gymnasium id whose env carries a control problem)."
                )
            env = gym.make(env)
        if env is not None:
            self._env_problem = problem_of_env(env, "NeuralPMP")
        super().__init__(
            policy=policy,
            env=env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            monitor_wrapper=True,
            seed=seed,
            supported_action_spaces=(gym.spaces.Box,),
        )
        if not (
            isinstance(self.policy_class, type) and issubclass(self.policy_class, HamiltonianPolicy)
        ):
            raise TypeError(
                f"NeuralPMP needs a HamiltonianPolicy; received policy {self.policy_class!r}. "
                "To fix, pass policy='HamiltonianPolicy'."
            )
        self.algorithm_name = "NeuralPMP"
        setattr(self, FORMAT_KEY, FORMAT_VERSION)
        self._counts = AccessCounts()
        self._completed: list[str] = []
        self._iterations = {"forward": 0, "backward": 0}
        self.problem_spec = (
            problem_spec(self._env_problem) if self._env_problem is not None else None
        )
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ properties
    @property
    def control_mode(self) -> str:
        """How the model acts (one of :data:`CONTROL_MODES`; settable)."""
        return self.config.control_mode

    @control_mode.setter
    def control_mode(self, value: str) -> None:
        old, self.config = self.config, self.config.replace(control_mode=value)
        if getattr(self, "policy", None) is not None:
            try:
                self._build_controller()
            except Exception:  # e.g. direct_lqr on the MLP h: keep the model as it was
                self.config = old
                raise

    @property
    def completed_phases(self) -> tuple[str, ...]:
        """Completed phases in order, a subset of ``("forward", "backward")``; ``()`` is
        the Random Hamiltonian."""
        return tuple(p for p in ("forward", "backward") if p in self._completed)

    @property
    def problem(self) -> ControlProblem:
        return self._problem

    @property
    def observe_time(self) -> bool:
        """Whether observations carry ``t/T`` as a last entry."""
        return self.observation_space.shape[0] == self._problem.state_dim + 1

    @property
    def access_counts(self) -> dict[str, int]:
        """What ``learn`` took from the true system over the model's life (SPEC §8):
        ``dynamics_values``, ``rollout_evaluations`` (``rollout_state_steps`` of them),
        ``jacobians``, ``cost_evaluations`` (free) and ``total`` (counted evaluations)."""
        return self._counts.as_dict()

    @property
    def access_level(self) -> str:
        return self.config.access

    # ------------------------------------------------------------------ setup
    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "_problem", "_env_problem", "_access", "_pool", "_validation_states",
            "_forward", "_backward", "_controller", "_best", "_predict_warned",
        ]  # fmt: skip

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return [
            "policy",
            "policy.optimizer_hamiltonian",
            "policy.optimizer_adjoint",
            "policy.optimizer_backward",
        ], []

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        env_problem = getattr(self, "_env_problem", None)
        if self.problem_spec is None and env_problem is None:
            raise ValueError("NeuralPMP needs an env (or a saved model's problem spec).")
        if env_problem is not None:
            if self.problem_spec is not None:
                check_compatible(self.problem_spec, problem_spec(env_problem))
            self._problem = env_problem
            self.problem_spec = self.problem_spec or problem_spec(env_problem)
        else:
            spec = self.problem_spec
            self._problem = resolve_problem(spec["spec_id"], **spec["config"])
        pb = self._problem
        n = pb.state_dim
        self._check_refine_dp(pb)
        if self.observation_space.shape not in ((n,), (n + 1,)):
            raise ValueError(
                f"observation shape {self.observation_space.shape} does not match the problem's "
                f"state_dim={n} (expected ({n},) or ({n + 1},) with observe_time)."
            )
        if pb.control_weights is None or not all(float(r) > 0 for r in pb.control_weights):
            raise ValueError(
                f"NeuralPMP needs a problem that declares control_weights R > 0 (f affine in u, "
                f"l = l₀(q) + Σ R_i u_i²): its u* comes from the learned model, never from the "
                f"true f_u. Received {type(pb).__name__} with control_weights="
                f"{pb.control_weights!r}. To fix, declare control_weights on the problem class "
                "if its dynamics and cost have that form."
            )
        arch = default_architecture(pb)
        structure = self.config.hamiltonian_structure
        if structure == "auto":
            structure = "control_affine"
        arch["hamiltonian_structure"] = structure
        arch["control_weights"] = [float(r) for r in pb.control_weights]
        if structure == "control_affine":
            arch["hamiltonian_hidden"] = (32, 32)
            arch["hamiltonian_linear_skip"] = True
            arch["hamiltonian_declared_cost"] = True
            # a zip saved before angle_dims existed loads with none (load sets it to [])
            angles = getattr(self, "_angle_dims", None)
            declared = list(getattr(pb, "angle_dims", ()))
            arch["hamiltonian_angle_dims"] = declared if angles is None else angles
        arch.update(self.policy_kwargs)
        if arch["hamiltonian_structure"] == "mlp" and "hamiltonian_angle_dims" not in (
            self.policy_kwargs
        ):  # the plain MLP h_θ(q, p) sees q as it is
            arch.pop("hamiltonian_angle_dims", None)
        self._angle_dims = list(arch.get("hamiltonian_angle_dims", []))
        self.policy = self.policy_class(
            self.observation_space, self.action_space, self.lr_schedule, state_dim=n, **arch
        )
        self.policy = self.policy.to(self.device).double()
        self.policy.attach_running_cost(_declared_state_cost(pb))
        self.policy.use_decoder_hamiltonian = "backward" in self._completed
        self._build_optimizers()
        self._access = SystemAccess(pb, self.config.access, self._counts)
        seed = 0 if self.seed is None else int(self.seed)
        self._pool = self._access.initial_states(
            self.config.n_train_states, "train", np.random.default_rng(seed)
        )
        self._validation_states = self._access.initial_states(
            self.config.validation_states(pb.num_steps),
            "validation",
            np.random.default_rng(seed + _VALIDATION_SEED_OFFSET),
        )
        self._forward: ForwardTrainer | None = None
        self._backward: BackwardTrainer | None = None
        self._best: dict[str, Any] | None = None
        self._predict_warned = False
        self._build_controller()

    def _build_optimizers(self) -> None:
        pol = self.policy
        lr = float(self.lr_schedule(1.0))
        lr_h = (self.config.hamiltonian_learning_rate or lr) * self._lr_width_factor()
        h_params = list(pol.hamiltonian.parameters())
        if pol.input_gain is not None:
            h_params += list(pol.input_gain.parameters())
        pol.optimizer_hamiltonian = torch.optim.Adam(h_params, lr=lr_h)
        pol.optimizer_adjoint = torch.optim.Adam(pol.adjoint.parameters(), lr=lr)
        pol.optimizer_backward = torch.optim.Adam(
            list(pol.encoder.parameters())
            + list(pol.decoder.parameters())
            + list(pol.decoder_hamiltonian.parameters()),
            lr=lr,
        )

    def _lr_width_factor(self) -> float:
        """``min(1, √(hamiltonian_lr_outputs / k))`` for the structured ``h_θ`` with
        ``k = n(1 + m)`` dynamics outputs; 1 for the MLP ``h_θ`` or without scaling."""
        ref = self.config.hamiltonian_lr_outputs
        if ref == 0 or not hasattr(self.policy.hamiltonian, "parts"):
            return 1.0
        n, m = self._problem.state_dim, self._problem.control_dim
        return min(1.0, math.sqrt(ref / (n * (1 + m))))

    def _build_controller(self) -> None:
        self._controller = make_controller(
            self.config.control_mode,
            self.policy,
            self._grid,
            self._problem.terminal_cost,
            self._flow_kwargs(),
            self.config,
            int(getattr(self._problem, "substeps", 1) or 1),
            problem=self._problem,
        )

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        problem = problem_of_env(env, "NeuralPMP")
        check_compatible(self.problem_spec, problem_spec(problem))
        super().set_env(env, force_reset)
        self._env_problem = self._problem = problem
        self._access = SystemAccess(problem, self.config.access, self._counts)
        self._build_controller()

    def _flow_kwargs(self) -> dict[str, Any]:
        cfg = self.config
        return {"solver": cfg.solver, "method": cfg.solver_method, "substeps": cfg.substeps}

    @property
    def _grid(self) -> torch.Tensor:
        return torch.as_tensor(self._problem.time_grid, dtype=torch.float64)

    def _check_finite(self, phase: str):
        def check(name: str, value: torch.Tensor) -> None:
            if not bool(torch.isfinite(value).all()):
                raise FloatingPointError(
                    f"NeuralPMP stopped: {name} is not finite (nan/inf) in phase {phase!r} at "
                    f"iteration {self._iterations.get(phase, 0)} (num_timesteps="
                    f"{self.num_timesteps}). Nothing was trained on it. Hint: lower the learning "
                    f"rate (now {float(self.lr_schedule(1.0)):g}) or the flow step (substeps="
                    f"{self.config.substeps}, dt={self._problem.dt}); for a custom problem check "
                    "that f, l, g are finite on the train states."
                )

        return check

    # ------------------------------------------------------------------ evaluation
    @contextlib.contextmanager
    def _learning_plans(self):
        """The plans ``learn`` makes itself (the validations' and the refine rounds') start from
        ``u = 0`` alone and polish with Newton from the start; ``predict`` (and a callback's
        evaluation) keeps ``act_direct_restarts`` and ``act_direct_gauss_newton``, and so do
        the final fit's and the refine rounds' validations under ``refine_search``
        (:meth:`_refine_searching`). On the
        cart-pole swing-up, five seeds trained so and acting with 6 starts were +0.94 % from
        the best known plans on average (−0.16 % against the reference of the time, 1 % high);
        trained with 6 starts, +1.72 % against that reference (one seed +6.0 %), in 2.7× the
        time (sessions 26–27); trained with the Gauss-Newton steps, +2.23 % against +1.03 %
        on average (four seeds worse, one the same; session 28)."""
        ctrl = self._controller
        if not hasattr(ctrl, "restarts"):
            yield
            return
        kept = ctrl.restarts, ctrl.gauss_newton, ctrl.search, ctrl.dp
        ctrl.restarts, ctrl.gauss_newton, ctrl.search, ctrl.dp = 1, 0, 0, False
        try:
            yield
        finally:
            ctrl.restarts, ctrl.gauss_newton, ctrl.search, ctrl.dp = kept

    def _validation_cost(self, acting: bool = False) -> float:
        """True-dynamics J on the validation states (counted rollouts), planned as ``learn``
        plans (:meth:`_learning_plans`) or with ``acting`` as ``predict`` does."""
        q0 = self._validation_states
        policy = closed_loop_policy(self, q0.shape[0], self._problem.horizon, self.observe_time)
        with contextlib.nullcontext() if acting else self._learning_plans():
            j = float(self._access.rollout(q0, policy=policy).total_cost.mean())
        with torch.no_grad():
            q_hat, _ = self.learned_flow(q0)
        self.logger.record("eval/validation_cost", j)
        self.logger.record(
            "eval/learned_flow_eval_cost", float(self._access.eval_cost(q_hat[:, -1]).mean())
        )
        return j

    def _evaluate_and_keep(self, callback) -> bool:
        before = self._counts.total
        j = self._validation_cost()
        if (
            self.config.keep_best
            and math.isfinite(j)
            and (self._best is None or j < self._best["cost"])
        ):
            self._best = {"cost": j, "state": copy.deepcopy(self.policy.state_dict())}
        return advance_timesteps(self, callback, self._counts.total - before)

    def _evaluation_cost(self) -> int:
        acc = self._access
        return self._validation_states.shape[0] * acc.num_steps * acc.evaluations_per_step

    # ------------------------------------------------------------------ learn
    @single_threaded
    def learn(
        self: SelfNeuralPMP,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "NeuralPMP",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        phase: str = "both",
    ) -> SelfNeuralPMP:
        """Train.

        :param total_timesteps: counted evaluations of ``f`` to spend on phase 1 (None: the
            preset's ``forward_iterations``). Validation rollouts and scale fitting are
            included; phase 2 evaluates no ``f`` and runs ``backward_iterations``.
        :param callback: SB3 callback(s), called on SB3's schedule (one ``on_step`` per
            ``n_envs`` counted evaluations).
        :param log_interval: iterations between logger dumps.
        :param tb_log_name: TensorBoard run name.
        :param reset_num_timesteps: reset the timestep counter (False: continue).
        :param progress_bar: show SB3's progress bar (tqdm + rich) over the budget.
        :param phase: ``"forward"`` (phase 1), ``"backward"`` (phase 2, needs phase 1) or
            ``"both"``.
        """
        return self._learn(
            total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps,
            progress_bar, phase,
        )  # fmt: skip

    def _forward_estimate(self, iterations: int) -> int:
        first = self._iterations["forward"] == 0
        fixed = (
            scale_cost(self._access, self._pool.shape[0], self.config.batch_size)
            if first and self.config.normalize
            else 0
        )
        evals = iterations // self.config.eval_interval + 1
        trainer, start = self._forward_trainer(), self._iterations["forward"]
        loop = sum(trainer.iteration_cost(it) for it in range(start, start + iterations))
        return fixed + loop + evals * self._evaluation_cost() + self._closing_cost()

    def _forward_trainer(self) -> ForwardTrainer:
        if self._forward is None:
            self._forward = ForwardTrainer(
                self.config, self.policy, self._access, self._pool,
                self.logger.record_mean if hasattr(self, "_logger") else (lambda k, v: None),
                self._check_finite("forward"),
                self._plan_nodes if self.config.plan_queries > 0 else None,
            )  # fmt: skip
        return self._forward

    def _plan_nodes(
        self, q0: torch.Tensor, acting: bool = False, dp: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(q̂ [B, N, n], û [B, N, m])``: the plans from ``q0`` (where the plan queries
        evaluate ``f``): the direct plans under ``direct_lqr`` (20 L-BFGS iterations; with
        ``acting``, the acting plan's iterations and polish, and the controller's starts: one
        inside :meth:`_learning_plans`; with ``acting`` and ``dp`` also the grid DP start,
        :func:`~pmp_agents.direct.dp_plan`, alone where the controller has 0 starts), else
        the acting sweep's extremals with the acting net's minimiser along them."""
        q0 = torch.as_tensor(q0, dtype=torch.float64)
        cfg = self.config
        if cfg.control_mode == "direct_lqr":
            learned = model_problem(self._problem, self.policy.acting_hamiltonian)
            ctrl = self._controller
            its, polish, starts, gauss_newton, search = (
                (
                    cfg.act_direct_iterations, cfg.act_direct_polish, ctrl.restarts,
                    ctrl.gauss_newton, ctrl.search,
                )
                if acting
                else (_QUERY_ITERATIONS, 0, 1, 0, 0)
            )  # fmt: skip
            dp = acting and dp  # the refine rounds under refine_dp
            plans = []
            if starts > 0 or not dp:  # the short plan (u = 0 at least, but beside the DP start)
                plans.append(
                    direct_plan(learned, q0, its, polish, max(starts, 1), gauss_newton, search)
                )
            if dp:
                bounds = dp_bounds(self.policy.acting_hamiltonian)
                plans.append(dp_plan(learned, q0, bounds, its, polish, gauss_newton))
            plan = functools.reduce(lower_plan, plans)
            return plan[0][:, :-1], plan[1]
        q_hat, p_hat, _, _ = self.plan_extremal(q0)
        h = self.policy.acting_hamiltonian
        flat_q, flat_p = q_hat.reshape(-1, q_hat.shape[-1]), p_hat.reshape(-1, p_hat.shape[-1])
        with torch.no_grad():
            ok = torch.isfinite(flat_q).all(-1) & torch.isfinite(flat_p).all(-1)
            u = torch.full((flat_q.shape[0], self._problem.control_dim), float("nan"))
            u = u.to(flat_q.dtype)
            if bool(ok.any()):
                u[ok] = self.policy.control(flat_q[ok], flat_p[ok], h).to(u.dtype)
        return q_hat, u.reshape(*q_hat.shape[:-1], -1)

    def _learn(self, total_timesteps, callback, log_interval, tb_log_name, reset, bar, phase):
        if phase not in _PHASES:
            raise ValueError(f"unknown phase {phase!r}; valid phases: {', '.join(_PHASES)}.")
        if phase == "backward" and "forward" not in self._completed:
            raise RuntimeError(
                "phase='backward' needs a model that completed phase 1 ('forward'); run "
                "learn(phase='forward') first or use phase='both'."
            )
        if total_timesteps is not None and (
            isinstance(total_timesteps, bool)
            or int(total_timesteps) != total_timesteps
            or total_timesteps < 1
        ):
            raise ValueError(
                f"total_timesteps must be a positive integer or None; received {total_timesteps!r}."
            )
        if self.env is None:
            raise RuntimeError(
                "this model has no env (loaded without one); pass env= to NeuralPMP.load or "
                "call model.set_env(env) before learn()."
            )
        run_forward = phase in ("forward", "both")
        iterations = None if total_timesteps is not None else self.config.forward_iterations
        if run_forward:
            budget = total_timesteps or self._forward_estimate(iterations)
            minimum = self._forward_estimate(1)
            if budget < minimum:
                raise ValueError(
                    f"total_timesteps={budget} is below one phase-1 iteration with its scale "
                    f"fitting and validation ({minimum} counted evaluations of f). To fix, pass "
                    f"total_timesteps >= {minimum}."
                )
        else:
            budget = 1
        budget, callback = self._setup_learn(budget, callback, reset, tb_log_name, bar)
        total_timesteps = budget  # what SB3's callbacks (progress bar) read from locals()
        callback.on_training_start(locals(), globals())
        stopped = False
        if run_forward:
            stopped = self._run_forward(budget, iterations, callback, log_interval)
        if phase in ("backward", "both") and not stopped:
            self._run_backward(callback, log_interval)
        callback.on_training_end()
        return self

    def _run_forward(self, budget: int, iterations: int | None, callback, log_interval) -> bool:
        cfg, pol = self.config, self.policy
        trainer = self._forward_trainer()
        trainer.record = self.logger.record_mean
        t_start, steps_at_start = time.time(), self.num_timesteps
        rollouts_at_start = self._counts.rollout_evaluations
        warmup_left = cfg.warmup_iterations + 1 - self._iterations["forward"]
        needed = self._forward_estimate(warmup_left) if warmup_left > 0 else 0
        pol.use_decoder_hamiltonian = False
        keep_going = True
        budget_ended = False
        if self._iterations["forward"] == 0 and cfg.normalize:
            before = self._counts.total
            gen = torch.Generator().manual_seed(self.seed or 0)
            fit_scales(self._access, self._pool, pol, gen, cfg.batch_size)
            keep_going = advance_timesteps(self, callback, self._counts.total - before)
        reserve = self._evaluation_cost()
        closing = reserve + self._closing_cost()  # the last validation and what follows
        done, evaluated_last = 0, False
        while keep_going:
            if iterations is not None and done >= iterations:
                break
            upcoming = trainer.iteration_cost(self._iterations["forward"]) + reserve * (
                (self._iterations["forward"] + 1) % cfg.eval_interval == 0
            )
            if (
                iterations is None
                and done > 0
                and (self.num_timesteps + upcoming + closing > budget)
            ):
                budget_ended = True
                break
            callback.on_rollout_start()
            before = self._counts.total
            trainer.iteration(self._iterations["forward"])
            self._iterations["forward"] += 1
            self._n_updates += cfg.gradient_steps
            done += 1
            keep_going = advance_timesteps(self, callback, self._counts.total - before)
            evaluated_last = False
            if keep_going and self._iterations["forward"] % cfg.eval_interval == 0:
                keep_going = self._evaluate_and_keep(callback)
                evaluated_last = True
            callback.on_rollout_end()
            if log_interval is not None and done % log_interval == 0:
                self._dump("forward", t_start, steps_at_start)
        if done > 0 and not evaluated_last:
            self._evaluate_and_keep(callback)
        kept_cost = None
        if cfg.keep_best and self._best is not None:
            pol.load_state_dict(self._best["state"])
            kept_cost = self._best["cost"]
        self._best = None
        steps = cfg.final_fit(done)
        if done > 0 and steps > 0 and trainer.data.structured:
            go_on, kept_cost = self._final_fit(trainer.data, steps, kept_cost, callback)
            keep_going = keep_going and go_on
            keep_going = keep_going and self._refine(trainer.data, steps, kept_cost, callback)
        # refine_dp (direct_lqr only): the plans use h_θ alone (no P_φ) and its box and rounds
        # query f where they plan, so the warning's "P_φ was not trained" does not apply
        # (session 37, MountainCarLong-cont: at learn(160_000) seeds 0-2 validate as at the
        # default budget; seeds 3 / 4 were not run at the default budget)
        cut_short = budget_ended and self._iterations["forward"] <= cfg.warmup_iterations
        if cut_short and not cfg.refine_dp:
            self._warn_warmup_not_done(
                budget, self.num_timesteps - steps_at_start,
                self._counts.rollout_evaluations - rollouts_at_start, needed,
            )  # fmt: skip
        if done > 0 and "forward" not in self._completed:
            self._completed.append("forward")
        pol.use_decoder_hamiltonian = "backward" in self._completed
        self._dump("forward", t_start, steps_at_start)
        return not keep_going

    def _final_fit(
        self, data, steps: int, kept_cost: float | None, callback
    ) -> tuple[bool, float | None]:
        """Fit ``h_θ``'s dynamics heads to convergence on the local memory
        (:meth:`~pmp_agents.training.tuples.TupleData.final_fit`, no new ``f``). With
        ``keep_best`` (``kept_cost``: the kept checkpoint's validation J) the fitted model is
        validated once (counted) and kept only if its J is lower; under
        :meth:`_refine_searching` both J are the acting planner's (the kept model's again,
        counted). Under ``refine_dp`` ``f`` is first queried over the grid DP start's box
        (:func:`~pmp_agents.direct.dp_box_states`, two controls per state as the local
        samples, counted and kept). Return the callback's "go on" and the kept model's
        validation J."""
        acting = self._acting_validations()
        if acting and kept_cost is not None:  # the kept model's J as predict plans (counted)
            before = self._counts.total
            kept_cost = self._validation_cost(acting=True)
            if not advance_timesteps(self, callback, self._counts.total - before):
                return False, kept_cost
        if self.config.refine_dp:  # f over the grid DP start's box (counted, kept)
            before = self._counts.total
            states = dp_box_states(self.policy.acting_hamiltonian)
            self.logger.record("train/dp_box_nodes", float(data.push_local(states, keep=True)))
            if not advance_timesteps(self, callback, self._counts.total - before):
                return False, kept_cost
        if len(data.local) == 0:  # local_samples = plan_queries = 0: nothing to fit on
            return True, kept_cost
        h = self.policy.hamiltonian
        kept = copy.deepcopy(h.state_dict())
        self.logger.record("train/loss_final_fit", data.final_fit(h, steps))
        if kept_cost is None:
            return True, None
        before = self._counts.total
        j = self._validation_cost(acting)
        chosen = math.isfinite(j) and j < kept_cost
        if not chosen:
            h.load_state_dict(kept)
        self.logger.record("train/final_fit_kept", float(chosen))
        go_on = advance_timesteps(self, callback, self._counts.total - before)
        return go_on, (j if chosen else kept_cost)

    def _refine(self, data, steps: int, kept_cost: float | None, callback) -> bool:
        """The refine rounds (at most :meth:`_refine_rounds`). Each queries ``f`` at the nodes
        of the acting plans from ``plan_queries`` train states (counted), which the local
        memory keeps for good, and fits again (:meth:`TupleData.final_fit`). With
        ``keep_best`` (``kept_cost``: the kept model's validation J) each refit is validated
        (counted); the rounds stop after ``_REFINE_PATIENCE`` in a row without a lower J, and
        the model with the lowest J is loaded at the end. Each round plans with the latest
        refit, kept or not: its plans go where that model is wrong, and the next fit learns
        it there. Return the callback's "go on"."""
        h = self.policy.hamiltonian
        best, misses = copy.deepcopy(h.state_dict()), 0
        for _ in range(self._refine_rounds()):
            pick = self._pool[torch.randint(0, self._pool.shape[0], (self.config.plan_queries,))]
            before = self._counts.total
            with self._learning_plans():
                q_plan, u_plan = self._plan_nodes(pick, acting=True, dp=self.config.refine_dp)
            stored = data.push_plan(q_plan, u_plan, keep=True) + self._search_rollouts(data)
            self.logger.record("train/refine_nodes", float(stored))
            if not advance_timesteps(self, callback, self._counts.total - before):
                if kept_cost is not None:  # stopped by a callback: the lowest J so far
                    h.load_state_dict(best)
                return False
            self.logger.record("train/loss_final_fit", data.final_fit(h, steps))
            if kept_cost is None:  # no keep_best: the last refit stays
                continue
            before = self._counts.total
            j = self._validation_cost(self._acting_validations())
            go_on = advance_timesteps(self, callback, self._counts.total - before)
            lower = math.isfinite(j) and j < kept_cost
            if lower:
                best, kept_cost, misses = copy.deepcopy(h.state_dict()), j, 0
            else:
                misses += 1
                if not math.isfinite(j):  # plan the next round from a finite model
                    h.load_state_dict(best)
            self.logger.record("train/refine_kept", float(lower))
            if not go_on or misses >= _REFINE_PATIENCE:
                h.load_state_dict(best)
                return go_on
        if kept_cost is not None:
            h.load_state_dict(best)
        return True

    def _refine_searching(self) -> bool:
        """Whether ``refine_search`` is on (under ``direct_lqr``): the refine rounds then also
        make :meth:`_search_rollouts`, and the final fit and the rounds validate with the
        acting planner, since those data go along the swings the acting search finds. A
        model whose acting plans fail on a few states passes a validation planned from
        ``u = 0`` alone (the acrobot, session 32); ``docs/neural_pmp_generality.md``."""
        cfg = self.config
        return cfg.control_mode == "direct_lqr" and cfg.refine_search > 0

    def _check_refine_dp(self, problem: ControlProblem) -> None:
        """Refuse ``refine_dp`` (with the fix) outside ``direct_lqr`` and on a problem without
        a 2-D state and a scalar control (the grid DP start's)."""
        cfg = self.config
        dims = (problem.state_dim, problem.control_dim)
        if cfg.refine_dp and (cfg.control_mode != "direct_lqr" or dims != (2, 1)):
            raise ValueError(
                "refine_dp fits the model where the grid DP start plans, which needs "
                "control_mode='direct_lqr' and a 2-D state with a scalar control; received "
                f"control_mode={cfg.control_mode!r} and {type(problem).__name__} with state_dim "
                f"{dims[0]} and control_dim {dims[1]}. To fix, pass refine_dp=False (the "
                "default), or control_mode='direct_lqr' on such a problem."
            )

    def _acting_validations(self) -> bool:
        """Whether the final fit and the refine rounds validate with the acting planner (and
        the kept phase-1 model once more): under ``refine_search`` and ``refine_dp``, whose
        data go where the acting plan's search or DP start plans."""
        cfg = self.config
        return self._refine_searching() or (cfg.refine_dp and cfg.control_mode == "direct_lqr")

    def _search_rollouts(self, data) -> int:
        """``refine_search``: true rollouts (counted) from ``plan_queries`` train states along
        the cheapest on the model of ``refine_search`` bang-bang schedules and along the
        20-iteration plan on the model from there; ``f`` queried at their nodes (counted,
        kept). Return the nodes stored (0 without ``refine_search``)."""
        if not self._refine_searching():
            return 0
        cfg = self.config
        pick = self._pool[torch.randint(0, self._pool.shape[0], (cfg.plan_queries,))]
        pick = pick.to(torch.float64)
        learned = model_problem(self._problem, self.policy.acting_hamiltonian)
        bang = search_controls(learned, pick, cfg.refine_search)
        planned = direct_plan(learned, pick, _QUERY_ITERATIONS, search=cfg.refine_search)[1]
        stored = 0
        for controls in (bang, planned):
            states = self._access.rollout(pick, controls=controls).states[:, :-1]
            stored += data.push_plan(states, controls, keep=True)
        return stored

    def _final_check(self) -> bool:
        """Whether phase 1 ends with the final fit's validation (one more counted rollout)."""
        cfg, structured = self.config, hasattr(self.policy.hamiltonian, "parts")
        return cfg.keep_best and cfg.final_fit_steps != 0 and structured

    def _closing_cost(self) -> int:
        """Counted evaluations after phase 1's loop and its last validation, at most: the
        final fit's validation and each refine round's plan nodes and validation (with
        ``refine_search`` also the search's rollouts and nodes; with it and ``refine_dp`` the
        kept model's J again; with ``refine_dp`` the DP box's queries)."""
        cfg, rounds = self.config, self._refine_rounds()
        acc = self._access
        plan = cfg.plan_queries * acc.num_steps
        validations = 1 + rounds
        if self._refine_searching():
            plan *= 3 + 2 * acc.evaluations_per_step  # the search's rollouts and their nodes
        validations += self._acting_validations()  # the kept model's J as predict plans
        fits = cfg.final_fit_steps != 0 and hasattr(self.policy.hamiltonian, "parts")
        box = 2 * DP_CELLS[0] * DP_CELLS[1] * (cfg.refine_dp and fits)  # refine_dp's box
        return validations * self._final_check() * self._evaluation_cost() + rounds * plan + box

    def _refine_rounds(self) -> int:
        """Refine rounds after the final fit: :meth:`NeuralPMPConfig.refine`, where there are
        plan queries and a final fit of a structured ``h_θ``, else 0."""
        cfg, structured = self.config, hasattr(self.policy.hamiltonian, "parts")
        runs = cfg.plan_queries > 0 and cfg.final_fit_steps != 0 and structured
        return cfg.refine() if runs else 0

    def _warn_warmup_not_done(self, budget: int, spent: int, rollouts: int, needed: int) -> None:
        """The budget ended phase 1 inside the warm-up: say what was not trained and why."""
        cfg = self.config
        warnings.warn(
            f"the budget of {budget:,} counted evaluations ended phase 1 after "
            f"{self._iterations['forward']} iterations, inside the {cfg.warmup_iterations}-"
            "iteration warm-up that fits h_θ alone: P_φ was not trained and no cost search "
            f"ran. {rollouts:,} of the {spent:,} evaluations went to true rollouts (the scale "
            f"fit and the validation; their cost grows with the {self._access.num_steps} "
            f"control steps). To fix, pass total_timesteps >= about {needed:,} (the warm-up "
            "and the first cost search), or lower warmup_iterations or n_validation_states.",
            stacklevel=6,  # the caller of learn (through _run_forward, _learn, the wrapper)
        )

    def _run_backward(self, callback, log_interval) -> None:
        pol = self.policy
        t_start, steps_at_start = time.time(), self.num_timesteps
        trainer = BackwardTrainer(
            self.config, pol, self._pool, self._grid, self.logger.record_mean,
            self._check_finite("backward"), first=self._iterations["backward"] == 0,
        )  # fmt: skip
        pol.use_decoder_hamiltonian = True
        for done in range(1, self.config.backward_iterations + 1):
            callback.on_rollout_start()
            trainer.iteration()
            self._iterations["backward"] += 1
            callback.on_rollout_end()
            if log_interval is not None and done % log_interval == 0:
                self._dump("backward", t_start, steps_at_start)
        if "backward" not in self._completed:
            self._completed.append("backward")
        self._dump("backward", t_start, steps_at_start)

    def _dump(self, ph: str, t_start: float, steps_at_start: int) -> None:
        elapsed = max(time.time() - t_start, 1e-9)
        rec = self.logger.record
        rec("time/phase", ph, exclude="tensorboard")
        rec("time/iterations", self._iterations[ph])
        rec("time/fps", int((self.num_timesteps - steps_at_start) / elapsed))
        rec("time/time_elapsed", int(elapsed), exclude="tensorboard")
        rec("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        for key, value in self._counts.as_dict().items():
            rec(f"access/{key}", value)
        self.logger.dump(step=self.num_timesteps)

    # ------------------------------------------------------------------ acting
    def learned_flow(self, q0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The acting Hamiltonian's flow from ``(q0, P_φ(q0))`` on the env's time grid.

        :param q0: initial states ``[B, n]``.
        :return: ``(q̂ [B, N+1, n], p̂ [B, N+1, n])`` (float64, no graph); the paper's
            learned-flow metric is ``problem.eval_cost`` of ``q̂``.
        """
        q0 = torch.as_tensor(q0, dtype=torch.float64)
        if q0.ndim != 2 or q0.shape[1] != self._problem.state_dim:
            raise ValueError(
                f"q0 must have shape [B, {self._problem.state_dim}]; received {tuple(q0.shape)}."
            )
        with torch.no_grad():
            p0 = self.policy.adjoint(q0)
            fl = hamiltonian_flow(
                self.policy.acting_hamiltonian, q0, p0, self._grid, create_graph=False,
                **self._flow_kwargs(),
            )  # fmt: skip
        return fl.q, fl.p

    def plan_extremal(self, q0: torch.Tensor, deterministic: bool = True, k0: int = 0):
        """The extremal of the acting ``h`` from ``q0`` at ``t_{k0}`` and its feedback gains
        (see :meth:`pmp_agents.controllers.SweepFeedback.plan`): ``(q̂, p̂, S, Ĵ)``."""
        controller = make_controller(
            "sweep_feedback", self.policy, self._grid, self._problem.terminal_cost,
            self._flow_kwargs(), self.config, int(getattr(self._problem, "substeps", 1) or 1),
        )  # fmt: skip
        return controller.plan(torch.as_tensor(q0, dtype=torch.float64), k0, deterministic)

    @single_threaded
    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Controls for a batch of observations (SPEC "Acting protocol").

        :param observation: ``[n_envs, n]`` or ``[n]`` (``[.., n + 1]`` with ``t/T``
            appended when the env observes time; ``t`` is then read from it).
        :param state: the rows returned by the previous call; None starts an episode
            (k = 0). Rows ``(k, then the controller's plan)``: ``open_loop``
            ``[n_envs, 1 + 2n]`` ``(k, q̂, p̂)``; ``sweep_feedback``
            ``[n_envs, 1 + N (2n + n²)]`` ``(k, q̂_j, p̂_j, S_j for j < N)``; ``direct_lqr``
            ``[n_envs, 1 + N (n + m + mn)]`` ``(k, x̂_j, û_j, K_j for j < N)``.
        :param episode_start: ``[n_envs]`` bool; True resets that row to k = 0.
        :param deterministic: False after phase 2 samples the VAE latent for the initial
            costate; before phase 2 it changes nothing.
        :return: ``(actions [n_envs, m] float32, state)`` (``[m]`` actions for a single
            ``[n]`` observation).
        """
        n, n_steps = self._problem.state_dim, self._problem.num_steps
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        obs = obs[None] if single else obs
        if obs.ndim != 2 or obs.shape[1] not in (n, n + 1):
            raise ValueError(
                f"observation must have shape [n_envs, {n}] or [n_envs, {n + 1}] (with t/T); "
                f"received {np.shape(observation)}."
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation contains nan/inf.")
        b = obs.shape[0]
        ctrl = self._controller
        width = 1 + ctrl.width
        if state is None:
            st, start = np.zeros((b, width)), np.ones(b, dtype=bool)
        else:
            st = np.asarray(state, dtype=np.float64)
            if st.shape != (b, width):
                raise ValueError(
                    f"state must have shape [{b}, {width}] in control_mode {self.control_mode!r} "
                    f"(rows (k, plan) as returned by predict); received {st.shape}. Pass "
                    "state=None to start episodes (the state of another control mode cannot be "
                    "continued)."
                )
            start = np.zeros(b, dtype=bool)
        if episode_start is not None:
            start |= np.asarray(episode_start, dtype=bool).reshape(-1)[:b]
        k = np.where(start, 0, np.rint(st[:, 0])).astype(np.int64)
        fresh = start.copy() if state is not None else np.ones(b, dtype=bool)
        if obs.shape[1] == n + 1:
            k = np.rint(obs[:, n] * n_steps).astype(np.int64)
        if np.any(k >= n_steps) or np.any(k < 0):
            raise ValueError(
                f"control index k={k.tolist()} is outside 0..{n_steps - 1}: the episode of "
                f"N={n_steps} steps has ended. Pass episode_start=True (or state=None) for a new "
                "episode."
            )
        self._warn_without_state(state, episode_start, single)
        q_obs = torch.as_tensor(obs[:, :n], dtype=torch.float64)
        rows = torch.as_tensor(st[:, 1:]).clone()
        with torch.no_grad():
            for k0 in np.unique(k[fresh]).tolist():
                sel = torch.as_tensor(fresh & (k == k0))
                rows[sel] = ctrl.start(q_obs[sel], int(k0), deterministic)
            u, rows = ctrl.act(rows, torch.as_tensor(k), q_obs)
        actions = u.numpy().astype(np.float32)
        if not np.all(np.isfinite(actions)):
            raise FloatingPointError(
                "NeuralPMP.predict produced non-finite controls (the planned extremal or the "
                "learned flow diverged); retrain with a lower learning rate or try another "
                "control_mode."
            )
        new_state = np.concatenate([(k + 1)[:, None].astype(np.float64), rows.numpy()], 1)
        return (actions[0] if single else actions), new_state

    def _warn_without_state(self, state, episode_start, single: bool) -> None:
        if state is None and episode_start is None and not single:
            self._calls_without_state = getattr(self, "_calls_without_state", 0) + 1
            if self._calls_without_state == 2 and not self._predict_warned:
                warnings.warn(
                    "NeuralPMP.predict was called twice with state=None: every call restarts the "
                    "episode at k=0. Pass the returned state back (and episode_start) to act "
                    "along an episode.",
                    stacklevel=4,
                )
                self._predict_warned = True

    # ------------------------------------------------------------------ save / load
    @classmethod
    def load(
        cls: type[SelfNeuralPMP],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: Any = None,
        device: torch.device | str = "cpu",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfNeuralPMP:
        """Load a model saved with :meth:`save` (SB3 zip); ``env`` is optional for predict.

        ``kwargs`` that name acting settings (``control_mode`` and the ``act_*`` fields of
        :class:`~pmp_agents.config.NeuralPMPConfig`) replace the saved ones, e.g.
        ``NeuralPMP.load(path, act_replan_interval=0)``; other keywords are set as
        attributes, as SB3 does.

        :raises ValueError: for a file that is not a NeuralPMP zip (corrupted, saved by
            another algorithm or by pmp-agents 0.1), an env with another problem or
            ``(T, dt)``, or a training setting among ``kwargs`` (fixed when the model is
            built: it would not reach the saved train states, scales or optimisers).
        """
        if isinstance(env, str):
            env = gym.make(env)
        data = validate_zip(path)
        saved = data.get("problem_spec")
        if "_angle_dims" not in data:  # saved before the model saw angles
            kwargs["_angle_dims"] = []
        if env is not None and isinstance(saved, dict):
            check_compatible(saved, problem_spec(problem_of_env(env, "NeuralPMP")))
        fields = {f.name for f in dataclasses.fields(NeuralPMPConfig)}
        acting = {k: kwargs.pop(k) for k in list(kwargs) if k in fields and _is_acting(k)}
        training = sorted(set(kwargs) & (fields | {"config", "preset"}))
        if training:
            raise ValueError(
                f"NeuralPMP.load changes only the acting settings (control_mode, act_*); "
                f"received the training setting(s) {training}. They are fixed when the model "
                "is built: to train with them, construct NeuralPMP(env, ...) with them."
            )
        model = super().load(
            path, env=env, device=device, custom_objects=custom_objects,
            print_system_info=print_system_info, force_reset=force_reset, **kwargs,
        )  # fmt: skip
        if acting:
            model.config = model.config.replace(**acting)
            model._build_controller()
        return model
