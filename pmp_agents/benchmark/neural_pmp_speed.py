"""NeuralPMP speed: wall time per phase (paper settings) and RK4 vs torchdiffeq.

    python -m pmp_agents.benchmark.neural_pmp_speed                 # Pendulum, 1 and 2 threads
    python -m pmp_agents.benchmark.neural_pmp_speed --env CartPole-cont --threads 1

Prints, per preset and thread count, the wall time of phase 1 (Forward) and phase 2
(Backward) of ``learn()`` with the paper settings, and the time of one differentiable flow
(batch 32 over the env's 21-point grid, forward + backward, the paper's MLP ``h``) with
fixed-step RK4 and direct backprop vs ``odeint`` / ``odeint_adjoint`` (torchdiffeq).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from pmp_agents.flows import hamiltonian_flow
from pmp_agents.nets import HamiltonianNet
from pmp_agents.neural_pmp import NeuralPMP


def time_phases(env_id: str, preset: str, threads: int, seed: int = 0) -> dict[str, float]:
    torch.set_num_threads(threads)
    model = NeuralPMP(env_id, preset=preset, seed=seed)
    t0 = time.perf_counter()
    model.learn(phase="forward")
    t1 = time.perf_counter()
    model.learn(phase="backward", reset_num_timesteps=False)
    t2 = time.perf_counter()
    return {"forward_s": t1 - t0, "backward_s": t2 - t1, "total_s": t2 - t0}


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


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Pendulum-cont")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--presets", nargs="+", default=["ours", "paper"])
    parser.add_argument("--json", default=None, help="write the numbers to this JSON file")
    args = parser.parse_args(argv)
    result: dict = {"env": args.env, "load_avg": os.getloadavg(), "phases": {}, "flows": {}}
    for preset in args.presets:
        for threads in args.threads:
            res = time_phases(args.env, preset, threads)
            result["phases"][f"{preset}/threads={threads}"] = res
            print(
                f"{args.env} {preset:5s} threads={threads}: phase 1 {res['forward_s']:.1f} s, "
                f"phase 2 {res['backward_s']:.1f} s, total {res['total_s']:.1f} s",
                flush=True,
            )
    flows = time_flow_solvers(args.env)
    result["flows"] = flows
    base = flows["rk4 (direct backprop, analytic ∇h)"]
    print("one differentiable flow, batch 32, 21 nodes (forward + backward):")
    for name, sec in flows.items():
        print(f"  {name:38s} {1000 * sec:8.1f} ms  ({sec / base:5.1f}x rk4)")
    adj = flows["odeint_adjoint dopri5"]
    print(f"ratio RK4 : odeint_adjoint(dopri5) = 1 : {adj / base:.1f}")
    print(f"load average during the run: {result['load_avg']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return result


if __name__ == "__main__":
    main()
