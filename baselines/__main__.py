"""Command line of :mod:`pmp_agents.baselines`.

``python -m pmp_agents.baselines train --algo sac --env Pendulum-cont [--observe-time]
[--timesteps N] [--seed S] [--out DIR]`` trains with the YAML hyperparameters and writes, in
``DIR/{env}__{algo}__{seed}__{time}/``: ``model.zip``, TensorBoard logs (``tb/``) and
``args.json`` (arguments, hyperparameters, wall time, and the true-dynamics mean ``J`` on the
test states unless ``--eval-states 0``).

``python -m pmp_agents.baselines oracle --env Pendulum-cont [--n-states 2000]`` prints the
oracle's mean ``J`` on the test states and its convergence report.

``--horizon/--dt/--substeps`` change the problem (e.g. ``--env MountainCar-cont --horizon
200 --dt 1 --substeps 2``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pmp_agents.envs import ENV_IDS

from .sb3_runner import ALGOS, env_problem, split_variant, train_sb3


def _env_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kwargs: dict[str, Any] = {}
    for key in ("horizon", "dt", "substeps"):
        val = getattr(args, key)
        if val is not None:
            kwargs[key] = val
    return kwargs


def _test_states(problem: Any, n: int, seed: int) -> torch.Tensor:
    return problem.sample_initial_states(n, "test", np.random.default_rng(seed))


def _cmd_train(args: argparse.Namespace) -> int:
    from pmp_agents.evaluation import rollout_model

    torch.set_num_threads(args.threads)
    env_kwargs = _env_kwargs(args)
    base, _ = split_variant(args.env)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    tag = args.env.replace("@", "-") + ("-time" if args.observe_time else "")
    run_name = f"{tag}__{args.algo}__{args.seed}__{stamp}"
    run_dir = Path(args.out) / run_name
    run_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    model = train_sb3(
        args.algo,
        args.env,
        observe_time=args.observe_time,
        seed=args.seed,
        total_timesteps=args.timesteps,
        env_kwargs=env_kwargs or None,
        tensorboard_log=str(run_dir / "tb"),
        tb_log_name=run_name,
        save_path=run_dir / "model.zip",
        verbose=args.verbose,
        progress_bar=args.progress_bar,
    )
    wall = time.perf_counter() - start
    params = dict(model.pmp_hyperparams)  # type: ignore[attr-defined]
    record: dict[str, Any] = {
        "run_name": run_name,
        "args": vars(args),
        "hyperparams": {k: (v if _jsonable(v) else repr(v)) for k, v in params.items()},
        "train_wall_s": wall,
        "timesteps": int(model.num_timesteps),
        "model": str(run_dir / "model.zip"),
    }
    if args.eval_states > 0:
        problem = env_problem(base, params["env_kwargs"])
        q0 = _test_states(problem, args.eval_states, args.test_seed)
        result = rollout_model(model, problem, q0, args.observe_time)
        record["eval"] = {
            "n_states": args.eval_states,
            "test_seed": args.test_seed,
            "mean_J": float(result.total_cost.mean()),
            "mean_terminal_eval": float(result.eval_costs[:, -1].mean()),
        }
    (run_dir / "args.json").write_text(json.dumps(record, indent=2, default=str))
    msg = f"{run_name}: {record['timesteps']} steps in {wall:.1f} s"
    if "eval" in record:
        mean_j = record["eval"]["mean_J"]
        msg += f", true-dynamics mean J = {mean_j:.6g} on {args.eval_states} test states"
    print(msg)
    print(f"saved to {run_dir}")
    return 0


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value)
    except TypeError:
        return False
    return True


def _cmd_oracle(args: argparse.Namespace) -> int:
    from .oracle import solve_oracle

    torch.set_num_threads(args.threads)
    base, _ = split_variant(args.env)
    problem = env_problem(base, _env_kwargs(args))
    q0 = _test_states(problem, args.n_states, args.test_seed)
    restarts = args.restarts.split(",") if args.restarts else None
    res = solve_oracle(
        problem, q0, restarts=restarts, max_iters=args.max_iters, seed=args.seed, verbose=True
    )
    rep = res.report
    print(f"env {args.env} {problem!r}, {args.n_states} test states (seed {args.test_seed})")
    final_eval = float(res.rollout.eval_costs[:, -1].mean())
    print(f"oracle mean J = {res.mean_cost:.6g}; mean eval(q_T) = {final_eval:.6g}")
    print(
        f"restarts {rep['restarts']} -> mean J per restart "
        + ", ".join(f"{c:.6g}" for c in rep["restart_mean_costs"])
    )
    print(
        f"{rep['iterations']} iterations, {rep['objective_evaluations']} rollouts, "
        f"{rep['wall_s']:.1f} s; converged {rep['n_converged']}/{rep['n_states']} "
        f"(max projected gradient {rep['max_projected_grad_norm']:.2e})"
    )
    if args.json:
        out = {
            k: (v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in rep.items()
            if not isinstance(v, np.ndarray) or v.size <= 32
        }
        out["env"] = args.env
        out["problem"] = problem.config()
        Path(args.json).write_text(json.dumps(out, indent=2, default=str))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m pmp_agents.baselines``."""
    parser = argparse.ArgumentParser(
        prog="python -m pmp_agents.baselines", description=__doc__.split("\n\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--env", required=True, help=f"env id: {', '.join(ENV_IDS)}")
        p.add_argument("--horizon", type=float, default=None, help="problem horizon T")
        p.add_argument("--dt", type=float, default=None, help="control interval")
        p.add_argument("--substeps", type=int, default=None, help="RK4 substeps per interval")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--test-seed", type=int, default=0, help="seed of the test states")
        p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")

    train = sub.add_parser("train", help="train PPO or SAC with the YAML hyperparameters")
    common(train)
    train.add_argument("--algo", required=True, choices=sorted(ALGOS))
    train.add_argument("--observe-time", action="store_true", help="append t/T to observations")
    train.add_argument("--timesteps", type=int, default=None, help="default: YAML n_timesteps")
    train.add_argument("--out", default="runs/baselines", help="output folder")
    train.add_argument("--eval-states", type=int, default=2000, help="0 to skip evaluation")
    train.add_argument("--verbose", type=int, default=0)
    train.add_argument("--progress-bar", action="store_true")
    train.set_defaults(func=_cmd_train)

    oracle = sub.add_parser("oracle", help="trajectory-optimisation oracle on the test states")
    common(oracle)
    oracle.add_argument("--n-states", type=int, default=2000)
    oracle.add_argument("--restarts", default=None, help="comma-separated initial guesses")
    oracle.add_argument("--max-iters", type=int, default=None)
    oracle.add_argument("--json", default=None, help="write the report to this file")
    oracle.set_defaults(func=_cmd_oracle)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
