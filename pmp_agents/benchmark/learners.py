"""The default rows' runners: baselines, oracle, PPO/SAC and the Hamiltonian models.

Every learner is trained with a :class:`~pmp_agents.benchmark.curves.CurveCallback` on the
run's shared grid of ``f``-evaluation budgets and evaluated on all test states at its tuned
budget (the row) and at the matched budget (``extra["matched_budget"]``). Importing this
module registers the runners in :data:`pmp_agents.benchmark.run.FAMILIES`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from pmp_agents.benchmark.config import MODELS
from pmp_agents.benchmark.curves import CurveCallback, rollout_J
from pmp_agents.benchmark.results import RowOutcome, jsonable
from pmp_agents.benchmark.run import FAMILIES, FamilyRunner, RunContext, failed
from pmp_agents.envs import ControlProblem, Rollout

__all__: list[str] = []


# ======================================================================= runners
def _run_zero(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
    from pmp_agents.baselines.policies import ZeroControlPolicy

    t0 = time.perf_counter()
    roll = rollout_J(ZeroControlPolicy(ctx.problem), ctx.problem, ctx.q0)
    return [RowOutcome.from_rollout("zero", roll, eval_time_s=time.perf_counter() - t0, f_evals=0)]


def _run_random(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
    from pmp_agents.baselines.policies import RandomControlPolicy

    t0 = time.perf_counter()
    roll = rollout_J(RandomControlPolicy(ctx.problem, seed=ctx.seed), ctx.problem, ctx.q0)
    return [
        RowOutcome.from_rollout("random", roll, eval_time_s=time.perf_counter() - t0, f_evals=0)
    ]


def _run_oracle(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
    from pmp_agents.baselines.oracle import solve_oracle

    cfg = ctx.config
    ctx.log("oracle: optimising the controls of all test states ...")
    t0 = time.perf_counter()
    result = solve_oracle(
        ctx.problem,
        ctx.q0,
        restarts=cfg.oracle_restarts,
        max_iters=cfg.oracle_max_iters,
        seed=ctx.seed,
    )
    # the optimisation is the oracle's "training"; it differentiates the model (no f count)
    return [
        RowOutcome.from_rollout(
            "oracle",
            result.rollout,
            train_time_s=time.perf_counter() - t0,
            extra={"report": jsonable(getattr(result, "report", {}))},
        )
    ]


def _sb3_runner(algo: str, observe_time: bool) -> FamilyRunner:
    def run(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
        from pmp_agents.baselines.zoo import train_sb3, yaml_timesteps

        key, fps, cfg = keys[0], ctx.f_per_step, ctx.config
        if ctx.budget is None:
            tuned = yaml_timesteps(algo, ctx.spec.env_id, observe_time, ctx.env_kwargs)
        else:
            tuned = max(1, ctx.budget // fps)
        steps = tuned
        if cfg.matched_budget:
            steps = max(tuned, math.ceil(cfg.matched_budget / fps))
        snapshots = {"matched": cfg.matched_budget} if cfg.matched_budget else {}
        if steps > tuned:  # trains on past its tuned budget: evaluate the row there
            snapshots["tuned"] = tuned * fps

        def evaluate(model: Any) -> Rollout:
            return rollout_J(model, ctx.problem, ctx.q0, observe_time)

        cb = ctx.curve_callback(fps, observe_time, snapshots, evaluate)
        overrides = _quick_sb3_overrides(algo, tuned) if cfg.quick else None
        path = ctx.model_path(key)
        ctx.log(f"{key}: training {algo.upper()} ({steps} env steps, {fps} f evals each) ...")
        t0 = time.perf_counter()
        kwargs: dict[str, Any] = dict(
            observe_time=observe_time,
            seed=ctx.seed,
            total_timesteps=steps,
            env_kwargs=ctx.env_kwargs,
            tensorboard_log=ctx.tb_train_dir(),
            tb_log_name=f"{key}__seed{ctx.seed}",
            save_path=path,
        )
        if overrides:
            kwargs["overrides"] = overrides
        model = train_sb3(algo, ctx.spec.env_id, callback=_with_progress(ctx, key, cb), **kwargs)
        cb.check()
        train_time = time.perf_counter() - t0 - cb.eval_time_s
        t1 = time.perf_counter()
        if "tuned" in cb.snapshots:
            snap = cb.snapshots["tuned"]
            roll, train_time, f_evals = snap["value"], snap["wall_time_s"], snap["f_evals"]
        else:
            roll, f_evals = evaluate(model), int(model.num_timesteps) * fps
        extra = {
            "hyperparams": jsonable(getattr(model, "pmp_hyperparams", {})),
            "f_per_step": fps,
            "trained_env_steps": int(model.num_timesteps),
            "matched_budget": ctx.matched_summary(cb.snapshots.get("matched")),
        }
        if path is not None:
            extra["model_path"] = str(path)
        return [
            RowOutcome.from_rollout(
                key,
                roll,
                train_time_s=train_time,
                eval_time_s=time.perf_counter() - t1,
                f_evals=f_evals,
                env_steps=f_evals // fps,
                curve=cb.curve,
                extra=extra,
            )
        ]

    return run


def _quick_sb3_overrides(algo: str, steps: int) -> dict[str, Any]:
    """Make a tiny budget meaningful: SAC starts learning within it."""
    return {"learning_starts": max(1, steps // 2)} if algo == "sac" else {}


def _hamiltonian_modes(model: Any, requested: Sequence[str]) -> list[str]:
    """Resolve ``"default"``/``"all"`` against the model's own modes (order kept, no dups)."""
    available = list(getattr(type(model), "CONTROL_MODES", []) or [])
    default = getattr(model, "control_mode", None)
    out: list[str] = []
    for mode in requested:
        names = available if mode == "all" else [default if mode == "default" else mode]
        for name in names:
            if name is None:
                continue
            if available and name not in available:
                raise ValueError(
                    f"control mode {name!r} is not offered by {type(model).__name__}; "
                    f"available: {', '.join(available)}."
                )
            if name not in out:
                out.append(name)
    return out


def _learned_flow_eval(model: Any, problem: ControlProblem, q0: torch.Tensor) -> np.ndarray:
    """Eval cost of ``q̂_t`` along the model's own flow, ``[S, N+1]`` (the paper's metric)."""
    q_hat, _ = model.learned_flow(q0)
    q_hat = torch.as_tensor(q_hat).detach()
    s, k, n = q_hat.shape
    with torch.no_grad():
        ev = problem.eval_cost(q_hat.reshape(s * k, n).to(torch.float64)).reshape(s, k)
    return ev.cpu().double().numpy()


def _evaluate_hamiltonian(
    model: Any, key: str, ctx: RunContext, train_time: float, curve: dict | None, extra: dict
) -> list[RowOutcome]:
    """One row per requested control mode, each with the (shared) learned-flow metric; the
    curve goes with the default mode's row."""
    t0 = time.perf_counter()
    flow = _learned_flow_eval(model, ctx.problem, ctx.q0)
    flow_time = time.perf_counter() - t0
    access = getattr(model, "access_counts", None)
    rows = []
    original = model.control_mode
    try:
        for mode in _hamiltonian_modes(model, ctx.config.control_modes):
            model.control_mode = mode
            t1 = time.perf_counter()
            try:
                roll = rollout_J(model, ctx.problem, ctx.q0)
            except Exception as err:
                if ctx.config.strict:
                    raise
                rows.append(failed(key, err, control_mode=mode))
                continue
            rows.append(
                RowOutcome.from_rollout(
                    key,
                    roll,
                    control_mode=mode,
                    learned_flow_eval=flow,
                    train_time_s=train_time,
                    eval_time_s=time.perf_counter() - t1 + flow_time,
                    f_evals=int(model.num_timesteps),
                    access_counts=None if access is None else jsonable(dict(access)),
                    curve=curve if mode == original else None,
                    extra={**extra, "default_control_mode": original},
                )
            )
    finally:
        model.control_mode = original
    return rows


def _neuralpmp_cls():
    from pmp_agents.neural_pmp import NeuralPMP

    return NeuralPMP


#: ``--quick``: small NeuralPMP nets' schedules (a smoke run, not a result)
QUICK_NEURALPMP = dict(
    n_train_states=64, batch_size=8, local_samples=8, n_validation_states=4, eval_interval=5,
    search_interval=50, warmup_iterations=2, backward_iterations=5,
)  # fmt: skip


class RowProgress(BaseCallback):
    """One progress line per tenth of a learner's budget, with an ETA (a line, not a bar:
    it reads well from Ray's worker logs).

    :param log: ``log(message)``, e.g. :meth:`RunContext.log`.
    :param key: the row's name.
    """

    def __init__(self, log, key: str) -> None:
        super().__init__()
        self.log, self.key = log, key
        self._next, self._t0, self._total, self._start = 0.1, 0.0, 0, 0

    def _on_training_start(self) -> None:
        self._t0, self._start = time.perf_counter(), self.num_timesteps
        self._total = max(int(self.locals.get("total_timesteps", 0)) - self._start, 1)
        self._next = 0.1

    def _on_step(self) -> bool:
        done = (self.num_timesteps - self._start) / self._total
        if done >= self._next:
            elapsed = time.perf_counter() - self._t0
            eta = elapsed * (1 - done) / max(done, 1e-9)
            self.log(
                f"{self.key}: {min(done, 1):.0%} of {self._total:,} timesteps, "
                f"{elapsed:.0f} s elapsed, ETA {eta:.0f} s"
            )
            self._next = math.floor(done * 10 + 1) / 10
        return True


def _with_progress(ctx: RunContext, key: str, cb: CurveCallback):
    """The curve callback, plus :class:`RowProgress` when the run is verbose."""
    return CallbackList([cb, RowProgress(ctx.log, key)]) if ctx.config.verbose else cb


def _model_kwargs(ctx: RunContext, preset: str) -> dict[str, Any]:
    """``--neuralpmp-params`` apply to the ``ours`` preset (trained and random rows);
    ``--quick`` shrinks the schedules of both presets."""
    quick = dict(QUICK_NEURALPMP) if ctx.config.quick else {}
    if preset != "ours":
        return {k: v for k, v in quick.items() if k != "warmup_iterations"}
    return {**quick, **dict(ctx.config.neuralpmp_params or {})}


def _random_hamiltonian_runner(preset: str) -> FamilyRunner:
    def run(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
        cls = _neuralpmp_cls()
        model = cls(
            _make_env(ctx), preset=preset, seed=ctx.seed, verbose=0, **_model_kwargs(ctx, preset)
        )
        return _evaluate_hamiltonian(model, keys[0], ctx, 0.0, None, {"preset": preset})

    return run


def _make_env(ctx: RunContext, observe_time: bool = False):
    from pmp_agents.envs import make

    return make(ctx.spec.env_id, observe_time=observe_time, **ctx.env_kwargs)


def _neuralpmp_runner(preset: str, phase1_key: str, full_key: str) -> FamilyRunner:
    """Train once: phase 1 (evaluated as ``phase1_key``), then phase 2 (``full_key``).

    Budgets: with ``budget=None`` phase 1 runs the preset's iteration counts; otherwise it
    spends ``budget`` counted ``f`` evaluations. Phase 2 trains on the model's own flows,
    evaluates no ``f`` and runs its ``backward_iterations``. Each row's ``f_evals`` is
    ``model.num_timesteps`` when it is evaluated (the model's counted total). One curve
    callback runs through both phases.
    """

    def run(ctx: RunContext, keys: list[str]) -> list[RowOutcome]:
        cls = _neuralpmp_cls()
        model = cls(
            _make_env(ctx),
            preset=preset,
            seed=ctx.seed,
            tensorboard_log=ctx.tb_train_dir(),
            verbose=0,
            **_model_kwargs(ctx, preset),
        )
        matched = ctx.config.matched_budget
        cb = ctx.curve_callback(
            1,
            False,
            {"matched": matched} if matched else None,
            lambda m: rollout_J(m, ctx.problem, ctx.q0),
        )
        rows: list[RowOutcome] = []
        budget = ctx.budget
        ctx.log(f"NeuralPMP[{preset}] phase 1 (budget {budget or 'default'} f evals) ...")
        t0 = time.perf_counter()
        model.learn(
            total_timesteps=budget,
            phase="forward",
            tb_log_name=f"{phase1_key}__seed{ctx.seed}",
            callback=_with_progress(ctx, phase1_key, cb),
        )
        _attach(cb, model)
        t_phase1 = time.perf_counter() - t0 - cb.eval_time_s
        extra = {"preset": preset, "phase1_time_s": t_phase1}
        if phase1_key in keys:
            curve1 = {k: list(v) for k, v in cb.curve.items()}
            rows += _evaluate_hamiltonian(model, phase1_key, ctx, t_phase1, curve1, extra)
        if full_key not in keys:
            return rows
        ctx.log(f"NeuralPMP[{preset}] phase 2 ...")
        t1, eval_before = time.perf_counter(), cb.eval_time_s
        try:
            model.learn(
                total_timesteps=None,
                phase="backward",
                tb_log_name=f"{full_key}__seed{ctx.seed}",
                reset_num_timesteps=False,
                callback=cb,
            )
            _attach(cb, model)
        except Exception as err:
            if ctx.config.strict:
                raise
            return [*rows, failed(full_key, err)]
        t_phase2 = time.perf_counter() - t1 - (cb.eval_time_s - eval_before)
        extra = {
            **extra,
            "phase2_time_s": t_phase2,
            "completed_phases": jsonable(list(getattr(model, "completed_phases", []))),
            "matched_budget": ctx.matched_summary(cb.snapshots.get("matched")),
        }
        path = ctx.model_path(full_key)
        if path is not None:
            model.save(str(path))
            extra["model_path"] = str(path)
        rows += _evaluate_hamiltonian(model, full_key, ctx, t_phase1 + t_phase2, cb.curve, extra)
        return rows

    return run


def _attach(cb: CurveCallback, model: Any) -> None:
    """Take the points a learner crossed without calling ``on_step`` (e.g. its last one)."""
    if getattr(cb, "model", None) is None:
        cb.model = model
    cb.check()


#: the runner of each default family (the rows themselves are in ``config.MODELS``)
_RUNNERS: dict[str, FamilyRunner] = {
    "zero": _run_zero,
    "random": _run_random,
    "random_hamiltonian": _random_hamiltonian_runner("ours"),
    "neuralpmp": _neuralpmp_runner("ours", "neuralpmp_phase1", "neuralpmp"),
    "random_hamiltonian_paper": _random_hamiltonian_runner("paper"),
    "neuralpmp_paper": _neuralpmp_runner("paper", "neuralpmp_paper_phase1", "neuralpmp_paper"),
    "ppo": _sb3_runner("ppo", False),
    "ppo_time": _sb3_runner("ppo", True),
    "sac": _sb3_runner("sac", False),
    "sac_time": _sb3_runner("sac", True),
    "oracle": _run_oracle,
}
for _family, _runner in _RUNNERS.items():
    FAMILIES.setdefault(_family, _runner)
assert {spec.family for spec in MODELS.values()} <= set(FAMILIES)
