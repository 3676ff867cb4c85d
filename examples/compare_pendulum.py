"""NeuralPMP vs PPO/SAC vs the optimal-control oracle on Pendulum-cont, side by side.

The first comparison to run (a few minutes on 2 CPU cores)::

    python examples/compare_pendulum.py                 # writes results/compare_pendulum/
    python examples/compare_pendulum.py --quick         # a ~1 min smoke version

Every row is evaluated on the same 2000 test states under the paper's protocol, in the
**true dynamics** (the env integrates the controls each row outputs); the Hamiltonian rows
also report the paper's **learned-flow** metric (the eval cost on the model's own flow), which
can look better than anything physically reachable. The oracle optimises the 20 piecewise-
constant controls of each state directly: its J is the physical limit, and the "gap" column
is every row's distance from it.

Each learner trains with its tuned setting (NeuralPMP's defaults, the PPO/SAC YAML files of
``pmp_agents.baselines``; ``--budget N`` gives every learner N counted evaluations of the
dynamics instead), one seed, as Ray Tune trials on a local Ray cluster (one CPU each). This
is ``python -m pmp_agents.benchmark --env Pendulum-cont --models
zero,neuralpmp,ppo_time,sac_time,oracle --seeds 0``; see ``docs/benchmarks.md`` for the full
benchmark (all rows, including the Random Hamiltonian and the paper-faithful preset).
"""

from __future__ import annotations

import argparse
import sys

import torch

from pmp_agents.benchmark.config import BenchmarkConfig
from pmp_agents.benchmark.grid import run_benchmark
from pmp_agents.benchmark.report import learned_flow_table, true_dynamics_table

ROWS = ["zero", "neuralpmp", "ppo_time", "sac_time", "oracle"]


def run(argv: list[str] | None = None):
    """Run the comparison; returns the :class:`BenchmarkResults`."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--budget",
        type=int,
        default=None,
        help="f evaluations per learner (default: each learner's tuned setting).",
    )
    parser.add_argument("--n-test", type=int, default=2000, help="test states.")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/compare_pendulum")
    parser.add_argument("--quick", action="store_true", help="tiny budgets, 200 states.")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    config = BenchmarkConfig(
        envs=["Pendulum-cont"],
        models=ROWS,
        seeds=[args.seed],
        budget=args.budget,
        n_test=args.n_test,
        quick=args.quick,
        out=args.out,
        save_models=True,  # under <out>/models: NeuralPMP.load / PPO.load them
        # each learner at its own tuned budget (the full benchmark adds a matched one)
        matched_budget=None,
        verbose=True,  # one line per row as it starts and ends
    )
    results = run_benchmark(
        config,
        command=[
            "python",
            "examples/compare_pendulum.py",
            *(argv if argv is not None else sys.argv[1:]),
        ],
    )
    env = results.envs[0]
    print(
        f"\nPendulum-cont, {env.rows[0].true_dynamics['eval_cost'].n if env.rows[0].ok else '?'}"
        " test states, true dynamics:\n"
    )
    print(true_dynamics_table(env))
    flow = learned_flow_table(env)
    if flow:
        print("\nLearned flow (the paper's metric) vs true dynamics, Hamiltonian rows:\n")
        print(flow)
    print(
        f"\nAll outputs (results.md, results.json, Pendulum-cont.png, TensorBoard, the trained "
        f"models in models/) in {args.out}/ ({results.total_wall_time_s:.0f} s)."
    )
    return results


def main(argv: list[str] | None = None) -> int:
    run(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
