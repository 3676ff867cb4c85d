"""Discrete-time PMP (paper §3): an open-loop control network trained with the PMP loss.

A network ``F_θ(q0) → (u_0, …, u_{N−1})`` plans the whole control sequence from the initial
state. Training rolls the plan out with explicit Euler on the problem's (possibly uneven) time
grid ``t_0 = 0 < t_1 < … < t_N = T``,

    q_{k+1} = q_k + Δ_{k+1} f(q_k, u_k),        Δ_{k+1} = t_{k+1} − t_k,
    J       = Σ_k Δ_{k+1} l(q_k, u_k) + g(q_N),

runs the discrete adjoint backwards with the indices of the discrete Lagrangian (the paper's
are off by one, see SPEC §3)

    H_k = l(q_k, u_k) + p_{k+1}·f(q_k, u_k),   p_N = ∇g(q_N),   p_k = p_{k+1} + Δ_{k+1} ∂H_k/∂q,

and minimises the PMP loss ``Σ_k ‖∂H_k/∂u‖`` (batch mean). With these indices
``∂J/∂u_k = Δ_{k+1}·∂H_k/∂u`` exactly, so the loss is zero exactly at the stationary points of
``J`` (the optimum for a convex problem such as the LQR). ``loss="cost"`` minimises ``J``
directly on the same graph.

Public helpers :func:`euler_rollout`, :func:`discrete_adjoint` and :func:`pmp_loss` expose the
math (tested against autograd and against the Riccati solution of ``LQR-uneven``).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    ConvertCallback,
    ProgressBarCallback,
)
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule
from torch import nn

from pmp_agents._sb3_common import advance_timesteps, problem_of_env, single_threaded
from pmp_agents.envs import ControlEnv, ControlProblem, resolve_problem
from pmp_agents.envs import make as make_env
from pmp_agents.envs import rollout as true_rollout
from pmp_agents.envs.access import AccessCounts, SystemAccess

__all__ = [
    "ControlSequencePolicy",
    "DiscretePMP",
    "EulerTrajectory",
    "discrete_adjoint",
    "euler_rollout",
    "pmp_loss",
]

SelfDiscretePMP = TypeVar("SelfDiscretePMP", bound="DiscretePMP")

#: the paper's number of training iterations (used by ``learn(total_timesteps=None)``)
PAPER_ITERATIONS = 100
LOSSES = ("pmp", "cost")
#: Adam step size decayed linearly from 1e-2 to 0 over each ``learn`` call (measured on
#: LQR-uneven: a constant 1e-2 or 3e-3 leaves the non-smooth ‖H_u‖ loss dithering at a 1-9 %
#: cost gap after 100 iterations; the decay reaches < 0.1 %)
DEFAULT_LEARNING_RATE = LinearSchedule(1e-2, 0.0, 1.0)


# ---------------------------------------------------------------------------- the math
@dataclass
class EulerTrajectory:
    """Differentiable Euler rollout of :func:`euler_rollout` (``B`` states, ``N`` steps).

    ``states [B, N+1, n]``, ``controls [B, N, m]``, ``step_costs [B, N]`` (``Δ_{k+1} l_k``),
    ``terminal_cost [B]`` (``g(q_N)``), ``total_cost [B]`` (``J``), ``durations [N]``
    (``Δ_{k+1}``). The per-step lists ``q``, ``u``, ``f``, ``l`` are the graph nodes that
    :func:`discrete_adjoint` differentiates (``q[k]`` is the node of ``q_k``, ``f[k] =
    f(q_k, u_k)``, ``l[k] = l(q_k, u_k)``).
    """

    states: th.Tensor
    controls: th.Tensor
    step_costs: th.Tensor
    terminal_cost: th.Tensor
    total_cost: th.Tensor
    durations: th.Tensor
    q: list[th.Tensor]
    u: list[th.Tensor]
    f: list[th.Tensor]
    l: list[th.Tensor]


def _time_grid(problem: ControlProblem) -> np.ndarray:
    grid = np.asarray(problem.time_grid, dtype=np.float64).reshape(-1)
    if grid.size < 2 or not np.all(np.isfinite(grid)) or np.any(np.diff(grid) <= 0):
        raise ValueError(
            f"{type(problem).__name__}.time_grid must be a strictly increasing array of at "
            f"least 2 finite times; received {grid.tolist()}."
        )
    return grid


def euler_rollout(system: ControlProblem, q0: th.Tensor, controls: th.Tensor) -> EulerTrajectory:
    """Explicit Euler rollout ``q_{k+1} = q_k + Δ_{k+1} f(q_k, u_k)`` on ``system.time_grid``.

    This is the model of DiscretePMP whatever the problem's own integrator (for
    ``LQR-uneven`` it *is* the env's integrator; for RK4 problems it is a one-step Euler
    discretisation of the same ``f`` and ``l``).

    :param system: any control problem (``dynamics``, ``running_cost``, ``terminal_cost``,
        ``time_grid``); inside ``learn`` the counted view of the true one.
    :param q0: initial states ``[B, n]``. The rollout starts from its own leaf copy
        (``q0.detach().requires_grad_()``), so the adjoint sees only the partial derivatives of
        each step; gradients do not flow back into the caller's ``q0``.
    :param controls: ``[B, N, m]``; must not be computed from the rollout's own states
        (open-loop plans only). Gradients flow into it (a leaf copy is made if it has none).
    :return: :class:`EulerTrajectory` with the autograd graph.
    """
    grid = _time_grid(system)
    n_steps, n, m = len(grid) - 1, system.state_dim, system.control_dim
    if not isinstance(q0, th.Tensor) or q0.ndim != 2 or q0.shape[1] != n:
        shape = tuple(q0.shape) if isinstance(q0, th.Tensor) else type(q0).__name__
        raise ValueError(f"q0 must be a tensor [B, {n}]; received {shape}.")
    b = q0.shape[0]
    if not isinstance(controls, th.Tensor) or controls.shape != (b, n_steps, m):
        shape = tuple(controls.shape) if isinstance(controls, th.Tensor) else type(controls)
        raise ValueError(
            f"controls must be a tensor [B={b}, N={n_steps}, m={m}]; received {shape}."
        )
    if not controls.requires_grad:
        controls = controls.detach().to(q0.dtype).requires_grad_(True)
    controls = controls.to(q0.dtype)
    durations = th.as_tensor(np.diff(grid), dtype=q0.dtype, device=q0.device)
    q = q0.detach().clone().requires_grad_(True)
    qs, us, fs, ls = [q], [], [], []
    for k in range(n_steps):
        u = controls[:, k]
        f = system.dynamics(q, u)
        l = system.running_cost(q, u)
        q = q + durations[k] * f
        qs.append(q)
        us.append(u)
        fs.append(f)
        ls.append(l)
    l_all = th.stack(ls, 1)
    step_costs = l_all * durations
    terminal = system.terminal_cost(q)
    return EulerTrajectory(
        states=th.stack(qs, 1),
        controls=controls,
        step_costs=step_costs,
        terminal_cost=terminal,
        total_cost=step_costs.sum(1) + terminal,
        durations=durations,
        q=qs,
        u=us,
        f=fs,
        l=ls,
    )


def discrete_adjoint(
    problem: ControlProblem,
    traj: EulerTrajectory,
    create_graph: bool = True,
    detach_costates: bool = False,
) -> tuple[th.Tensor, th.Tensor]:
    """Costates and control gradients of the Hamiltonian along an Euler trajectory.

    ``p_N = ∇g(q_N)``; for ``k = N−1 … 0``: ``H_k = l(q_k, u_k) + p_{k+1}·f(q_k, u_k)``,
    ``p_k = p_{k+1} + Δ_{k+1} ∂H_k/∂q``. Partial derivatives are vector-Jacobian products
    of the stored ``(l_k, f_k)`` nodes with weights ``(1, p_{k+1})``.

    :param problem: the problem the trajectory was rolled out on.
    :param traj: from :func:`euler_rollout`.
    :param create_graph: keep the graph through the adjoint (needed to train on the PMP loss:
        its gradient w.r.t. the controls flows through ``p_{k+1}(q(u))``); False returns
        detached tensors.
    :param detach_costates: ablation: treat each ``p_{k+1}`` as a constant in the graph
        (stop-gradient), so ``H_u`` is differentiated only through ``(q_k, u_k)`` locally.
    :return: ``(p [B, N+1, n], H_u [B, N, m])`` with ``H_u[:, k] = ∂H_k/∂u`` (so
        ``∂J/∂u_k = Δ_{k+1} H_u[:, k]``).
    """
    n_steps = len(traj.u)
    p = problem.terminal_cost_grad(traj.q[-1])
    if not create_graph:
        p = p.detach()
    ps, hus = [p], []
    ones = th.ones_like(traj.l[0])
    for k in range(n_steps - 1, -1, -1):
        q_k, u_k = traj.q[k], traj.u[k]
        h_q, h_u = th.autograd.grad(
            (traj.l[k], traj.f[k]),
            (q_k, u_k),
            grad_outputs=(ones, p.detach() if detach_costates else p),
            create_graph=create_graph,
            retain_graph=True,
            allow_unused=True,
        )
        h_q = th.zeros_like(q_k) if h_q is None else h_q
        h_u = th.zeros_like(u_k) if h_u is None else h_u
        p = p + traj.durations[k] * h_q
        ps.append(p)
        hus.append(h_u)
    return th.stack(ps[::-1], 1), th.stack(hus[::-1], 1)


class _CountedModel:
    """The true problem as :func:`euler_rollout` and :func:`discrete_adjoint` see it during
    ``learn``: declared members of the access layer, and ``f`` with its graph, counted
    (level ``"jacobians"``: DiscretePMP differentiates the true dynamics by design)."""

    def __init__(self, access: SystemAccess) -> None:
        self._access = access
        self.time_grid = access.time_grid
        self.state_dim, self.control_dim = access.state_dim, access.control_dim
        self.dynamics = access.dynamics_with_graph
        self.running_cost = access.running_cost
        self.terminal_cost = access.terminal_cost
        self.terminal_cost_grad = access.terminal_cost_grad


def pmp_loss(h_u: th.Tensor) -> th.Tensor:
    """The paper's PMP loss ``Σ_k ‖∂H_k/∂u‖`` (Euclidean norm over ``m``), batch mean.

    :param h_u: ``[B, N, m]`` from :func:`discrete_adjoint`.
    :return: scalar tensor. Its gradient is 0 (not NaN) where ``H_u = 0``.
    """
    sq = (h_u * h_u).sum(-1)
    positive = sq > 0
    # sqrt has an infinite slope at 0: route zeros through a safe value (gradient 0 there)
    norm = th.where(positive, th.sqrt(th.where(positive, sq, th.ones_like(sq))), th.zeros_like(sq))
    return norm.sum(1).mean()


# ---------------------------------------------------------------------------- policy
class ControlSequencePolicy(BasePolicy):
    """``F_θ(q0) → (u_0, …, u_{N−1})``: an MLP from the initial state to the whole plan.

    The last linear layer outputs ``N·m`` numbers ``a``; the controls are ``u = c + w·tanh(a)``
    with ``c, w`` the centre and half-width of the control box, so every planned control lies
    inside the box (a clipped control would have ``H_u = 0`` whatever its value).

    :param observation_space: the env's observation space (``n`` or ``n+1`` with time).
    :param action_space: the control box ``Box(low, high, (m,))``.
    :param lr_schedule: learning-rate schedule (SB3).
    :param state_dim: ``n``.
    :param num_steps: ``N`` control intervals.
    :param net_arch: hidden widths (default ``[32, 32]``).
    :param activation_fn: hidden activation (default ``nn.Tanh``).
    :param optimizer_class: default Adam.
    :param optimizer_kwargs: extra optimizer kwargs.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        state_dim: int,
        num_steps: int,
        net_arch: Sequence[int] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=False,
        )
        self.state_dim = int(state_dim)
        self.num_steps = int(num_steps)
        self.net_arch = [32, 32] if net_arch is None else [int(w) for w in net_arch]
        self.activation_fn = activation_fn
        self.control_dim = int(np.prod(action_space.shape))
        layers: list[nn.Module] = []
        width = self.state_dim
        for hidden in self.net_arch:
            layers += [nn.Linear(width, hidden), activation_fn()]
            width = hidden
        layers.append(nn.Linear(width, self.num_steps * self.control_dim))
        self.net = nn.Sequential(*layers)
        # start from plans near the box centre (as SB3 initialises its action nets, gain 0.01)
        nn.init.orthogonal_(layers[-1].weight, gain=0.01)
        nn.init.zeros_(layers[-1].bias)
        low = np.asarray(action_space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(action_space.high, dtype=np.float64).reshape(-1)
        self._centre = th.as_tensor(0.5 * (low + high), dtype=th.float32)
        self._half_width = th.as_tensor(0.5 * (high - low), dtype=th.float32)
        self.optimizer = self.optimizer_class(
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        """Kwargs that rebuild this policy in SB3's ``policy.save``/``Policy.load`` (the
        learning rate is not needed there, as in SB3's own policies)."""
        data = super()._get_constructor_parameters()
        data.pop("normalize_images", None)  # Box states, no images
        data.update(
            lr_schedule=self._dummy_schedule,
            state_dim=self.state_dim,
            num_steps=self.num_steps,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data

    def forward(self, q0: th.Tensor) -> th.Tensor:
        """Plan from ``q0 [B, n]`` (any float dtype) → controls ``[B, N, m]`` (float32)."""
        a = self.net(q0.to(th.float32))
        centre = self._centre.to(a.device)
        half = self._half_width.to(a.device)
        return centre + half * th.tanh(a.reshape(-1, self.num_steps, self.control_dim))

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """First control of the plan from ``observation[:, :n]`` taken as ``q0``."""
        return self.forward(observation[:, : self.state_dim])[:, 0]


# ---------------------------------------------------------------------------- algorithm
class DiscretePMP(BaseAlgorithm):
    """Discrete-time PMP of the paper's §3 with the Stable-Baselines3 API.

    A :class:`ControlSequencePolicy` ``F_θ(q0) → (u_0, …, u_{N−1})`` is trained on batches of
    initial states from the problem's ``"train"`` split, through a differentiable explicit-Euler
    rollout on the problem's time grid and the backward discrete adjoint (module docstring).
    No env steps are taken: the problem's differentiable ``f``, ``l``, ``g`` are the black box.
    For problems whose env integrates with RK4 (Pendulum, CartPole, ...), DiscretePMP's model
    is the Euler discretisation *by definition*; ``eval/cost`` is then measured in the true
    (RK4) dynamics and ``eval/cost_euler_model`` in the Euler model. For ``LQR-uneven`` the
    env itself is Euler, so both agree.

    **How the PMP loss trains F_θ.** The loss ``Σ_k ‖H_u(q_k, u_k, p_{k+1})‖`` depends on θ
    through ``u_k`` *and* through the costates ``p_{k+1}``, which depend on the later states
    ``q_{k+1..N}(θ)``. We backpropagate through everything (rollout and adjoint, double
    backward). This is necessary, not a detail: with the paper's ``r = 0`` the LQR Hamiltonian
    ``½q² + p·u`` has ``H_u = p_{k+1}`` independent of ``u_k``, so with ``p`` treated as a
    constant the loss would have zero gradient; all training signal comes through
    ``p(q(θ))``. The loss vanishes iff ``∂J/∂u_k = Δ_{k+1} H_u = 0`` for every k, i.e. at
    the stationary points of ``J``. ``differentiate_costates=False`` is the ablation that
    treats ``p`` as computed (stop-gradient on ``p_{k+1}``, differentiate through ``u_k`` and
    ``q_k`` only). Measured on LQR-uneven (paper settings, seed 0, 2000 test states): full
    backprop reaches a cost gap to Riccati of 0.055 % (r = 0) and 0.039 % (r = 0.1); the
    ablation 0.027 % at r = 0.1 (there ``|r u_k + p_{k+1}|`` is a preconditioned gradient on
    ``J``) but has an exactly zero gradient at r = 0 and stays at the untrained +657 %.

    **Beyond the LQR.** The PMP loss is zero at *every* stationary point of ``J``, and
    gradient training finds a local one. Measured with the defaults except
    ``batch_size=640`` (T=1, dt=0.05, 2000 test states, true RK4 dynamics, seed 0):
    CartPole-cont J = 0.048 (``loss="pmp"``) and 0.0016 (``loss="cost"``; zero control 13.2,
    oracle 2.6e-4); Pendulum-cont J ≈ 14.4 with either loss and lr 1e-2 … 3e-4, worse than
    zero control (5.09; oracle 1.606): from a near-zero plan it converges to the swing-over
    extremal, where the wrapped terminal cost makes ``J`` discontinuous in ``u``.

    **Acting.** ``predict`` returns ``u_k`` of the plan ``F_θ(q0)``. The recurrent ``state``
    ``[n_envs, 1 + n]`` holds ``(k, q0)``; ``state=None`` or ``episode_start=True`` starts a
    plan at the observed state with ``k = 0``. With an ``observe_time`` observation (``n + 1``
    entries, last ``t/T``) ``k`` is read from the time instead of the counter (``q0`` still
    comes from ``state``). ``deterministic`` has no effect (the plan is deterministic).

    :param policy: ``"ControlSequencePolicy"`` (alias ``"MlpPolicy"``) or a policy class.
    :param env: a Gymnasium id of this package (``"LQR-uneven"``), a ``gymnasium.Env`` or
        ``VecEnv`` whose ``unwrapped.problem`` is a :class:`ControlProblem`, or a
        :class:`ControlProblem` (then a :class:`ControlEnv` is built). ``DiscretePMP(env)``
        also works (the arguments are swapped when the first one is not a policy).
    :param learning_rate: Adam learning rate, a float or an SB3 schedule of the progress
        remaining; default ``LinearSchedule(1e-2, 0, 1)`` (1e-2 decayed linearly to 0 over
        each ``learn`` call).
    :param batch_size: initial states per iteration (paper: 1600), drawn fresh every iteration.
    :param gradient_steps: Adam steps per iteration on that batch (the paper does not say;
        default 10: measured on LQR-uneven, one step per iteration, i.e. 100 Adam steps in
        all, ends at a 7-18 % cost gap to Riccati, ten steps at < 0.1 %).
    :param n_iterations: iterations run by ``learn(total_timesteps=None)`` (paper: 100).
    :param loss: ``"pmp"`` (paper: ``Σ_k ‖∂H_k/∂u‖``) or ``"cost"`` (minimise ``J``).
    :param differentiate_costates: backpropagate the PMP loss through the costates
        ``p_{k+1}(q(θ))`` (default; required when ``H_u`` does not contain ``u``, as at r = 0);
        False treats them as constants (ablation).
    :param n_eval_states: size of the fixed batch of validation states (the test
        distribution drawn with ``eval_seed``, never the benchmark's test seed 0) behind
        ``eval/cost``; its rollouts inside ``learn`` are counted.
    :param eval_seed: seed of that batch.
    :param eval_interval: iterations between those evaluations (and log dumps).
    :param env_kwargs: kwargs for an env id (``DiscretePMP("LQR-uneven", env_kwargs={"r": .1})``).
    :param policy_kwargs: kwargs of the policy (``net_arch``, ``activation_fn``, ...).
    :param tensorboard_log: TensorBoard log folder (None: no TensorBoard).
    :param verbose: 0 silent, 1 prints the logs.
    :param seed: seed of the networks and of the training states.
    :param device: torch device of the network (``"auto"``).

    Timesteps (SPEC §8): one timestep is one counted evaluation of the true ``f``. DiscretePMP
    differentiates the true dynamics by design (access level ``"jacobians"``): each point of
    the Euler rollout counts its value and its Jacobian, ``1 + n + m``, so one iteration costs
    :attr:`timesteps_per_iteration` ``= batch_size·N·gradient_steps·(1 + n + m)``, plus the
    validation rollouts every ``eval_interval`` iterations; ``learn(total_timesteps)`` runs
    the most iterations (at least one) whose training and validation fit the budget.
    Callbacks follow SB3's schedule (one ``on_step`` per ``n_envs`` counted evaluations);
    :attr:`access_counts` has the tally.

    TensorBoard keys: ``train/loss_pmp``, ``train/cost`` (mean Euler-model J of the batch),
    ``train/loss`` (the optimised one), ``train/hu_abs_max``, ``train/grad_norm``,
    ``train/learning_rate``, ``train/n_updates``, ``eval/cost`` (fixed test batch, true
    dynamics), ``eval/loss_pmp``, ``time/iteration_s``, ``time/fps``, ``time/iterations``,
    ``time/total_timesteps``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "ControlSequencePolicy": ControlSequencePolicy,
        "MlpPolicy": ControlSequencePolicy,
    }
    policy: ControlSequencePolicy

    def __init__(
        self,
        policy: str | type[ControlSequencePolicy] | Any = "ControlSequencePolicy",
        env: GymEnv | str | ControlProblem | None = None,
        learning_rate: float | Schedule = DEFAULT_LEARNING_RATE,
        batch_size: int = 1600,
        gradient_steps: int = 10,
        n_iterations: int = PAPER_ITERATIONS,
        loss: str = "pmp",
        differentiate_costates: bool = True,
        n_eval_states: int = 64,
        eval_seed: int = 7919,
        eval_interval: int = 10,
        env_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if not _is_policy_spec(policy) and (env is None or _is_policy_spec(env)):
            policy, env = (
                ("ControlSequencePolicy" if env is None else env),
                policy,
            )  # DiscretePMP(env) or DiscretePMP(env, policy)
        if loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}; received {loss!r}.")
        for name, value in (
            ("batch_size", batch_size),
            ("gradient_steps", gradient_steps),
            ("n_iterations", n_iterations),
            ("n_eval_states", n_eval_states),
            ("eval_interval", eval_interval),
        ):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer; received {value!r}.")
        self.env_kwargs = dict(env_kwargs or {})
        env = _build_env(env, self.env_kwargs)
        self.batch_size = int(batch_size)
        self.gradient_steps = int(gradient_steps)
        self.n_iterations = int(n_iterations)
        self.loss = loss
        self.differentiate_costates = bool(differentiate_costates)
        self.n_eval_states = int(n_eval_states)
        self.eval_seed = int(eval_seed)
        self.eval_interval = int(eval_interval)
        self._counts = AccessCounts()
        self.problem_spec: tuple[str, dict[str, Any]] | None = None
        self.plan_grid: list[float] | None = None  # the time grid F_θ plans on (saved)
        self.observe_time: bool = False
        self.training_history: list[dict[str, float]] = []
        self._rng: np.random.Generator | None = None
        self._iterations = 0
        super().__init__(
            policy=policy,
            env=env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
            supported_action_spaces=(spaces.Box,),
        )
        self.problem: ControlProblem | None = None
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup / saving
    def _setup_model(self) -> None:
        if not (
            isinstance(self.policy_class, type)
            and issubclass(self.policy_class, ControlSequencePolicy)
        ):
            raise TypeError(
                f"DiscretePMP needs a ControlSequencePolicy (or a subclass); received policy class "
                f"{getattr(self.policy_class, '__name__', self.policy_class)!r}. If this came "
                "from DiscretePMP.load, the zip was saved by another algorithm: load it with "
                "that algorithm's class."
            )
        if self.env is not None:
            problem, observe_time = _problem_of_env(self.env)
            if self.problem_spec is not None and self.problem_spec[0] != problem.spec_id:
                raise ValueError(
                    f"this DiscretePMP was built for {self.problem_spec[0]}; received an env of "
                    f"{problem.spec_id}."
                )
            if self.plan_grid is not None:
                _check_same_grid(self.plan_grid, problem)
            self.problem, self.observe_time = problem, observe_time
            self.problem_spec = (problem.spec_id, problem.config())
        elif self.problem_spec is not None:
            self.problem = resolve_problem(self.problem_spec[0], **self.problem_spec[1])
        else:
            raise ValueError(
                "DiscretePMP needs an env or a control problem; received env=None. To fix, pass "
                "e.g. DiscretePMP('LQR-uneven') or DiscretePMP(env=LQRUnevenProblem(r=0.1))."
            )
        self._grid = _time_grid(self.problem)
        self.plan_grid = self._grid.tolist()
        self._setup_lr_schedule()
        super().set_random_seed(self.seed)  # not self.set_random_seed: keep a loaded _rng
        if self._rng is None:
            self._rng = np.random.default_rng(self.seed)
        self.policy = self.policy_class(
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            state_dim=self.problem.state_dim,
            num_steps=len(self._grid) - 1,
            **self.policy_kwargs,
        ).to(self.device)
        self._access = SystemAccess(self.problem, "jacobians", self._counts)
        self._eval_states = self._access.initial_states(
            self.n_eval_states, "validation", np.random.default_rng(self.eval_seed)
        )
        self._warned_stateless = False
        self._stateless_calls = 0

    def set_random_seed(self, seed: int | None = None) -> None:
        """Seed Python, NumPy, torch, the action space, the env (as SB3 does) and the stream
        of training states drawn by :meth:`train`; ``None`` changes nothing."""
        super().set_random_seed(seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "problem",
            "_access",
            "_eval_states",
            "_grid",
            "_warned_stateless",
            "_stateless_calls",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """Set a new env (same problem class and time grid as the one trained on)."""
        env = _build_env(env, self.env_kwargs)
        problem, observe_time = _problem_of_env(self._wrap_env(env, self.verbose))
        if self.problem_spec is not None:
            if self.problem_spec[0] != problem.spec_id:
                raise ValueError(
                    f"this DiscretePMP was trained on {self.problem_spec[0]}; received an env of "
                    f"{problem.spec_id}."
                )
        if self.plan_grid is not None:
            _check_same_grid(self.plan_grid, problem)
        super().set_env(env, force_reset=force_reset)
        self.problem, self.observe_time = problem, observe_time
        self.problem_spec = (problem.spec_id, problem.config())
        self._access = SystemAccess(problem, "jacobians", self._counts)

    @property
    def access_counts(self) -> dict[str, int]:
        """What ``learn`` took from the true system (SPEC §8; level ``"jacobians"``): see
        :class:`~pmp_agents.envs.access.AccessCounts`."""
        return self._counts.as_dict()

    @property
    def access_level(self) -> str:
        return "jacobians"

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, ProgressBarCallback()])
        callback.init_callback(self)
        return callback

    # ------------------------------------------------------------------ training
    @property
    def timesteps_per_iteration(self) -> int:
        """Counted evaluations of ``f`` per training iteration: every Euler step of every
        gradient step evaluates ``f`` with its graph, ``1 + n + m`` each:
        ``batch_size · N · gradient_steps · (1 + n + m)``."""
        pb = self.problem
        per_point = 1 + pb.state_dim + pb.control_dim
        return self.batch_size * (len(self._grid) - 1) * self.gradient_steps * per_point

    def _evaluation_cost(self) -> int:
        """Counted evaluations of one validation evaluation inside ``learn``: the true
        rollout plus the Euler-model losses (``1 + n + m`` per point)."""
        pb, steps = self.problem, len(self._grid) - 1
        per_step = 1 if pb.integrator == "euler" else 4 * pb.substeps
        return self.n_eval_states * steps * (per_step + 1 + pb.state_dim + pb.control_dim)

    def _iterations_within(self, budget: int) -> int:
        """The most iterations (at least 1) whose training and validation fit ``budget``."""
        per_iter, per_eval = self.timesteps_per_iteration, self._evaluation_cost()
        n = max(1, budget // per_iter)

        def cost(k: int) -> int:
            return (
                k * per_iter + (k // self.eval_interval + (k % self.eval_interval > 0)) * per_eval
            )

        while n > 1 and cost(n) > budget:
            n -= 1
        return n

    @property
    def eval_states(self) -> th.Tensor:
        """The fixed ``"test"``-split batch ``[n_eval_states, n]`` behind ``eval/cost``."""
        return self._eval_states.clone()

    def plan(self, q0: th.Tensor | np.ndarray) -> th.Tensor:
        """The planned controls ``F_θ(q0)``: ``q0 [B, n]`` → ``[B, N, m]`` float64 (no graph)."""
        q0 = th.as_tensor(np.asarray(q0, dtype=np.float64) if not th.is_tensor(q0) else q0)
        if q0.ndim != 2 or q0.shape[1] != self.problem.state_dim:
            raise ValueError(
                f"q0 must have shape [B, {self.problem.state_dim}]; received {tuple(q0.shape)}."
            )
        with th.no_grad():
            return self.policy(q0.to(self.device)).to(th.float64).cpu()

    def _losses(self, q0: th.Tensor, train: bool, model: Any = None) -> dict[str, th.Tensor]:
        model = self.problem if model is None else model
        controls = self.policy(q0.to(self.device)).to(th.float64).cpu()
        traj = euler_rollout(model, q0, controls)
        need_graph = train and self.loss == "pmp"
        _, h_u = discrete_adjoint(
            model,
            traj,
            create_graph=need_graph,
            detach_costates=not self.differentiate_costates,
        )
        loss_pmp = pmp_loss(h_u)
        cost = traj.total_cost.mean()
        return {
            "loss_pmp": loss_pmp,
            "cost": cost,
            "loss": loss_pmp if self.loss == "pmp" else cost,
            "hu_abs_max": h_u.detach().abs().max(),
        }

    def _check_finite(self, values: dict[str, th.Tensor], q0: th.Tensor) -> None:
        bad = [k for k, v in values.items() if not th.isfinite(v).all()]
        if bad:
            raise FloatingPointError(
                f"DiscretePMP iteration {self._iterations}: non-finite {bad} "
                f"({ {k: float(v.detach()) for k, v in values.items()} }) on a batch with "
                f"|q0| <= {float(q0.abs().max()):.3g}. The Euler model diverged or the costs "
                "overflow: lower learning_rate, or check the problem's f/l/g on this time grid."
            )

    def train(self) -> dict[str, float]:
        """One iteration: a fresh batch of train states and ``gradient_steps`` Adam steps."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        q0 = self._access.initial_states(self.batch_size, "train", self._rng)
        model = _CountedModel(self._access)
        stats: dict[str, float] = {}
        for _ in range(self.gradient_steps):
            values = self._losses(q0, train=True, model=model)
            self._check_finite(values, q0)
            self.policy.optimizer.zero_grad()
            values["loss"].backward()
            grads = [p.grad for p in self.policy.parameters() if p.grad is not None]
            grad_norm = th.sqrt(sum((g * g).sum() for g in grads)) if grads else th.tensor(0.0)
            if not th.isfinite(grad_norm):
                raise FloatingPointError(
                    f"DiscretePMP iteration {self._iterations}: non-finite gradient norm; lower "
                    "learning_rate or check the problem's derivatives."
                )
            self.policy.optimizer.step()
            self._n_updates += 1
            stats = {k: float(v.detach()) for k, v in values.items()}
            stats["grad_norm"] = float(grad_norm)
        return stats

    def evaluate(self, q0: th.Tensor | None = None, _counted: bool = False) -> dict[str, float]:
        """Mean cost of the plans on ``q0`` (default: the fixed validation batch).

        A measurement, not learning: not counted, except for the evaluations ``learn``
        itself runs (``eval/`` scalars), which go through the counted access layer.

        :return: ``cost`` (true dynamics, the env's integrator), ``cost_euler_model`` and
            ``loss_pmp`` (Euler model).
        """
        q0 = self._eval_states if q0 is None else th.as_tensor(q0, dtype=th.float64)
        self.policy.set_training_mode(False)
        controls = self.plan(q0)
        with th.no_grad():
            if _counted:
                run = self._access.rollout(q0, controls=controls)
            else:
                run = true_rollout(self.problem, q0, controls, compute_eval=False)
        true_cost = run.total_cost
        values = self._losses(
            q0, train=False, model=_CountedModel(self._access) if _counted else None
        )
        return {
            "cost": float(true_cost.mean()),
            "cost_euler_model": float(values["cost"].detach()),
            "loss_pmp": float(values["loss_pmp"].detach()),
        }

    @single_threaded
    def learn(
        self: SelfDiscretePMP,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "DiscretePMP",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDiscretePMP:
        """Train ``F_θ``.

        :param total_timesteps: counted evaluations of ``f`` to spend (see the class
            docstring); None runs ``n_iterations`` iterations (the paper's 100 × 1600 states).
        :param callback: SB3 callback(s), on SB3's schedule: one ``on_step`` per ``n_envs``
            counted evaluations of ``f``.
        :param log_interval: dump the logs every this many iterations.
        :param tb_log_name: TensorBoard run name.
        :param reset_num_timesteps: restart the timestep counter (False continues it).
        :param progress_bar: show a tqdm/rich progress bar.
        """
        if self.env is None:
            self.set_env(ControlEnv(self.problem, observe_time=self.observe_time))
        per_iter = self.timesteps_per_iteration
        if total_timesteps is None:
            n_iter = self.n_iterations
        else:
            if isinstance(total_timesteps, bool) or int(total_timesteps) != total_timesteps:
                raise ValueError(
                    f"total_timesteps must be an integer; received {total_timesteps!r}."
                )
            if total_timesteps < 1:
                raise ValueError(f"total_timesteps must be >= 1; received {total_timesteps}.")
            n_iter = self._iterations_within(int(total_timesteps))
        n_evals = n_iter // self.eval_interval + (1 if n_iter % self.eval_interval else 0)
        total_timesteps, callback = self._setup_learn(
            n_iter * per_iter + n_evals * self._evaluation_cost(),
            callback,
            reset_num_timesteps,
            tb_log_name,
            progress_bar,
        )
        if reset_num_timesteps:
            self._iterations = 0
            self.training_history = []
        callback.on_training_start(locals(), globals())
        start = time.perf_counter()
        for it in range(n_iter):
            callback.on_rollout_start()
            tic = time.perf_counter()
            before = self._counts.total
            stats = self.train()
            self._iterations += 1
            keep_going = advance_timesteps(self, callback, self._counts.total - before)
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            stats["iteration_s"] = time.perf_counter() - tic
            last = it == n_iter - 1 or not keep_going
            if self._iterations % self.eval_interval == 0 or last:
                before = self._counts.total
                ev = self.evaluate(_counted=True)
                keep_going = advance_timesteps(self, callback, self._counts.total - before) and (
                    keep_going
                )
                stats.update({f"eval_{k}": v for k, v in ev.items()})
            if log_interval is not None and (self._iterations % log_interval == 0 or last):
                self._log(stats, start)
            self.training_history.append({"iteration": self._iterations, **stats})
            callback.on_rollout_end()
            if not keep_going:
                break
        callback.on_training_end()
        return self

    def _log(self, stats: dict[str, float], start: float) -> None:
        for key in ("loss_pmp", "cost", "loss", "hu_abs_max", "grad_norm"):
            self.logger.record(f"train/{key}", stats[key])
        self.logger.record(
            "train/learning_rate", self.lr_schedule(self._current_progress_remaining)
        )
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if "eval_cost" in stats:
            self.logger.record("eval/cost", stats["eval_cost"])
            self.logger.record("eval/loss_pmp", stats["eval_loss_pmp"])
            if self.problem.integrator != "euler":
                self.logger.record("eval/cost_euler_model", stats["eval_cost_euler_model"])
        for key, value in self._counts.as_dict().items():
            self.logger.record(f"access/{key}", value)
        elapsed = max(time.perf_counter() - start, 1e-9)
        self.logger.record("time/iterations", self._iterations, exclude="tensorboard")
        self.logger.record("time/iteration_s", stats["iteration_s"])
        steps = self.num_timesteps - self._num_timesteps_at_start
        self.logger.record("time/fps", int(steps / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)

    # ------------------------------------------------------------------ acting
    @single_threaded
    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: np.ndarray | tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Control ``u_k`` of the plan ``F_θ(q0)`` for each observation.

        :param observation: ``[n_envs, n]`` (or ``[n]``), or ``[n_envs, n+1]`` with ``t/T`` last
            (``observe_time``).
        :param state: the returned state of the previous call, ``[n_envs, 1 + n]`` = ``(k, q0)``;
            None starts a plan at ``k = 0`` from the observed state.
        :param episode_start: ``[n_envs]`` bools; True restarts that env's plan at ``k = 0``.
        :param deterministic: ignored (the plan is deterministic).
        :return: ``(actions [n_envs, m] or [m], state [n_envs, 1 + n])`` with ``k`` advanced.
        """
        if isinstance(observation, dict):
            raise TypeError("DiscretePMP takes Box observations (q or (q, t/T)); received a dict.")
        n, grid = self.problem.state_dim, self._grid
        n_steps = len(grid) - 1
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        obs = obs.reshape(1, -1) if single else obs
        if obs.ndim != 2 or obs.shape[1] not in (n, n + 1):
            raise ValueError(
                f"observation must have shape [n_envs, {n}] (q) or [n_envs, {n + 1}] (q, t/T); "
                f"received {np.shape(observation)}."
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation must be finite; received NaN/inf.")
        b = obs.shape[0]
        q = obs[:, :n]
        if isinstance(state, tuple):
            state = state[0] if len(state) == 1 else None
        starts = (
            np.zeros(b, dtype=bool)
            if episode_start is None
            else np.asarray(episode_start, dtype=bool).reshape(-1)
        )
        if starts.shape != (b,):
            raise ValueError(f"episode_start must have shape [{b}]; received {starts.shape}.")
        if state is None:
            carried = np.zeros((b, 1 + n))
            starts = np.ones(b, dtype=bool)
        else:
            carried = np.array(state, dtype=np.float64)
            if carried.shape != (b, 1 + n):
                raise ValueError(
                    f"state must be the [n_envs={b}, {1 + n}] array (k, q0) returned by the "
                    f"previous predict; received shape {carried.shape}."
                )
        k = carried[:, 0].round().astype(np.int64)
        k[starts] = 0
        q0 = carried[:, 1:].copy()
        q0[starts] = q[starts]
        if obs.shape[1] == n + 1:
            t = obs[:, n] * self.problem.horizon
            k_time = np.abs(t[:, None] - grid[None, :]).argmin(1)
            off = np.abs(grid[k_time] - t)
            if np.any(off > 1e-4 * max(1.0, self.problem.horizon)):
                raise ValueError(
                    f"observed times t/T={obs[:, n].tolist()} are not on the time grid "
                    f"{grid.tolist()} (T={self.problem.horizon})."
                )
            late = (k_time > 0) & starts
            if np.any(late):
                raise ValueError(
                    f"observed times t={t[late].tolist()} > 0 without a recurrent state: the plan "
                    "F(q0) needs q0 from the start of the episode. Pass the state returned by "
                    "the previous predict call (as evaluate_policy does), starting at t = 0."
                )
            k = k_time
        elif state is None and episode_start is None:
            self._stateless_calls += 1
            if self._stateless_calls == 2 and not self._warned_stateless:
                self._warned_stateless = True
                warnings.warn(
                    "DiscretePMP.predict was called repeatedly without `state`: every call is "
                    "treated as the first step (k = 0) of a new plan. Pass the returned state "
                    "back (actions, state = model.predict(obs, state=state, episode_start=...)) "
                    "or observe time (observe_time=True).",
                    stacklevel=2,
                )
        if np.any(k >= n_steps) or np.any(k < 0):
            raise ValueError(
                f"control index k={k.tolist()} is outside 0..{n_steps - 1}: the episode has "
                f"{n_steps} control intervals. Reset (episode_start=True) for a new episode."
            )
        self.policy.set_training_mode(False)
        plan = self.plan(q0).numpy()  # [b, N, m]
        actions = plan[np.arange(b), k].astype(np.float32)
        new_state = np.concatenate([(k + 1)[:, None].astype(np.float64), q0], 1)
        return (actions[0] if single else actions), new_state


# ---------------------------------------------------------------------------- helpers
def _is_policy_spec(x: Any) -> bool:
    if isinstance(x, str):
        return x in DiscretePMP.policy_aliases
    return isinstance(x, type) and issubclass(x, BasePolicy)


def _build_env(env: Any, env_kwargs: dict[str, Any]) -> Any:
    if isinstance(env, str):
        return make_env(env, **env_kwargs)
    if env_kwargs and env is not None:
        raise ValueError(
            f"env_kwargs={env_kwargs} only apply to an env id; received a {type(env).__name__}."
        )
    if isinstance(env, ControlProblem) or (
        isinstance(env, type) and issubclass(env, ControlProblem)
    ):
        return ControlEnv(env)
    return env


def _problem_of_env(env: Any) -> tuple[ControlProblem, bool]:
    """The control problem and ``observe_time`` flag behind a (vectorised) env."""
    problem = problem_of_env(env, "DiscretePMP")
    obs_shape = env.observation_space.shape
    n = problem.state_dim
    if obs_shape not in ((n,), (n + 1,)):
        raise ValueError(
            f"observation space shape {obs_shape} is neither (n,)=({n},) nor (n+1,) with time."
        )
    return problem, obs_shape == (n + 1,)


def _check_same_grid(saved_grid: Sequence[float], new: ControlProblem) -> None:
    a, b = np.asarray(saved_grid, dtype=np.float64), _time_grid(new)
    if a.shape != b.shape or not np.allclose(a, b, rtol=0, atol=1e-12):
        raise ValueError(
            f"this DiscretePMP plans on the time grid {a.tolist()}; received a problem with grid "
            f"{b.tolist()}. A plan F(q0) has one control per interval of its own grid: train a new "
            "model for another grid."
        )
