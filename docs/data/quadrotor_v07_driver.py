"""Quadrotor2D-cont with the v0.7 defaults (records: docs/data/quadrotor_v07.json).

Usage (from the repository root): python docs/data/quadrotor_v07_driver.py 0 1 2 3 4
Trains ``NeuralPMP(gym.make("Quadrotor2D-cont"), seed=s).learn()`` for each seed given (or
loads ``$QUAD_OUT/quad_v07_s{s}.zip``), then runs the true-dynamics closed loop on 200
validation states (rng 12345) and 2000 test states (rng 0). Gaps are against the stored
oracle means of docs/data/quadrotor_v06.json (the test oracle takes over an hour); the
per-state validation J* come from docs/data/quadrotor_oracle_s9.json.
"""

from __future__ import annotations

import json
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch

from pmp_agents import NeuralPMP
from pmp_agents.evaluation import rollout_model

OUT = os.environ.get("QUAD_OUT", "results/quad_v07")


def main(seeds: list[int]) -> None:
    os.makedirs(OUT, exist_ok=True)
    stored = json.load(open("docs/data/quadrotor_v06.json"))
    oracle_s9 = json.load(open("docs/data/quadrotor_oracle_s9.json"))
    val_star = np.array(oracle_s9["oracle_zero_lqr"]["J"])
    env = gym.make("Quadrotor2D-cont")
    pb = env.unwrapped.problem

    def states(n: int, seed: int) -> torch.Tensor:
        q0 = pb.sample_initial_states(n, "test", np.random.default_rng(seed))
        return torch.as_tensor(q0, dtype=torch.float64)

    qv, qt = states(200, 12345), states(2000, 0)
    for seed in seeds:
        path = f"{OUT}/quad_v07_s{seed}.zip"
        learn_s = None
        if os.path.exists(path):
            model = NeuralPMP.load(path, env=env)
        else:
            start = time.time()
            model = NeuralPMP(env, seed=seed).learn()
            learn_s = round(time.time() - start, 1)
            model.save(path)
        start = time.time()
        jv = rollout_model(model, pb, qv).total_cost.numpy()
        jt = rollout_model(model, pb, qt).total_cost.numpy()
        rec = {
            "seed": seed,
            "evals": int(model.access_counts["total"]),
            "learn_s": learn_s,
            "eval_s": round(time.time() - start, 1),
            "J_val": float(jv.mean()),
            "gap_val": float(jv.mean() / stored["oracle_val_mean"] - 1),
            "val_within2": int((jv <= 1.02 * val_star).sum()),
            "val_worst_ratio": float((jv / val_star).max()),
            "val_median_ratio": float(np.median(jv / val_star)),
            "J_test": float(jt.mean()),
            "gap_test": float(jt.mean() / stored["oracle_test_mean"] - 1),
            "J_test_max": float(jt.max()),
            "test_nonfinite": int((~np.isfinite(jt)).sum()),
        }
        print(json.dumps(rec), flush=True)
        with open(f"{OUT}/quad_v07.jsonl", "a") as fh:
            fh.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main([int(s) for s in sys.argv[1:]])
