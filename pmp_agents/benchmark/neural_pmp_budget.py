"""NeuralPMP's true-dynamics gap to the oracle against its counted budget, over seeds.

Protocol (SPEC §8): every evaluation of ``f`` that ``learn`` makes is counted
(``model.access_counts``); the budget is ``learn(total_timesteps=B)`` (``default``: the
preset's ``learn(None)``). Each trained model is evaluated in the true dynamics on

* **validation** states: the test distribution drawn with ``--val-seed`` (12345), the states
  the defaults were chosen on, and
* **test** states: the benchmark's own (``--test-seed`` 0, 2000 states), reported only,

each against the oracle solved on the same states (or, with ``--oracle-means FILE``, its
stored means for exactly those states, for problems whose oracle takes hours; the file
names the env and each split's state count and rng seed, and a mismatch is an error).
Prints one JSON line per run and a summary table (mean gap over seeds and the worst seed);
``--out`` writes the JSON, ``--docs`` a markdown page.

Run: ``python -m pmp_agents.benchmark.neural_pmp_budget --envs Pendulum-cont CartPole-cont
--seeds 0 1 2 3 4 --budgets default 25000 50000 100000 200000``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pmp_agents.envs import ControlEnv, get_problem, resolve_problem

__all__ = ["main", "run"]


def _budget(text: str) -> int | None:
    return None if text == "default" else int(text)


def _problem(env_id: str):
    """A registered id, or a user's problem as ``"module:Class"`` (e.g. the README's
    ``custom_problem:DampedOscillator`` with ``examples/`` on the path)."""
    return resolve_problem(env_id) if ":" in env_id else get_problem(env_id)


def _zero_control_cost(problem, q0: torch.Tensor) -> float:
    """Mean J of the box point of least control cost held constant (the "do nothing" row)."""
    from pmp_agents.envs import rollout

    lo, hi = problem.control_bounds(q0)
    c = torch.zeros_like(lo).clamp(lo, hi)
    controls = c.expand(q0.shape[0], problem.num_steps, problem.control_dim).contiguous()
    return float(rollout(problem, q0, controls=controls).total_cost.mean())


def _oracle(problem, q0: torch.Tensor) -> torch.Tensor:
    from pmp_agents.baselines import solve_oracle

    return solve_oracle(problem, q0).total_cost


def load_oracle_means(
    path: Path, env_id: str, splits: dict[str, tuple[int, int]]
) -> dict[str, float]:
    """Stored oracle means ``{split: J*}`` from ``path``, checked against this run.

    The file is JSON ``{"env": id, "val": {"n": N, "seed": S, "mean": J*}, "test": {...}}``;
    ``splits`` maps each split to the ``(n, seed)`` of this run's states. Raises
    ``ValueError`` naming the field where the file was made for other states.
    """
    stored = json.loads(Path(path).read_text())
    if stored.get("env") != env_id:
        raise ValueError(
            f"{path} holds oracle means for env {stored.get('env')!r}, not {env_id!r}; "
            "pass --oracle-means only with the env it was solved on."
        )
    means = {}
    for split, (n, seed) in splits.items():
        entry = stored.get(split)
        if not isinstance(entry, dict) or "mean" not in entry:
            raise ValueError(
                f"{path} has no {split!r} entry with a 'mean'; expected "
                f'{{"{split}": {{"n": {n}, "seed": {seed}, "mean": J*}}}}.'
            )
        if (entry.get("n"), entry.get("seed")) != (n, seed):
            raise ValueError(
                f"{path}: the {split} oracle was solved on n={entry.get('n')}, "
                f"seed={entry.get('seed')}; this run's {split} states are n={n}, seed={seed}. "
                f"Use --n-{split} {entry.get('n')} and --{split}-seed {entry.get('seed')}, or "
                "drop --oracle-means to solve the oracle."
            )
        means[split] = float(entry["mean"])
    return means


def run(
    env_id: str,
    seeds: Sequence[int],
    budgets: Sequence[int | None],
    n_val: int,
    n_test: int,
    val_seed: int,
    test_seed: int,
    overrides: dict[str, Any],
    oracle_means: Path | None = None,
) -> list[dict[str, Any]]:
    """Train and evaluate every (budget, seed); return one record per run (``oracle_means``:
    a file for :func:`load_oracle_means` instead of solving the oracle)."""
    from pmp_agents import NeuralPMP
    from pmp_agents.evaluation import rollout_model

    problem = _problem(env_id)
    sets = {
        "val": problem.sample_initial_states(n_val, "test", np.random.default_rng(val_seed)),
        "test": problem.sample_initial_states(n_test, "test", np.random.default_rng(test_seed)),
    }
    sets = {k: v.double() for k, v in sets.items()}
    if oracle_means is None:
        oracle = {k: float(_oracle(problem, q0).mean()) for k, q0 in sets.items()}
    else:
        splits = {"val": (n_val, val_seed), "test": (n_test, test_seed)}
        oracle = load_oracle_means(oracle_means, env_id, splits)
    zero = {k: _zero_control_cost(problem, q0) for k, q0 in sets.items()}
    records = []
    for budget in budgets:
        for seed in seeds:
            tic = time.perf_counter()
            env = ControlEnv(problem) if ":" in env_id else env_id
            model = NeuralPMP(env, seed=seed, **overrides).learn(budget)
            train_s = time.perf_counter() - tic
            rec: dict[str, Any] = {
                "env": env_id, "budget": budget or "default", "seed": seed,
                "train_s": round(train_s, 1), "counts": model.access_counts,
                "overrides": overrides,
                "oracle": "solved" if oracle_means is None else str(oracle_means),
            }  # fmt: skip
            for name, q0 in sets.items():
                j = float(rollout_model(model, problem, q0).total_cost.mean())
                rec[f"J_{name}"], rec[f"oracle_{name}"] = j, oracle[name]
                rec[f"zero_{name}"] = zero[name]
                rec[f"gap_{name}"] = j / oracle[name] - 1.0
            print(json.dumps(rec), flush=True)
            records.append(rec)
    return records


def summary(records: list[dict[str, Any]]) -> str:
    """Markdown table: per env and budget, counted evaluations, mean and worst gap."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["env"], str(r["budget"])), []).append(r)
    lines = [
        "| env | budget | counted evaluations (mean) | seeds | validation gap: mean / worst |"
        " test gap: mean / worst | test J: mean (oracle, zero control) | train s (mean) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (env, budget), rs in groups.items():
        evals = np.mean([r["counts"]["total"] for r in rs])
        val = [100 * r["gap_val"] for r in rs]
        test = [100 * r["gap_test"] for r in rs]
        lines.append(
            f"| {env} | {budget} | {evals:,.0f} | {len(rs)} | {np.mean(val):+.2f} % / "
            f"{max(val):+.2f} % | {np.mean(test):+.2f} % / {max(test):+.2f} % | "
            f"{np.mean([r['J_test'] for r in rs]):.4g} ({rs[0]['oracle_test']:.4g}, "
            f"{rs[0].get('zero_test', float('nan')):.4g}) | "
            f"{np.mean([r['train_s'] for r in rs]):.0f} |"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m pmp_agents.benchmark.neural_pmp_budget",
        description="NeuralPMP gap to the oracle vs counted evaluations of f, over seeds "
        "(validation states for choices, test states reported).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--envs", nargs="+", default=["Pendulum-cont", "CartPole-cont"],
        help="registered ids or 'module:Class' problems",
    )  # fmt: skip
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument(
        "--budgets", nargs="+", default=["default"], help="'default' or counted evaluations"
    )
    parser.add_argument("--n-val", type=int, default=500, help="validation states")
    parser.add_argument("--n-test", type=int, default=2000, help="test states")
    parser.add_argument("--val-seed", type=int, default=12345)
    parser.add_argument("--test-seed", type=int, default=0)
    parser.add_argument(
        "--oracle-means", type=Path, default=None,
        help="JSON of stored oracle means for these states instead of solving the oracle",
    )  # fmt: skip
    parser.add_argument("--set", nargs="*", default=[], help="NeuralPMP overrides KEY=JSON")
    parser.add_argument("--out", type=Path, default=None, help="JSON lines output")
    parser.add_argument("--docs", type=Path, default=None, help="markdown summary output")
    return parser


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    budgets = [_budget(b) for b in args.budgets]
    records = []
    for env_id in args.envs:
        records += run(
            env_id, args.seeds, budgets, args.n_val, args.n_test, args.val_seed,
            args.test_seed, overrides, args.oracle_means,
        )  # fmt: skip
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    table = summary(records)
    print(table)
    if args.docs is not None:
        args.docs.parent.mkdir(parents=True, exist_ok=True)
        args.docs.write_text(table + "\n")
    return records


if __name__ == "__main__":
    main()
