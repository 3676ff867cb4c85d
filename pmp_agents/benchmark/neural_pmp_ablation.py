"""NeuralPMP ablation: the paper's method as specified vs ours, in the true dynamics.

    python -m pmp_agents.benchmark.neural_pmp_ablation                       # 3 envs
    python -m pmp_agents.benchmark.neural_pmp_ablation --envs Pendulum-cont --n-test 500

Every row trains with ``learn()`` (paper settings: 640 train states, batch 32, both phases)
and is evaluated on the same test states (``--n-test`` from the ``"test"`` split, rng seed
0). For each control mode listed it reports the mean total cost ``J`` in the true dynamics
(the env integrates the model's controls in closed loop), and the learned-flow metric of the
paper (mean eval cost of ``q̂_T`` on the model's own flow, Table 1) after phase 1 and after
both phases. Rows: ``paper`` (the paper's losses, MLP h), intermediate steps, ``ours``.
Writes ``ablation.md`` and ``ablation.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from pmp_agents.evaluation import rollout_model
from pmp_agents.neural_pmp import NeuralPMP

#: the paper's Table 1 (learned flow, terminal eval cost): phase 1 / NeuralPMP
PAPER_TABLE1 = {
    "Pendulum-cont": (0.1701, 0.1986),
    "CartPole-cont": (0.0212, 0.0202),
    "MountainCar-cont": (0.5793, 0.4945),
}
#: SPEC §6 anchors: oracle J*, zero control J
ANCHORS = {
    "Pendulum-cont": (1.606, 5.09),
    "CartPole-cont": (2.63e-4, 13.2),
    "MountainCar-cont": (1.70, 1.70),
}

CHEAP_MODES = (
    "open_loop",
    "open_loop_midpoint",
    "costate_feedback_midpoint",
    "adjoint_feedback_midpoint",
    "time_adjoint_feedback_midpoint",
    "sweep_feedback",
    "sweep_feedback_midpoint",
)
SHOOTING_MODES = ("shooting_costate_feedback_midpoint",)

#: rows: name -> NeuralPMP kwargs
ROWS = {
    "paper": {"preset": "paper"},
    "ours, MLP h (no control-affine structure)": {
        "preset": "ours",
        "hamiltonian_structure": "mlp",
    },
    "ours, no cost search in training": {"preset": "ours", "cost_search": False},
    "ours, no linear skip / local dynamics fit": {
        "preset": "ours",
        "local_dynamics_fit": 0.0,
        "policy_kwargs": {"hamiltonian_linear_skip": False},
    },
    "ours": {"preset": "ours"},
}
#: rows run on every env (the others on Pendulum-cont only, for time)
ALL_ENV_ROWS = ("paper", "ours, no linear skip / local dynamics fit", "ours")


def evaluate(model: NeuralPMP, q0: torch.Tensor, modes) -> dict[str, float]:
    out = {}
    keep = model.control_mode
    for mode in modes:
        model.control_mode = mode
        out[mode] = float(rollout_model(model, model.problem, q0).total_cost.mean())
    model.control_mode = keep
    return out


def learned_flow_metric(model: NeuralPMP, q0: torch.Tensor) -> float:
    q_hat, _ = model.learned_flow(q0)
    return float(model.problem.eval_cost(q_hat[:, -1]).mean())


def run_row(env_id: str, kwargs: dict, q0: torch.Tensor, modes, seed: int) -> dict:
    model = NeuralPMP(env_id, seed=seed, **kwargs)
    t0 = time.perf_counter()
    model.learn(phase="forward")
    t1 = time.perf_counter()
    phase1 = evaluate(model, q0, modes)
    lf1 = learned_flow_metric(model, q0)
    t2 = time.perf_counter()
    model.learn(phase="backward", reset_num_timesteps=False)
    t3 = time.perf_counter()
    both = evaluate(model, q0, [model.control_mode])
    return {
        "default_mode": model.control_mode,
        "phase1_J": phase1,
        "both_J": both,
        "learned_flow_phase1": lf1,
        "learned_flow_both": learned_flow_metric(model, q0),
        "forward_s": t1 - t0,
        "backward_s": t3 - t2,
        "timesteps": int(model.num_timesteps),
        "cost_queries": int(model._cost_queries),
    }


def markdown(results: dict) -> str:
    lines = []
    for env_id, rows in results["envs"].items():
        j_star, zero = ANCHORS.get(env_id, (float("nan"), float("nan")))
        t1 = PAPER_TABLE1.get(env_id, (float("nan"), float("nan")))
        lines.append(f"### {env_id} (oracle J* = {j_star:g}, zero control J = {zero:g})\n")
        modes = sorted({m for r in rows.values() for m in r["phase1_J"]})
        head = ["row", *[f"J {m} (phase 1)" for m in modes], "J default (both)"]
        head += ["learned-flow eval(q̂_T) phase1 / both", "time phase1 / phase2 [s]"]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        for name, r in rows.items():
            cells = [name]
            for m in modes:
                v = r["phase1_J"].get(m)
                cells.append("" if v is None else f"{v:.4g}")
            cells.append(f"{next(iter(r['both_J'].values())):.4g} ({r['default_mode']})")
            cells.append(f"{r['learned_flow_phase1']:.4g} / {r['learned_flow_both']:.4g}")
            cells.append(f"{r['forward_s']:.0f} / {r['backward_s']:.0f}")
            lines.append("| " + " | ".join(cells) + " |")
        gap = " |" * (len(modes) + 1)
        lines.append(f"| paper Table 1 (learned flow) |{gap} {t1[0]} / {t1[1]} | |\n")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--envs", nargs="+", default=["Pendulum-cont", "CartPole-cont", "MountainCar-cont"]
    )
    parser.add_argument("--rows", nargs="+", default=None, help="subset of row names")
    parser.add_argument("--n-test", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/neural_pmp_ablation")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {
        "protocol": {
            "n_test": args.n_test,
            "test_split": "test",
            "test_rng_seed": 0,
            "train_seed": args.seed,
            "metric": "true-dynamics total cost J (closed loop); learned-flow eval(q̂_T)",
            "threads": 1,
            "load_avg_start": os.getloadavg(),
        },
        "envs": {},
    }
    for env_id in args.envs:
        rows = {}
        for name, kwargs in ROWS.items():
            if args.rows and name not in args.rows:
                continue
            if env_id != "Pendulum-cont" and name not in ALL_ENV_ROWS:
                continue  # intermediate steps on Pendulum only (time)
            probe = NeuralPMP(env_id, **kwargs)
            q0 = probe.problem.sample_initial_states(args.n_test, "test", np.random.default_rng(0))
            modes = list(CHEAP_MODES) + (list(SHOOTING_MODES) if name == "ours" else [])
            if name != "ours" and probe.control_mode not in modes:
                modes.append(probe.control_mode)
            rows[name] = run_row(env_id, kwargs, q0, modes, args.seed)
            print(env_id, name, json.dumps(rows[name]), flush=True)
            results["envs"][env_id] = rows
            (out / "ablation.json").write_text(json.dumps(results, indent=2))
            (out / "ablation.md").write_text(markdown(results))
    print(markdown(results))
    return results


if __name__ == "__main__":
    main()
