"""Train NeuralPMP on Pendulum-cont and print its eval costs in both metrics.

    python examples/train_pendulum.py            # default: ours, both phases (< 1 min)
    python examples/train_pendulum.py --preset paper

The *true-dynamics* metric integrates the controls the model outputs in the env's own
dynamics (closed loop, 2000 test states by default); the *learned-flow* metric is the paper's
(the eval cost of q̂_T on the model's own Hamiltonian flow; it says nothing about control).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pmp_agents import NeuralPMP
from pmp_agents.evaluation import rollout_model

ORACLE_J = 1.606  # SPEC §6: CasADi+IPOPT, 2000 test states
ZERO_J = 5.09


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="ours", choices=["ours", "paper"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-test", type=int, default=2000)
    parser.add_argument("--forward-iterations", type=int, default=None)
    parser.add_argument("--backward-iterations", type=int, default=None)
    parser.add_argument("--tensorboard-log", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    iterations = {
        "forward_iterations": args.forward_iterations,
        "backward_iterations": args.backward_iterations,
    }
    model = NeuralPMP(
        "Pendulum-cont",
        preset=args.preset,
        seed=args.seed,
        tensorboard_log=args.tensorboard_log,
        **{k: v for k, v in iterations.items() if v is not None},
    )
    t0 = time.time()
    model.learn()  # paper settings: phase 1 (Forward) then phase 2 (Backward)
    wall = time.time() - t0

    problem = model.problem
    q0 = problem.sample_initial_states(args.n_test, "test", np.random.default_rng(0)).double()
    true = rollout_model(model, problem, q0)
    q_hat, _ = model.learned_flow(q0)
    result = {
        "true_J": float(true.total_cost.mean()),
        "true_eval_T": float(true.eval_costs[:, -1].mean()),
        "learned_flow_eval_T": float(problem.eval_cost(q_hat[:, -1]).mean()),
        "train_seconds": wall,
    }
    print(f"NeuralPMP ({args.preset}, control_mode={model.control_mode}) on Pendulum-cont")
    print(f"  phases completed: {model.completed_phases}; training {wall:.1f} s")
    counts = model.access_counts
    print(
        f"  took {counts['total']:,} counted evaluations of f ({counts['dynamics_values']:,} "
        f"values, {counts['rollout_evaluations']:,} in rollouts, {counts['jacobians']} Jacobians)"
    )
    print(
        f"  true dynamics : J = {result['true_J']:.4f}  eval(q_T) = {result['true_eval_T']:.4f}"
        f"  (oracle J* = {ORACLE_J}, zero control {ZERO_J})"
    )
    print(
        f"  learned flow  : eval(q̂_T) = {result['learned_flow_eval_T']:.4f}"
        "  (paper Table 1: 0.1986)"
    )
    return result


if __name__ == "__main__":
    main()
