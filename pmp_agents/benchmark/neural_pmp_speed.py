"""NeuralPMP speed: ``learn()`` wall time as shipped and with torch's own threads, on an
idle machine and beside a CPU-bound process; RK4 vs torchdiffeq flows.

    python -m pmp_agents.benchmark.neural_pmp_speed                 # Pendulum, ours
    python -m pmp_agents.benchmark.neural_pmp_speed --busy          # also with a busy core

``learn()`` and ``predict()`` run with one torch thread and restore the caller's setting
(:func:`pmp_agents._sb3_common.one_thread`). Rows: ``shipped`` (the default call, torch's
default thread count outside), ``torch threads`` (the guard disabled: torch uses its default
``torch.get_num_threads()`` threads inside, the previous behaviour) and ``1 thread``
(``torch.set_num_threads(1)`` and no guard, the reference). ``--busy`` repeats each row with
a CPU-bound process (a Python busy loop) running beside it. Also the time of one
differentiable flow (batch 32, the env's grid, the paper's MLP ``h``) with fixed-step RK4 vs
``odeint`` / ``odeint_adjoint`` (torchdiffeq). ``--plan-envs`` times the acting plan (the
Newton sweep of :mod:`pmp_agents.sweep`, the first ``predict`` of an episode) of the untrained
default model with the nets' closed-form Hessian (``grad_hess``) and with autograd's ``2n``
backward passes, on the same states:

    python -m pmp_agents.benchmark.neural_pmp_speed --no-flows --rows --plan-envs LQR-n16 LQR-n32

``--oracle-envs`` times the oracle (``solve_oracle`` on ``--plan-batch`` test states) and
``--direct-envs`` the direct plan on the untrained ``direct_lqr`` model (200 L-BFGS
iterations), each with the discrete adjoint of :mod:`pmp_agents.envs.adjoint` and with
autograd through the rollout:

    python -m pmp_agents.benchmark.neural_pmp_speed --no-flows --rows \\
        --oracle-envs Pendulum-cont CartPole-cont DoubleIntegrator-cont Quadrotor2D-cont \\
        --direct-envs CartPoleSwingUp-cont
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import time
from unittest import mock

import numpy as np
import torch

from pmp_agents.flows import hamiltonian_flow
from pmp_agents.nets import HamiltonianNet
from pmp_agents.neural_pmp import NeuralPMP


def _spin(stop) -> None:  # a CPU-bound process: the "other job" of a busy laptop
    x = 0
    while not stop.is_set():
        x = (x * 31 + 7) % 1_000_003


@contextlib.contextmanager
def _busy(enabled: bool):
    if not enabled:
        yield
        return
    stop = multiprocessing.Event()
    proc = multiprocessing.Process(target=_spin, args=(stop,), daemon=True)
    proc.start()
    try:
        yield
    finally:
        stop.set()
        proc.join(timeout=5)


def time_learn(env_id: str, preset: str, row: str, busy: bool, seed: int = 0) -> dict:
    """Wall time of ``learn()`` (both phases) in one ``row`` (see the module docstring)."""
    default_threads = torch.get_num_threads()
    guard = contextlib.nullcontext if row != "shipped" else None
    if row == "1 thread":
        torch.set_num_threads(1)
    patch = (
        mock.patch("pmp_agents._sb3_common.one_thread", guard)
        if guard is not None
        else contextlib.nullcontext()
    )
    try:
        with patch, _busy(busy):
            model = NeuralPMP(env_id, preset=preset, seed=seed)
            t0 = time.perf_counter()
            model.learn()
            wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(default_threads)
    return {"learn_s": wall, "threads_outside": default_threads, "busy": busy}


def time_flow_solvers(env_id: str, repeats: int = 5) -> dict[str, float]:
    """Seconds per differentiable flow (forward + backward) for each solver."""
    torch.set_num_threads(1)
    model = NeuralPMP(env_id, preset="paper", seed=0)
    pb = model.problem
    net = HamiltonianNet(pb.state_dim, model.policy.arch["hamiltonian_hidden"]).double()
    q0 = pb.sample_initial_states(32, "train", np.random.default_rng(0))
    p0 = torch.zeros_like(q0).requires_grad_(True)
    grid = torch.as_tensor(pb.time_grid)
    configs = {
        "rk4 (direct backprop, analytic ∇h)": dict(solver="rk4"),
        "rk4 (direct backprop, autograd ∇h)": dict(solver="rk4", gradient="autograd"),
        "odeint rk4": dict(solver="odeint", method="rk4"),
        "odeint dopri5": dict(solver="odeint", method="dopri5"),
        "odeint_adjoint rk4": dict(solver="odeint_adjoint", method="rk4"),
        "odeint_adjoint dopri5": dict(solver="odeint_adjoint", method="dopri5"),
    }
    out = {}
    for name, kw in configs.items():
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fl = hamiltonian_flow(net, q0, p0, grid, **kw)
            (fl.q[:, -1].sum() + fl.p[:, -1].sum()).backward()
            times.append(time.perf_counter() - t0)
        out[name] = float(np.median(times))
    return out


def time_plan_hessians(env_id: str, batch: int = 32, repeats: int = 2) -> dict[str, float]:
    """Best-of-``repeats`` seconds of one acting plan on ``batch`` test states of the untrained
    default model, with the closed-form and the autograd Hessian, and the largest difference
    of their planned states."""
    from pmp_agents import sweep
    from pmp_agents.nets import _autograd_grad_hess

    def autograd_grad_hess(h, z, n):
        return _autograd_grad_hess(sweep._of_z(h, n), z)

    def autograd_grad(h, z, n):
        return sweep._grad(sweep._of_z(h, n), z)

    torch.set_num_threads(1)
    model = NeuralPMP(env_id, seed=0, verbose=0)
    pb = model.problem
    q0 = pb.sample_initial_states(batch, "test", np.random.default_rng(0))
    out: dict[str, float] = {"n": pb.state_dim, "batch": batch}
    plans = {}
    for name in ("closed form", "autograd"):
        with contextlib.ExitStack() as stack:
            if name == "autograd":
                stack.enter_context(mock.patch.object(sweep, "_h_grad_hess", autograd_grad_hess))
                stack.enter_context(mock.patch.object(sweep, "_h_grad", autograd_grad))
            best = float("inf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                plans[name] = model._controller.plan(q0)
                best = min(best, time.perf_counter() - t0)
        out[f"{name} s"] = best
    out["ratio"] = out["autograd s"] / out["closed form s"]
    out["max |dq|"] = float((plans["closed form"][0] - plans["autograd"][0]).abs().max())
    return out


def time_adjoint(env_id: str, batch: int = 32, direct: bool = False) -> dict[str, float]:
    """Seconds of one :func:`~pmp_agents.baselines.oracle.solve_oracle` on the first
    ``batch`` test states (rng 0) with the discrete adjoint (:mod:`pmp_agents.envs.adjoint`)
    and with autograd through the rollout, and the largest relative difference of their
    costs. ``direct``: instead, the direct plan (200 L-BFGS iterations from ``u = 0``) on the
    learned model of the untrained ``direct_lqr`` default."""
    from pmp_agents.baselines import oracle
    from pmp_agents.direct import direct_plan, model_problem
    from pmp_agents.envs import get_problem

    torch.set_num_threads(1)
    model = NeuralPMP(env_id, seed=0, verbose=0, control_mode="direct_lqr") if direct else None
    problem = model.problem if direct else get_problem(env_id)
    q0 = problem.sample_initial_states(batch, "test", np.random.default_rng(0))
    out: dict[str, float] = {"n": problem.state_dim, "batch": batch, "direct": direct}
    costs = {}
    for name in ("adjoint", "autograd"):
        with contextlib.ExitStack() as stack:
            if name == "autograd":
                stack.enter_context(
                    mock.patch.object(oracle.adjoint, "supports_adjoint", lambda problem: False)
                )
            t0 = time.perf_counter()
            if direct:
                learned = model_problem(problem, model.policy.hamiltonian)
                costs[name] = direct_plan(learned, q0, 200)[2]
            else:
                costs[name] = oracle.solve_oracle(problem, q0, polish_iters=0).total_cost  # L-BFGS
            out[f"{name} s"] = time.perf_counter() - t0
    out["ratio"] = out["autograd s"] / out["adjoint s"]
    out["max rel dJ"] = float(
        ((costs["adjoint"] - costs["autograd"]) / costs["autograd"]).abs().max()
    )
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m pmp_agents.benchmark.neural_pmp_speed",
        description="NeuralPMP learn() wall time: shipped / torch threads / 1 thread, idle and "
        "beside a busy core; RK4 vs torchdiffeq flows.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--env", default="Pendulum-cont")
    parser.add_argument("--presets", nargs="+", default=["ours"])
    parser.add_argument(
        "--rows", nargs="*", default=["shipped", "torch threads", "1 thread"], help="see above"
    )
    parser.add_argument("--busy", action="store_true", help="also with a CPU-bound process")
    parser.add_argument("--no-flows", action="store_true", help="skip the flow-solver timing")
    parser.add_argument(
        "--plan-envs", nargs="*", default=[], help="time the acting plan's Hessians on these ids"
    )
    parser.add_argument("--plan-batch", type=int, default=32, help="states per timed plan")
    parser.add_argument("--plan-repeats", type=int, default=2, help="best of this many plans")
    parser.add_argument(
        "--oracle-envs", nargs="*", default=[], help="time the oracle: adjoint vs autograd"
    )
    parser.add_argument(
        "--direct-envs", nargs="*", default=[], help="time the direct plan: adjoint vs autograd"
    )
    parser.add_argument("--json", default=None, help="write the numbers to this JSON file")
    args = parser.parse_args(argv)
    result: dict = {
        "env": args.env, "load_avg_start": os.getloadavg(), "learn": {}, "flows": {}, "plans": {},
        "adjoint": {},
    }  # fmt: skip
    for preset in args.presets:
        for busy in [False, True] if args.busy else [False]:
            for row in args.rows:
                res = time_learn(args.env, preset, row, busy)
                key = f"{preset} / {row} / {'busy' if busy else 'idle'}"
                result["learn"][key] = res
                print(f"{args.env} {key}: learn() {res['learn_s']:.1f} s", flush=True)
    if not args.no_flows:
        flows = time_flow_solvers(args.env)
        result["flows"] = flows
        base = flows["rk4 (direct backprop, analytic ∇h)"]
        print("one differentiable flow, batch 32, 21 nodes (forward + backward):")
        for name, sec in flows.items():
            print(f"  {name:38s} {1000 * sec:8.1f} ms  ({sec / base:5.1f}x rk4)")
    for env_id in args.plan_envs:
        res = time_plan_hessians(env_id, args.plan_batch, args.plan_repeats)
        result["plans"][env_id] = res
        print(
            f"{env_id} (n = {res['n']}) acting plan of {res['batch']} states: closed-form "
            f"Hessian {res['closed form s']:.2f} s, autograd {res['autograd s']:.2f} s "
            f"({res['ratio']:.2f}x); max |dq| {res['max |dq|']:.1e}",
            flush=True,
        )
    for direct, ids in ((False, args.oracle_envs), (True, args.direct_envs)):
        for env_id in ids:
            res = time_adjoint(env_id, args.plan_batch, direct)
            what = "direct plan" if direct else "oracle"
            result["adjoint"][f"{what} {env_id}"] = res
            print(
                f"{env_id} (n = {res['n']}) {what} of {res['batch']} states: adjoint "
                f"{res['adjoint s']:.2f} s, autograd {res['autograd s']:.2f} s "
                f"({res['ratio']:.2f}x); max relative |dJ| {res['max rel dJ']:.1e}",
                flush=True,
            )
    result["load_avg_end"] = os.getloadavg()
    print(f"load average: start {result['load_avg_start']}, end {result['load_avg_end']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return result


if __name__ == "__main__":
    main()
