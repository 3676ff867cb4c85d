"""The control-problem interface and its Gymnasium environment.

A :class:`ControlProblem` is a finite-horizon optimal control problem

    minimise  J = ∫_0^T l(q(t), u(t)) dt + g(q(T))   subject to  dq/dt = f(q, u),  u ∈ box,

with a batched, differentiable torch interface (shapes ``q: [B, n]``, ``u: [B, m]``,
``p: [B, n]``; scalar quantities are returned as ``[B]``). :class:`ControlEnv` wraps any
problem as a :class:`gymnasium.Env` whose ``unwrapped.problem`` exposes that interface.

A new problem only has to implement :meth:`ControlProblem.dynamics`,
:meth:`ControlProblem.running_cost`, :meth:`ControlProblem.terminal_cost` and
:meth:`ControlProblem.sample_initial_states`; every other member has a working default.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from .substeps import measured_substeps

__all__ = ["ControlProblem", "ControlEnv", "resolve_problem"]

SPLITS = ("train", "test")


class ControlProblem:
    """Base class of a finite-horizon, box-constrained optimal control problem.

    Subclasses set the class attributes ``state_dim``, ``control_dim``, ``control_low``,
    ``control_high`` (and optionally ``control_weights``, ``angle_dims``,
    ``default_horizon``, ``default_dt``, ``default_substeps``) and implement :meth:`dynamics`,
    :meth:`running_cost`, :meth:`terminal_cost` and :meth:`sample_initial_states`.

    :param horizon: final time ``T`` (time units of the problem). Default ``default_horizon``.
    :param dt: control interval: a control is held constant over ``[k·dt, (k+1)·dt)``.
        ``T/dt`` must be an integer. Default ``default_dt``.
    :param substeps: RK4 substeps per control interval. Default: ``default_substeps`` at
        ``dt = default_dt`` (measured to agree with a 100-substep reference to 1e-6 relative
        on the test split); for another ``dt`` the same measurement,
        :func:`pmp_agents.envs.measure_substeps`, is run on this problem's own
        :meth:`config` (cached per class and config).
    """

    #: state dimension ``n``
    state_dim: ClassVar[int]
    #: control dimension ``m``
    control_dim: ClassVar[int]
    #: lower bounds of the control box, length ``m``
    control_low: ClassVar[Sequence[float]]
    #: upper bounds of the control box, length ``m``
    control_high: ClassVar[Sequence[float]]
    #: diagonal ``R`` when ``f`` is control-affine and ``l = l0(q) + Σ R_i u_i²``, else None
    control_weights: ClassVar[Sequence[float] | None] = None
    #: indices of the state coordinates that are angles, ``f(q + 2π eᵢ, u) = f(q, u)`` for
    #: each: NeuralPMP's control-affine model sees them as ``(sin qᵢ, cos qᵢ)`` (a swing that
    #: winds a joint once more meets a model already trained there); ``()``: none
    angle_dims: ClassVar[tuple[int, ...]] = ()
    default_horizon: ClassVar[float] = 1.0
    default_dt: ClassVar[float] = 0.05
    default_substeps: ClassVar[int] = 4
    #: ``"rk4"`` (continuous time) or ``"euler"`` (a discrete-time problem on ``time_grid``)
    integrator: ClassVar[str] = "rk4"
    #: name of the Gymnasium classic-control env used for rendering, or None
    render_env_id: ClassVar[str | None] = None

    def __init__(
        self,
        horizon: float | None = None,
        dt: float | None = None,
        substeps: int | None = None,
    ) -> None:
        self.horizon = float(self.default_horizon if horizon is None else horizon)
        self.dt = float(self.default_dt if dt is None else dt)
        if not (math.isfinite(self.horizon) and self.horizon > 0):
            raise ValueError(f"horizon must be a positive finite time; received {horizon!r}.")
        if not (math.isfinite(self.dt) and 0 < self.dt <= self.horizon):
            raise ValueError(
                f"dt must be in (0, horizon={self.horizon}]; received {dt!r}. "
                "To fix, pass a control interval that divides the horizon."
            )
        steps = self.horizon / self.dt
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            raise ValueError(
                f"horizon/dt must be an integer number of control intervals; received "
                f"horizon={self.horizon}, dt={self.dt} (ratio {steps:.6g}). To fix, choose dt "
                f"= horizon/N, e.g. dt={self.horizon / max(1, round(steps)):.6g}."
            )
        if substeps is None:
            if self.integrator != "rk4" or abs(self.dt - self.default_dt) < 1e-12:
                substeps = self.default_substeps
            else:
                key = self.config_for_substeps()
                substeps = measured_substeps(type(self), key)
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer; received {substeps!r}.")
        self.substeps = int(substeps)
        low = np.asarray(self.control_low, dtype=np.float64).reshape(-1)
        high = np.asarray(self.control_high, dtype=np.float64).reshape(-1)
        if low.shape != (self.control_dim,) or high.shape != (self.control_dim,):
            raise ValueError(
                f"control_low/control_high must have length control_dim={self.control_dim}; "
                f"received shapes {low.shape} and {high.shape}."
            )
        self._low_np, self._high_np = low, high

    # ------------------------------------------------------------------ sizes and grid
    @property
    def num_steps(self) -> int:
        """Number of control intervals ``N``."""
        return len(self.time_grid) - 1

    @property
    def time_grid(self) -> np.ndarray:
        """Control times ``t_0 = 0 < t_1 < ... < t_N = T``, shape ``[N+1]`` (float64)."""
        n = round(self.horizon / self.dt)
        return np.arange(n + 1, dtype=np.float64) * self.dt

    @property
    def step_durations(self) -> np.ndarray:
        """``Δ_{k+1} = t_{k+1} − t_k`` for k = 0..N−1, shape ``[N]``."""
        return np.diff(self.time_grid)

    def config_for_substeps(self) -> tuple[tuple[str, Any], ...]:
        """Constructor kwargs except ``substeps``, as sorted ``(name, value)`` pairs: the
        problem whose substeps :func:`~pmp_agents.envs.measure_substeps` measures when ``dt``
        is not the default. Uses :meth:`config` (a subclass with extra parameters should set
        them before calling ``super().__init__`` and add them to ``config``), or horizon and
        dt when ``config`` cannot run yet."""
        had = "substeps" in self.__dict__
        if not had:
            self.substeps = 1  # placeholder: config() may read it
        try:
            cfg = {k: v for k, v in self.config().items() if k != "substeps"}
        except AttributeError:
            cfg = {"horizon": self.horizon, "dt": self.dt}
        finally:
            if not had:
                del self.substeps
        return tuple(sorted(cfg.items()))

    def config(self) -> dict[str, Any]:
        """Constructor kwargs that rebuild this problem (used by save/load)."""
        return {"horizon": self.horizon, "dt": self.dt, "substeps": self.substeps}

    @property
    def spec_id(self) -> str:
        """``module:Class`` of this problem, accepted by :func:`resolve_problem`."""
        cls = type(self)
        return f"{cls.__module__}:{cls.__qualname__}"

    def __repr__(self) -> str:
        kw = ", ".join(f"{k}={v!r}" for k, v in self.config().items())
        return f"{type(self).__name__}({kw})"

    # ------------------------------------------------------------------ control box
    def control_bounds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Control box as tensors ``[m]`` with ``like``'s dtype and device (cached)."""
        key = (like.dtype, like.device)
        cache = self.__dict__.setdefault("_bounds_cache", {})
        if key not in cache:
            low = torch.as_tensor(self._low_np, dtype=like.dtype, device=like.device)
            high = torch.as_tensor(self._high_np, dtype=like.dtype, device=like.device)
            cache[key] = (low, high)
        return cache[key]

    def clip_control(self, u: torch.Tensor) -> torch.Tensor:
        """Project ``u [B, m]`` onto the control box (derivative 1 on the closed box, 0 off
        it, as ``torch.clamp`` defines it)."""
        low, high = self.control_bounds(u)
        return torch.clamp(u, low, high)

    # ------------------------------------------------------------------ to implement
    def dynamics(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``f(q, u) = dq/dt``: ``q [B, n]``, ``u [B, m]`` → ``[B, n]``."""
        raise NotImplementedError

    def running_cost(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``l(q, u)``: ``q [B, n]``, ``u [B, m]`` → ``[B]`` (cost per unit time)."""
        raise NotImplementedError

    def terminal_cost(self, q: torch.Tensor) -> torch.Tensor:
        """``g(q)``: ``q [B, n]`` → ``[B]``."""
        raise NotImplementedError

    def sample_initial_states(
        self, n: int, split: str = "train", rng: np.random.Generator | None = None
    ) -> torch.Tensor:
        """Draw ``n`` initial states from ``split`` (``"train"`` or ``"test"``) with ``rng``.

        :return: float64 tensor ``[n, state_dim]``.
        """
        raise NotImplementedError

    # ------------------------------------------------------------------ defaults
    def eval_cost(self, q: torch.Tensor) -> torch.Tensor:
        """The paper's evaluation cost of a state, ``q [B, n]`` → ``[B]`` (default ``g``)."""
        return self.terminal_cost(q)

    def terminal_cost_grad(self, q: torch.Tensor) -> torch.Tensor:
        """``∇g(q)``, ``q [B, n]`` → ``[B, n]`` (autograd; differentiable if ``q`` is)."""
        with torch.enable_grad():
            create = q.requires_grad
            x = q if create else q.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.terminal_cost(x).sum(), x, create_graph=create)
        return grad

    def dynamics_jacobian_u(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``f_u = ∂f/∂u`` at ``(q, u)``: ``[B, n, m]`` (autograd over the batch)."""
        with torch.enable_grad():
            create = q.requires_grad or u.requires_grad
            uu = u if u.requires_grad else u.detach().requires_grad_(True)
            f = self.dynamics(q, uu)
            rows = []
            for i in range(self.state_dim):
                (gi,) = torch.autograd.grad(
                    f[:, i].sum(), uu, create_graph=create, retain_graph=True, allow_unused=True
                )
                rows.append(torch.zeros_like(uu) if gi is None else gi)
        return torch.stack(rows, dim=1)

    def hamiltonian(self, q: torch.Tensor, p: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``H(q, p, u) = p·f(q, u) + l(q, u)`` → ``[B]``."""
        return (p * self.dynamics(q, u)).sum(-1) + self.running_cost(q, u)

    def optimal_control(self, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``u*(q, p) = argmin_{u ∈ box} H(q, p, u)`` → ``[B, m]``.

        Exact when ``control_weights`` is set (control-affine ``f``, quadratic control cost
        ``Σ R_i u_i²``): ``u* = clip(−½ R⁻¹ f_uᵀ p)`` with ``f_u`` taken at the centre of the
        box (an interior ``u``, where a clip inside ``f`` has slope 1); a zero weight ``R_i``
        gives the bang-bang minimiser of the linear term (``u_i = low`` if ``(f_uᵀp)_i > 0``,
        ``high`` if ``< 0``, the box point nearest 0 if ``= 0``). The result is
        differentiable in ``q`` and ``p`` (zero slope where the box is active). Otherwise a
        numeric box-constrained minimiser (grid search, then projected sign-gradient steps),
        returned detached (the envelope theorem keeps ``h``'s first derivatives exact).
        """
        if self.control_weights is None:
            return self._numeric_optimal_control(q.detach(), p.detach())
        low, high = self.control_bounds(q)
        centre = (0.5 * (low + high)).expand(q.shape[0], self.control_dim)
        b = self._control_coefficient(q, p, centre)  # [B, m]: f_uᵀ p, the slope of p·f in u
        r = torch.as_tensor(self.control_weights, dtype=q.dtype, device=q.device)
        safe_r = torch.where(r > 0, r, torch.ones_like(r))
        interior = -0.5 * b / safe_r
        bang = torch.where(b > 0, low, torch.where(b < 0, high, torch.zeros_like(b)))
        return torch.clamp(torch.where(r > 0, interior, bang), low, high)

    def _control_coefficient(self, q: torch.Tensor, p: torch.Tensor, u: torch.Tensor):
        """``f_u(q, u)ᵀ p`` → ``[B, m]``: an analytic :meth:`dynamics_jacobian_u` if the
        problem overrides it, else one vector-Jacobian product (one backward pass)."""
        if type(self).dynamics_jacobian_u is not ControlProblem.dynamics_jacobian_u:
            return torch.einsum("bnm,bn->bm", self.dynamics_jacobian_u(q, u), p)
        with torch.enable_grad():
            create = q.requires_grad or p.requires_grad
            uu = u.detach().requires_grad_(True)
            (b,) = torch.autograd.grad(
                (p * self.dynamics(q, uu)).sum(), uu, create_graph=create, allow_unused=True
            )
        return torch.zeros_like(uu) if b is None else b

    def _numeric_optimal_control(self, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        low, high = self.control_bounds(q)
        b, m = q.shape[0], self.control_dim
        k = 21 if m == 1 else (9 if m == 2 else 0)
        if k:
            axes = [torch.linspace(0, 1, k, dtype=q.dtype, device=q.device)] * m
            grid = torch.cartesian_prod(*axes).reshape(-1, m)
        else:
            gen = torch.Generator(device="cpu").manual_seed(0)
            grid = torch.rand(128, m, generator=gen, dtype=q.dtype).to(q.device)
        cand = low + grid * (high - low)  # [K, m]
        nk = cand.shape[0]
        qq = q.repeat_interleave(nk, 0)
        pp = p.repeat_interleave(nk, 0)
        hv = self.hamiltonian(qq, pp, cand.repeat(b, 1)).reshape(b, nk)
        u = cand[hv.argmin(1)].clone()
        step = (high - low) / (k if k else 8)
        for _ in range(40):
            with torch.enable_grad():
                uu = u.detach().requires_grad_(True)
                hval = self.hamiltonian(q, p, uu)
                (grad,) = torch.autograd.grad(hval.sum(), uu)
            trial = torch.maximum(torch.minimum(u - step * torch.sign(grad), high), low)
            better = self.hamiltonian(q, p, trial) < hval.detach()
            u = torch.where(better[:, None], trial, u)
            step = step * 0.8
        return u.detach()

    def reduced_hamiltonian(self, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``h(q, p) = H(q, p, u*(q, p))`` → ``[B]``."""
        return self.hamiltonian(q, p, self.optimal_control(q, p))

    # ------------------------------------------------------------------ integration
    def integrate_interval(
        self, q: torch.Tensor, u: torch.Tensor, duration: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Hold ``u [B, m]`` over ``duration``; return ``(q_next [B, n], ∫ l dt [B])``.

        RK4 with ``substeps`` equal substeps on the state augmented with the running-cost
        integral (``integrator="rk4"``), or one Euler step (``integrator="euler"``).
        Differentiable in ``q`` and ``u``.
        """
        if self.integrator == "euler":
            return q + duration * self.dynamics(q, u), duration * self.running_cost(q, u)
        h = duration / self.substeps
        sixth = h / 6.0
        cost = torch.zeros(q.shape[0], dtype=q.dtype, device=q.device)
        for _ in range(self.substeps):
            q_next, points = self._rk4_substep(q, u, h)
            c1, c2, c3, c4 = (self.running_cost(x, u) for x in points)
            cost = cost + sixth * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
            q = q_next
        return q, cost

    def _rk4_substep(
        self, q: torch.Tensor, u: torch.Tensor, h: float
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """One RK4 substep of length ``h`` holding ``u``: ``(q_next, (q₁, q₂, q₃, q₄))``, the
        four stage points where ``f`` was evaluated (the running cost's quadrature nodes)."""
        half = 0.5 * h
        k1 = self.dynamics(q, u)
        q2 = q + half * k1
        k2 = self.dynamics(q2, u)
        q3 = q + half * k2
        k3 = self.dynamics(q3, u)
        q4 = q + h * k3
        k4 = self.dynamics(q4, u)
        return q + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), (q, q2, q3, q4)

    def _step_single(self, q: np.ndarray, u: np.ndarray, duration: float):
        """One env step for a single state (float64 numpy in and out).

        Problems with a scalar (float) form of their formulas override this for speed; the
        default runs :meth:`integrate_interval` on a batch of one.
        """
        qt = torch.as_tensor(q, dtype=torch.float64)[None]
        ut = torch.as_tensor(u, dtype=torch.float64)[None]
        with torch.no_grad():
            qn, c = self.integrate_interval(qt, ut, duration)
            ev = self.eval_cost(qn)
        return qn[0].numpy(), float(c[0]), float(ev[0])

    def _terminal_single(self, q: np.ndarray) -> float:
        with torch.no_grad():
            return float(self.terminal_cost(torch.as_tensor(q, dtype=torch.float64)[None])[0])

    def _eval_single(self, q: np.ndarray) -> float:
        with torch.no_grad():
            return float(self.eval_cost(torch.as_tensor(q, dtype=torch.float64)[None])[0])

    # ------------------------------------------------------------------ rendering
    def render_state(self, gym_env: gym.Env, q: np.ndarray, u: np.ndarray | None) -> None:
        """Copy ``q`` (and the last control) into a Gymnasium classic-control env."""
        gym_env.unwrapped.state = np.array(q, dtype=np.float64)


def resolve_problem(problem: Any, **kwargs: Any) -> ControlProblem:
    """Build a :class:`ControlProblem` from an instance, a subclass or a ``"module:Class"``."""
    if isinstance(problem, ControlProblem):
        if kwargs:
            raise TypeError(
                f"received a problem instance {problem!r} together with kwargs {sorted(kwargs)}; "
                "pass either an instance or a class plus kwargs."
            )
        return problem
    if isinstance(problem, str):
        module, _, name = problem.partition(":")
        if not name:
            raise ValueError(f"expected 'module:Class' for a problem; received {problem!r}.")
        problem = getattr(importlib.import_module(module), name)
    if isinstance(problem, type) and issubclass(problem, ControlProblem):
        try:
            return problem(**kwargs)
        except TypeError as err:
            raise TypeError(f"could not build {problem.__name__}(**{kwargs}): {err}") from err
    raise TypeError(
        f"expected a ControlProblem instance, subclass or 'module:Class' string; received "
        f"{type(problem).__name__}: {problem!r}."
    )


class ControlEnv(gym.Env):
    """Gymnasium environment of a :class:`ControlProblem` (continuous time, fixed horizon).

    ## Description
    The control ``u`` chosen at ``t_k`` is held constant over ``[t_k, t_{k+1})``; the state
    and the running-cost integral are integrated together with RK4 (``substeps`` per
    interval, float64; one explicit Euler step for discrete-time problems such as
    ``LQR-uneven``). The differentiable problem is ``env.unwrapped.problem``; the env's
    float fast path evaluates the same formulas as its batched torch interface, and
    :func:`pmp_agents.envs.rollout` reproduces every episode to round-off.

    ## Action Space
    ``Box(control_low, control_high, (m,), float32)``; actions outside the box are clipped
    by the dynamics and costs themselves.

    ## Observation Space
    ``Box(-inf, inf, (n,), float32)``: the state ``q``. With ``observe_time=True`` a last
    entry ``t/T ∈ [0, 1]`` is appended (finite-horizon optimal policies are time-varying).

    ## Rewards
    ``-∫_{t_k}^{t_{k+1}} l(q, u) dt``, and at the last step also ``-g(q_T)``; so the sum of
    rewards of an episode is ``-J``.

    ## Starting State
    ``problem.sample_initial_states(1, split, np_random)`` with the env's ``split``
    (``"train"`` by default; ``gymnasium.make(id, split="test")`` makes an evaluation env);
    ``reset(options={"split": "test"})`` overrides it for one episode and
    ``reset(options={"state": q0})`` starts at ``q0``.

    ## Episode End
    ``terminated=True`` after ``N = T/dt`` steps, never ``truncated``: the finite-horizon
    problem really ends at ``T`` and its terminal cost is already in the last reward. (With
    ``truncated`` SB3 bootstraps a value past the horizon; measured, PPO on Pendulum-cont then
    scored J = 9.8, worse than zero control at 5.1, and 1.67–2.4 with ``terminated``.)

    ## Info
    ``eval_cost`` (of the new state), ``running_cost`` (this step's integral),
    ``terminal_cost`` (``g(q_T)`` on the last step, else 0), ``t`` (time of the new state).

    ## Arguments
    ``problem`` (instance, class or ``"module:Class"``), ``observe_time`` (bool), ``split``
    (``"train"``/``"test"``: where ``reset`` draws initial states), ``render_mode``
    (``"rgb_array"``/``"human"``), and problem kwargs such as ``horizon``,
    ``dt``, ``substeps``: ``gymnasium.make("Pendulum-cont", horizon=2.0, dt=0.02)``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(
        self,
        problem: Any,
        observe_time: bool = False,
        render_mode: str | None = None,
        split: str = "train",
        **problem_kwargs: Any,
    ) -> None:
        super().__init__()
        self.problem = resolve_problem(problem, **problem_kwargs)
        if split not in SPLITS:
            raise ValueError(
                f"split must be one of {SPLITS}; received {split!r}. To fix, pass "
                "split='test' for an evaluation env or leave it out for the train split."
            )
        self.split = split
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None; "
                f"received {render_mode!r}."
            )
        self.render_mode = render_mode
        self.observe_time = bool(observe_time)
        pb = self.problem
        self.action_space = spaces.Box(
            low=pb._low_np.astype(np.float32), high=pb._high_np.astype(np.float32), dtype=np.float32
        )
        low = np.full(pb.state_dim, -np.inf, dtype=np.float32)
        high = np.full(pb.state_dim, np.inf, dtype=np.float32)
        if self.observe_time:
            low, high = np.append(low, np.float32(0.0)), np.append(high, np.float32(1.0))
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)
        self._grid = pb.time_grid
        self._durations = np.diff(self._grid)
        self._grid_list: list[float] = self._grid.tolist()
        self._duration_list: list[float] = self._durations.tolist()
        self._n_steps = len(self._duration_list)
        self._state: np.ndarray | None = None
        self._k = 0
        self._last_u: np.ndarray | None = None
        self._renderer: gym.Env | None = None
        self._window: Any = None
        self._clock: Any = None
        fps = round(1.0 / float(self._durations.mean())) if pb.integrator == "rk4" else 4
        self.metadata = {**self.metadata, "render_fps": max(1, min(60, fps))}

    # ------------------------------------------------------------------ helpers
    @property
    def state(self) -> np.ndarray | None:
        """Current state ``q`` (float64 copy) or None before :meth:`reset`."""
        return None if self._state is None else self._state.copy()

    @property
    def step_index(self) -> int:
        """Index ``k`` of the current control interval."""
        return self._k

    def _obs(self) -> np.ndarray:
        assert self._state is not None
        if self.observe_time:
            frac = self._grid[self._k] / self.problem.horizon
            return np.append(self._state, frac).astype(np.float32)
        return self._state.astype(np.float32)

    def _validate_action(self, action: Any) -> np.ndarray:
        m = self.problem.control_dim
        try:
            arr = np.asarray(action)
        except Exception as err:  # pragma: no cover - exotic objects
            raise TypeError(
                f"action must be array-like of {m} floats; received {action!r}."
            ) from err
        if arr.dtype.kind not in "fiub":
            raise TypeError(
                f"action must be a real numeric array of shape ({m},); received dtype "
                f"{arr.dtype} ({action!r}). To fix, pass e.g. np.zeros({m}, dtype=np.float32)."
            )
        if arr.shape != (m,) and not (m == 1 and arr.shape in ((), (1, 1))):
            raise ValueError(
                f"action must have shape ({m},) for {type(self.problem).__name__}; received "
                f"shape {arr.shape}. To fix, reshape it to ({m},)."
            )
        arr = arr.astype(np.float64).reshape(m)
        if not np.isfinite(arr).all():
            raise ValueError(f"action must be finite; received {arr.tolist()}.")
        return arr

    def _info(self, running: float, terminal: float, ev: float) -> dict[str, float]:
        return {
            "eval_cost": ev,
            "running_cost": running,
            "terminal_cost": terminal,
            "t": self._grid_list[self._k],
        }

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"state", "split"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; expected 'state' (an initial state "
                "of shape (n,)) and/or 'split' ('train' or 'test')."
            )
        n = self.problem.state_dim
        split = options.get("split", self.split)
        if split not in SPLITS:
            raise ValueError(
                f"options['split'] must be one of {SPLITS}; received {split!r}. To fix, pass "
                "reset(options={'split': 'test'}) or leave it out for the train split."
            )
        if options.get("state") is not None:
            state = options["state"]
            if isinstance(state, torch.Tensor):
                state = state.detach().cpu().numpy()
            q0 = np.asarray(state)
            if q0.dtype.kind not in "fiu":
                raise TypeError(
                    f"options['state'] must be real numbers of shape ({n},); received dtype "
                    f"{q0.dtype}. To fix, pass e.g. np.zeros({n})."
                )
            q0 = q0.astype(np.float64)
            if q0.size != n or (q0.ndim > 1 and max(q0.shape) != n):
                raise ValueError(
                    f"options['state'] must have shape ({n},); received shape {q0.shape}."
                )
            q0 = q0.reshape(n)
            if not np.all(np.isfinite(q0)):
                raise ValueError(f"options['state'] must be finite; received {q0.tolist()}.")
        else:
            sample = self.problem.sample_initial_states(1, split, self.np_random)
            q0 = np.asarray(torch.as_tensor(sample).detach().cpu(), dtype=np.float64)
            if q0.shape != (1, n) or not np.all(np.isfinite(q0)):
                raise ValueError(
                    f"{type(self.problem).__name__}.sample_initial_states(1, {split!r}, rng) "
                    f"must return finite values of shape [1, {n}]; received {q0.tolist()} of "
                    f"shape {q0.shape}."
                )
            q0 = q0.reshape(n)
        self._state = q0
        self._k = 0
        self._last_u = None
        if self.render_mode == "human":
            self.render()
        return self._obs(), self._info(0.0, 0.0, self.problem._eval_single(q0))

    def step(self, action: Any):
        if self._state is None:
            raise RuntimeError("step() was called before reset(); call env.reset(seed=...) first.")
        if self._k >= len(self._durations):
            raise RuntimeError(
                f"step() was called after the episode ended at t = T = {self.problem.horizon} "
                f"({len(self._durations)} steps, terminated=True); call env.reset() to start a "
                "new episode."
            )
        u = self._validate_action(action)
        try:
            q, running, ev = self.problem._step_single(self._state, u, self._duration_list[self._k])
        except (OverflowError, ZeroDivisionError, ValueError) as err:
            if isinstance(err, ValueError) and "math domain" not in str(err):
                raise
            q, running, ev = np.full_like(self._state, np.nan), math.nan, math.nan
        if not (np.isfinite(q).all() and math.isfinite(running)):
            raise FloatingPointError(
                f"the dynamics produced a non-finite state {q.tolist()} (running cost "
                f"{running}) from state {self._state.tolist()} with action {u.tolist()} at t = "
                f"{self._grid[self._k]}. The state has diverged: reset() the env, and check the "
                "problem's dynamics for overflow at such states."
            )
        self._state, self._last_u = q, u
        self._k += 1
        terminated = self._k == self._n_steps
        terminal = self.problem._terminal_single(q) if terminated else 0.0
        reward = -(running + terminal)
        if self.render_mode == "human":
            self.render()
        return self._obs(), float(reward), terminated, False, self._info(running, terminal, ev)

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human' "
                "to gymnasium.make."
            )
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render().")
        if self.problem.render_env_id is None:
            frame = _draw_position_frame(self._state, self._grid[self._k] / self.problem.horizon)
            if self.render_mode == "rgb_array":
                return frame
            self._show_frame(frame)
            return None
        if self._renderer is None:
            self._renderer = gym.make(self.problem.render_env_id, render_mode=self.render_mode)
            self._renderer.reset(seed=0)
        self.problem.render_state(self._renderer, self._state, self._last_u)
        return self._renderer.render()

    def _show_frame(self, frame: np.ndarray) -> None:
        """Human mode for problems without a Gymnasium renderer: a pygame window."""
        try:
            import pygame
        except ImportError as err:  # pragma: no cover - depends on the install
            raise gym.error.DependencyNotInstalled(
                'pygame is not installed; run `pip install "pmp-agents[render]"`.'
            ) from err
        if self._window is None:
            pygame.display.init()
            self._window = pygame.display.set_mode((frame.shape[1], frame.shape[0]))
            self._clock = pygame.time.Clock()
        self._window.blit(pygame.surfarray.make_surface(frame.swapaxes(0, 1)), (0, 0))
        pygame.event.pump()
        pygame.display.flip()
        self._clock.tick(self.metadata["render_fps"])

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._window is not None:
            import pygame

            pygame.display.quit()
            pygame.quit()
            self._window = None


def _draw_position_frame(q: np.ndarray, frac: float, size: int = 200) -> np.ndarray:
    """A minimal RGB drawing for problems without a Gymnasium renderer.

    A red dot at ``q[0]`` on a horizontal axis (``±4`` across the frame, a tick at 0) and a
    blue progress bar of ``t/T`` at the bottom; ``[size, size, 3]`` uint8.
    """
    img = np.full((size, size, 3), 255, dtype=np.uint8)
    mid = size // 2
    img[mid, :, :] = 0
    img[mid - 6 : mid + 7, mid] = 0
    x0 = float(q[0]) if np.isfinite(q[0]) else 0.0
    x = int(np.clip(mid + x0 * size / 8.0, 4, size - 5))
    img[mid - 4 : mid + 5, x - 4 : x + 5] = (200, 30, 30)
    img[size - 6 :, : int(np.clip(frac, 0.0, 1.0) * (size - 1)) + 1] = (30, 30, 200)
    return img
