"""Command line of pmp_agents.baselines: the RL rows through rl-baselines3-zoo, their
evaluation on the benchmark's test states, and the trajectory-optimisation oracle."""

from __future__ import annotations

import argparse
import json
import os
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pmp_agents.envs import ENV_IDS, VARIANT_IDS

_ZOO_SCRIPTS = ("train", "enjoy")

_EPILOG = """\
examples:
  # train SAC with t/T in the observation (zoo options; -n overrides n_timesteps)
  pmp-baselines train --algo sac --env Pendulum-cont-time --seed 0 -f logs
  # the same with the zoo's own script
  python -m rl_zoo3.train --algo sac --env Pendulum-cont-time --gym-packages pmp_agents \\
      --conf-file "$(pmp-baselines conf-file sac)"
  # tune PPO with Optuna (TPE sampler, median pruner, a study shared through sqlite)
  pmp-baselines train --algo ppo --env Pendulum-cont-time -optimize --n-trials 20 \\
      -n 50000 --n-evaluations 5 --sampler tpe --pruner median \\
      --storage sqlite:///ppo_pendulum.db --study-name ppo-pendulum
  # NeuralPMP through the zoo (only this CLI can pass --algo neuralpmp to the zoo)
  pmp-baselines train --algo neuralpmp --env Pendulum-cont -f logs
  # watch the latest run (the zoo's enjoy) and score it on the 2000 test states
  pmp-baselines enjoy --algo sac --env Pendulum-cont-time -f logs --no-render -n 200
  pmp-baselines evaluate --algo sac --env Pendulum-cont-time -f logs
  # the oracle's J on the test states
  pmp-baselines oracle --env MountainCar-cont --horizon 200 --dt 1 --substeps 2

env ids: {ids}
  "-time" ids append t/T to the observation (observe_time=True); MountainCar-cont-T200
  has horizon 200, dt 1, substeps 2. The YAML entries are keyed by these ids.

installed commands: pmp-baselines (this one, also python -m pmp_agents.baselines),
pmp-benchmark (the full benchmark), rl_zoo3 (the zoo's train/enjoy/plot scripts; add
--gym-packages pmp_agents and --conf-file there yourself).
"""

_ZOO_HELP = """\
{script} runs rl-baselines3-zoo's {script} script (python -m rl_zoo3.{script}) with
NeuralPMP registered as --algo neuralpmp, --gym-packages pmp_agents added, and, for train
with --algo ppo, sac or neuralpmp, --conf-file set to this package's YAML unless given.
All other options are the zoo's; its own option list follows.
"""


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults after every option's help; descriptions and examples kept as written."""


def _env_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    return {k: getattr(args, k) for k in ("horizon", "dt", "substeps") if getattr(args, k)}


def _test_states(problem: Any, n: int, seed: int) -> torch.Tensor:
    return problem.sample_initial_states(n, "test", np.random.default_rng(seed))


def _saved_env_kwargs(run_dir: Path, env_id: str) -> dict[str, Any]:
    """The ``env_kwargs`` a zoo run was trained with (its ``{env}/args.yml``), else {}."""
    import yaml

    path = run_dir / env_id / "args.yml"
    if not path.is_file():
        return {}
    with path.open() as fh:
        # the zoo writes this file with Python tags and reads it back the same way (enjoy.py)
        saved = yaml.load(fh, Loader=yaml.UnsafeLoader)  # noqa: S506
    return dict(saved.get("env_kwargs") or {})


def _cmd_evaluate(args: argparse.Namespace) -> int:
    import gymnasium as gym
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import get_model_path

    from pmp_agents.evaluation import rollout_model

    from .zoo import load_sb3

    torch.set_num_threads(args.threads)
    if args.model:
        model_path = Path(args.model)
        run_dir = model_path.parent
    else:
        try:
            _, found, log_path = get_model_path(
                args.exp_id, args.folder, args.algo, EnvironmentName(args.env), args.load_best
            )
        except (AssertionError, ValueError) as err:
            raise SystemExit(
                f"no {args.algo} run for {args.env} in {args.folder!r} (exp id {args.exp_id}): "
                f"{err}. To fix, pass the --folder (-f) used for training, or --model PATH."
            ) from err
        model_path, run_dir = Path(found), Path(log_path)
    env_kwargs = {**_saved_env_kwargs(run_dir, args.env), **_env_kwargs(args)}
    env = gym.make(args.env, **env_kwargs)
    problem, observe_time = env.unwrapped.problem, env.unwrapped.observe_time
    env.close()
    model = load_sb3(args.algo, model_path)
    q0 = _test_states(problem, args.n_states, args.test_seed)
    result = rollout_model(model, problem, q0, observe_time)
    record = {
        "model": str(model_path),
        "algo": args.algo,
        "env": args.env,
        "env_kwargs": env_kwargs,
        "observe_time": bool(observe_time),
        "n_states": args.n_states,
        "test_seed": args.test_seed,
        "num_timesteps": int(model.num_timesteps),
        "mean_J": float(result.total_cost.mean()),
        "mean_terminal_eval": float(result.eval_costs[:, -1].mean()),
    }
    print(
        f"{args.algo} {args.env} ({model_path}): true-dynamics mean J = {record['mean_J']:.6g}, "
        f"mean eval(q_T) = {record['mean_terminal_eval']:.6g} on {args.n_states} test states "
        f"(seed {args.test_seed})"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(record, indent=2, default=str))
    return 0


def _cmd_conf_file(args: argparse.Namespace) -> int:
    from .zoo import conf_file

    print(conf_file(args.algo))
    return 0


def _cmd_oracle(args: argparse.Namespace) -> int:
    from pmp_agents.envs import get_problem

    from .oracle import solve_oracle

    torch.set_num_threads(args.threads)
    base, fixed = VARIANT_IDS.get(args.env, (args.env, {}))
    fixed = {k: v for k, v in fixed.items() if k != "observe_time"}
    problem = get_problem(base, **{**fixed, **_env_kwargs(args)})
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


def _wrap(text: str) -> str:
    return textwrap.fill(text, width=88)


def _prog() -> str:
    name = os.path.basename(sys.argv[0])
    return name if name == "pmp-baselines" else "python -m pmp_agents.baselines"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``pmp-baselines`` / ``python -m pmp_agents.baselines``."""
    ids = ", ".join([*ENV_IDS, *VARIANT_IDS])
    parser = argparse.ArgumentParser(
        prog=_prog(),
        description=_wrap(
            "Baselines of pmp-agents. PPO, SAC and NeuralPMP train, tune (Optuna) and replay "
            "through rl-baselines3-zoo with this package's hyperparameters; evaluate scores a "
            "trained model on the benchmark's test states; oracle solves the test states by "
            "direct trajectory optimisation (the physical limit of every row)."
        ),
        epilog=_EPILOG.format(ids=ids),
        formatter_class=_HelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for script in _ZOO_SCRIPTS:
        sub.add_parser(
            script,
            help=f"rl-baselines3-zoo's {script} (options: pmp-baselines {script} --help)",
            add_help=False,
        )

    algos = ["ppo", "sac", "neuralpmp"]
    # fmt: off
    common = [
        (["--env"], dict(default="Pendulum-cont", choices=[*ENV_IDS, *VARIANT_IDS],
                         metavar="ENV", help="env id (see the list below the commands)")),
        (["--horizon"], dict(type=float, help="problem horizon T in time units (unset: the id's)")),
        (["--dt"], dict(type=float, help="control interval in time units (unset: the id's)")),
        (["--substeps"], dict(type=int, help="RK4 substeps per interval (unset: the id's)")),
        (["--n-states"], dict(type=int, default=2000, help="number of test states")),
        (["--test-seed"], dict(type=int, default=0, help="seed of the test states")),
        (["--threads"], dict(type=int, default=1, help="torch threads")),
        (["--json"], dict(help="also write the result to this JSON file")),
    ]
    commands = {
        "evaluate": (_cmd_evaluate, "true-dynamics mean J of a trained model on the test states",
            "Load a model trained by the zoo (the latest run in FOLDER/ALGO/ENV_n/ unless "
            "--exp-id or --model) and roll it out in the true dynamics from the benchmark's "
            "test states. The env kwargs it was trained with are read from the run's args.yml.",
            [*common,
             (["--algo"], dict(default="ppo", choices=algos, help="algorithm of the saved model")),
             (["-f", "--folder"], dict(default="logs", help="the zoo's log folder")),
             (["--exp-id"], dict(type=int, default=0, help="run ENV_n in the folder (0: latest)")),
             (["--load-best"], dict(action="store_true", help="load best_model.zip instead")),
             (["--model"], dict(help="path of a saved model (.zip) instead of the folder"))]),
        "oracle": (_cmd_oracle, "trajectory-optimisation oracle on the test states",
            "Direct optimisation of the piecewise-constant controls through the differentiable "
            "rollout (box-projected, with restarts) from every test state; prints its mean J.",
            [*common,
             (["--seed"], dict(type=int, default=0, help="seed of the random restarts")),
             (["--restarts"], dict(help="comma-separated initial guesses (unset: the oracle's)")),
             (["--max-iters"], dict(type=int, help="iterations per restart (unset: default)"))]),
        "conf-file": (_cmd_conf_file, "print the path of a zoo YAML of this package",
            "Print the path of this package's zoo YAML (for the zoo's --conf-file).",
            [(["algo"], dict(nargs="?", default="ppo", choices=algos, help="algorithm"))]),
    }
    # fmt: on
    for name, (func, summary, description, options) in commands.items():
        cmd = sub.add_parser(
            name, help=summary, description=_wrap(description), formatter_class=_HelpFormatter
        )
        for flags, kwargs in options:
            cmd.add_argument(*flags, **kwargs)
        cmd.set_defaults(func=func)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``pmp-baselines``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _ZOO_SCRIPTS:
        from .zoo import run_zoo_script

        if "-h" in argv[1:] or "--help" in argv[1:]:
            print(_ZOO_HELP.format(script=argv[0]))
        run_zoo_script(argv[0], argv[1:])
        return 0
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
