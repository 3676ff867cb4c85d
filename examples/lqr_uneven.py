"""DiscretePMP on the paper's uneven-step LQR (§3), checked against the exact Riccati optimum.

Trains ``F_θ(q0) → (u_0..u_3)`` with the PMP loss on the grid [0, 1, 2, 4, 8] (paper
settings: 100 iterations × 1600 initial states), prints learned vs optimal controls and costs
for a few ``q0``, and writes two figures to ``--out`` (default ``runs/lqr_uneven/``):

* ``car_behaviour.png``: the paper's "car behaviour" figure, ``q(t)`` of the learned plans
  (markers) against the Riccati optimum (lines);
* ``loss_curve.png``: the PMP loss and the eval cost gap to Riccati per iteration.

Run ``python examples/lqr_uneven.py`` (paper: ``r = 0``) or ``--r 0.1`` (a control cost).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from pmp_agents import DiscretePMP
from pmp_agents.envs import LQRUnevenProblem, rollout


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--r", type=float, default=0.0, help="control weight (paper: 0)")
    parser.add_argument("--s", type=float, default=0.0, help="terminal weight (paper: 0)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=100, help="paper: 100")
    parser.add_argument("--out", type=Path, default=Path("runs/lqr_uneven"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    problem = LQRUnevenProblem(r=args.r, s=args.s)
    riccati = problem.riccati()
    model = DiscretePMP(problem, n_iterations=args.iterations, eval_interval=1, seed=args.seed)
    tic = time.perf_counter()
    model.learn()
    train_s = time.perf_counter() - tic

    q_test = problem.sample_initial_states(2000, "test", np.random.default_rng(0))
    j_model = model.evaluate(q_test)["cost"]
    j_star = float(riccati.cost(q_test.numpy()[:, 0]).mean())
    gap = j_model / j_star - 1.0
    print(f"LQR-uneven r={args.r} s={args.s}, grid {problem.time_grid.tolist()}")
    print(f"trained {args.iterations} iterations × {model.batch_size} states in {train_s:.1f} s")
    print(
        f"2000 test states: J(DiscretePMP) = {j_model:.5f}, J*(Riccati) = {j_star:.5f}, "
        f"gap = {100 * gap:+.3f} %"
    )

    q_show = torch.tensor([[-2.0], [-1.0], [0.5], [1.5], [2.0]], dtype=torch.float64)
    plan = model.plan(q_show)[..., 0].numpy()
    q_opt, u_opt, _ = riccati.trajectory(q_show[:, 0].numpy())
    print(
        "\n   q0 | learned u_0..u_3                  | Riccati u_0..u_3                  "
        "| J learned | J*"
    )
    for i, q0 in enumerate(q_show[:, 0].tolist()):
        j_i = model.evaluate(q_show[i : i + 1])["cost"]
        learned = " ".join(f"{u:+7.3f}" for u in plan[i])
        optimal = " ".join(f"{u:+7.3f}" for u in u_opt[i])
        print(f"{q0:+5.2f} | {learned} | {optimal} | {j_i:9.5f} | {riccati.cost(q0):.5f}")
    if args.r == 0 and args.s == 0:
        print("(r = s = 0: the last control has no effect on J; compare costs, not u_3)")

    args.out.mkdir(parents=True, exist_ok=True)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is a bench/dev extra
        print("matplotlib is not installed: no figures (pip install pmp-agents[bench]).")
        return {"gap": gap, "train_s": train_s}

    grid = problem.time_grid
    q_learned = rollout(problem, q_show, controls=model.plan(q_show)).states[..., 0].numpy()
    fig, ax = plt.subplots(figsize=(6, 4))
    for i in range(len(q_show)):
        (line,) = ax.plot(grid, q_opt[i], "-", alpha=0.6)
        ax.plot(grid, q_learned[i], "o", color=line.get_color())
    ax.plot([], [], "k-", label="Riccati optimum")
    ax.plot([], [], "ko", label="DiscretePMP plan")
    ax.set_xlabel("time t (grid [0, 1, 2, 4, 8])")
    ax.set_ylabel("position q")
    ax.set_title(f"Trained car's behaviour (r={args.r})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out / "car_behaviour.png", dpi=120)

    hist = model.training_history
    it = [h["iteration"] for h in hist]
    fig, ax1 = plt.subplots(figsize=(6, 4))
    ax1.plot(it, [h["loss_pmp"] for h in hist], label="PMP loss Σ‖H_u‖ (train batch)")
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("PMP loss")
    ax1.set_yscale("log")
    ax2 = ax1.twinx()
    j_star_eval = float(riccati.cost(model.eval_states.numpy()[:, 0]).mean())
    eval_gap = [100 * (h["eval_cost"] / j_star_eval - 1.0) for h in hist]
    ax2.plot(it, eval_gap, "C1", label="eval cost gap to Riccati [%]")
    ax2.set_yscale("log")
    ax2.set_ylabel(f"cost gap [%] ({len(model.eval_states)} eval states)")
    lines = ax1.get_lines() + ax2.get_lines()
    ax1.legend(lines, [ln.get_label() for ln in lines], loc="upper right")
    ax1.set_title("DiscretePMP training on LQR-uneven")
    fig.tight_layout()
    fig.savefig(args.out / "loss_curve.png", dpi=120)
    print(f"\nfigures: {args.out / 'car_behaviour.png'}, {args.out / 'loss_curve.png'}")
    return {"gap": gap, "train_s": train_s}


if __name__ == "__main__":
    main()
