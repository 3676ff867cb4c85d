"""The benchmark on a real local Ray cluster: a tiny grid end to end, a SIGKILLed trial that
is retried, a killed driver resumed, and a tune study that prunes a bad configuration."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.xdist_group("ray")  # one local Ray cluster at a time (pyproject)

from pmp_agents.benchmark.config import BenchmarkConfig  # noqa: E402
from pmp_agents.benchmark.grid import run_benchmark  # noqa: E402
from pmp_agents.benchmark.results import load_results  # noqa: E402

# a tiny grid: zero control, the oracle and PPO on a tiny budget (8 f evals per env step)
TINY = dict(
    envs=["Pendulum-cont"],
    models=["zero", "oracle", "ppo"],
    seeds=[0, 1],
    n_test=8,
    n_curve=8,
    budget=4096,
    matched_budget=2048,
    curve_budgets=[1024, 2048, 4096],
    n_replicates=100,
    n_resamples=200,
    oracle_restarts=1,
    oracle_max_iters=10,
    tensorboard=False,
    save_models=False,
    verbose=False,
)


@pytest.fixture(scope="module")
def ray_cluster():
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


def _records(out):
    return sorted((out / "trials").rglob("*.json"))


def test_tiny_grid_end_to_end(tmp_path, ray_cluster):
    cfg = BenchmarkConfig(out=str(tmp_path / "out"), **TINY)
    res = run_benchmark(cfg)
    rows = res.envs[0].rows
    assert all(r.ok for r in rows), [r.error for r in rows if not r.ok]
    assert sorted((r.key, r.seed) for r in rows) == [
        ("oracle", None), ("ppo", 0), ("ppo", 1), ("zero", None)
    ]  # fmt: skip
    ppo = [r for r in rows if r.key == "ppo"]
    for r in ppo:  # budget unit: env steps × 4 × substeps (RK4, 2 substeps: 8 per step)
        assert r.f_evals == 8 * r.env_steps and r.f_evals >= 4096
        assert r.curve["budget"] == [1024, 2048, 4096] and len(r.curve["J"]) == 3
        assert r.extra["matched_budget"]["f_evals"] >= 2048
    assert res.machine["engine"]["engine"] == "ray" and res.machine["engine"]["trials"] == 4
    assert len(_records(tmp_path / "out")) == 4
    agg = res.aggregates
    assert agg["runs"] == {"ppo": 2} and "ppo" in agg["iqm"]
    out = tmp_path / "out"
    assert (out / "Pendulum-cont_curves.png").stat().st_size > 0
    assert (out / "profiles.png").exists() and "rliable" in (out / "results.md").read_text()
    back = load_results(out)  # curves, f evals and aggregates survive results.json
    assert [r.curve for r in back.envs[0].rows] == [r.curve for r in rows]
    assert back.aggregates["iqm"] == agg["iqm"] and back.to_dict() == res.to_dict()


def test_killed_and_failing_trials(tmp_path, ray_cluster):
    """One PPO trial SIGKILLs its worker mid-run and is retried; the oracle's trial raises
    every time (``oracle_restarts=0`` passes the driver) and is recorded with its traceback
    after 1 + max_failures attempts; the rest go on, and every result is there once."""
    marker = tmp_path / "killed"
    cfg = BenchmarkConfig(
        out=str(tmp_path / "out"),
        debug_kill_once=str(marker),
        max_failures=1,
        **{**TINY, "oracle_restarts": 0},
    )
    res = run_benchmark(cfg, write=False)
    killed_at = marker.stat().st_mtime
    rows = {(r.key, r.seed): r for r in res.envs[0].rows}
    assert len(rows) == len(res.envs[0].rows) == 4  # every result exactly once
    assert all(rows[k].ok for k in [("zero", None), ("ppo", 0), ("ppo", 1)])
    records = [json.loads(p.read_text()) for p in _records(tmp_path / "out")]
    assert len(records) == 4
    # the killed PPO trial was started again after the kill, and finished
    ppo = [r for r in records if r["unit"]["family"] == "ppo"]
    assert any(r["started_unix"] > killed_at for r in ppo) and all(r["status"] == "ok" for r in ppo)
    oracle = rows[("oracle", None)]
    assert not oracle.ok and "restarts must be >= 1" in oracle.error
    assert 'File "' in oracle.traceback and "solve_oracle" in oracle.traceback
    assert "\x1b" not in oracle.traceback and oracle.extra["attempts"] == 2


@pytest.mark.slow  # a driver subprocess, about 25 s
def test_killed_driver_resumes_without_redoing(tmp_path, ray_cluster):
    out = tmp_path / "out"
    argv = [
        sys.executable, "-m", "pmp_agents.benchmark", "--env", "Pendulum-cont",
        "--models", "zero,oracle,ppo", "--seeds", "0,1", "--n-test", "8", "--n-curve", "8",
        "--budget", "40000", "--matched-budget", "0", "--curve-budgets", "20000",
        "--oracle-restarts", "1", "--oracle-iters", "10", "--no-tensorboard",
        "--no-save-models", "--quiet", "--out", str(out), "--address", ray_cluster,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # the first record comes within seconds on a quiet machine; CI beside 4 other jobs took
    # more than 120 s (session 15), so wait long: the loop ends at the first record
    deadline = time.time() + 900
    while time.time() < deadline and not _records(out):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = {
        p: (p.stat().st_mtime_ns, json.loads(p.read_text())["finished"]) for p in _records(out)
    }
    assert 1 <= len(before) < 4, "the driver should die with trials still unfinished"
    # the same settings as the command line (else --resume would rerun the stale records)
    same = {**TINY, "budget": 40000, "matched_budget": None, "curve_budgets": [20000]}
    same.update(n_replicates=1000, n_resamples=10_000)
    cfg = BenchmarkConfig(out=str(out), resume=True, **same)
    res = run_benchmark(cfg, write=False)
    assert res.machine["engine"]["resumed_trials"] == len(before)
    assert res.machine["engine"]["trials"] == 4 - len(before)
    for p, stamp in before.items():  # nothing finished was redone
        assert (p.stat().st_mtime_ns, json.loads(p.read_text())["finished"]) == stamp
    assert len(_records(out)) == 4 and all(r.ok for r in res.envs[0].rows)


class ConstantModel:
    """A trivially cheap stand-in learner: constant control, counted f grows per "update"."""

    def __init__(self, c):
        self.c, self.num_timesteps = float(c), 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.full((len(observation), 1), self.c, dtype=np.float32), state


def cheap_trainable(config, setup):
    """Through the benchmark's CurveCallback and tune_reporter, like neuralpmp_trainable."""
    from pmp_agents.benchmark.config import EnvSpec
    from pmp_agents.benchmark.curves import CurveCallback
    from pmp_agents.tune import tune_reporter, validation_states

    spec = EnvSpec.parse(setup["env"])
    q = validation_states(spec, setup["n_val"], setup["validation_seed"])
    cb = CurveCallback(spec.problem(), q, setup["budgets"], report=tune_reporter())
    cb.model = ConstantModel(config["c"])
    for budget in setup["budgets"]:
        cb.model.num_timesteps = budget
        cb.check()


def test_tune_prunes_a_bad_configuration(tmp_path, ray_cluster):
    import yaml

    from pmp_agents.tune import read_params, run_study

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    # validation J per constant control: 0 → 5.6, −0.5 → 2.1, −1 → 22 (the bad one, last)
    summary = run_study(
        "Pendulum-cont",
        trials=3,
        space={"c": {"uniform": [-1.0, 1.0]}},
        budgets=[100, 200, 400],
        budget=400,
        n_val=8,
        reduction_factor=2,
        points_to_evaluate=[{"c": 0.0}, {"c": -0.5}, {"c": -1.0}],
        max_concurrent=1,
        out=tmp_path / "tune",
        trainable=cheap_trainable,
    )
    by_c = {t["params"]["c"]: t for t in summary["trials"]}
    assert by_c[-1.0]["pruned"] and by_c[-1.0]["reports"] < 3
    assert not by_c[-0.5]["pruned"] and by_c[-0.5]["reports"] == 3
    assert summary["best_params"] == {"c": -0.5}
    assert read_params(tmp_path / "tune" / "best_params.yaml") == {"c": -0.5}
    assert yaml.safe_load((tmp_path / "tune" / "trials.yaml").read_text())["validation_seed"] != 0
    with pytest.raises(ValueError, match="test seed"):
        run_study("Pendulum-cont", trials=1, validation_seed=0, trainable=cheap_trainable)
