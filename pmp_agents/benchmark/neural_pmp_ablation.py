"""NeuralPMP ablation on validation states: the paper's method vs ours and its parts.

    python -m pmp_agents.benchmark.neural_pmp_ablation                       # 3 envs, 2 seeds
    python -m pmp_agents.benchmark.neural_pmp_ablation --envs Pendulum-cont --seeds 0

Every row trains with ``learn()`` (its preset's settings, both phases) and is evaluated on
**validation** states: ``--n-val`` states of the test distribution drawn with rng seed
``--val-seed`` (12345), never the benchmark's test states (rng seed 0). This is where the
defaults are chosen (SPEC §8). For each control mode it reports the mean total cost ``J`` in
the true dynamics (closed loop) over the training seeds with the worst seed, against the
oracle on the same states; and the counted evaluations of ``f`` each row took. Rows:
``paper`` (the paper's losses, MLP h), ``ours`` (default), ``ours`` without one of its parts,
and ``ours, white-box`` (access ``"jacobians"``: gradient matching through ``f_q``, the
previous default). Writes ``ablation.md`` and ``ablation.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from pmp_agents.baselines import solve_oracle
from pmp_agents.config import CONTROL_MODES
from pmp_agents.evaluation import rollout_model
from pmp_agents.neural_pmp import NeuralPMP

#: rows: name -> NeuralPMP kwargs
ROWS = {
    "paper": {"preset": "paper"},
    "ours": {"preset": "ours"},
    "ours, dynamics_fit 1 (replay tuples weighted as in v0.1)": {"dynamics_fit": 1.0},
    "ours, no local dynamics fit": {"local_samples": 0, "local_dynamics_fit": 0.0},
    "ours, no cost search in training": {"cost_search": False},
    "ours, every flow node queried (nodes_per_flow 0)": {"nodes_per_flow": 0},
    "ours, white-box (access jacobians, gradient matching 1)": {
        "access": "jacobians",
        "gradient_matching": 1.0,
    },
}
#: rows run on every env (the others on Pendulum-cont and CartPole-cont only, for time)
ALL_ENV_ROWS = ("paper", "ours")


def run_row(env_id: str, kwargs: dict, q0: torch.Tensor, seed: int) -> dict:
    model = NeuralPMP(env_id, seed=seed, **kwargs)
    t0 = time.perf_counter()
    model.learn()
    train_s = time.perf_counter() - t0
    default = model.control_mode
    costs = {}
    for mode in CONTROL_MODES:
        try:
            model.control_mode = mode
        except TypeError:  # direct_lqr needs the control-affine h (the paper's MLP has none)
            costs[mode] = float("nan")
            continue
        costs[mode] = float(rollout_model(model, model.problem, q0).total_cost.mean())
    model.control_mode = default
    q_hat, _ = model.learned_flow(q0)
    return {
        "default_mode": default,
        "J": costs,
        "learned_flow": float(model.problem.eval_cost(q_hat[:, -1]).mean()),
        "train_s": train_s,
        "counts": model.access_counts,
        "access": model.access_level,
    }


def _gap(j: float, oracle: float) -> str:
    """``+x.xx %`` near the oracle, ``×r`` (a multiple of J*) far from it."""
    ratio = j / oracle
    return f"{100 * (ratio - 1):+.2f} %" if ratio < 10 else f"×{ratio:.3g}"


def markdown(results: dict) -> str:
    lines = []
    for env_id, rows in results["envs"].items():
        oracle = results["oracle"][env_id]
        lines.append(f"### {env_id} (oracle J* on the same states = {oracle:.6g})\n")
        head = ["row", *[f"J {m}" for m in CONTROL_MODES], "counted f evaluations", "train s"]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        for name, runs in rows.items():
            cells = [f"{name} ({runs[0]['access']})"]
            for m in CONTROL_MODES:
                js = [r["J"][m] for r in runs]
                if not np.all(np.isfinite(js)):
                    cells.append("—")
                    continue
                mark = "**" if m == runs[0]["default_mode"] else ""
                cells.append(
                    f"{mark}{np.mean(js):.5g}{mark} ({_gap(np.mean(js), oracle)}; worst "
                    f"{_gap(max(js), oracle)})"
                )
            cells.append(f"{np.mean([r['counts']['total'] for r in runs]):,.0f}")
            cells.append(f"{np.mean([r['train_s'] for r in runs]):.0f}")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m pmp_agents.benchmark.neural_pmp_ablation",
        description="NeuralPMP ablation on validation states (means over seeds, worst seed).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--envs", nargs="+", default=["Pendulum-cont", "CartPole-cont", "MountainCar-cont"]
    )
    parser.add_argument("--rows", nargs="+", default=None, help="subset of row names")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--n-val", type=int, default=500, help="validation states")
    parser.add_argument("--val-seed", type=int, default=12345)
    parser.add_argument("--out", default="results/neural_pmp_ablation")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {
        "protocol": {
            "states": "validation: test distribution, rng seed val_seed (not the benchmark's 0)",
            "n_val": args.n_val,
            "val_seed": args.val_seed,
            "seeds": args.seeds,
            "metric": "true-dynamics total cost J (closed loop), mean over seeds, worst seed",
            "threads": 1,
            "load_avg_start": os.getloadavg(),
        },
        "oracle": {},
        "envs": {},
    }
    for env_id in args.envs:
        rows: dict = {}
        for name, kwargs in ROWS.items():
            if (args.rows and name not in args.rows) or (
                env_id not in ("Pendulum-cont", "CartPole-cont") and name not in ALL_ENV_ROWS
            ):
                continue
            probe = NeuralPMP(env_id, **kwargs)
            rng = np.random.default_rng(args.val_seed)
            q0 = probe.problem.sample_initial_states(args.n_val, "test", rng).double()
            if env_id not in results["oracle"]:
                oracle = solve_oracle(probe.problem, q0).total_cost.mean()
                results["oracle"][env_id] = float(oracle)
            rows[name] = [run_row(env_id, kwargs, q0, seed) for seed in args.seeds]
            print(env_id, name, json.dumps(rows[name]), flush=True)
            results["envs"][env_id] = rows
            (out / "ablation.json").write_text(json.dumps(results, indent=2))
            (out / "ablation.md").write_text(markdown(results))
    print(markdown(results))
    return results


if __name__ == "__main__":
    main()
