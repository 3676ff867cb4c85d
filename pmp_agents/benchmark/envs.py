"""Throughput of the envs: single-env ``step()`` and the batched torch rollout.

Run ``python -m pmp_agents.benchmark.envs`` (``--quick`` for a few-second run). It prints

1. single-env ``step()`` rate (steps/s, best of ``--repeats``) of every registered id through
   ``gymnasium.make`` (with Gymnasium's default wrappers, as SB3 sees it), next to
   Gymnasium's ``Pendulum-v1`` measured the same way on the same machine, and the ratio
   (target: ≥ 1/5 of ``Pendulum-v1``);
2. the batched rollout :func:`pmp_agents.envs.rollout` of ``B = 2000`` test states over the
   id's ``N`` control steps (20 for the paper's envs, 4 for ``LQR-uneven``): wall time without
   autograd, time of forward + backward of ``J`` w.r.t. the controls, and state-steps/s
   (target: 2000 × 20 in < 0.5 s).

Actions are drawn once, uniformly in the box, and cycled; episodes are reset when they end
(reset time counts). Nothing is written to disk unless ``--json PATH`` is given.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch

from pmp_agents.envs import ENV_IDS, get_problem, rollout

REFERENCE_ID = "Pendulum-v1"
STEP_RATIO_TARGET = 0.2
BATCH_TIME_TARGET_S = 0.5


def step_rates(env_ids: Sequence[str], n_steps: int, repeats: int, seed: int = 0):
    """Best-of-``repeats`` single-env ``step()`` rates in steps/s (resets included).

    The ids are timed round-robin within each repeat, so a load change on a shared machine
    hits all of them alike and the ratios stay meaningful.
    """
    rng = np.random.default_rng(seed)
    envs, actions = {}, {}
    for env_id in env_ids:
        env = gym.make(env_id)
        low, high = env.action_space.low, env.action_space.high
        envs[env_id] = env
        actions[env_id] = rng.uniform(low, high, size=(1024, *low.shape)).astype(np.float32)
    best = dict.fromkeys(env_ids, 0.0)
    for _ in range(repeats):
        for env_id, env in envs.items():
            acts = actions[env_id]
            env.reset(seed=seed)
            start = time.perf_counter()
            for i in range(n_steps):
                _, _, terminated, truncated, _ = env.step(acts[i & 1023])
                if terminated or truncated:
                    env.reset()
            best[env_id] = max(best[env_id], n_steps / (time.perf_counter() - start))
    for env in envs.values():
        env.close()
    return best


def batched_times(env_id: str, batch: int, repeats: int, seed: int = 0) -> dict[str, float]:
    """Best-of-``repeats`` wall times of one batched rollout (no grad; forward + backward)."""
    pb = get_problem(env_id)
    rng = np.random.default_rng(seed)
    q0 = pb.sample_initial_states(batch, "test", rng)
    u = torch.as_tensor(
        rng.uniform(pb._low_np, pb._high_np, size=(batch, pb.num_steps, pb.control_dim))
    )
    best_fwd = best_bwd = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        with torch.no_grad():
            rollout(pb, q0, controls=u)
        best_fwd = min(best_fwd, time.perf_counter() - start)
        uu = u.clone().requires_grad_(True)
        start = time.perf_counter()
        rollout(pb, q0, controls=uu, compute_eval=False).total_cost.sum().backward()
        best_bwd = min(best_bwd, time.perf_counter() - start)
    return {
        "batch": batch,
        "steps": pb.num_steps,
        "substeps": pb.substeps,
        "forward_s": best_fwd,
        "forward_backward_s": best_bwd,
        "state_steps_per_s": batch * pb.num_steps / best_fwd,
    }


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m pmp_agents.benchmark.envs", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--quick", action="store_true", help="short run (a few seconds)")
    parser.add_argument("--steps", type=int, default=None, help="env steps per repeat")
    parser.add_argument("--repeats", type=int, default=None, help="repeats (best is kept)")
    parser.add_argument("--batch", type=int, default=2000, help="states in the batched rollout")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--json", default=None, help="also write the numbers to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    n_steps = args.steps or (3_000 if args.quick else 30_000)
    repeats = args.repeats or (2 if args.quick else 5)

    rates = step_rates([REFERENCE_ID, *ENV_IDS], n_steps, repeats)
    ref_rate = rates[REFERENCE_ID]
    results: dict = {
        "protocol": {
            "steps_per_repeat": n_steps,
            "repeats": repeats,
            "batch": args.batch,
            "torch_threads": args.threads,
            "torch": torch.__version__,
            "gymnasium": gym.__version__,
            "python": platform.python_version(),
            "machine": platform.machine(),
        },
        "reference": {"id": REFERENCE_ID, "steps_per_s": ref_rate},
        "envs": {},
    }
    print(
        f"single-env step() via gymnasium.make, best of {repeats} x {n_steps} steps (round-robin)"
    )
    print(f"{'id':<18}{'steps/s':>10}{'ratio':>8}   (target ratio >= {STEP_RATIO_TARGET:g})")
    print(f"{REFERENCE_ID:<18}{ref_rate:>10.0f}{1.0:>8.2f}")
    for env_id in ENV_IDS:
        rate = rates[env_id]
        ratio = rate / ref_rate
        ok = "ok" if ratio >= STEP_RATIO_TARGET else "SLOW"
        print(f"{env_id:<18}{rate:>10.0f}{ratio:>8.2f}   {ok}")
        results["envs"][env_id] = {"steps_per_s": rate, "ratio_to_reference": ratio}

    print(f"\nbatched rollout, B = {args.batch} test states, float64, best of {repeats}")
    print(
        f"{'id':<18}{'N':>4}{'sub':>5}{'no-grad s':>11}{'fwd+bwd s':>11}{'state-steps/s':>15}"
        f"   (target {args.batch} x 20 < {BATCH_TIME_TARGET_S:g} s)"
    )
    for env_id in ENV_IDS:
        res = batched_times(env_id, args.batch, repeats)
        ok = "ok" if res["forward_s"] < BATCH_TIME_TARGET_S else "SLOW"
        print(
            f"{env_id:<18}{res['steps']:>4}{res['substeps']:>5}{res['forward_s']:>11.4f}"
            f"{res['forward_backward_s']:>11.4f}{res['state_steps_per_s']:>15.3g}   {ok}"
        )
        results["envs"][env_id]["batched"] = res
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
        print(f"\nwrote {args.json}")
    return results


if __name__ == "__main__":
    main()
