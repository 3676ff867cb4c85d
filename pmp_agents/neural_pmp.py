"""NeuralPMP (paper §4) with the Stable-Baselines3 API.

See :class:`NeuralPMP`.
"""

from __future__ import annotations

import copy
import io
import json
import math
import pathlib
import time
import warnings
import zipfile
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.type_aliases import MaybeCallback

from pmp_agents._sb3_common import REQUIRED_PROBLEM_MEMBERS, TimestepProgressBar, problem_of_env
from pmp_agents.envs import ENV_IDS, ControlProblem, resolve_problem
from pmp_agents.flows import hamiltonian_flow, validate_solver
from pmp_agents.policies import HamiltonianPolicy, default_architecture
from pmp_agents.sweep import solve_extremal

__all__ = ["NeuralPMP", "PRESETS", "REQUIRED_PROBLEM_MEMBERS"]

SelfNeuralPMP = TypeVar("SelfNeuralPMP", bound="NeuralPMP")


#: hyper-parameter presets; ``NeuralPMP(..., preset=...)`` fills every unset argument
PRESETS: dict[str, dict[str, Any]] = {
    # the paper's method as specified (SPEC §3), the ablation row
    "paper": {
        "loss_type": "smooth_l1",
        "alpha1": 0.1,
        "alpha2": 1.0,
        "beta1": 10.0,
        "beta2": 1.0,
        "cost_weight": 0.0,
        "gradient_matching": 0.0,
        "normalize": False,
        "cost_search": False,
        "hamiltonian_batch_size": 32,
        "gradient_steps": 1,
        "hamiltonian_learning_rate": None,
        "exploration_noise": 0.0,
        "bounded_replay": False,
        "probe_costates": False,
        "backward_hamiltonian_matching": 0.0,
        "init_decoder_from_phase1": False,
        "train_decoder_hamiltonian": True,
        "keep_best": False,
        "control_mode": "open_loop",
        "hamiltonian_structure": "mlp",
        "hamiltonian_linear_skip": False,
        "local_dynamics_fit": 0.0,
        "forward_iterations": 600,
        "backward_iterations": 300,
        "warmup_iterations": 0,
        "search_interval": 25,
    },
    # the default: accurate h on a bounded replay + costate chosen by predicted cost
    "ours": {
        "loss_type": "mse",
        "alpha1": 0.0,
        "alpha2": 0.0,
        "beta1": 10.0,
        "beta2": 1.0,
        "cost_weight": 0.0,
        "gradient_matching": 1.0,
        "normalize": True,
        "cost_search": True,
        "hamiltonian_batch_size": 256,
        "gradient_steps": 4,
        "hamiltonian_learning_rate": 3e-3,
        "exploration_noise": 0.3,
        "bounded_replay": True,
        "probe_costates": False,
        "backward_hamiltonian_matching": 10.0,
        "init_decoder_from_phase1": True,
        "train_decoder_hamiltonian": False,
        "keep_best": True,
        "control_mode": "sweep_feedback_midpoint",
        "hamiltonian_structure": "auto",
        "hamiltonian_linear_skip": True,
        "local_dynamics_fit": 1000.0,
        "forward_iterations": 400,
        "backward_iterations": 150,
        "warmup_iterations": 100,
        "search_interval": 25,
    },
}

_LOSS_TYPES = ("mse", "smooth_l1")
_PHASES = ("forward", "backward", "both")
_FORMAT_KEY = "neural_pmp_format"
_FORMAT_VERSION = 1


def _problem_from_env(env: Any) -> ControlProblem:
    """The control problem behind a (vectorised, wrapped) env, or a clear error."""
    return problem_of_env(env, "NeuralPMP")


def _log_uniform(
    shape: tuple[int, ...],
    dtype: torch.dtype,
    decades: float = 3.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Factors ``10^U(−decades, 0)``: noise magnitudes spread over several scales."""
    return torch.pow(10.0, -decades * torch.rand(shape, dtype=dtype, generator=generator))


def _problem_spec(problem: ControlProblem) -> dict[str, Any]:
    return {"spec_id": problem.spec_id, "config": dict(problem.config())}


class NeuralPMP(BaseAlgorithm):
    """NeuralPMP: reduced-Hamiltonian learning with PMP (paper §4), SB3 API.

    Phase 1 (``Forward(T)``) learns the reduced Hamiltonian ``h_θ(q, p)`` and the adjoint
    net ``P_φ(q0)``; phase 2 (``Backward(T)``) a Hamiltonian VAE with a decoder
    Hamiltonian ``h_λ``. The model acts by flowing ``(q0, P_φ(q0))`` under the acting
    Hamiltonian (``h_λ`` after phase 2, else ``h_θ``) and applying
    ``u* = argmin_u H(q̂, p̂, u)`` (the env's exact ``optimal_control``). An untrained model
    is the paper's "Random Hamiltonian" (seeded nets); :attr:`completed_phases` tells which
    phases a model has finished.

    **Presets.** ``preset="paper"`` is the paper's method as specified (SPEC §3: losses
    α1‖P_φ(q0) − ∇g(q0)‖² + α2‖p_T − ∇g(q_T)‖² + β1‖h_θ − (p·f(q,û) + l(q,û))‖² with
    smooth-L1, replay memory along the flow, left-endpoint ``u*``, open loop). Measured in
    the true dynamics it controls *worse than zero control*: its loss cannot tell PMP
    extremals apart (SPEC §3). ``preset="ours"`` (default) is the smallest change we found
    that really controls:

    1. ``h_θ`` has the structure of control-affine problems when the problem declares
       ``control_weights`` (:class:`~pmp_agents.nets.ControlAffineHamiltonianNet`:
       ``h = p·a(q) + l₀(q) + min_{u ∈ box}(B(q)ᵀp·u + R u²)``, ``a``, ``B``, ``l₀`` one
       MLP of ``q`` plus a zero-initialised linear path of the locally scaled ``q``);
       otherwise the paper's MLP. Measured: the paper's tiny MLP fitted on the replay stays
       at 10–100 % error of ``∂h`` and its flows drift by ~0.5 rad in T;
    2. it is fitted on a *bounded* replay distribution (nodes beyond ``replay_bound`` q
       scales or ``costate_bound`` p scales are dropped) with normalised inputs and outputs
       (scales from constant-control rollouts of the train states, ``∇g`` and the control
       sensitivity), MSE on the value *and gradient matching* (envelope theorem:
       ``∂h/∂p = f(q, û)``, ``∂h/∂q = ∂H/∂q(q, p, û)``), plus, for the structured net, the
       tuple itself (``a + Bû = f``, ``l₀ + Rû² = l``) at the replay's ``û`` and
       (``local_dynamics_fit``) at uniform random controls around the train states, where
       the replay's ``û`` alone leaves ``B`` 50 % wrong on CartPole;
    3. the costate is chosen by cost: multi-start shooting (a cross-entropy search over
       ``p0``) keeps the extremal with the lowest cost *predicted along the model's own
       flow*, ``Ĵ = ∫ l(q̂, u(q̂, p̂)) dt + g(q̂_T)`` (black-box ``l``, ``g`` at the model's
       states), for a table over the train states that ``P_φ`` is distilled from; the data
       flows follow the table's extremals (plus noise);
    4. acting **solves the boundary-value problem instead of shooting it**: at the episode
       start, Newton with a Riccati sweep (:mod:`pmp_agents.sweep`) finds the extremal of
       the learned ``h`` from ``q0`` with ``p(T) = ∇g(q(T))`` (starts: zero costate and the
       flow of ``P_φ(q0)``; the lower predicted cost wins), and every interval applies the
       **neighbouring-extremal costate** ``p = p̂_k + S_k (q − q̂_k)`` at the observed
       state, ``S_k = ∂p/∂q`` from the sweep, with ``u*`` at the interval's midpoint. Why:
       the paper's open-loop flow, and any shooting, integrate the unstable mode forward
       (on CartPole a costate error grows like e^{3.9 t}; even the *exact* ``h`` with the
       best act-time search reached only J 0.067 vs J* 2.6e-4), while the sweep never does;
    5. the best checkpoint on a fixed batch of *train-split* states (true-dynamics J in the
       default mode) is kept; phase 2 keeps ``h_λ = h_θ`` and trains the encoder/decoder
       only (a trained ``h_λ`` is tied to the true ``h`` only at the two ends and drifted:
       J 1.64 -> 3.56).

    Measured (2000 test states, rng seed 0, seed 0, true dynamics, both phases,
    ``python -m pmp_agents.benchmark.neural_pmp_ablation``, ``docs/neural_pmp_ablation.md``;
    oracle on the same states: Pendulum 1.6057, CartPole 2.634e-4, MountainCar 1.7015):

    ===================  ===================  ======================  ================
    J (true dynamics)    Pendulum-cont        CartPole-cont           MountainCar-cont
    ===================  ===================  ======================  ================
    zero control         5.09                 13.2                    1.70
    ``paper``            14.72                298.7                   1.7015
    ours, default mode   **1.6073 (+0.1 %)**  **2.635e-4 (+0.05 %)**  1.7015
    ours, no skip/local  1.6066               0.0107                  1.7015
    ours, shooting mode  1.654                19.2                    1.7015
    ===================  ===================  ======================  ================

    (``ours, no skip/local``: ``local_dynamics_fit=0`` and no linear path, the previous
    default; ``shooting mode``: ``shooting_costate_feedback_midpoint``, the previous default
    mode.) With the exact ``h`` the same acting reaches 2.556e-4 on 300 CartPole states
    (oracle-level), so what remains is model error. The paper preset picks the swing-over
    extremal on Pendulum (14.72 in every mode); its learned-flow eval(q̂_T) 2.38 / 2.03 on
    Pendulum, 0.0186 / 0.0185 on CartPole, 0.578 / 0.487 on MountainCar (paper's Table 1:
    0.1701 / 0.1986, 0.0212 / 0.0202, 0.5793 / 0.4945). Ours' learned-flow numbers
    (0.053, 16.6, 0.85) are those of the open-loop flow of ``(q0, P_φ(q0))``, which ours
    does not act on (on CartPole that flow leaves the upright region).

    **Control modes** (:data:`CONTROL_MODES`): ``sweep_feedback`` (default ``ours``: the
    planned extremal + neighbouring-extremal feedback above; its recurrent ``state`` rows
    carry ``(k, q̂_k, p̂_k, S_k for every k)``), ``open_loop`` (the paper: one flow from
    ``(q0, P_φ(q0))``), ``costate_feedback`` (carry ``p̂``, re-anchor ``q̂`` on the
    observed ``q`` every interval), ``adjoint_feedback`` (``p = P_φ(q_t)``),
    ``time_adjoint_feedback`` (``p = P(q_t, t)``, a time-conditioned adjoint net distilled
    from the flows), ``shooting_open_loop`` / ``shooting_costate_feedback`` (``p0`` from the
    acting-time search, then as above), each with ``u*`` at the left end of the interval
    (the paper) or at its ``_midpoint``; ``resolving_costate_feedback_midpoint`` (MPC-like:
    ``p̂ ← P_φ(q0)``, then *every* interval ``act_refine_steps`` Adam steps on the
    predicted cost-to-go from the observed state; ~30x slower than the sweep and far less
    precise: CartPole, exact ``h``, 1.8e-3). Default ``sweep_feedback_midpoint`` for
    ``ours``, ``open_loop`` for ``paper``. The sweep plans once per episode (2000
    CartPole states in 10–20 s, Pendulum ~5 s on one thread); with ``deterministic=False``
    after phase 2 the VAE's sample only changes the Newton start, so acting is nearly
    deterministic in the sweep modes.

    **Timesteps.** One query of the black box ``(f, l)`` at one point is one timestep:
    phase 1 counts every stored tuple ``(q, p, û, f(q,û), l(q,û))``; phase 2 counts the
    states encoded. The cost-only queries of ``l`` and ``g`` along the learned flows of the
    cost search are not timesteps; they are logged as ``time/cost_queries``. Evaluation
    batches do not count. ``learn(total_timesteps=None)`` runs the preset's iteration counts
    ("paper settings": 640 train states, batch 32, Adam 1e-3; ``forward_iterations`` and
    ``backward_iterations``).

    **Speed.** The nets are tiny, so the cost is per-op overhead: call
    ``torch.set_num_threads(1)``. Measured on Pendulum-cont (2-core machine, load ~1.1,
    ``python -m pmp_agents.benchmark.neural_pmp_speed``): ours phase 1 29.3 s + phase 2
    7.5 s, paper 16.6 s + 8.4 s with one thread (two threads: 34.4 s for ours at that load;
    with other jobs on the machine a two-thread run once took more than 9 minutes).

    **Departures from the paper's text** (SPEC §3): its second term is written
    ``‖P_φ(q_T) − p_T‖²``; we use the PMP condition ``‖p_T − ∇g(q_T)‖²`` (as its code
    does); ``f̂ = f(q, û)``; ``p0* = ∇g(q0)`` (the reference's choice; ``alpha1=0`` is the
    PMP-consistent option); ``û`` is the exact box-constrained argmin. By default β1 trains
    ``h_θ`` only and α1/α2 train ``P_φ`` only (``joint=True``: the paper's L(θ, φ) on all).

    :param env: env id (e.g. ``"Pendulum-cont"``), ``gymnasium.Env`` or ``VecEnv`` whose
        ``unwrapped.problem`` is a control problem.
    :param policy: ``"HamiltonianPolicy"`` (or the class).
    :param preset: ``"ours"`` (default) or ``"paper"``; explicit arguments override it.
    :param learning_rate: Adam learning rate of ``P_φ`` and of phase 2 (paper 1e-3).
    :param hamiltonian_learning_rate: Adam learning rate of ``h_θ`` (None: ``learning_rate``).
    :param n_train_states: size of the fixed pool of train states (paper 640).
    :param batch_size: ``q0`` per iteration (paper 32).
    :param hamiltonian_batch_size: replay tuples per ``h_θ`` step.
    :param gradient_steps: ``h_θ`` steps per iteration.
    :param buffer_size: replay memory capacity (FIFO; not saved with the model).
    :param alpha1: weight of ``‖P_φ(q0) − p0*‖²``, ``p0* = ∇g(q0)``.
    :param alpha2: weight of the terminal condition ``‖p_T − ∇g(q_T)‖²``.
    :param beta1: weight of Hamiltonian matching ``‖h_θ − (p·f + l)‖²``.
    :param beta2: weight of the phase-2 KL term.
    :param cost_weight: weight of the predicted cost Ĵ in ``P_φ``'s loss (ours).
    :param gradient_matching: weight of ``‖∇h_θ − (∂H/∂q, f)‖²`` (ours).
    :param loss_type: ``"mse"`` or ``"smooth_l1"`` (β = 1).
    :param normalize: normalised net inputs and loss scales (ours).
    :param cost_search: multi-start search of ``p0`` by predicted cost (ours).
    :param exploration_noise: std of the costate noise (in ``p`` scales) of the data flows.
    :param bounded_replay: drop replay nodes outside 3 scales.
    :param backward_hamiltonian_matching: weight of Hamiltonian matching for ``h_λ``.
    :param init_decoder_from_phase1: start ``h_λ`` as a copy of ``h_θ``.
    :param train_decoder_hamiltonian: train ``h_λ`` in phase 2 (paper). ``False`` (ours)
        keeps ``h_λ = h_θ`` and trains only the encoder/decoder: measured, a trained ``h_λ``
        drifted from the true ``h`` (the VAE loss only ties its two ends) and the true-dynamics
        J after phase 2 rose from 1.64 to 3.56 on Pendulum.
    :param probe_costates: also store tuples at the flow's states with costates spread over
        three decades of the ``p`` scale (ours; ``û`` then spans the control box).
    :param search_interval: iterations between cost searches (ours).
    :param search_states: pool states per cost search.
    :param search_samples: candidates per state and round of the cross-entropy search.
    :param search_rounds: rounds of the cross-entropy search.
    :param replay_bound: bounded replay keeps states within this many ``q`` scales.
    :param costate_bound: ... and costates within this many ``p`` scales (the costate of an
        optimal extremal can grow well beyond its start, e.g. Pendulum p_θ from 3 to −11).
    :param multiscale_noise: exploration and search noise with magnitudes log-uniform over
        three decades of the ``p`` scale (for problems whose optimal costates are far
        below the scale, e.g. CartPole).
    :param closed_loop_replay: every this many iterations (after the warm-up; 0: off) roll
        a batch of train states out in the *true* dynamics under the model's own controls
        (``costate_feedback_midpoint`` plus uniform control noise of ``closed_loop_noise``
        box half-widths) and store tuples at the visited states with the model's costates
        and multi-scale costate probes: data where the controlled system lives.
    :param closed_loop_noise: control noise of those rollouts (fraction of the box).
    :param local_dynamics_fit: weight (ours 1000, paper 0) of a local tuple loss of the
        structured net (``a + B u = f``, ``l₀ + R u² = l``) on states around the train
        states (5x their spread) and the closed-loop states, at *uniform random* controls
        of the box and at ``u = 0``, normalised by the spread of the local drift
        ``f(q, 0)`` and of ``l`` (not the replay's, which falling flows dominate); 0: off.
    :param scale_controls: constant controls (fractions of the box) of the rollouts that set
        the ``q`` normalisation.
    :param probe_start_region: also store tuples at states around the train states (5x
        their spread) with multi-scale costates.
    :param distill_steps: regression steps of ``P_φ`` / ``P(q, t)`` per iteration.
    :param act_search_rounds: rounds of the acting-time search (``shooting_*`` modes).
    :param act_search_samples: candidates per round of the acting-time search.
    :param act_refine_steps: Adam steps on the predicted cost-to-go per control interval
        of ``resolving_costate_feedback_midpoint``.
    :param act_refine_lr: their learning rate (in ``p`` scales).
    :param act_sweep_substeps: implicit-midpoint nodes per control interval of the
        ``sweep_*`` modes' boundary-value solve (None: the env's RK4 ``substeps``).
    :param act_sweep_iterations: Newton iterations at most of that solve.
    :param hamiltonian_structure: ``"mlp"`` (paper), ``"control_affine"`` (see
        :class:`~pmp_agents.nets.ControlAffineHamiltonianNet`) or ``"auto"`` (ours:
        control-affine when the problem declares ``control_weights``).
    :param keep_best: keep the best checkpoint by true J on a fixed train-split batch.
    :param joint: train ``h_θ`` and ``P_φ`` on the sum of all phase-1 terms.
    :param control_mode: one of :data:`CONTROL_MODES` (settable attribute).
    :param solver: flow solver ``"rk4"`` (default), ``"odeint"`` or ``"odeint_adjoint"``.
    :param solver_method: torchdiffeq method for the ``odeint`` solvers.
    :param substeps: RK4 steps per control interval in training flows.
    :param forward_iterations: phase-1 iterations of ``learn(None)``.
    :param backward_iterations: phase-2 iterations of ``learn(None)``.
    :param warmup_iterations: phase-1 iterations that only fit ``h_θ`` (ours).
    :param backward_budget_fraction: share of ``total_timesteps`` for phase 2 when
        ``phase="both"`` (phase 1 runs until its share is spent).
    :param eval_interval: iterations between evaluations on the fixed batches.
    :param n_eval_states: size of the fixed test batch for the ``eval/`` scalars.
    :param tensorboard_log: TensorBoard log folder (None: no TensorBoard).
    :param policy_kwargs: network sizes (see :class:`HamiltonianPolicy`); defaults per env
        from the paper's appendix A.
    :param verbose: 0 silent, 1 SB3 tables, 2 debug.
    :param seed: seed of torch, numpy and the state pools.
    :param device: torch device (``"cpu"``; the nets are tiny).
    """

    policy_aliases: ClassVar[dict[str, type[HamiltonianPolicy]]] = {
        "HamiltonianPolicy": HamiltonianPolicy
    }
    #: valid values of :attr:`control_mode`
    CONTROL_MODES: ClassVar[tuple[str, ...]] = (
        "open_loop",
        "open_loop_midpoint",
        "costate_feedback",
        "costate_feedback_midpoint",
        "adjoint_feedback",
        "adjoint_feedback_midpoint",
        "time_adjoint_feedback",
        "time_adjoint_feedback_midpoint",
        "shooting_open_loop",
        "shooting_open_loop_midpoint",
        "shooting_costate_feedback",
        "shooting_costate_feedback_midpoint",
        "resolving_costate_feedback_midpoint",
        "sweep_feedback",
        "sweep_feedback_midpoint",
    )
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = PRESETS
    policy: HamiltonianPolicy

    def __init__(
        self,
        env: Any = None,
        policy: str | type[HamiltonianPolicy] = "HamiltonianPolicy",
        preset: str = "ours",
        learning_rate: float = 1e-3,
        hamiltonian_learning_rate: float | None | str = "preset",
        n_train_states: int = 640,
        batch_size: int = 32,
        hamiltonian_batch_size: int | None = None,
        gradient_steps: int | None = None,
        buffer_size: int = 20_000,
        alpha1: float | None = None,
        alpha2: float | None = None,
        beta1: float | None = None,
        beta2: float | None = None,
        cost_weight: float | None = None,
        gradient_matching: float | None = None,
        loss_type: str | None = None,
        normalize: bool | None = None,
        cost_search: bool | None = None,
        exploration_noise: float | None = None,
        bounded_replay: bool | None = None,
        probe_costates: bool | None = None,
        backward_hamiltonian_matching: float | None = None,
        init_decoder_from_phase1: bool | None = None,
        train_decoder_hamiltonian: bool | None = None,
        keep_best: bool | None = None,
        joint: bool = False,
        control_mode: str | None = None,
        hamiltonian_structure: str | None = None,
        solver: str = "rk4",
        solver_method: str | None = None,
        substeps: int = 1,
        forward_iterations: int | None = None,
        backward_iterations: int | None = None,
        warmup_iterations: int | None = None,
        search_interval: int | None = None,
        search_states: int = 32,
        search_samples: int = 48,
        search_rounds: int = 5,
        distill_steps: int = 10,
        replay_bound: float = 3.0,
        costate_bound: float = 6.0,
        probe_start_region: bool = False,
        multiscale_noise: bool = False,
        closed_loop_replay: int = 0,
        closed_loop_noise: float = 0.1,
        local_dynamics_fit: float | None = None,
        scale_controls: tuple[float, ...] = (0.0, 0.5, -0.5, 1.0, -1.0),
        act_search_rounds: int = 4,
        act_search_samples: int = 32,
        act_refine_steps: int = 30,
        act_refine_lr: float = 0.1,
        act_sweep_substeps: int | None = None,
        act_sweep_iterations: int = 12,
        backward_budget_fraction: float = 0.025,
        eval_interval: int = 100,
        n_eval_states: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        _init_setup_model: bool = True,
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
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}.")
        self._env_problem: ControlProblem | None = None
        if isinstance(env, str):
            if env not in ENV_IDS and env not in gym.registry:
                raise ValueError(
                    f"unknown env id {env!r}; valid ids: {', '.join(ENV_IDS)} (or any registered "
                    "Gymnasium id whose env carries a control problem)."
                )
            env = gym.make(env)
        if env is not None:
            self._env_problem = _problem_from_env(env)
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
        setattr(self, _FORMAT_KEY, _FORMAT_VERSION)
        cfg = dict(PRESETS[preset])
        given = {
            "alpha1": alpha1,
            "alpha2": alpha2,
            "beta1": beta1,
            "beta2": beta2,
            "cost_weight": cost_weight,
            "gradient_matching": gradient_matching,
            "loss_type": loss_type,
            "normalize": normalize,
            "cost_search": cost_search,
            "hamiltonian_batch_size": hamiltonian_batch_size,
            "gradient_steps": gradient_steps,
            "exploration_noise": exploration_noise,
            "bounded_replay": bounded_replay,
            "probe_costates": probe_costates,
            "backward_hamiltonian_matching": backward_hamiltonian_matching,
            "init_decoder_from_phase1": init_decoder_from_phase1,
            "train_decoder_hamiltonian": train_decoder_hamiltonian,
            "keep_best": keep_best,
            "control_mode": control_mode,
            "hamiltonian_structure": hamiltonian_structure,
            "local_dynamics_fit": local_dynamics_fit,
            "forward_iterations": forward_iterations,
            "backward_iterations": backward_iterations,
            "warmup_iterations": warmup_iterations,
            "search_interval": search_interval,
        }
        if hamiltonian_learning_rate != "preset":
            given["hamiltonian_learning_rate"] = hamiltonian_learning_rate
        cfg.update({k: v for k, v in given.items() if v is not None})
        if cfg["loss_type"] not in _LOSS_TYPES:
            raise ValueError(
                f"unknown loss_type {cfg['loss_type']!r}; valid: {', '.join(_LOSS_TYPES)}."
            )
        for name in ("alpha1", "alpha2", "beta1", "beta2", "cost_weight", "gradient_matching"):
            value = float(cfg[name])
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite weight >= 0; received {cfg[name]!r}.")
            cfg[name] = value
        for name, value in (
            ("n_train_states", n_train_states),
            ("batch_size", batch_size),
            ("buffer_size", buffer_size),
            ("substeps", substeps),
            ("eval_interval", eval_interval),
            ("n_eval_states", n_eval_states),
            ("hamiltonian_batch_size", cfg["hamiltonian_batch_size"]),
            ("gradient_steps", cfg["gradient_steps"]),
        ):
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer; received {value!r}.")
        if not 0.0 <= backward_budget_fraction < 1.0:
            raise ValueError(
                f"backward_budget_fraction must be in [0, 1); received {backward_budget_fraction}."
            )
        self.solver, self.solver_method = validate_solver(solver, solver_method)
        self.preset = preset
        self.hamiltonian_learning_rate = cfg.pop("hamiltonian_learning_rate")
        mode = cfg.pop("control_mode")
        self.__dict__.update(cfg)
        self.n_train_states = int(n_train_states)
        self.batch_size = int(batch_size)
        self.buffer_size = int(buffer_size)
        self.joint = bool(joint)
        self.substeps = int(substeps)
        self.backward_budget_fraction = float(backward_budget_fraction)
        self.eval_interval = int(eval_interval)
        self.search_states = int(search_states)
        self.search_samples = int(search_samples)
        self.search_rounds = int(search_rounds)
        self.distill_steps = int(distill_steps)
        self.replay_bound = float(replay_bound)
        self.costate_bound = float(costate_bound)
        self.probe_start_region = bool(probe_start_region)
        self.multiscale_noise = bool(multiscale_noise)
        if int(closed_loop_replay) != closed_loop_replay or closed_loop_replay < 0:
            raise ValueError(
                f"closed_loop_replay must be an integer >= 0 (0: off); received "
                f"{closed_loop_replay!r}."
            )
        self.closed_loop_replay = int(closed_loop_replay)
        self.closed_loop_noise = float(closed_loop_noise)
        ldf = self.local_dynamics_fit
        if not (math.isfinite(float(ldf)) and ldf >= 0):
            raise ValueError(f"local_dynamics_fit must be a finite weight >= 0; received {ldf!r}.")
        self.local_dynamics_fit = float(ldf)
        self._local_memory: torch.Tensor | None = None
        self.scale_controls = tuple(float(c) for c in scale_controls)
        self.act_search_rounds = int(act_search_rounds)
        self.act_search_samples = int(act_search_samples)
        if int(act_refine_steps) != act_refine_steps or act_refine_steps < 1:
            raise ValueError(
                f"act_refine_steps must be a positive integer; received {act_refine_steps!r}."
            )
        if not (math.isfinite(float(act_refine_lr)) and act_refine_lr > 0):
            raise ValueError(f"act_refine_lr must be > 0; received {act_refine_lr!r}.")
        self.act_refine_steps = int(act_refine_steps)
        self.act_refine_lr = float(act_refine_lr)
        self.act_search_seed = 0 if seed is None else int(seed)
        for name, value in (
            ("act_sweep_substeps", 1 if act_sweep_substeps is None else act_sweep_substeps),
            ("act_sweep_iterations", act_sweep_iterations),
        ):
            if int(value) != value or value < 1:
                raise ValueError(
                    f"{name} must be a positive integer{' or None' if 'sub' in name else ''}; "
                    f"received {value!r}."
                )
        self.act_sweep_substeps = None if act_sweep_substeps is None else int(act_sweep_substeps)
        self.act_sweep_iterations = int(act_sweep_iterations)
        self._cost_queries = 0
        self.n_eval_states = int(n_eval_states)
        self._control_mode = "open_loop"
        self.control_mode = mode
        self._completed: list[str] = []
        self._iterations = {"forward": 0, "backward": 0}
        self.problem_spec = (
            _problem_spec(self._env_problem) if self._env_problem is not None else None
        )
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ properties
    @property
    def control_mode(self) -> str:
        """How the model acts (one of :data:`CONTROL_MODES`; settable)."""
        return self._control_mode

    @control_mode.setter
    def control_mode(self, value: str) -> None:
        if value not in self.CONTROL_MODES:
            raise ValueError(
                f"unknown control_mode {value!r}; valid modes: {', '.join(self.CONTROL_MODES)}."
            )
        self._control_mode = value

    @property
    def completed_phases(self) -> tuple[str, ...]:
        """Completed phases in order, a subset of ``("forward", "backward")``; ``()`` is
        the Random Hamiltonian."""
        return tuple(p for p in ("forward", "backward") if p in self._completed)

    @property
    def problem(self) -> ControlProblem:
        """The control problem (from the env, or rebuilt from the saved spec)."""
        return self._problem

    @property
    def observe_time(self) -> bool:
        """Whether observations carry ``t/T`` as a last entry."""
        return self.observation_space.shape[0] == self._problem.state_dim + 1

    # ------------------------------------------------------------------ setup
    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "_problem",
            "_env_problem",
            "_memory",
            "_local_memory",
            "_pool",
            "_val_states",
            "_eval_states",
            "_best",
            "_predict_warned",
            "_search_states",
            "_search_costates",
            "_phase2_x",
            "_phase2_y",
            "_table_p",
            "_table_valid",
        ]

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
            spec = _problem_spec(env_problem)
            if self.problem_spec is not None:
                self._check_compatible(self.problem_spec, spec)
            self._problem = env_problem
            if self.problem_spec is None:
                self.problem_spec = spec
        else:
            self._problem = resolve_problem(
                self.problem_spec["spec_id"], **self.problem_spec["config"]
            )
        pb = self._problem
        n = pb.state_dim
        if self.observation_space.shape not in ((n,), (n + 1,)):
            raise ValueError(
                f"observation shape {self.observation_space.shape} does not match the problem's "
                f"state_dim={n} (expected ({n},) or ({n + 1},) with observe_time)."
            )
        arch = default_architecture(pb)
        structure = self.hamiltonian_structure
        if structure == "auto":
            structure = "control_affine" if pb.control_weights is not None else "mlp"
        arch["hamiltonian_structure"] = structure
        if structure == "control_affine":
            arch["hamiltonian_hidden"] = (32, 32)
            arch["control_weights"] = [float(r) for r in pb.control_weights]
            arch["hamiltonian_linear_skip"] = bool(getattr(self, "hamiltonian_linear_skip", False))
        arch.update(self.policy_kwargs)
        self.hamiltonian_linear_skip = bool(arch.get("hamiltonian_linear_skip", False))
        self.policy = self.policy_class(
            self.observation_space, self.action_space, self.lr_schedule, state_dim=n, **arch
        )
        self.policy = self.policy.to(self.device).double()
        self.policy.use_decoder_hamiltonian = "backward" in self._completed
        self._build_optimizers()
        self._memory: torch.Tensor | None = None
        self._local_memory: torch.Tensor | None = None
        self._pool: torch.Tensor | None = None
        self._best: dict[str, Any] | None = None
        self._predict_warned = False
        self._init_state_pools()

    def _build_optimizers(self) -> None:
        pol = self.policy
        lr = float(self.lr_schedule(1.0))
        lr_h = (
            lr if self.hamiltonian_learning_rate is None else float(self.hamiltonian_learning_rate)
        )
        pol.optimizer_hamiltonian = torch.optim.Adam(pol.hamiltonian.parameters(), lr=lr_h)
        pol.optimizer_adjoint = torch.optim.Adam(
            list(pol.adjoint.parameters()) + list(pol.time_adjoint.parameters()), lr=lr
        )
        pol.optimizer_backward = torch.optim.Adam(
            list(pol.encoder.parameters())
            + list(pol.decoder.parameters())
            + list(pol.decoder_hamiltonian.parameters()),
            lr=lr,
        )

    def _init_state_pools(self) -> None:
        seed = 0 if self.seed is None else int(self.seed)
        pb = self._problem
        self._pool = pb.sample_initial_states(
            self.n_train_states, "train", np.random.default_rng(seed)
        ).to(torch.float64)
        self._val_states = pb.sample_initial_states(
            64, "train", np.random.default_rng(seed + 7919)
        ).to(torch.float64)
        self._eval_states = pb.sample_initial_states(
            self.n_eval_states, "test", np.random.default_rng(seed + 104729)
        ).to(torch.float64)

    @staticmethod
    def _check_compatible(saved: dict[str, Any], given: dict[str, Any]) -> None:
        if saved["spec_id"] != given["spec_id"]:
            raise ValueError(
                f"this model was trained on {saved['spec_id']} but the env's problem is "
                f"{given['spec_id']}. To fix, pass an env of the same problem."
            )
        for key in ("horizon", "dt"):
            a, b = saved["config"].get(key), given["config"].get(key)
            if a is not None and b is not None and abs(float(a) - float(b)) > 1e-12:
                raise ValueError(
                    f"this model was trained with {key}={a} but the env has {key}={b}; a "
                    "NeuralPMP model is tied to its (T, dt) time grid. To fix, make the env with "
                    f"{key}={a} (gymnasium.make(id, horizon=..., dt=...)) or train a new model."
                )

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        problem = _problem_from_env(env)
        self._check_compatible(self.problem_spec, _problem_spec(problem))
        super().set_env(env, force_reset)
        self._env_problem = problem
        self._problem = problem

    # ------------------------------------------------------------------ scales
    def _solver_kwargs(self) -> dict[str, Any]:
        return {"solver": self.solver, "method": self.solver_method}

    @property
    def _grid(self) -> torch.Tensor:
        return torch.as_tensor(self._problem.time_grid, dtype=torch.float64)

    def _fit_scales(self) -> int:
        """Normalisation from constant-control rollouts of the pool (ours). Returns queries."""
        from pmp_agents.envs import rollout

        pb = self._problem
        pool = self._pool
        lo, hi = pb.control_bounds(pool)
        n_steps = pb.num_steps
        states = []
        with torch.no_grad():
            for frac in self.scale_controls:
                u = (frac * hi if frac >= 0 else -frac * lo).expand(pool.shape[0], -1)
                ctrl = u[:, None, :].expand(-1, n_steps, -1).contiguous()
                res = rollout(pb, pool, controls=ctrl, compute_eval=False)
                states.append(res.states)
                if frac == 0.0:
                    cost_zero = float(res.total_cost.mean())
        qs = torch.cat(states).reshape(-1, pb.state_dim)
        qs = qs[torch.isfinite(qs).all(1)]
        q_shift = qs.mean(0)
        q_scale = qs.std(0).clamp_min(1e-6)
        grad_g = pb.terminal_cost_grad(qs).detach()
        rms_g = grad_g.pow(2).mean(0).sqrt()
        sub = qs[torch.randperm(qs.shape[0])[:2000]]
        zero = torch.zeros(sub.shape[0], pb.control_dim, dtype=sub.dtype)
        fu = pb.dynamics_jacobian_u(sub, zero).detach().abs().sum(-1).mean(0)
        du = float((hi - lo).max()) / 2
        dl = (pb.running_cost(sub, hi.expand_as(zero)) - pb.running_cost(sub, zero)).abs().mean()
        relevance = torch.where(fu > 1e-12, dl / (fu * du).clamp_min(1e-12), torch.zeros_like(fu))
        # costate = ∂J/∂q: zero-control cost over the state scale, or the control relevance
        value_grad = cost_zero / q_scale
        p_scale = torch.maximum(torch.minimum(rms_g, value_grad), relevance)
        p_scale = p_scale.clamp_min(1e-3 * float(p_scale.max()) + 1e-12)
        self.policy.set_scales(q_shift, q_scale, p_scale)
        # output scale of the Hamiltonian nets: spread of h over (rollout q, p ~ N(0, p_scale²))
        p_probe = p_scale * torch.randn(sub.shape[0], pb.state_dim, dtype=sub.dtype)
        h_probe = self._split(self._targets(sub, p_probe))["h"]
        h_scale = float(h_probe.std().clamp_min(1e-8))
        f0 = pb.dynamics(sub, zero).detach()
        l0 = pb.running_cost(sub, zero).detach()
        for net in (self.policy.hamiltonian, self.policy.decoder_hamiltonian):
            net.h_scale.fill_(h_scale)
            if getattr(net, "skip", None) is not None:
                spread = pool.std(0)
                net.skip_scale.copy_(spread.clamp_min(1e-3 * float(spread.max()) + 1e-12))
            if hasattr(net, "drift_scale"):
                net.drift_scale.copy_(f0.std(0).clamp_min(1e-3 * float(f0.std(0).max()) + 1e-12))
                net.input_scale.copy_(fu.clamp_min(1e-3 * float(fu.max()) + 1e-12))
                net.cost_scale.fill_(
                    float(l0.std().clamp_min(1e-3 * float(l0.abs().mean()) + 1e-8))
                )
        return int(qs.shape[0] * pb.substeps * 4)

    # ------------------------------------------------------------------ losses
    def _loss(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Batch mean of the per-sample sum over components (MSE or smooth-L1, β=1)."""
        if pred.ndim == 1:
            pred, target = pred[:, None], target[:, None]
        if self.loss_type == "mse":
            per = (pred - target).pow(2)
        else:
            per = F.smooth_l1_loss(pred, target, reduction="none", beta=1.0)
        return per.sum(-1).mean()

    def _check_finite(self, name: str, value: torch.Tensor, phase: str) -> None:
        if not bool(torch.isfinite(value).all()):
            lr = float(self.lr_schedule(1.0))
            raise FloatingPointError(
                f"NeuralPMP stopped: {name} is not finite (nan/inf) in phase {phase!r} at "
                f"iteration {self._iterations.get(phase, 0)} (num_timesteps={self.num_timesteps}). "
                "Nothing was trained on it. Hint: lower the learning rate "
                f"(now {lr:g}) or the flow step (substeps={self.substeps}, dt="
                f"{self._problem.dt}); for a custom problem check that f, l, g are finite on "
                "the train states."
            )

    def _targets(self, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Replay tuples ``[B, 3n+1+m... ]``: q, p, û, f(q,û), l(q,û), h target, ∂H/∂q."""
        pb = self._problem
        q, p = q.detach(), p.detach()
        u = pb.optimal_control(q, p).detach().to(q.dtype)
        with torch.enable_grad():
            qq = q.clone().requires_grad_(True)
            f = pb.dynamics(qq, u)
            l_val = pb.running_cost(qq, u)
            h_val = (p * f).sum(-1) + l_val
            (h_q,) = torch.autograd.grad(h_val.sum(), qq)
        return torch.cat(
            [q, p, u, f.detach(), l_val.detach()[:, None], h_val.detach()[:, None], h_q], 1
        )

    def _split(self, batch: torch.Tensor) -> dict[str, torch.Tensor]:
        n, m = self._problem.state_dim, self._problem.control_dim
        i = 0
        out = {}
        for name, width in (("q", n), ("p", n), ("u", m), ("f", n), ("l", 1), ("h", 1), ("hq", n)):
            out[name] = batch[:, i : i + width]
            i += width
        out["l"], out["h"] = out["l"][:, 0], out["h"][:, 0]
        return out

    def _push(self, q: torch.Tensor, p: torch.Tensor) -> int:
        """Store the tuples of the nodes ``(q, p)`` (bounded if configured); return count."""
        q = q.reshape(-1, self._problem.state_dim).detach()
        p = p.reshape(-1, self._problem.state_dim).detach()
        ok = torch.isfinite(q).all(1) & torch.isfinite(p).all(1)
        if self.bounded_replay:
            h = self.policy.hamiltonian
            ok &= (((q - h.q_shift) / h.q_scale).abs() < self.replay_bound).all(1)
            ok &= ((p / h.p_scale).abs() < self.costate_bound).all(1)
        q, p = q[ok], p[ok]
        if q.shape[0] == 0:
            return 0
        if self.probe_costates:
            # probe tuples: the same states with costates spread over 3 decades of the p
            # scale, so that û spans the control box and the replay covers h around the flow
            h = self.policy.hamiltonian
            mag = _log_uniform((q.shape[0], 1), q.dtype)
            probe = 3.0 * h.p_scale * mag * (torch.rand_like(p) * 2 - 1)
            q, p = torch.cat([q, q]), torch.cat([p, probe])
        items = self._targets(q, p)
        if self._memory is None:
            self._memory = items[-self.buffer_size :]
        else:
            self._memory = torch.cat([self._memory, items])[-self.buffer_size :]
        return int(q.shape[0])

    def _target_scales(self) -> dict[str, torch.Tensor]:
        mem = self._split(self._memory)
        if not self.normalize:
            one = torch.ones((), dtype=torch.float64)
            return {"h": one, "f": one, "hq": one}
        f_std, hq_std = mem["f"].std(0), mem["hq"].std(0)
        return {
            "h": mem["h"].std().clamp_min(1e-8),
            # components that never vary (e.g. ∂h/∂x of a cart position) get the floor of
            # the others, not a division by ~0
            "f": f_std.clamp_min(1e-3 * float(f_std.max()) + 1e-12),
            "hq": hq_std.clamp_min(1e-3 * float(hq_std.max()) + 1e-12),
        }

    def _hamiltonian_matching(
        self, net: torch.nn.Module, gradient_weight: float
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(value loss, gradient loss, residual) of ``net`` on a replay batch."""
        size = self._memory.shape[0]
        idx = torch.randint(0, size, (min(self.hamiltonian_batch_size, size),))
        b = self._split(self._memory[idx])
        s = self._target_scales()
        h_pred = net(b["q"], b["p"])
        residual = (h_pred - b["h"]).abs().mean().detach()
        if self.normalize:
            # per-sample weights: residuals of h and ∂h/∂q scale with |p|; weigh every
            # decade of costates alike
            size_p = (b["p"] / net.p_scale).norm(dim=-1, keepdim=True)
            w = 1.0 / (size_p + 0.01)
        else:
            w = torch.ones_like(h_pred)[:, None]
        value = self._loss(w[:, 0] * h_pred / s["h"], w[:, 0] * b["h"] / s["h"])
        if gradient_weight > 0:
            h_q, h_p = net.gradients(b["q"], b["p"])
            grad = self._loss(h_p / s["f"], b["f"] / s["f"]) + self._loss(
                w * h_q / s["hq"], w * b["hq"] / s["hq"]
            )
        else:
            grad = torch.zeros((), dtype=h_pred.dtype)
        if hasattr(net, "parts") and gradient_weight > 0:
            # the structured net also matches the tuple itself: a(q) + B(q)û = f(q, û) and
            # l₀(q) + Rû² = l(q, û) (linear in B: removes the B = 0 saddle of the gradient
            # loss, where the net's own minimiser and hence ∂(Bu)/∂B vanish)
            a, b_mat, l0 = net.parts(b["q"])
            f_hat = a + torch.einsum("bnm,bm->bn", b_mat, b["u"])
            l_hat = l0 + (net.control_weights * b["u"] * b["u"]).sum(-1)
            col = 3 * self._problem.state_dim + self._problem.control_dim
            s_l = self._memory[:, col].std().clamp_min(1e-8)
            grad = grad + self._loss(f_hat / s["f"], b["f"] / s["f"])
            grad = grad + self._loss(l_hat / s_l, b["l"] / s_l)
        return value, grad, residual

    def _cost_along_flow(self, net=None):
        """``c(q, p) = l(q, u)``: the black-box running cost along a learned flow, at the
        control the flow applies (the structured net's own minimiser, else ``u*(q, p)``)."""
        pb = self._problem
        if net is not None and hasattr(net, "control"):

            def model_cost(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
                return pb.running_cost(q, net.control(q, p))

            return model_cost

        def cost(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
            return pb.running_cost(q, pb.optimal_control(q, p).to(q.dtype))

        return cost

    def _predicted_cost(self, net, q0, p0, create_graph: bool, k0: int = 0):
        """Cost-to-go from ``t_{k0}`` predicted along the flow of ``net``:
        ``Ĵ = ∫ l(q̂, u*(q̂, p̂)) dt + g(q̂_T)`` (black-box ``l``, ``g`` at the model's
        states). Returns ``(Ĵ [B], flow)``."""
        grid = self._grid[k0:]
        fl = hamiltonian_flow(
            net,
            q0,
            p0,
            grid,
            create_graph=create_graph,
            running_cost=self._cost_along_flow(net),
            substeps=self.substeps,
            **self._solver_kwargs(),
        )
        total = fl.cost[:, -1] + self._problem.terminal_cost(fl.q[:, -1])
        steps = len(grid) - 1
        self._cost_queries += int(q0.shape[0]) * (steps * 4 * self.substeps + 1)
        return total, fl

    def _shooting(
        self,
        net,
        states: torch.Tensor,
        inits: list[torch.Tensor],
        k0: int = 0,
        rounds: int = 5,
        samples: int = 48,
        std: float = 0.3,
        uniform: bool = True,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Multi-start shooting: cross-entropy search of the costate at ``t_{k0}`` that
        minimises the predicted cost-to-go; ``inits`` are candidate costates ``[B, n]``
        (e.g. ``P_φ(q)``); ``uniform`` adds uniform draws over ``±3·p_scale`` in the first
        round. Returns ``(best p [B, n], best Ĵ [B])``."""
        scale = net.p_scale
        b, n = states.shape
        best_p = best_j = None
        with torch.no_grad():
            for cand in inits:
                jj, _ = self._predicted_cost(net, states, cand, False, k0)
                jj = torch.where(torch.isfinite(jj), jj, torch.full_like(jj, math.inf))
                if best_j is None:
                    best_p, best_j = cand.clone(), jj
                else:
                    better = jj < best_j
                    best_p = torch.where(better[:, None], cand, best_p)
                    best_j = torch.where(better, jj, best_j)
            sig = std * scale.expand(b, n)
            for r in range(rounds):
                noise = torch.randn(b, samples, n, dtype=states.dtype, generator=generator)
                if r == 0 and self.multiscale_noise:  # magnitudes log-uniform over 3 decades
                    noise = noise * _log_uniform((b, samples, 1), states.dtype, generator=generator)
                cand = best_p[:, None] + sig[:, None] * noise
                if r == 0 and uniform:
                    uni = torch.rand(b, samples // 2, n, dtype=states.dtype, generator=generator)
                    uni = uni * 2 - 1
                    uni = uni * 3.0 * scale
                    if self.multiscale_noise:
                        uni = uni * _log_uniform(
                            (b, samples // 2, 1), states.dtype, generator=generator
                        )
                    cand = torch.cat([cand[:, : samples - samples // 2], uni], 1)
                cand = torch.maximum(torch.minimum(cand, 3.0 * scale), -3.0 * scale)
                qq = states[:, None].expand(-1, samples, -1).reshape(-1, n)
                jj, _ = self._predicted_cost(net, qq, cand.reshape(-1, n), False, k0)
                jj = torch.where(torch.isfinite(jj), jj, torch.full_like(jj, math.inf))
                jj = jj.reshape(b, samples)
                top = jj.topk(max(2, samples // 8), dim=1, largest=False)
                elite = torch.gather(cand, 1, top.indices[..., None].expand(-1, -1, n))
                better = top.values[:, 0] < best_j
                best_p = torch.where(better[:, None], elite[:, 0], best_p)
                best_j = torch.where(better, top.values[:, 0], best_j)
                sig = (elite.std(1) * 0.5).clamp_min(1e-3 * scale)
        return best_p, best_j

    # ------------------------------------------------------------------ phase 1
    def _cost_search(self) -> int:
        """Multi-start shooting on the learned flow (ours).

        For the next ``search_states`` pool states (cyclically), a cross-entropy search over
        ``p0`` (candidates: the stored costate, ``P_φ(q0)``, Gaussian clouds around the best
        and, in the first round, uniform draws over the bounded costate box ``±3·p_scale``)
        minimises the cost predicted along the model's own flow,
        ``Ĵ = ∫ l(q̂, u*(q̂, p̂)) dt + g(q̂_T)``. The winners go into a costate table (the
        distillation targets of ``P_φ`` and ``P(q, t)``); their flows into the replay memory.
        """
        pol = self.policy
        h = pol.hamiltonian
        n = self._problem.state_dim
        size = self._pool.shape[0]
        if getattr(self, "_table_p", None) is None:
            self._table_p = torch.zeros(size, n, dtype=torch.float64)
            self._table_valid = torch.zeros(size, dtype=torch.bool)
            self._search_cursor = 0
        start = self._search_cursor
        idx = torch.arange(start, start + self.search_states) % size
        self._search_cursor = int((start + self.search_states) % size)
        states = self._pool[idx]
        with torch.no_grad():
            inits = [pol.adjoint(states)]
            if bool(self._table_valid[idx].any()):
                inits.append(
                    torch.where(self._table_valid[idx, None], self._table_p[idx], inits[0])
                )
        best_p, best_j = self._shooting(
            h, states, inits, 0, self.search_rounds, self.search_samples, 0.3, True
        )
        self._table_p[idx] = best_p
        self._table_valid[idx] = torch.isfinite(best_j)
        return 0

    def _table_batch(self, size: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        valid = torch.nonzero(getattr(self, "_table_valid", torch.zeros(0, dtype=torch.bool)))
        if valid.numel() == 0:
            return None
        pick = valid[torch.randint(0, valid.shape[0], (size,)), 0]
        return self._pool[pick], self._table_p[pick]

    def _forward_iteration(self) -> int:
        pol = self.policy
        pb = self._problem
        grid = self._grid
        it = self._iterations["forward"]
        h, adj = pol.hamiltonian, pol.adjoint
        idx = torch.randint(0, self._pool.shape[0], (self.batch_size,))
        q0 = self._pool[idx]
        queries = 0
        logs: dict[str, float] = {}
        in_warmup = it < self.warmup_iterations
        kw = {"substeps": self.substeps, **self._solver_kwargs()}

        if (
            self.cost_search
            and not in_warmup
            and ((it - self.warmup_iterations) % self.search_interval == 0)
        ):
            self._cost_search()
        table = self._table_batch(self.batch_size) if self.cost_search else None

        # data flows (P_φ's own flow, exploration around P_φ and the searched costates),
        # batched into one flow -> replay memory
        need_graph = self.cost_weight > 0 or self.alpha2 > 0 or self.joint
        nodes_q = nodes_p = clean_q = clean_p = None
        if self.exploration_noise > 0:
            with torch.no_grad():
                b0 = q0.shape[0]
                parts_q, parts_p, parts_s = [q0, q0], [adj(q0), adj(q0)], [0.0, 1.0]
                if table is not None:
                    parts_q += [table[0], table[0]]
                    parts_p += [table[1], table[1]]
                    parts_s += [0.0, 0.1]
                q0e = torch.cat(parts_q)
                p_base = torch.cat(parts_p)
                noise = torch.cat(
                    [
                        torch.full_like(x, s * self.exploration_noise)
                        for x, s in zip(parts_q, parts_s)
                    ]
                )
                mag = _log_uniform((q0e.shape[0], 1), q0e.dtype) if self.multiscale_noise else 1.0
                p0 = p_base + noise * mag * h.p_scale * torch.randn_like(q0e)
                fl = hamiltonian_flow(h, q0e, p0, grid, create_graph=False, **kw)
            queries += self._push(fl.q[b0:], fl.p[b0:])
            clean_q, clean_p = fl.q[:b0], fl.p[:b0]
            if not need_graph or in_warmup:
                queries += self._push(clean_q, clean_p)
            if table is not None:
                n_t = table[0].shape[0]
                nodes_q = fl.q[2 * b0 : 2 * b0 + n_t]
                nodes_p = fl.p[2 * b0 : 2 * b0 + n_t]

        if self.probe_start_region:
            # coverage of the start region: states around the train states (5x their
            # spread) with costates over three decades
            spread = self._pool.std(0)
            pick = self._pool[torch.randint(0, self._pool.shape[0], (self.batch_size,))]
            q_probe = pick + 5.0 * spread * torch.randn_like(pick)
            mag = _log_uniform((q_probe.shape[0], 1), q_probe.dtype)
            p_probe = 3.0 * h.p_scale * mag * (torch.rand_like(q_probe) * 2 - 1)
            queries += self._push(q_probe, p_probe)

        if (
            getattr(self, "closed_loop_replay", 0) > 0
            and not in_warmup
            and (it - self.warmup_iterations) % self.closed_loop_replay == 0
        ):
            queries += self._closed_loop_push(q0)

        if getattr(self, "local_dynamics_fit", 0.0) > 0 and hasattr(h, "parts"):
            spread = self._pool.std(0)
            pick = self._pool[torch.randint(0, self._pool.shape[0], (self.batch_size,))]
            queries += self._push_local(pick + 5.0 * spread * torch.randn_like(pick))

        # P_φ step (through the flow of the frozen h_θ unless joint)
        if not in_warmup:
            for prm in h.parameters():
                prm.requires_grad_(self.joint)
            terms: dict[str, torch.Tensor] = {}
            if table is not None and nodes_q is not None:
                # distillation steps (cheap regressions, no flow)
                scale = h.p_scale
                dq = nodes_q.reshape(-1, pb.state_dim)
                dp = nodes_p.reshape(-1, pb.state_dim)
                dt_frac = (grid / float(pb.horizon)).repeat(nodes_q.shape[0])
                for _ in range(self.distill_steps - 1):
                    sub = torch.randint(0, dq.shape[0], (256,))
                    d_loss = self._loss(adj(table[0]) / scale, table[1] / scale) + self._loss(
                        pol.time_adjoint(dq[sub], dt_frac[sub]) / scale, dp[sub] / scale
                    )
                    pol.optimizer_adjoint.zero_grad()
                    d_loss.backward()
                    pol.optimizer_adjoint.step()
            p0 = adj(q0)
            if self.cost_weight > 0:
                jpred, fl = self._predicted_cost(h, q0, p0, create_graph=True)
                terms["predicted_cost"] = jpred.mean()
                q_nodes, p_nodes = fl.q, fl.p
            elif need_graph or clean_q is None:
                fl = hamiltonian_flow(h, q0, p0, grid, create_graph=need_graph, **kw)
                q_nodes, p_nodes = fl.q, fl.p
            else:
                q_nodes, p_nodes = clean_q, clean_p
            self._check_finite(
                "the learned flow (q̂, p̂)", torch.cat([q_nodes, p_nodes], -1), "forward"
            )
            q_t, p_t = q_nodes[:, -1], p_nodes[:, -1]
            terms["adjoint_prior"] = self._loss(p0, pb.terminal_cost_grad(q0).detach())
            terms["terminal"] = self._loss(p_t, pb.terminal_cost_grad(q_t))
            scale = h.p_scale
            # the time-conditioned adjoint net P(q, t): distilled from flow nodes (the
            # searched extremals when there are any, else the flow of P_φ)
            src_q = nodes_q if nodes_q is not None else q_nodes
            src_p = nodes_p if nodes_p is not None else p_nodes
            tq = src_q.detach().reshape(-1, pb.state_dim)
            tp = src_p.detach().reshape(-1, pb.state_dim)
            t_frac = (grid / float(pb.horizon)).repeat(src_q.shape[0])
            if table is not None:
                terms["distill"] = self._loss(adj(table[0]) / scale, table[1] / scale)
            terms["time_adjoint"] = self._loss(pol.time_adjoint(tq, t_frac) / scale, tp / scale)
            loss_p = (
                self.alpha1 * terms["adjoint_prior"]
                + self.alpha2 * terms["terminal"]
                + self.cost_weight * terms.get("predicted_cost", 0.0)
                + terms.get("distill", 0.0)
                + terms["time_adjoint"]
            )
            if self.joint and self._memory is not None:
                value, grad, residual = self._hamiltonian_matching(h, self.gradient_matching)
                loss_p = loss_p + self.beta1 * value + self.gradient_matching * grad
            self._check_finite("the phase-1 adjoint loss", loss_p, "forward")
            pol.optimizer_adjoint.zero_grad()
            if self.joint:
                pol.optimizer_hamiltonian.zero_grad()
            loss_p.backward()
            pol.optimizer_adjoint.step()
            if self.joint:
                pol.optimizer_hamiltonian.step()
            for prm in h.parameters():
                prm.requires_grad_(True)
            for name, value in terms.items():
                logs[f"train/loss_{name}"] = float(value.detach())
            if self.exploration_noise == 0 or need_graph:
                queries += self._push(q_nodes, p_nodes)

        # h_θ steps on the replay memory
        if self._memory is not None and not self.joint:
            for _ in range(self.gradient_steps):
                value, grad, residual = self._hamiltonian_matching(h, self.gradient_matching)
                loss_h = self.beta1 * value + self.gradient_matching * grad
                if getattr(self, "_local_memory", None) is not None:
                    loss_h = loss_h + self.local_dynamics_fit * self._local_dynamics_loss(h)
                self._check_finite("the Hamiltonian-matching loss (β1 term)", loss_h, "forward")
                pol.optimizer_hamiltonian.zero_grad()
                loss_h.backward()
                pol.optimizer_hamiltonian.step()
            logs["train/loss_hamiltonian"] = float(value.detach())
            logs["train/loss_gradient_matching"] = float(grad.detach())
            logs["train/hamiltonian_residual"] = float(residual)
        for key, value in logs.items():
            self.logger.record_mean(key, value)
        return queries

    def _closed_loop_push(self, q0: torch.Tensor) -> int:
        """Tuples along the model's own closed loop in the true dynamics (option)."""
        from pmp_agents.envs import rollout

        pb = self._problem
        pol = self.policy
        lo, hi = pb.control_bounds(q0)
        b, n = q0.shape
        carry = {"q": q0.clone(), "p": torch.zeros_like(q0)}
        seen_q, seen_p = [], []

        def act(q: torch.Tensor, k: int, t: float) -> torch.Tensor:
            kk = torch.full((b,), k, dtype=torch.long)
            start = torch.full((b,), k == 0, dtype=torch.bool)
            u, q_next, p_next = pol.control_step(
                pb,
                q.detach(),
                kk,
                carry["q"],
                carry["p"],
                start,
                "costate_feedback_midpoint",
                solver={**self._solver_kwargs(), "substeps": 1},
            )
            p_used = torch.where(start[:, None], pol.adjoint(q.detach()), carry["p"])
            seen_q.append(q.detach())
            seen_p.append(p_used.detach())
            carry["q"], carry["p"] = q_next, p_next
            noise = self.closed_loop_noise * (torch.rand_like(u) * 2 - 1) * (hi - lo) / 2
            return torch.maximum(torch.minimum(u + noise, hi), lo)

        with torch.no_grad():
            rollout(pb, q0, policy=act, compute_eval=False)
        qs, ps = torch.cat(seen_q), torch.cat(seen_p)
        queries = 0
        if getattr(self, "local_dynamics_fit", 0.0) > 0 and hasattr(pol.hamiltonian, "parts"):
            queries += self._push_local(qs)
        ok = torch.isfinite(ps).all(1)
        qs, ps = qs[ok], ps[ok]
        mag = _log_uniform((qs.shape[0], 1), qs.dtype)
        probe = ps + pol.hamiltonian.p_scale * mag * torch.randn_like(ps)
        return queries + self._push(torch.cat([qs, qs]), torch.cat([ps, probe]))

    def _push_local(self, q: torch.Tensor) -> int:
        """Store local dynamics tuples ``(q, u, f(q, u), l(q, u))`` at uniform random
        controls (option ``local_dynamics_fit``); return the count."""
        pb = self._problem
        q = q.detach()
        q = q[torch.isfinite(q).all(1)]
        if self.bounded_replay:
            h = self.policy.hamiltonian
            q = q[(((q - h.q_shift) / h.q_scale).abs() < self.replay_bound).all(1)]
        if q.shape[0] == 0:
            return 0
        lo, hi = pb.control_bounds(q)
        u = lo + (hi - lo) * torch.rand(q.shape[0], pb.control_dim, dtype=q.dtype)
        # and the same states at u = 0: their f sets the (drift) scale of the loss
        q, u = torch.cat([q, q]), torch.cat([u, torch.zeros_like(u)])
        with torch.no_grad():
            f = pb.dynamics(q, u)
            l_val = pb.running_cost(q, u)
        items = torch.cat([q, u, f, l_val[:, None]], 1)
        mem = self._local_memory
        cap = max(self.buffer_size // 4, 1)
        self._local_memory = (items if mem is None else torch.cat([mem, items]))[-cap:]
        return int(q.shape[0])

    def _local_dynamics_loss(self, net) -> torch.Tensor:
        """Tuple loss of the structured net on the local memory, normalised locally."""
        n, m = self._problem.state_dim, self._problem.control_dim
        mem = self._local_memory
        idx = torch.randint(0, mem.shape[0], (min(self.hamiltonian_batch_size, mem.shape[0]),))
        b = mem[idx]
        q, u, f, l_val = b[:, :n], b[:, n : n + m], b[:, n + m : 2 * n + m], b[:, 2 * n + m]
        at_zero = (mem[:, n : n + m] == 0).all(1)
        f_std = mem[at_zero, n + m : 2 * n + m].std(0)
        s_f = f_std.clamp_min(1e-3 * float(f_std.max()) + 1e-12)
        s_l = mem[:, 2 * n + m].std().clamp_min(1e-8)
        a, b_mat, l0 = net.parts(q)
        f_hat = a + torch.einsum("bnm,bm->bn", b_mat, u)
        l_hat = l0 + (net.control_weights * u * u).sum(-1)
        return self._loss(f_hat / s_f, f / s_f) + self._loss(l_hat / s_l, l_val / s_l)

    # ------------------------------------------------------------------ phase 2
    def _prepare_backward(self) -> None:
        pol = self.policy
        if (self.init_decoder_from_phase1 and self._iterations["backward"] == 0) or not (
            self.train_decoder_hamiltonian
        ):
            pol.decoder_hamiltonian.load_state_dict(pol.hamiltonian.state_dict())
        with torch.no_grad():
            p0 = pol.adjoint(self._pool)
            fl = hamiltonian_flow(
                pol.hamiltonian,
                self._pool,
                p0,
                self._grid,
                create_graph=False,
                substeps=self.substeps,
                **self._solver_kwargs(),
            )
        self._phase2_x = torch.cat([self._pool, p0], 1)
        self._phase2_y = torch.cat([fl.q[:, -1], fl.p[:, -1]], 1)
        if self.backward_hamiltonian_matching > 0 and self._memory is None:
            self._push(fl.q, fl.p)

    def _backward_iteration(self) -> int:
        pol = self.policy
        n = self._problem.state_dim
        idx = torch.randint(0, self._pool.shape[0], (self.batch_size,))
        x, y = self._phase2_x[idx], self._phase2_y[idx]
        h = pol.hamiltonian
        scale = (
            torch.cat([h.q_scale, h.p_scale])
            if self.normalize
            else torch.ones(2 * n, dtype=x.dtype)
        )
        mu, logvar = pol.encoder(y[:, :n], y[:, n:])
        z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
        q_hat_t, p_hat_t = pol.decoder(z)
        back = hamiltonian_flow(
            pol.decoder_hamiltonian,
            q_hat_t,
            p_hat_t,
            self._grid.flip(0),
            create_graph=True,
            substeps=self.substeps,
            **self._solver_kwargs(),
        )
        x_hat = torch.cat([back.q[:, -1], back.p[:, -1]], 1)
        y_hat = torch.cat([q_hat_t, p_hat_t], 1)
        terms = {
            "recon_start": self._loss(x_hat / scale, x / scale),
            "recon_end": self._loss(y_hat / scale, y / scale),
            "kl": (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1)).mean(),
        }
        loss = terms["recon_start"] + terms["recon_end"] + self.beta2 * terms["kl"]
        train_h = self.train_decoder_hamiltonian
        if train_h and self.backward_hamiltonian_matching > 0 and self._memory is not None:
            value, grad, residual = self._hamiltonian_matching(
                pol.decoder_hamiltonian, self.gradient_matching
            )
            terms["decoder_hamiltonian"] = value + grad
            loss = loss + self.backward_hamiltonian_matching * terms["decoder_hamiltonian"]
            self.logger.record_mean("train/hamiltonian_residual", float(residual))
        self._check_finite("the phase-2 (VAE) loss", loss, "backward")
        pol.optimizer_backward.zero_grad()
        loss.backward()
        if not train_h:  # h_λ stays the phase-1 Hamiltonian (ours): encoder/decoder only
            for prm in pol.decoder_hamiltonian.parameters():
                prm.grad = None
        pol.optimizer_backward.step()
        for name, value in terms.items():
            key = "train/kl" if name == "kl" else f"train/loss_{name}"
            self.logger.record_mean(key, float(value.detach()))
        return int(x.shape[0])

    # ------------------------------------------------------------------ evaluation
    def _true_cost(self, states: torch.Tensor) -> torch.Tensor:
        from pmp_agents.evaluation import rollout_model

        res = rollout_model(self, self._problem, states, observe_time=self.observe_time)
        return res.total_cost

    def _evaluate(self, phase: str) -> float:
        """Record the ``eval/`` scalars; return the true-dynamics J on the val batch."""
        with torch.no_grad():
            j_test = self._true_cost(self._eval_states)
            q_hat, _ = self.learned_flow(self._eval_states)
            lf = self._problem.eval_cost(q_hat[:, -1])
            rollout_eval = None
        del rollout_eval
        self.logger.record("eval/true_dynamics_eval_cost", float(j_test.mean()))
        self.logger.record("eval/learned_flow_eval_cost", float(lf.mean()))
        if not (self.keep_best and phase == "forward"):
            return float(j_test.mean())
        j_val = float(self._true_cost(self._val_states).mean())
        self.logger.record("eval/validation_cost", j_val)
        if math.isfinite(j_val) and (self._best is None or j_val < self._best["cost"]):
            self._best = {"cost": j_val, "state": copy.deepcopy(self.policy.state_dict())}
        return j_val

    # ------------------------------------------------------------------ learn
    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        cb = super()._init_callback(callback, progress_bar=False)
        if progress_bar:
            cb = CallbackList([cb, TimestepProgressBar()])
            cb.init_callback(self)
        return cb

    def _estimate_iteration_timesteps(self, phase: str) -> int:
        if phase == "backward":
            return self.batch_size
        return self.batch_size * (self._problem.num_steps + 1) * 2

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

        :param total_timesteps: black-box queries to spend (None: the preset's iteration
            counts, ``forward_iterations`` then ``backward_iterations``). With
            ``phase="both"`` phase 1 runs until ``(1 − backward_budget_fraction)`` of the
            budget is spent, phase 2 on the rest.
        :param callback: SB3 callback(s); ``on_step`` runs once per iteration.
        :param log_interval: iterations between logger dumps.
        :param tb_log_name: TensorBoard run name.
        :param reset_num_timesteps: reset the timestep counter (False: continue).
        :param progress_bar: show SB3's progress bar (tqdm + rich).
        :param phase: ``"forward"`` (phase 1), ``"backward"`` (phase 2, needs phase 1) or
            ``"both"``.
        """
        if phase not in _PHASES:
            raise ValueError(f"unknown phase {phase!r}; valid phases: {', '.join(_PHASES)}.")
        if phase == "backward" and "forward" not in self._completed:
            raise RuntimeError(
                "phase='backward' needs a model that completed phase 1 ('forward'); run "
                "learn(phase='forward') first or use phase='both'."
            )
        if total_timesteps is not None and (
            int(total_timesteps) != total_timesteps or total_timesteps < 1
        ):
            raise ValueError(
                f"total_timesteps must be a positive integer or None; received {total_timesteps!r}."
            )
        if self.env is None:
            raise RuntimeError(
                "this model has no env (loaded without one); pass env= to NeuralPMP.load or "
                "call model.set_env(env) before learn()."
            )
        phases = ["forward", "backward"] if phase == "both" else [phase]
        if total_timesteps is None:
            iters = {"forward": self.forward_iterations, "backward": self.backward_iterations}
            budget = {p: None for p in phases}
            estimate = sum(iters[p] * self._estimate_iteration_timesteps(p) for p in phases)
        else:
            iters = {p: None for p in phases}
            if phase == "both":
                back = int(round(total_timesteps * self.backward_budget_fraction))
                budget = {"forward": total_timesteps - back, "backward": back}
            else:
                budget = {phase: int(total_timesteps)}
            estimate = int(total_timesteps)
        total, callback = self._setup_learn(
            estimate, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        total_timesteps = total  # what SB3's callbacks (progress bar) read from locals()
        callback.on_training_start(locals(), globals())
        start_steps = self.num_timesteps
        stop = False
        for ph in phases:
            if stop:
                break
            stop = self._run_phase(ph, iters[ph], budget[ph], callback, log_interval)
            del start_steps
            start_steps = self.num_timesteps
        callback.on_training_end()
        return self

    def _run_phase(self, ph, n_iters, budget, callback, log_interval) -> bool:
        pol = self.policy
        t_start = time.time()
        steps_at_start = self.num_timesteps
        if ph == "forward":
            if self._iterations["forward"] == 0 and self.normalize:
                self._fit_scales()
            pol.use_decoder_hamiltonian = False
            if self._memory is None and not (self.cost_weight > 0 or self.cost_search):
                pass
        else:
            self._prepare_backward()
            pol.use_decoder_hamiltonian = True
        done = 0
        stopped = False
        while True:
            if n_iters is not None and done >= n_iters:
                break
            if budget is not None and self.num_timesteps - steps_at_start >= budget:
                break
            if ph == "forward":
                count = self._forward_iteration()
            else:
                count = self._backward_iteration()
            self._iterations[ph] += 1
            done += 1
            self.num_timesteps += max(1, count)
            self._n_updates += 1
            if self._iterations[ph] % self.eval_interval == 0:
                self._evaluate(ph)
            callback.update_locals(locals())
            if not callback.on_step():
                stopped = True
            if log_interval is not None and done % log_interval == 0:
                self._dump(ph, t_start, steps_at_start)
            if stopped:
                break
        if ph == "forward" and self.keep_best:
            self._evaluate(ph)
            if self._best is not None:
                self.policy.load_state_dict(self._best["state"])
            self._best = None
        if ph not in self._completed and not stopped:
            self._completed.append(ph)
        elif ph not in self._completed and stopped and done > 0:
            self._completed.append(ph)
        pol.use_decoder_hamiltonian = "backward" in self._completed
        self._dump(ph, t_start, steps_at_start)
        return stopped

    def _dump(self, ph: str, t_start: float, steps_at_start: int) -> None:
        elapsed = max(time.time() - t_start, 1e-9)
        self.logger.record("time/phase", ph, exclude="tensorboard")
        self.logger.record("time/iterations", self._iterations[ph])
        self.logger.record("time/fps", int((self.num_timesteps - steps_at_start) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.record("time/cost_queries", self._cost_queries)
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
                self.policy.acting_hamiltonian,
                q0,
                p0,
                self._grid,
                create_graph=False,
                substeps=self.substeps,
                **self._solver_kwargs(),
            )
        return fl.q, fl.p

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
            (k = 0). ``[n_envs, 1 + 2n]`` rows ``(k, q̂, p̂)``, or in the ``sweep_*`` modes
            ``[n_envs, 1 + N (2n + n²)]`` rows ``(k, then q̂_j, p̂_j, S_j for j < N)``.
        :param episode_start: ``[n_envs]`` bool; True resets that row to k = 0.
        :param deterministic: False after phase 2 samples the VAE latent for the initial
            costate (see :meth:`HamiltonianPolicy.initial_costate`); before phase 2 it
            changes nothing.
        :return: ``(actions [n_envs, m] float32, state)`` with ``state`` as above (``[m]``
            actions for a single ``[n]`` observation).
        """
        pb = self._problem
        n = pb.state_dim
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        if single:
            obs = obs[None]
        if obs.ndim != 2 or obs.shape[1] not in (n, n + 1):
            raise ValueError(
                f"observation must have shape [n_envs, {n}] or [n_envs, {n + 1}] (with t/T); "
                f"received {np.shape(observation)}."
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation contains nan/inf.")
        b = obs.shape[0]
        n_steps = pb.num_steps
        sweep = self.control_mode.startswith("sweep_")
        width = 1 + n_steps * (2 * n + n * n) if sweep else 1 + 2 * n
        if state is None:
            st = np.zeros((b, width))
            start = np.ones(b, dtype=bool)
        else:
            st = np.asarray(state, dtype=np.float64)
            if st.shape != (b, width):
                layout = "k, q̂_k, p̂_k, S_k for every k" if sweep else "k, q̂, p̂"
                raise ValueError(
                    f"state must have shape [{b}, {width}] in control_mode "
                    f"{self.control_mode!r} (rows {layout} as returned by predict); received "
                    f"{st.shape}. Pass state=None to start episodes (the state of another "
                    "control mode cannot be continued)."
                )
            start = np.zeros(b, dtype=bool)
        if episode_start is not None:
            start |= np.asarray(episode_start, dtype=bool).reshape(-1)[:b]
        k = np.where(start, 0, np.rint(st[:, 0])).astype(np.int64)
        if obs.shape[1] == n + 1:
            k = np.rint(obs[:, n] * n_steps).astype(np.int64)
            start |= k == 0
        if np.any(k >= n_steps) or np.any(k < 0):
            raise ValueError(
                f"control index k={k.tolist()} is outside 0..{n_steps - 1}: the episode of "
                f"N={n_steps} steps has ended. Pass episode_start=True (or state=None) for a new "
                "episode."
            )
        if state is None and episode_start is None and not single:
            self._predict_calls_without_state = getattr(self, "_predict_calls_without_state", 0) + 1
            if self._predict_calls_without_state == 2 and not getattr(
                self, "_predict_warned", False
            ):
                warnings.warn(
                    "NeuralPMP.predict was called twice with state=None: every call restarts the "
                    "episode at k=0. Pass the returned state back (and episode_start) to act "
                    "along an episode.",
                    stacklevel=2,
                )
                self._predict_warned = True
        q_obs = torch.as_tensor(obs[:, :n], dtype=torch.float64)
        if sweep:
            fresh = start | (state is None)  # rows without a plan (k > 0: from observe_time)
            actions, new_state = self._predict_sweep(q_obs, k, st, fresh, deterministic)
            return (actions[0] if single else actions), new_state
        q_hat = torch.as_tensor(st[:, 1 : 1 + n]).clone()
        p_hat = torch.as_tensor(st[:, 1 + n :]).clone()
        start_t = torch.as_tensor(start)
        mode = self.control_mode
        resolving = mode.startswith("resolving_")
        if resolving:
            mode = mode[len("resolving_") :]
            if bool(start_t.any()):
                rows = start_t
                with torch.no_grad():
                    init = self.policy.initial_costate(q_obs[rows], deterministic, self._grid)
                q_hat[rows], p_hat[rows] = q_obs[rows], init
                start_t = torch.zeros_like(start_t)
        if mode.startswith("shooting_"):
            mode = mode[len("shooting_") :]
            if bool(start_t.any()):
                rows = start_t
                h = self.policy.acting_hamiltonian
                with torch.no_grad():
                    init = self.policy.initial_costate(q_obs[rows], deterministic, self._grid)
                best_p, _ = self._shooting(
                    h,
                    q_obs[rows],
                    [init],
                    0,
                    self.act_search_rounds,
                    self.act_search_samples,
                    0.3,
                    True,
                    # a fixed generator: acting is deterministic given the observations
                    generator=torch.Generator().manual_seed(self.act_search_seed),
                )
                q_hat[rows], p_hat[rows] = q_obs[rows], best_p
                start_t = torch.zeros_like(start_t)
        if resolving:
            for k_val in np.unique(k).tolist():
                rows = torch.as_tensor(k == k_val)
                p_hat[rows] = self._refine_costate(q_obs[rows], p_hat[rows], int(k_val))
        u, q_next, p_next = self.policy.control_step(
            pb,
            q_obs,
            torch.as_tensor(k),
            q_hat,
            p_hat,
            start_t,
            mode,
            deterministic=deterministic,
            solver={**self._solver_kwargs(), "substeps": 1},
        )
        new_state = np.concatenate(
            [(k + 1)[:, None].astype(np.float64), q_next.numpy(), p_next.numpy()], 1
        )
        actions = u.numpy().astype(np.float32)
        if not np.all(np.isfinite(actions)):
            raise FloatingPointError(
                "NeuralPMP.predict produced non-finite controls (the learned flow diverged); "
                "retrain with a lower learning rate or try control_mode='adjoint_feedback'."
            )
        if single:
            actions = actions[0]
        return actions, new_state

    def _sweep_times(self) -> tuple[torch.Tensor, int]:
        """The fine grid of the act-time sweep ``[N·s + 1]`` and ``s`` (nodes per interval)."""
        s = self.act_sweep_substeps or int(getattr(self._problem, "substeps", 1) or 1)
        g = self._grid
        frac = torch.arange(s, dtype=g.dtype) / s
        inner = g[:-1, None] + (g[1:] - g[:-1])[:, None] * frac[None]
        return torch.cat([inner.reshape(-1), g[-1:]]), s

    def plan_extremal(
        self, q0: torch.Tensor, deterministic: bool = True, k0: int = 0
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The extremal of the acting Hamiltonian from ``q0`` at ``t_{k0}`` and its gains.

        Solves ``q̇ = ∂h/∂p, ṗ = −∂h/∂q, q(t_{k0}) = q0, p(T) = ∇g(q(T))`` for the learned ``h``
        by Newton with a Riccati sweep (:func:`pmp_agents.sweep.solve_extremal`, implicit
        midpoint on ``act_sweep_substeps`` nodes per control interval) from two starts,
        the zero costate and the flow of ``P_φ(q0)``, and keeps per state the converged
        solution with the lowest predicted cost ``Ĵ = Σ τ l(q̂, u(q̂, p̂)) + g(q̂_T)``.
        States where no start converges fall back to the open-loop flow of ``P_φ(q0)`` with
        zero gain (the costates of that flow, applied at the observed states).

        :param q0: ``[B, n]`` states at ``t_{k0}``.
        :param k0: control index of the start (0: the episode's start).
        :return: ``(q̂ [B, N−k0, n], p̂ [B, N−k0, n], S [B, N−k0, n, n], Ĵ [B])`` at the
            control times ``t_{k0} … t_{N−1}``; ``S_k = ∂p/∂q`` is the neighbouring-extremal
            gain; ``Ĵ`` the predicted cost-to-go (inf where no start converged).
        """
        pb = self._problem
        h = self.policy.acting_hamiltonian
        q0 = torch.as_tensor(q0, dtype=torch.float64)
        b, n = q0.shape
        times, s = self._sweep_times()
        times = times[k0 * s :]
        tau = times[1:] - times[:-1]
        cost = self._cost_along_flow(h)
        with torch.no_grad():
            p_init = self.policy.initial_costate(q0, deterministic, self._grid)
            fl = hamiltonian_flow(
                h, q0, p_init, times, create_graph=False, substeps=1, **self._solver_kwargs()
            )
        bound = 1e6
        flow_q = torch.nan_to_num(fl.q, nan=0.0).clamp(-bound, bound)
        flow_p = torch.nan_to_num(fl.p, nan=0.0).clamp(-bound, bound)
        best = None
        for guess in ((None, None), (flow_q, flow_p)):
            ex = solve_extremal(
                h, pb.terminal_cost, q0, times, *guess, max_iter=self.act_sweep_iterations
            )
            with torch.no_grad():
                qm = 0.5 * (ex.q[:, 1:] + ex.q[:, :-1]).reshape(-1, n)
                pm = 0.5 * (ex.p[:, 1:] + ex.p[:, :-1]).reshape(-1, n)
                run = (cost(qm, pm).reshape(b, -1) * tau).sum(1)
                j = run + pb.terminal_cost(ex.q[:, -1])
            self._cost_queries += b * (len(tau) + 1)
            j = torch.where(ex.converged & torch.isfinite(j), j, torch.full_like(j, math.inf))
            if best is None:
                best = [ex.q, ex.p, ex.gain, j]
            else:
                better = j < best[3]
                for i, new in enumerate((ex.q, ex.p, ex.gain, j)):
                    shape = (-1,) + (1,) * (new.ndim - 1)
                    best[i] = torch.where(better.reshape(shape), new, best[i])
        q_hat, p_hat, gain, j = best
        failed = ~torch.isfinite(j)
        if bool(failed.any()):
            q_hat = torch.where(failed[:, None, None], flow_q, q_hat)
            p_hat = torch.where(failed[:, None, None], flow_p, p_hat)
            gain = torch.where(failed[:, None, None, None], torch.zeros_like(gain), gain)
        nodes = torch.arange(self._problem.num_steps - k0) * s
        return q_hat[:, nodes], p_hat[:, nodes], gain[:, nodes], j

    def _predict_sweep(self, q_obs, k, st, start, deterministic):
        """``predict`` of the ``sweep_feedback`` modes: plan at episode starts, then apply
        the neighbouring-extremal costate ``p = p̂_k + S_k (q − q̂_k)`` at the observed
        state (``u*`` at the left end or, ``_midpoint``, half an interval along the flow)."""
        pb = self._problem
        n, n_steps = pb.state_dim, pb.num_steps
        b = q_obs.shape[0]
        plan = torch.as_tensor(st[:, 1:]).reshape(b, n_steps, 2 * n + n * n).clone()
        for k0 in np.unique(k[start]).tolist():
            rows = torch.as_tensor(start & (k == k0))
            q_hat, p_hat, gain, _ = self.plan_extremal(q_obs[rows], deterministic, int(k0))
            part = torch.cat([q_hat, p_hat, gain.reshape(*gain.shape[:2], n * n)], -1)
            sub = plan[rows]
            sub[:, k0:] = part
            plan[rows] = sub
        kk = torch.as_tensor(k)
        now = plan[torch.arange(b), kk]
        q_k, p_k, s_k = now[:, :n], now[:, n : 2 * n], now[:, 2 * n :].reshape(b, n, n)
        p_fb = p_k + (s_k @ (q_obs - q_k)[..., None])[..., 0]
        mode = "costate_feedback" + ("_midpoint" if self.control_mode.endswith("_midpoint") else "")
        u, _, _ = self.policy.control_step(
            pb,
            q_obs,
            kk,
            q_obs,
            p_fb,
            torch.zeros(b, dtype=torch.bool),
            mode,
            deterministic=deterministic,
            solver={**self._solver_kwargs(), "substeps": 1},
        )
        actions = u.numpy().astype(np.float32)
        if not np.all(np.isfinite(actions)):
            raise FloatingPointError(
                "NeuralPMP.predict produced non-finite controls (the planned extremal or the "
                "learned flow diverged); retrain with a lower learning rate or try "
                "control_mode='costate_feedback_midpoint'."
            )
        new_state = np.concatenate(
            [(k + 1)[:, None].astype(np.float64), plan.reshape(b, -1).numpy()], 1
        )
        return actions, new_state

    def _refine_costate(self, q: torch.Tensor, p: torch.Tensor, k0: int) -> torch.Tensor:
        """Adam steps on ``p`` (in ``p`` scales) of the predicted cost-to-go from ``t_{k0}``
        along the acting Hamiltonian's flow; returns the refined ``p [B, n]``."""
        h = self.policy.acting_hamiltonian
        scale = h.p_scale
        z = (p / scale).detach().clone().requires_grad_(True)
        opt = torch.optim.Adam([z], lr=self.act_refine_lr)
        best_z = z.detach().clone()
        best_j = torch.full((q.shape[0],), math.inf, dtype=q.dtype)
        for prm in h.parameters():
            prm.requires_grad_(False)
        try:
            with torch.enable_grad():
                for _ in range(self.act_refine_steps + 1):
                    j, _ = self._predicted_cost(h, q, z * scale, True, k0)
                    ok = torch.isfinite(j) & (j < best_j)
                    best_j = torch.where(ok, j.detach(), best_j)
                    best_z = torch.where(ok[:, None], z.detach(), best_z)
                    opt.zero_grad()
                    torch.where(torch.isfinite(j), j, torch.zeros_like(j)).sum().backward()
                    opt.step()
        finally:
            for prm in h.parameters():
                prm.requires_grad_(True)
        return best_z * scale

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

        :raises ValueError: for a file that is not a NeuralPMP zip (corrupted, or saved by
            another algorithm), or an env with another problem or ``(T, dt)``.
        """
        data = _validate_zip(path)
        if isinstance(path, io.BufferedIOBase):
            path.seek(0)
        if "hamiltonian_linear_skip" not in data and "hamiltonian_linear_skip" not in kwargs:
            # saved before the key existed: those models had no linear skip path
            kwargs["hamiltonian_linear_skip"] = False
        if isinstance(env, str):
            env = gym.make(env)
        if env is not None and isinstance(data.get("problem_spec"), dict):
            cls._check_compatible(data["problem_spec"], _problem_spec(_problem_from_env(env)))
        model = super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        return model


def _validate_zip(path: Any) -> dict[str, Any]:
    where = path if isinstance(path, (str, pathlib.Path)) else "<buffer>"
    if isinstance(path, (str, pathlib.Path)):
        p = pathlib.Path(path)
        if not p.exists() and p.with_suffix(".zip").exists():
            p = p.with_suffix(".zip")
        if not p.exists():
            raise FileNotFoundError(f"no model file at {where!s}.")
        source: Any = p
    else:
        source = path
    try:
        with zipfile.ZipFile(source) as archive:
            names = archive.namelist()
            if "data" not in names:
                raise ValueError(
                    f"{where!s} is a zip but not an SB3 model (no 'data' entry; entries: "
                    f"{names[:5]})."
                )
            data = json.loads(archive.read("data").decode("utf-8"))
    except zipfile.BadZipFile as err:
        raise ValueError(
            f"{where!s} is not a valid zip file (corrupted or not a saved model): {err}. To fix, "
            "pass a file written by NeuralPMP.save."
        ) from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{where!s}: the model's 'data' entry is corrupted ({err}).") from err
    finally:
        if isinstance(path, io.BufferedIOBase):
            path.seek(0)
    if data.get(_FORMAT_KEY) is None or data.get("algorithm_name") != "NeuralPMP":
        policy = data.get("policy_class", {})
        name = policy.get("__module__", "?") if isinstance(policy, dict) else "?"
        raise ValueError(
            f"{where!s} was not saved by NeuralPMP (its policy comes from {name}); load it with "
            "the algorithm that saved it."
        )
    return data
