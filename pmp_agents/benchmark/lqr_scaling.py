"""Study: how NeuralPMP, the oracle and PPO scale with the state dimension n (``LQR-n*``).

On ``LQR-n2`` … ``LQR-n64`` (random LQR, ``n`` states, ``m = n/2`` controls, ``T = 2``,
``dt = 0.05``, 40 steps; exact optimum ``problem.riccati_optimum(q0)``) it measures, per n:

* **NeuralPMP** (``NeuralPMP(id, seed=s).learn(B)``; ``B`` counts evaluations of ``f``,
  SPEC §8) at the default budget (``learn()``) and at multiples of the default's counted
  total: the true-dynamics gap ``J/J* − 1`` on validation states (test distribution, rng
  seed 12345) at the end of every run and along a log grid of budgets
  (:class:`~pmp_agents.benchmark.curves.CurveCallback`, phase 1), the counted evaluations
  at which that gap first goes ≤ 1 %, the test gap (rng seed 0, reported only), ``learn``
  wall time, ``predict`` latency per step (one observation at a time along episodes, the
  recurrent state carried) and the peak resident memory of the run's own process;
* **the oracle** (:func:`pmp_agents.baselines.solve_oracle`): wall time and its gap to
  the Riccati optimum on the test states;
* **PPO** (Stable-Baselines3 through the project's zoo wrapper, the ``Pendulum-cont`` entry
  of ``pmp_agents/baselines/hyperparams/ppo.yml``, observing ``(q, t/T)``), up to a cap of
  ``f`` evaluations (env steps × :func:`~pmp_agents.benchmark.curves.f_evals_per_step`): the
  evaluations at which its validation gap first goes ≤ 1 %, or the best gap it reaches;

and fits the growth exponent of evaluations-to-1 % in n (least squares on log–log, over the
n that reached 1 %).

Every run is one subprocess (one torch thread), run one at a time; its record is cached
under ``--out/records`` so an interrupted study resumes, and ``results.json`` collects all
records with the git commit that produced each. Run::

    python -m pmp_agents.benchmark.lqr_scaling --ns 2 4 8 16 32 64 --seeds 0 \\
        --out runs/lqr_scaling --docs docs/lqr_scaling.md

``--from-json docs/lqr_scaling/results.json --docs docs/lqr_scaling.md`` re-renders the page
(and its figure ``docs/lqr_scaling/scaling.png``) without rerunning; ``--quick`` is a smoke
run with tiny budgets (used by the tests), not a result.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "evals_to_target",
    "fit_exponent",
    "log_grid",
    "main",
    "render_page",
    "run_job",
    "summarise",
]

TARGET_GAP = 0.01  #: the gap J/J* − 1 that counts as "reached"
VAL_SEED, TEST_SEED = 12345, 0
#: the PPO entry of ppo.yml used for every LQR-n (the project's tuned default settings)
PPO_SOURCE_ENTRY = "Pendulum-cont"


# ===================================================================== pure helpers
def fit_exponent(ns: Sequence[float], values: Sequence[float]) -> dict[str, Any] | None:
    """Least-squares fit of ``log values = log c + k·log n``.

    :param ns: sizes ``n`` (> 0).
    :param values: the measured quantity at each ``n`` (> 0), e.g. evaluations to 1 %.
    :return: ``{"exponent": k, "prefactor": c, "r2": R², "ns": [...], "points": m}``, or
        None with fewer than two distinct ``n``.
    """
    x = np.log(np.asarray(ns, dtype=float))
    y = np.log(np.asarray(values, dtype=float))
    if x.shape != y.shape:
        raise ValueError(f"ns and values must have the same length; got {x.shape}, {y.shape}.")
    if len(np.unique(x)) < 2:
        return None
    k, log_c = np.polyfit(x, y, 1)
    resid = y - (log_c + k * x)
    ss_tot = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - float((resid**2).sum()) / ss_tot if ss_tot > 0 else 1.0
    return {
        "exponent": float(k),
        "prefactor": float(math.exp(log_c)),
        "r2": r2,
        "ns": [float(n) for n in ns],
        "points": int(len(x)),
    }


def evals_to_target(points: Sequence[tuple[int, float | None]], target: float = TARGET_GAP):
    """The smallest counted evaluation total whose gap is ≤ ``target`` (None: never).

    :param points: ``(counted f evaluations, gap J/J* − 1)`` pairs, in any order; a None gap
        (non-finite J) never counts.
    """
    hits = [int(f) for f, gap in points if gap is not None and gap <= target]
    return min(hits) if hits else None


def log_grid(start: int, stop: int, per_octave: int = 2) -> list[int]:
    """Budgets from ``start`` to ``stop`` (both included), ``per_octave`` points per doubling."""
    if start < 1 or stop < start:
        raise ValueError(f"need 1 <= start <= stop; received start={start}, stop={stop}.")
    count = max(1, math.ceil(per_octave * math.log2(stop / start)))
    grid = np.unique(np.round(np.geomspace(start, stop, count + 1)).astype(int))
    return [int(b) for b in grid]


def eval_states(n: int, state_budget: int, low: int, high: int) -> int:
    """Validation (and test) states per size: ``state_budget / n`` clipped to ``[low, high]``
    (NeuralPMP's closed-loop evaluation costs grow steeply with n)."""
    return int(min(high, max(low, state_budget // n)))


def git_commit() -> dict[str, Any]:
    """The repository's HEAD and whether the working tree differs from it."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root, capture_output=True, text=True, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": head, "dirty": bool(dirty)}


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import stable_baselines3

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch_threads": 1,
        "platform": platform.platform(),
    }


def _peak_rss_mib() -> float:
    """Peak resident set size of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ===================================================================== one run
def _states(problem, n_val: int, n_test: int) -> dict[str, torch.Tensor]:
    return {
        "val": problem.sample_initial_states(n_val, "test", np.random.default_rng(VAL_SEED)),
        "test": problem.sample_initial_states(n_test, "test", np.random.default_rng(TEST_SEED)),
    }


def _gap(j: float | None, j_star: float) -> float | None:
    return None if j is None or not np.isfinite(j) else float(j / j_star - 1.0)


def _mean_cost(model, problem, q0, observe_time: bool = False) -> float | None:
    from pmp_agents.evaluation import rollout_model

    val = float(rollout_model(model, problem, q0, observe_time=observe_time).total_cost.mean())
    return val if np.isfinite(val) else None


def predict_latency_ms(model, problem, q0: torch.Tensor, observe_time: bool = False) -> float:
    """Median wall time of one ``predict`` call on one observation, along whole episodes.

    Each episode starts from a row of ``q0`` and is stepped in the true dynamics with the
    env's own integrator; the recurrent ``state`` is carried between calls and
    ``episode_start`` is True at ``k = 0`` only (as SB3's ``evaluate_policy`` does).
    """
    from pmp_agents.envs import ControlEnv

    env = ControlEnv(problem, observe_time=observe_time)
    times = []
    for i in range(q0.shape[0]):
        obs, _ = env.reset(options={"state": q0[i].numpy()})
        state, start, done = None, np.ones(1, dtype=bool), False
        while not done:
            tic = time.perf_counter()
            action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
            times.append(time.perf_counter() - tic)
            obs, _, terminated, truncated, _ = env.step(action)
            start, done = np.zeros(1, dtype=bool), terminated or truncated
    return 1000.0 * float(np.median(times))


class _Curve:
    """A CurveCallback on validation states whose records also carry the gap."""

    @staticmethod
    def make(problem, q0, budgets, f_per_timestep=1, observe_time=False):
        from pmp_agents.benchmark.curves import CurveCallback

        return CurveCallback(problem, q0, budgets, f_per_timestep, observe_time)

    @staticmethod
    def points(cb, j_star: float) -> dict[str, list]:
        curve = {k: list(v) for k, v in cb.curve.items()}
        curve["gap"] = [_gap(j, j_star) for j in curve["J"]]
        return curve


def _run_neuralpmp(job: dict[str, Any]) -> dict[str, Any]:
    from pmp_agents import NeuralPMP
    from pmp_agents.benchmark.learners import QUICK_NEURALPMP
    from pmp_agents.envs import get_problem

    problem = get_problem(job["env_id"])
    sets = _states(problem, job["n_val"], job["n_test"])
    j_star = {k: float(problem.riccati_optimum(q0).cost.mean()) for k, q0 in sets.items()}
    # --quick: the benchmark's small schedules and a few phase-1 iterations (a smoke run)
    overrides = {**QUICK_NEURALPMP, "forward_iterations": 6} if job.get("quick") else {}
    rss_before = _peak_rss_mib()
    model = NeuralPMP(job["env_id"], seed=job["seed"], verbose=0, **overrides)
    budget = job["budget"]
    cb = None
    if job.get("curve_grid"):
        cb = _Curve.make(problem, sets["val"], job["curve_grid"])
    tic = time.perf_counter()
    model.learn(total_timesteps=budget, callback=cb)
    wall = time.perf_counter() - tic
    learn_s = wall - (cb.eval_time_s if cb is not None else 0.0)
    if cb is not None:  # the points reached at the very end (no on_step after them)
        cb.model = cb.model or model
        cb.check()
    rss_after_learn = _peak_rss_mib()
    rec: dict[str, Any] = {
        "f_evals": int(model.access_counts["total"]),
        "num_timesteps": int(model.num_timesteps),
        "access_counts": {k: int(v) for k, v in dict(model.access_counts).items()},
        "learn_s": learn_s,
        "learn_wall_s": wall,
        "completed_phases": list(getattr(model, "completed_phases", [])),
        "control_mode": getattr(model, "control_mode", None),
        "J_star": j_star,
    }
    for name, q0 in sets.items():
        j = _mean_cost(model, problem, q0)
        rec[f"J_{name}"], rec[f"gap_{name}"] = j, _gap(j, j_star[name])
    if cb is not None:
        rec["curve"] = _Curve.points(cb, j_star["val"])
    rec["predict_ms_per_step"] = predict_latency_ms(
        model, problem, sets["test"][: job["n_latency"]]
    )
    rec["peak_rss_mib"] = _peak_rss_mib()
    rec["rss_before_model_mib"] = rss_before
    rec["peak_rss_learn_mib"] = rss_after_learn
    return rec


def _ppo_yaml(env_id: str, path: Path) -> dict[str, Any]:
    """Write a zoo YAML whose entry for ``env_id`` observing ``t/T`` (the zoo's key, e.g.
    ``LQR-n8-time``) is the project's PPO default entry."""
    import yaml

    from pmp_agents.baselines.zoo import conf_file, zoo_env_id

    with open(conf_file("ppo")) as fh:
        table = yaml.safe_load(fh)
    entry = dict(table[PPO_SOURCE_ENTRY])
    key, _ = zoo_env_id(env_id, observe_time=True)
    path.write_text(yaml.safe_dump({key: entry, env_id: entry}))
    return entry


def _run_ppo(job: dict[str, Any]) -> dict[str, Any]:
    from pmp_agents.baselines.zoo import train_sb3
    from pmp_agents.benchmark.curves import f_evals_per_step
    from pmp_agents.envs import get_problem

    problem = get_problem(job["env_id"])
    sets = _states(problem, job["n_val"], job["n_test"])
    j_star = {k: float(problem.riccati_optimum(q0).cost.mean()) for k, q0 in sets.items()}
    fps = f_evals_per_step(problem)
    steps = max(1, job["cap_f_evals"] // fps)
    cb = _Curve.make(problem, sets["val"], job["curve_grid"], fps, observe_time=True)
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "ppo.yml"
        entry = _ppo_yaml(job["env_id"], conf)
        overrides = {"n_steps": 16, "batch_size": 32} if job.get("quick") else None
        tic = time.perf_counter()
        model = train_sb3(
            "ppo", job["env_id"], observe_time=True, seed=job["seed"], total_timesteps=steps,
            callback=cb, config=str(conf), overrides=overrides,
        )  # fmt: skip
        cb.check()
        wall = time.perf_counter() - tic
    rec: dict[str, Any] = {
        "f_per_step": fps,
        "env_steps": int(model.num_timesteps),
        "f_evals": int(model.num_timesteps) * fps,
        "hyperparams": {k: str(v) for k, v in entry.items()},
        "learn_s": wall - cb.eval_time_s,
        "learn_wall_s": wall,
        "J_star": j_star,
        "curve": _Curve.points(cb, j_star["val"]),
    }
    for name, q0 in sets.items():
        j = _mean_cost(model, problem, q0, observe_time=True)
        rec[f"J_{name}"], rec[f"gap_{name}"] = j, _gap(j, j_star[name])
    lat = sets["test"][: job["n_latency"]]
    rec["predict_ms_per_step"] = predict_latency_ms(model, problem, lat, observe_time=True)
    rec["peak_rss_mib"] = _peak_rss_mib()
    return rec


def _run_oracle(job: dict[str, Any]) -> dict[str, Any]:
    from pmp_agents.baselines import solve_oracle
    from pmp_agents.envs import get_problem

    problem = get_problem(job["env_id"])
    q0 = _states(problem, 1, job["n_test"])["test"]
    tic = time.perf_counter()
    riccati = problem.riccati_optimum(q0)
    riccati_s = time.perf_counter() - tic
    kwargs = {"max_iters": 20, "restarts": 1} if job.get("quick") else {}
    tic = time.perf_counter()
    result = solve_oracle(problem, q0, **kwargs)
    wall = time.perf_counter() - tic
    j, j_star = float(result.total_cost.mean()), float(riccati.cost.mean())
    return {
        "oracle_s": wall,
        "riccati_s": riccati_s,
        "J_test": j,
        "J_star": {"test": j_star},
        "gap_test": _gap(j, j_star),
        "peak_rss_mib": _peak_rss_mib(),
    }


RUNNERS = {"neuralpmp": _run_neuralpmp, "ppo": _run_ppo, "oracle": _run_oracle}


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Run one job in this process and return its record (job fields included)."""
    torch.set_num_threads(1)
    from pmp_agents.envs import get_problem

    tic = time.perf_counter()
    rec = {**job, "n": int(get_problem(job["env_id"]).state_dim), **git_commit()}
    try:
        rec.update(RUNNERS[job["kind"]](job))
    except Exception as err:  # a failed run is a result: keep it, say why
        rec["error"] = f"{type(err).__name__}: {err}"
    rec["job_s"] = time.perf_counter() - tic
    return rec


def _job_name(job: dict[str, Any]) -> str:
    tag = {"neuralpmp": f"x{job.get('multiple')}", "ppo": f"cap{job.get('cap_f_evals')}"}
    extra = tag.get(job["kind"], "")
    return f"{job['env_id']}__{job['kind']}__seed{job.get('seed', 0)}__{extra}".rstrip("_")


def _execute(job: dict[str, Any], records_dir: Path, subprocess_per_run: bool, log) -> dict:
    """Run a job (cached by name) in a subprocess of its own, or here."""
    path = records_dir / f"{_job_name(job)}.json"
    if path.exists():
        rec = json.loads(path.read_text())
        if "error" not in rec and {k: rec.get(k) for k in job} == job:
            log(f"cached: {path.name}")
            return rec
    log(f"running: {path.name} ...")
    tic = time.perf_counter()
    if subprocess_per_run:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        cmd = [sys.executable, "-m", "pmp_agents.benchmark.lqr_scaling", "--job", json.dumps(job)]
        cmd += ["--job-out", str(path)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0 or not path.exists():
            rec = {**job, "error": f"subprocess exit {proc.returncode}: {proc.stderr[-2000:]}"}
            path.write_text(json.dumps(rec, indent=1))
    else:
        path.write_text(json.dumps(run_job(job), indent=1))
    rec = json.loads(path.read_text())
    log(
        f"  done in {time.perf_counter() - tic:.0f} s"
        + (f": {rec['error']}" if "error" in rec else "")
    )
    return rec


# ===================================================================== the study
def run_study(args: argparse.Namespace, log=print) -> dict[str, Any]:
    out: Path = args.out
    records_dir = out / "records"
    records_dir.mkdir(parents=True, exist_ok=True)
    sub = not args.in_process

    def common(n: int) -> dict[str, Any]:
        size = eval_states(n, args.eval_state_budget, args.n_eval_min, args.n_eval_max)
        out = {"n_val": size, "n_test": size, "n_latency": args.n_latency}
        return {**out, "quick": True} if args.quick else out

    records = []
    # 1. NeuralPMP at the default budget, then at multiples of its counted total; every run
    #    records its phase-1 learning curve on one fixed grid (the points its count reaches)
    grid = log_grid(args.curve_start, args.curve_stop, args.curve_per_octave)
    npmp_ns = [n for n in args.ns if args.neuralpmp_max_n is None or n <= args.neuralpmp_max_n]
    for n in [] if args.skip_neuralpmp else npmp_ns:
        for seed in args.seeds:
            env_id = f"LQR-n{n}"
            base = {"kind": "neuralpmp", "env_id": env_id, "seed": seed, **common(n)}
            if n <= args.curve_max_n:
                base["curve_grid"] = grid
            default = _execute({**base, "multiple": 1, "budget": None}, records_dir, sub, log)
            records.append(default)
            if "error" in default:
                continue
            for mult in (
                args.multiples if args.multiples_ns is None or n in args.multiples_ns else []
            ):
                job = {**base, "multiple": mult, "budget": int(mult * default["f_evals"])}
                records.append(_execute(job, records_dir, sub, log))
    # 2. the oracle
    if not args.skip_oracle:
        for n in args.ns:
            job = {"kind": "oracle", "env_id": f"LQR-n{n}", "seed": 0,
                   "n_test": common(n)["n_test"]}  # fmt: skip
            if args.quick:
                job["quick"] = True
            records.append(_execute(job, records_dir, sub, log))
    # 3. PPO up to the cap (and the extra runs N:CAP at larger caps)
    extra = [(int(n), int(float(cap))) for n, cap in (x.split(":") for x in args.ppo_extra)]
    for n, cap in [(n, int(args.ppo_cap)) for n in args.ppo_ns] + extra:
        for seed in args.ppo_seeds:
            grid = log_grid(min(args.curve_start, cap), cap, args.curve_per_octave)
            job = {"kind": "ppo", "env_id": f"LQR-n{n}", "seed": seed, "cap_f_evals": cap,
                   "curve_grid": grid, **common(n)}  # fmt: skip
            records.append(_execute(job, records_dir, sub, log))
    # every record on disk (earlier invocations included), newest first per name
    all_records = [json.loads(p.read_text()) for p in sorted(records_dir.glob("*.json"))]
    results = {
        "protocol": protocol(args),
        "machine": machine(),
        "git": git_commit(),
        "command": "python -m pmp_agents.benchmark.lqr_scaling " + " ".join(args.argv),
        "records": all_records,
    }
    results["summary"] = summarise(all_records)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    return results


def protocol(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "ns": list(args.ns), "seeds": list(args.seeds), "multiples": list(args.multiples),
        "eval_states": {n: eval_states(n, args.eval_state_budget, args.n_eval_min,
                                       args.n_eval_max) for n in sorted({*args.ns, *args.ppo_ns})},
        "n_latency": args.n_latency, "curve_max_n": args.curve_max_n,
        "multiples_ns": args.multiples_ns,
        "val_seed": VAL_SEED, "test_seed": TEST_SEED, "target_gap": TARGET_GAP,
        "curve_start": args.curve_start, "curve_stop": args.curve_stop,
        "curve_per_octave": args.curve_per_octave,
        "ppo_ns": list(args.ppo_ns), "ppo_seeds": list(args.ppo_seeds),
        "ppo_cap_f_evals": int(args.ppo_cap), "ppo_extra": list(args.ppo_extra),
        "neuralpmp_max_n": args.neuralpmp_max_n,
        "ppo_entry": PPO_SOURCE_ENTRY, "quick": bool(args.quick),
    }  # fmt: skip


# ===================================================================== summary
def _neuralpmp_points(recs: list[dict[str, Any]]) -> list[tuple[int, float | None]]:
    """Every (counted evaluations, validation gap) measured for one n and seed: the end of
    each run and each curve point (phase 1 of a larger run, at the count it was taken)."""
    points = []
    for r in recs:
        if "error" in r:
            continue
        points.append((r["f_evals"], r["gap_val"]))
        curve = r.get("curve") or {}
        points += list(zip(curve.get("f_evals", []), curve.get("gap", []), strict=True))
    return points


RUN_FIELDS = ("seed", "multiple", "budget", "f_evals", "gap_val", "gap_test", "learn_s",
              "peak_rss_mib", "error")  # fmt: skip


def _median(xs):
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per n: the table's numbers (medians over seeds where several) and the exponent fits."""
    by_n: dict[int, dict[str, Any]] = {}
    for r in records:
        by_n.setdefault(int(r["n"]), {}).setdefault(r["kind"], []).append(r)
    rows = []
    for n in sorted(by_n):
        kinds = by_n[n]
        row: dict[str, Any] = {"n": n}
        npmp = kinds.get("neuralpmp", [])
        seeds = sorted({r["seed"] for r in npmp})
        hits_end, hits_any = [], []
        for seed in seeds:
            mine = [r for r in npmp if r["seed"] == seed and "error" not in r]
            hits_any.append(evals_to_target(_neuralpmp_points(mine)))
            ends = [(r["f_evals"], r["gap_val"]) for r in mine]
            hits_end.append(evals_to_target(ends))
        defaults = [r for r in npmp if r.get("multiple") == 1 and "error" not in r]
        row["neuralpmp"] = {
            "seeds": seeds,
            "errors": [r["error"] for r in npmp if "error" in r],
            "evals_to_1pct": hits_any,  # per seed, curve points included
            "evals_to_1pct_end_of_run": hits_end,  # per seed, final models only
            "default_f_evals": _median([r["f_evals"] for r in defaults]),
            "default_gap_val": _median([r["gap_val"] for r in defaults]),
            "default_gap_test": _median([r["gap_test"] for r in defaults]),
            "default_learn_s": _median([r["learn_s"] for r in defaults]),
            "predict_ms_per_step": _median([r["predict_ms_per_step"] for r in defaults]),
            "peak_rss_mib": _median([r["peak_rss_mib"] for r in defaults]),
            "rss_before_model_mib": _median([r["rss_before_model_mib"] for r in defaults]),
            "peak_rss_learn_mib": _median([r.get("peak_rss_learn_mib") for r in defaults]),
            "runs": [
                {k: r.get(k) for k in RUN_FIELDS}
                for r in sorted(npmp, key=lambda r: (r["seed"], r.get("multiple") or 0))
            ],
        }
        oracle = [r for r in kinds.get("oracle", []) if "error" not in r]
        if oracle:
            row["oracle"] = {k: oracle[0][k] for k in ("oracle_s", "riccati_s", "gap_test")}
        ppo = kinds.get("ppo", [])
        if ppo:  # the largest cap run for this n (its curve contains the smaller caps')
            ppo = [r for r in ppo if r["cap_f_evals"] == max(x["cap_f_evals"] for x in ppo)]
            ok = [r for r in ppo if "error" not in r]
            best = [min([g for g in r["curve"]["gap"] if g is not None], default=None) for r in ok]
            row["ppo"] = {
                "seeds": [r["seed"] for r in ok],
                "errors": [r["error"] for r in ppo if "error" in r],
                "cap_f_evals": ppo[0]["cap_f_evals"],
                "evals_to_1pct": [
                    evals_to_target(
                        list(zip(r["curve"]["f_evals"], r["curve"]["gap"], strict=True))
                    )
                    for r in ok
                ],  # fmt: skip
                "best_gap_val": best,
                "final_gap_test": [r["gap_test"] for r in ok],
                "learn_s": _median([r["learn_s"] for r in ok]),
                "predict_ms_per_step": _median([r["predict_ms_per_step"] for r in ok]),
                "peak_rss_mib": _median([r["peak_rss_mib"] for r in ok]),
            }
        rows.append(row)
    fits = {}
    for algo in ("neuralpmp", "ppo"):
        reached, missed = [], []
        for row in rows:
            if algo not in row or not row[algo].get("seeds"):
                continue
            hits = row[algo]["evals_to_1pct"]
            if hits and all(h is not None for h in hits):
                reached.append((row["n"], float(np.median(hits))))
            else:
                missed.append(row["n"])
        fit = fit_exponent([n for n, _ in reached], [v for _, v in reached]) if reached else None
        fits[algo] = {"fit": fit, "reached": [n for n, _ in reached], "missed": missed}
    return {"rows": rows, "fits": fits}


# ===================================================================== the page
def _fmt_int(x) -> str:
    return "–" if x is None else f"{int(x):,}"


def _fmt_pct(x) -> str:
    if x is None:
        return "–"
    return f"{100 * x:+.2f} %" if abs(x) >= 5e-5 else f"{100 * x:+.1e} %"


def _fmt_f(x, spec=".1f") -> str:
    return "–" if x is None else format(x, spec)


def _hits(hits: list) -> str:
    if not hits:
        return "–"
    return " / ".join("not reached" if h is None else f"{h:,}" for h in hits)


def plot(summary: dict[str, Any], path: Path) -> None:
    """Log–log: evaluations to 1 % against n (with the fits), and learn wall time against n."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for algo, label, color in (("neuralpmp", "NeuralPMP", "C0"), ("ppo", "PPO (q, t/T)", "C1")):
        pts = [(r["n"], h) for r in rows if algo in r for h in r[algo]["evals_to_1pct"] if h]
        if pts:
            ax1.loglog(*zip(*pts, strict=True), "o", color=color, label=f"{label}: ≤ 1 %")
        miss = [r["n"] for r in rows if algo in r and None in r[algo]["evals_to_1pct"]]
        if miss:
            cap = [
                r[algo].get("cap_f_evals") or max(x["f_evals"] or 0 for x in r[algo]["runs"])
                for r in rows
                if r["n"] in miss
            ]
            ax1.loglog(miss, cap, "x", color=color, ms=9, label=f"{label}: not reached by")
        fit = summary["fits"][algo]["fit"]
        if fit:
            xs = np.geomspace(min(fit["ns"]), max(fit["ns"]), 20)
            ax1.loglog(xs, fit["prefactor"] * xs ** fit["exponent"], "--", color=color,
                       label=f"fit: ∝ n^{fit['exponent']:.2f}")  # fmt: skip
    ax1.set_xlabel("n (states)")
    ax1.set_ylabel("counted evaluations of f to gap ≤ 1 %")
    ax1.legend(fontsize=7)
    ax1.grid(True, which="both", alpha=0.3)
    series = (
        ("neuralpmp", "default_learn_s", "NeuralPMP learn() (default budget)", "C0"),
        ("ppo", "learn_s", "PPO learn (to its cap)", "C1"),
        ("oracle", "oracle_s", "oracle solve (its test states)", "C2"),
    )
    for algo, key, label, color in series:
        pts = [(r["n"], r[algo][key]) for r in rows if algo in r and r[algo].get(key)]
        if pts:
            ax2.loglog(*zip(*pts, strict=True), "o-", color=color, label=label)
    ax2.set_xlabel("n (states)")
    ax2.set_ylabel("wall time (s, one thread)")
    ax2.legend(fontsize=7)
    ax2.grid(True, which="both", alpha=0.3)
    for ax in (ax1, ax2):
        ns = [r["n"] for r in rows]
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def observations(summary: dict[str, Any]) -> list[str]:
    """One line per n: NeuralPMP's default gap against 1 % and its best curve point."""
    out = []
    for row in summary["rows"]:
        a = row["neuralpmp"]
        if not a["seeds"]:
            out.append(f"* n = {row['n']}: no NeuralPMP run recorded.")
            continue
        best = [(r["gap_val"], r["f_evals"], r["multiple"]) for r in a["runs"] if r.get("gap_val")]
        gap, evals, mult = min(best) if best else (None, None, None)
        verdict = "reached" if all(h is not None for h in a["evals_to_1pct"]) else "did not reach"
        out.append(
            f"* n = {row['n']}: NeuralPMP {verdict} 1 % (default budget: validation gap "
            f"{_fmt_pct(a['default_gap_val'])}; best end of run {_fmt_pct(gap)} at "
            f"{_fmt_int(evals)} evaluations)."
        )
    return out


def curve_table(records: list[dict[str, Any]]) -> list[str]:
    """Markdown: every run's validation gap along its learning curve, each point in the
    column of the nearest ``8000·2^k`` (PPO's grids end at its cap, so they differ slightly;
    for PPO only the largest cap per n, whose curve contains the smaller caps')."""
    runs = [r for r in records if r.get("curve") and "error" not in r]
    caps = {}
    for r in runs:
        if r["kind"] == "ppo":
            caps[r["n"]] = max(caps.get(r["n"], 0), r["cap_f_evals"])
    runs = [r for r in runs if r["kind"] != "ppo" or r["cap_f_evals"] == caps[r["n"]]]
    if not runs:
        return []
    start = min(b for r in runs for b in r["curve"]["budget"])

    def column(budget: int) -> int:
        return round(math.log2(budget / start))

    cols = sorted({column(b) for r in runs for b in r["curve"]["budget"]})
    head = "| run | " + " | ".join(f"≈ {start * 2**c:,}" for c in cols) + " | end of run |"
    lines = ["", "### Learning curves: validation gap at counted f evaluations", "",
             "NeuralPMP: phase 1 as it stands; PPO: its policy at that count (columns: the "
             "nearest power-of-two multiple of the first point).", "",
             head, "|---|" + "---|" * (len(cols) + 1)]  # fmt: skip
    order = {"neuralpmp": 0, "ppo": 1}
    for r in sorted(runs, key=lambda r: (order[r["kind"]], r["n"], r.get("multiple") or 0)):
        at = {column(b): g for b, g in zip(r["curve"]["budget"], r["curve"]["gap"], strict=True)}
        name = f"{'NeuralPMP' if r['kind'] == 'neuralpmp' else 'PPO'} n={r['n']}"
        if r["kind"] == "neuralpmp":
            name += " default" if r.get("multiple") == 1 else f" {r['multiple']:g}×"
        cells = ["" if c not in at else _fmt_pct(at[c]) for c in cols]
        end = f"{_fmt_pct(r['gap_val'])} at {r['f_evals']:,}"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {end} |")
    return lines


def render_page(results: dict[str, Any], docs: Path, json_rel: str, figure_rel: str) -> str:
    """The markdown page (also written to ``docs``)."""
    s = summarise(results["records"])
    p, m = results["protocol"], results["machine"]
    commits = sorted({(r.get("commit") or "?")[:10] + ("+dirty" if r.get("dirty") else "")
                      for r in results["records"]})  # fmt: skip
    lines = [
        "# LQR-n scaling: NeuralPMP, the oracle and PPO against the state dimension n",
        "",
        f"*Generated by `{results['command']}`; do not edit by hand. Raw records: "
        f"[`{json_rel}`]({json_rel}); `--from-json {Path(docs).parent / json_rel}` re-renders "
        f"this page. Code: git {', '.join(commits)} (per record in the JSON).*",
    ]
    if p.get("quick"):
        lines += ["", "**Quick mode: tiny budgets, a smoke test of the script, not a result.**"]
    lines += [
        "",
        "## Protocol",
        "",
        "* Problems `LQR-n{n}` (random LQR, n states, m = n/2 controls, T = 2, dt = 0.05, 40 "
        "steps). Gap = J/J* − 1 with J the mean true-dynamics cost of the closed-loop model "
        "(`pmp_agents.evaluation.rollout_model`, the env's RK4) and J* the exact Riccati optimum "
        "(`problem.riccati_optimum`) on the same states.",
        "* Validation states: the test distribution, rng seed "
        f'{p["val_seed"]} (every "reached 1 %" is decided on them); test states: rng seed '
        f"{p['test_seed']} (reported only). As many of each per n (n: states) = "
        + ", ".join(f"{n}: {k}" for n, k in p["eval_states"].items())
        + " — fewer at large n because NeuralPMP's closed-loop evaluation (its "
        "`sweep_feedback` controller) costs ≈ 0.03 / 0.13 / 0.28 / 1.1 s per state-episode at "
        "n = 4 / 8 / 16 / 32 on this machine.",
        f"* NeuralPMP (on n ≤ {p.get('neuralpmp_max_n') or max(p['ns'])}): "
        "`NeuralPMP(id, seed=s).learn()` (default budget) and "
        f"`learn(total_timesteps=k × the default's counted total)` for k in {p['multiples']} "
        f"(on n = {p['multiples_ns'] or 'all'}), training seeds {p['seeds']}. "
        "Evaluations to 1 %: the smallest counted total "
        "(`model.access_counts['total']`) at which the validation gap is ≤ 1 % — at the end of "
        "a run, or at a point of the learning curve of any run (`CurveCallback` on the "
        f"validation states, one grid for every run: from {p['curve_start']:,} f "
        f"evaluations, a factor 2^(1/{p['curve_per_octave']}) apart, "
        f"for n ≤ {p['curve_max_n']}; the "
        "curve covers phase 1, whose model is evaluated as it stands, before phase 2). "
        "The end-of-run-only value is in the JSON "
        "(`evals_to_1pct_end_of_run`). The resolution is the grid's.",
        f"* `learn` s: wall time of `learn()` at the default budget, curve evaluations excluded. "
        f"`predict` ms/step: median over {p['n_latency']} test episodes × 40 steps of one "
        "`predict(obs, state=state, episode_start=...)` call on one observation — the median "
        "leaves out NeuralPMP's first call of an episode, which plans the whole episode (its "
        "sweep) and costs hundreds of times more at n ≥ 8 (not in the records). Memory: peak "
        "resident set (`ru_maxrss`) of the run's own process (one subprocess per run), when "
        "`learn` returns (curve evaluations included) and at the end of the run (the final "
        "evaluations included: batched `predict` on all validation/test states); the resident "
        "size before the model was built (Python, torch, SB3) is beside it.",
        "* Oracle: `solve_oracle(problem, q0)` (L-BFGS over the piecewise-constant controls, its "
        "default restarts) on all test states; wall time and its gap to the Riccati optimum.",
        f"* PPO: Stable-Baselines3 through `pmp_agents.baselines.train_sb3`, the project's "
        f"`{p['ppo_entry']}` entry of `ppo.yml` verbatim (no LQR-n entry exists; not tuned "
        f"for LQR-n), observing (q, t/T) (the optimal feedback is time-varying); seeds "
        f"{p['ppo_seeds']}; cap {p['ppo_cap_f_evals']:,} counted f evaluations (larger "
        f"caps, N:CAP: {', '.join(p.get('ppo_extra') or []) or 'none'}; each row's cap is in "
        "the table) (env steps × "
        "the RK4's 4·substeps evaluations per step). Its learning curve on the validation "
        f"states (from {p['curve_start']:,} to the cap, a factor "
        f"2^(1/{p['curve_per_octave']}) apart) "
        "gives the evaluations to 1 %, or the best gap within the cap.",
        "* Growth exponent: least squares of log(evaluations to 1 %) on log n (median over "
        "seeds) over the n that reached 1 % (every seed).",
        f"* Machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, torch {m['torch']}, "
        f"SB3 {m['stable_baselines3']}; one torch thread, one run at a time, on a machine "
        "shared with another training job (wall times are under that load).",
        "",
        "## Results",
        "",
        "| n | NeuralPMP evals to 1 % (per seed) | default budget: counted evals | gap val / test "
        "| learn s | predict ms/step | peak RSS MiB: after learn / whole run (before model) "
        "| oracle s | oracle gap to "
        "Riccati | PPO evals to 1 % (cap) | PPO best val gap / final test gap | PPO learn s | "
        "PPO predict ms/step |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in s["rows"]:
        a = row["neuralpmp"]
        o = row.get("oracle", {})
        q = row.get("ppo")
        if q:
            ppo_cells = [
                f"{_hits(q['evals_to_1pct'])} ({q['cap_f_evals']:,})",
                " / ".join(_fmt_pct(x) for x in q["best_gap_val"])
                + " / "
                + " / ".join(_fmt_pct(x) for x in q["final_gap_test"]),
                _fmt_f(q["learn_s"], ".0f"),
                _fmt_f(q["predict_ms_per_step"], ".3f"),
            ]
        else:
            ppo_cells = ["not run", "–", "–", "–"]
        lines.append(
            "| "
            + " | ".join([
                str(row["n"]),
                (_hits(a["evals_to_1pct"]) if a["seeds"] else "not run")
                + (" (errors)" if a["errors"] else ""),
                _fmt_int(a["default_f_evals"]),
                f"{_fmt_pct(a['default_gap_val'])} / {_fmt_pct(a['default_gap_test'])}",
                _fmt_f(a["default_learn_s"], ".0f"),
                _fmt_f(a["predict_ms_per_step"], ".3f"),
                f"{_fmt_f(a['peak_rss_learn_mib'], '.0f')} / {_fmt_f(a['peak_rss_mib'], '.0f')} "
                f"({_fmt_f(a['rss_before_model_mib'], '.0f')})",
                _fmt_f(o.get("oracle_s"), ".1f"),
                _fmt_pct(o.get("gap_test")) if o else "–",
                *ppo_cells,
            ])
            + " |"
        )  # fmt: skip
    lines += ["", "### Every NeuralPMP run", "",
              "| n | seed | budget | counted evals | gap val | gap test | learn s | peak RSS MiB |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for row in s["rows"]:
        for r in row["neuralpmp"]["runs"]:
            budget = "default" if r["multiple"] == 1 else f"{r['multiple']:g}× default"
            if r.get("error"):
                lines.append(f"| {row['n']} | {r['seed']} | {budget} | failed: {r['error'][:200]} "
                             "| | | | |")  # fmt: skip
                continue
            lines.append(
                f"| {row['n']} | {r['seed']} | {budget} | {_fmt_int(r['f_evals'])} | "
                f"{_fmt_pct(r['gap_val'])} | {_fmt_pct(r['gap_test'])} | "
                f"{_fmt_f(r['learn_s'], '.0f')} | {_fmt_f(r['peak_rss_mib'], '.0f')} |"
            )
    lines += curve_table(results["records"])
    lines += ["", "## Growth exponent of evaluations to 1 %", ""]
    for algo, label in (("neuralpmp", "NeuralPMP"), ("ppo", "PPO")):
        f = s["fits"][algo]
        reached = ", ".join(map(str, f["reached"])) or "none"
        missed = ", ".join(map(str, f["missed"])) or "none"
        if f["fit"]:
            fit = f["fit"]
            lines.append(
                f"* {label}: evaluations to 1 % ∝ n^{fit['exponent']:.2f} (R² = {fit['r2']:.3f}, "
                f"{fit['points']} sizes: n = {reached}); not reached: n = {missed}."
            )
        else:
            lines.append(
                f"* {label}: no fit (needs ≥ 2 sizes that reached 1 %); reached: n = {reached}; "
                f"not reached: n = {missed}."
            )
    lines += ["", "## Observations (from the records)", ""]
    lines += observations(s)
    lines += ["", f"![scaling]({figure_rel})", ""]
    text = "\n".join(lines)
    docs.parent.mkdir(parents=True, exist_ok=True)
    docs.write_text(text)
    return text


def publish(results: dict[str, Any], docs: Path) -> None:
    """Write the page, its figure and the raw JSON next to it (``docs/<stem>/``)."""
    folder = docs.parent / docs.stem
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps(results, indent=1))
    plot(summarise(results["records"]), folder / "scaling.png")
    render_page(results, docs, f"{docs.stem}/results.json", f"{docs.stem}/scaling.png")


# ===================================================================== CLI
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m pmp_agents.benchmark.lqr_scaling",
        description="LQR-n scaling study: NeuralPMP, the oracle and PPO against n.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--ns", nargs="+", type=int, default=[2, 4, 8, 16, 32, 64])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], help="NeuralPMP seeds")
    parser.add_argument("--multiples", nargs="*", type=float, default=[2, 4],
                        help="larger NeuralPMP budgets, × the default's counted total")  # fmt: skip
    parser.add_argument(
        "--multiples-ns",
        nargs="*",
        type=int,
        default=None,
        help="the n that get the larger budgets (default: all)",
    )
    parser.add_argument(
        "--eval-state-budget",
        type=int,
        default=2048,
        help="validation = test states per n: this / n, clipped",
    )
    parser.add_argument("--n-eval-min", type=int, default=32)
    parser.add_argument("--n-eval-max", type=int, default=200)
    parser.add_argument("--n-latency", type=int, default=3, help="episodes timed for predict")
    parser.add_argument(
        "--curve-max-n",
        type=int,
        default=32,
        help="NeuralPMP learning curves only up to this n (costly evaluations)",
    )
    parser.add_argument("--curve-start", type=int, default=8000, help="curve grid, f evals")
    parser.add_argument("--curve-stop", type=int, default=4_096_000, help="curve grid end")
    parser.add_argument("--curve-per-octave", type=int, default=1)
    parser.add_argument("--ppo-ns", nargs="*", type=int, default=[2, 8, 32])
    parser.add_argument("--ppo-seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--ppo-cap", type=float, default=1e6, help="PPO cap, f evaluations")
    parser.add_argument("--skip-oracle", action="store_true")
    parser.add_argument("--skip-neuralpmp", action="store_true")
    parser.add_argument(
        "--neuralpmp-max-n",
        type=int,
        default=None,
        help="NeuralPMP only up to this n (the oracle and PPO: all --ns)",
    )
    parser.add_argument(
        "--ppo-extra",
        nargs="*",
        default=[],
        help="extra PPO runs at a larger cap, N:CAP (e.g. 8:4e6)",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/lqr_scaling"))
    parser.add_argument("--docs", type=Path, default=None, help="markdown page to write")
    parser.add_argument("--from-json", type=Path, default=None,
                        help="re-render --docs from this results.json (no runs)")  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="tiny budgets (a smoke test)")
    parser.add_argument(
        "--in-process", action="store_true", help="run jobs here (memory: this process's)"
    )
    parser.add_argument("--job", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--job-out", type=Path, default=None, help=argparse.SUPPRESS)
    return parser


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    torch.set_num_threads(1)
    if args.job is not None:  # a child: one run, its record to --job-out
        rec = run_job(json.loads(args.job))
        args.job_out.write_text(json.dumps(rec, indent=1))
        return rec
    if args.from_json is not None:
        results = json.loads(args.from_json.read_text())
        if args.docs is None:
            raise SystemExit("--from-json needs --docs (the page to write).")
        publish(results, args.docs)
        return results
    if args.quick:
        args.ns = args.ns if args.ns != [2, 4, 8, 16, 32, 64] else [2, 4]
        args.ppo_cap = min(args.ppo_cap, 4_000)
        args.eval_state_budget, args.n_eval_min, args.n_eval_max, args.n_latency = 16, 8, 16, 1
        args.curve_start, args.curve_stop = 500, 64_000
    results = run_study(args, log=lambda msg: print(msg, flush=True))
    if args.docs is not None:
        publish(results, args.docs)
    print(json.dumps(results["summary"]["fits"], indent=1))
    return results


if __name__ == "__main__":
    main()
