"""The benchmark harness: end to end, outputs, schema round trip, determinism, failures.

The Hamiltonian rows run with a small stand-in model (same API as NeuralPMP: ``learn`` with
phases, ``control_mode``/``CONTROL_MODES``, recurrent ``predict``, ``learned_flow``) so these
tests check the harness itself in a few seconds; the real NeuralPMP and the SB3 rows run in
the slow end-to-end test.
"""

import json

import numpy as np
import pytest
import torch

from pmp_agents.benchmark import config as bconfig
from pmp_agents.benchmark import learners as blearners
from pmp_agents.benchmark import run as brun
from pmp_agents.benchmark.__main__ import build_parser, main
from pmp_agents.benchmark.config import BenchmarkConfig, EnvSpec, ModelSpec, parse_models
from pmp_agents.benchmark.grid import run_benchmark
from pmp_agents.benchmark.report import render_markdown
from pmp_agents.benchmark.results import BenchmarkResults, RowOutcome, load_results
from pmp_agents.benchmark.run import register_model
from pmp_agents.envs import get_problem, rollout


class FakeHamiltonianModel:
    """NeuralPMP's benchmark-facing API with a hand-written feedback law and flow."""

    CONTROL_MODES = ("costate_feedback", "open_loop")

    constructed: list = []  # the kwargs of every construction (for --neuralpmp-params)

    def __init__(self, env, preset="ours", seed=0, tensorboard_log=None, verbose=0, **kwargs):
        FakeHamiltonianModel.constructed.append((preset, kwargs))
        self.problem = env.unwrapped.problem
        self.preset, self.seed = preset, seed
        self.control_mode = "costate_feedback"
        self.num_timesteps = 0
        self.completed_phases = []
        self.gain = 0.0

    def learn(self, total_timesteps=None, phase="both", tb_log_name="x", **kw):
        self.num_timesteps += int(total_timesteps or 100)
        self.completed_phases.append(phase)
        self.gain += 1.0
        return self

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation, dtype=np.float64)
        sign = 1.0 if self.control_mode == "open_loop" else -1.0
        u = np.clip(sign * 0.1 * self.gain * obs[:, :1], -2, 2).astype(np.float32)
        k = np.zeros((len(obs), 1)) if state is None else state + 1
        return u, k

    def learned_flow(self, q0):
        decay = torch.linspace(1.0, 0.5**self.gain, self.problem.num_steps + 1, dtype=q0.dtype)
        q = q0[:, None, :] * decay[None, :, None]
        return q, torch.zeros_like(q)

    def save(self, path):
        with open(path, "w") as fh:
            fh.write("fake")


def _zero_runner(ctx, keys):
    u = torch.zeros(
        ctx.q0.shape[0], ctx.problem.num_steps, ctx.problem.control_dim, dtype=ctx.q0.dtype
    )
    roll = rollout(ctx.problem, ctx.q0, controls=u)
    return [RowOutcome.from_rollout(keys[0], roll, f_evals=0)]


def _best_constant_runner(ctx, keys):
    """A stand-in oracle: the best of a few constant controls, per state."""
    best = None
    for c in np.linspace(-1, 1, 5):
        u = torch.full((ctx.q0.shape[0], ctx.problem.num_steps, 1), float(c), dtype=torch.float64)
        roll = rollout(ctx.problem, ctx.q0, controls=u)
        best = roll if best is None or roll.total_cost.mean() < best.total_cost.mean() else best
    return [RowOutcome.from_rollout("oracle", best, train_time_s=0.01)]


def _broken_runner(ctx, keys):
    raise ImportError("stand-in row that is not available yet")


@pytest.fixture
def standins(monkeypatch):
    """Stand-in zero/oracle/broken rows and the fake Hamiltonian model."""
    saved_models, saved_families = dict(bconfig.MODELS), dict(brun.FAMILIES)
    monkeypatch.setattr(blearners, "_neuralpmp_cls", lambda: FakeHamiltonianModel)
    register_model(ModelSpec("test_zero", "Stand-in zero", "test_zero", seeded=False), _zero_runner)
    register_model(ModelSpec("test_broken", "Stand-in broken", "test_broken"), _broken_runner)
    brun.FAMILIES["oracle"] = _best_constant_runner
    yield
    # the registry dicts are shared by every module that imported them: restore in place
    bconfig.MODELS.clear()
    bconfig.MODELS.update(saved_models)
    brun.FAMILIES.clear()
    brun.FAMILIES.update(saved_families)


def _config(tmp_path, models, **kw):
    base = dict(
        envs=["Pendulum-cont"],
        models=models,
        n_test=40,
        n_replicates=200,
        n_resamples=400,
        out=str(tmp_path / "out"),
        verbose=False,
        tensorboard=False,
        engine="inline",
        seeds=[0],
        curve_budgets=[50, 100],
        n_curve=8,
        matched_budget=None,
        max_failures=0,
    )
    base.update(kw)
    return BenchmarkConfig(**base)


HAM_MODELS = ["random_hamiltonian", "neuralpmp_phase1", "neuralpmp"]


def test_rows_metrics_gap_and_failure(tmp_path, standins):
    cfg = _config(tmp_path, ["test_zero", "test_broken", "oracle", *HAM_MODELS])
    res = run_benchmark(cfg, write=False)
    rows = {r.name: r for r in res.envs[0].rows}
    # each Hamiltonian model gives one row per control mode ("default" = its own)
    assert "NeuralPMP [costate_feedback (default)]" in rows and "NeuralPMP [open_loop]" in rows
    assert "NeuralPMP-phase1 [open_loop]" in rows and "Random Hamiltonian [open_loop]" in rows
    names = list(rows)
    assert names.index("NeuralPMP [costate_feedback (default)]") < names.index(
        "NeuralPMP [open_loop]"
    )
    broken = rows["Stand-in broken"]
    assert broken.status == "failed" and "not available yet" in broken.error
    assert "ImportError" in broken.traceback
    zero, oracle = rows["Stand-in zero"], rows["Oracle (trajectory optimisation)"]
    # the same test states for every row: identical eval cost at t = 0
    t0 = {r.true_dynamics["eval_cost"].mean[0] for r in rows.values() if r.ok}
    assert len(t0) == 1
    problem = get_problem("Pendulum-cont")
    q0 = problem.sample_initial_states(40, "test", np.random.default_rng(0))
    assert t0.pop() == pytest.approx(float(problem.eval_cost(q0).mean()))
    j0, js = zero.mean_total_cost, oracle.mean_total_cost
    assert zero.optimality_gap == pytest.approx(j0 / js - 1) and oracle.optimality_gap == 0.0
    # learned flow only for Hamiltonian rows; shared by the modes of one model
    assert zero.learned_flow is None and oracle.f_evals is None
    full = rows["NeuralPMP [open_loop]"]
    flow_qT = FakeHamiltonianModel.learned_flow(
        type("M", (), {"gain": 2.0, "problem": problem})(), q0
    )[0][:, -1]
    expected = float(problem.eval_cost(flow_qT).mean())
    assert full.learned_flow["eval_cost"].mean[-1] == pytest.approx(expected)
    assert rows["NeuralPMP [costate_feedback (default)]"].learned_flow == full.learned_flow
    # phase 1 and the full model come from one training; f evals = model.num_timesteps
    assert rows["NeuralPMP-phase1 [open_loop]"].f_evals == 100
    assert full.f_evals == 200 and full.extra["completed_phases"] == ["forward", "backward"]
    assert rows["Random Hamiltonian [open_loop]"].f_evals == 0
    # the curve: on the default mode's row, at the grid points the count crossed
    default = rows["NeuralPMP [costate_feedback (default)]"]
    assert default.curve["budget"] == [50, 100] and full.curve is None
    assert default.curve["f_evals"] == [100, 100] and len(default.curve["J"]) == 2
    md = render_markdown(res)
    assert "FAILED: ImportError: stand-in row that is not available yet" in md
    assert "**Learned flow**" in md and "paper Table 1" in md
    # --strict re-raises the failing row
    with pytest.raises(ImportError):
        run_benchmark(_config(tmp_path, ["test_broken"], strict=True), write=False)


def test_results_json_round_trip(tmp_path, standins):
    cfg = _config(tmp_path, ["test_zero", "test_broken", "neuralpmp"], seeds=[0, 1])
    res = run_benchmark(cfg, write=False)
    path = res.save(tmp_path / "r.json")
    raw = json.loads(path.read_text())
    assert raw["schema"] == "pmp-agents-benchmark/2"
    assert raw["protocol"]["n_test_states"] == 40 and raw["protocol"]["seeds"] == [0, 1]
    assert raw["versions"]["torch"] and raw["versions"]["numpy"] == np.__version__
    back = load_results(path)
    assert back.to_dict() == raw
    assert back == BenchmarkResults.from_dict(res.to_dict())
    assert [r.name for r in back.envs[0].rows] == [r.name for r in res.envs[0].rows]
    # a v1 file (one seed, "env_queries") still loads; its count is kept aside
    v1 = json.loads(json.dumps(raw))
    v1["schema"] = "pmp-agents-benchmark/1"
    v1["config"]["jobs"] = 2
    for row in v1["envs"][0]["rows"]:
        for key in ("f_evals", "env_steps", "access_counts", "curve"):
            row.pop(key)
        row["env_queries"] = 7
    (tmp_path / "v1.json").write_text(json.dumps(v1))
    old = load_results(tmp_path / "v1.json")
    assert old.envs[0].rows[0].extra["v1_env_queries"] == 7 and old.envs[0].rows[0].curve is None
    render_markdown(old)
    raw["schema"] = "something-else"
    (tmp_path / "bad.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="schema"):
        load_results(tmp_path / "bad.json")


def test_same_seed_same_table(tmp_path, standins):
    models = ["test_zero", "oracle", "neuralpmp"]
    a = run_benchmark(_config(tmp_path, models), write=False)
    b = run_benchmark(_config(tmp_path, models), write=False)
    assert render_markdown(a, timings=False) == render_markdown(b, timings=False)
    c = run_benchmark(_config(tmp_path, models, stats_seed=1), write=False)
    assert render_markdown(a, timings=False) != render_markdown(c, timings=False)


def test_cli_writes_all_outputs_and_regenerates(tmp_path, standins, capsys):
    out, docs = tmp_path / "out", tmp_path / "docs" / "benchmarks.md"
    argv = [
        "--env",
        "Pendulum-cont",
        "--models",
        "test_zero,oracle,neuralpmp",
        "--quick",
        "--n-test",
        "30",
        "--out",
        str(out),
        "--docs",
        str(docs),
        "--quiet",
        "--engine",
        "inline",
    ]
    assert main(argv) == 0
    for name in ("results.json", "results.md", "Pendulum-cont.png"):
        assert (out / name).stat().st_size > 0, name
    assert list((out / "tensorboard" / "eval").rglob("events.out.tfevents*"))
    assert (docs.parent / "benchmarks" / "Pendulum-cont.png").exists()
    text = docs.read_text()
    assert "Why the two metrics differ" in text and "benchmarks/Pendulum-cont.png" in text
    res = load_results(out / "results.json")
    assert res.config.quick and res.config.n_test == 30 and res.config.budget == 12_000
    assert res.config.seeds == [0] and res.config.engine == "inline"
    assert res.config.bootstrap_reps == 200  # --quick's; the full run's is 2000
    assert res.command[-3:] == ["--quiet", "--engine", "inline"]
    # regenerating from the JSON rewrites the same tables without running anything
    (out / "results.md").unlink()
    assert main(["--from-json", str(out / "results.json")]) == 0
    assert "Stand-in zero" in (out / "results.md").read_text()


def test_env_spec_and_model_parsing():
    spec = EnvSpec.parse("MountainCar-cont:T=200:dt=1:substeps=2")
    assert spec.env_kwargs == {"horizon": 200.0, "dt": 1.0, "substeps": 2}
    assert spec.key == "MountainCar-cont (T=200, dt=1, substeps=2)"
    assert spec.slug == "MountainCar-cont_T200_dt1_sub2" and not spec.is_paper_setting()
    assert EnvSpec.parse("Pendulum-cont", dt=0.05).is_paper_setting()
    assert EnvSpec.parse("CartPole-cont:dt=0.1", horizon=2).env_kwargs == {"horizon": 2, "dt": 0.1}
    with pytest.raises(ValueError, match="valid ids"):
        EnvSpec.parse("Pendulum-v1")
    with pytest.raises(ValueError, match="key=value"):
        EnvSpec.parse("Pendulum-cont:gravity=3")
    assert parse_models("sb3") == ["ppo", "ppo_time", "sac", "sac_time"]
    assert parse_models(["oracle,zero"]) == ["zero", "oracle"]  # registry order
    assert len(parse_models("all")) == len(bconfig.MODELS)
    with pytest.raises(ValueError, match="valid"):
        parse_models("dqn")


def test_quick_real_baseline_rows(tmp_path):
    """The real zero/random/oracle rows through the CLI: all ok, oracle below zero control."""
    out = tmp_path / "out"
    argv = [
        "--env",
        "Pendulum-cont",
        "--models",
        "baselines",
        "--quick",
        "--n-test",
        "50",
        "--out",
        str(out),
        "--quiet",
        "--no-tensorboard",
        "--engine",
        "inline",
    ]
    assert main(argv) == 0
    res = load_results(out)
    rows = {r.key: r for r in res.envs[0].rows}
    assert all(r.ok for r in rows.values()), [r.error for r in rows.values()]
    assert rows["oracle"].mean_total_cost < rows["zero"].mean_total_cost
    assert rows["zero"].optimality_gap > 0 and rows["random"].f_evals == 0
    assert len(rows["zero"].true_dynamics["eval_cost"].mean) == 21
    assert (out / "Pendulum-cont.png").exists() and (out / "results.md").exists()


@pytest.mark.slow
def test_full_quick_run_every_row(tmp_path):
    """`--quick` with every row on the paper's three envs: nothing fails, all outputs exist
    (inline: one process beside the other test worker; Ray's engine is tests/test_benchmark_ray)."""
    out = tmp_path / "quick"
    assert main(["--quick", "--out", str(out), "--quiet", "--engine", "inline"]) == 0
    res = load_results(out)
    assert [e.spec.env_id for e in res.envs] == [
        "MountainCar-cont",
        "CartPole-cont",
        "Pendulum-cont",
    ]
    for env in res.envs:
        failed = [(r.name, r.error) for r in env.rows if not r.ok]
        assert not failed, failed
        assert {r.key for r in env.rows} == set(bconfig.MODELS)
        assert (out / f"{env.spec.slug}.png").exists()
        flows = [r for r in env.rows if bconfig.MODELS[r.key].hamiltonian]
        assert flows and all(r.learned_flow is not None for r in flows)
    assert list((out / "tensorboard").rglob("events.out.tfevents*"))


def test_cli_neuralpmp_params_file(tmp_path, standins):
    """--neuralpmp-params YAML: kwargs of the default-preset rows (not the paper preset)."""
    params = tmp_path / "best.yaml"
    params.write_text("# tuned\nlearning_rate: 0.01\nbatch_size: 64\n")
    FakeHamiltonianModel.constructed.clear()
    argv = [
        "--env", "Pendulum-cont", "--models", "neuralpmp,random_hamiltonian_paper",
        "--quick", "--n-test", "12", "--out", str(tmp_path / "out"), "--quiet",
        "--engine", "inline", "--no-tensorboard", "--neuralpmp-params", str(params),
    ]  # fmt: skip
    assert main(argv) == 0
    assert load_results(tmp_path / "out").config.neuralpmp_params == {
        "learning_rate": 0.01, "batch_size": 64,
    }  # fmt: skip
    kwargs = dict(FakeHamiltonianModel.constructed)
    # --quick shrinks both presets' schedules; the YAML's values win for the ours rows only
    from pmp_agents.benchmark.learners import QUICK_NEURALPMP

    assert kwargs["ours"] == {**QUICK_NEURALPMP, "learning_rate": 0.01, "batch_size": 64}
    assert "learning_rate" not in kwargs["paper"] and kwargs["paper"]["batch_size"] == 8
    with pytest.raises(FileNotFoundError, match="pmp_agents.tune"):
        main([*argv[:-1], str(tmp_path / "missing.yaml")])


def test_inline_engine_retries_a_failing_trial(tmp_path, standins):
    calls = []

    def flaky(ctx, keys):
        calls.append(ctx.seed)
        if len(calls) == 1:
            raise RuntimeError("transient failure")
        return _zero_runner(ctx, keys)

    register_model(ModelSpec("test_flaky", "Stand-in flaky", "test_flaky"), flaky)
    res = run_benchmark(_config(tmp_path, ["test_flaky"], max_failures=1), write=False)
    assert calls == [0, 0] and res.envs[0].rows[0].ok
    res = run_benchmark(_config(tmp_path, ["test_broken"], max_failures=2), write=False)
    row = res.envs[0].rows[0]
    assert not row.ok and row.extra["attempts"] == 3 and "ImportError" in row.traceback


def test_resume_keeps_finished_trials_of_the_same_settings(tmp_path, standins):
    models = ["test_zero", "neuralpmp"]
    first = run_benchmark(_config(tmp_path, models, resume=True), write=False)
    assert first.machine["engine"]["resumed_trials"] == 0
    assert set(first.machine["trial_times_s"]["Pendulum-cont"]) == {
        "test_zero__seed0", "neuralpmp__seed0",
    }  # fmt: skip
    records = sorted((tmp_path / "out" / "trials").rglob("*.json"))
    stamps = [json.loads(p.read_text())["finished"] for p in records]
    again = run_benchmark(_config(tmp_path, models, resume=True), write=False)
    assert again.machine["engine"]["resumed_trials"] == 2
    assert [json.loads(p.read_text())["finished"] for p in records] == stamps
    assert render_markdown(again, timings=False) == render_markdown(first, timings=False)
    # other settings (here the test set) make the old records stale: run again
    other = run_benchmark(_config(tmp_path, models, resume=True, n_test=30), write=False)
    assert other.machine["engine"]["resumed_trials"] == 0
    assert other.envs[0].rows[0].true_dynamics["total_cost"].n == 30


def test_row_progress_lines_with_an_eta():
    from stable_baselines3 import PPO

    from pmp_agents.benchmark.learners import RowProgress

    lines: list[str] = []
    model = PPO("MlpPolicy", "Pendulum-cont", n_steps=64, batch_size=64, n_epochs=1, seed=0)
    model.learn(640, callback=RowProgress(lines.append, "ppo"))
    assert 9 <= len(lines) <= 11 and all("ETA" in line for line in lines), lines
    assert lines[-1].startswith("ppo: 100% of 640 timesteps")


def test_bootstrap_reps_default_quick_and_bad_values():
    assert BenchmarkConfig().bootstrap_reps == 2000
    assert BenchmarkConfig(quick=True).bootstrap_reps == 200
    assert BenchmarkConfig(quick=True, bootstrap_reps=500).bootstrap_reps == 500
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match=f"bootstrap_reps must be an int >= 1; received {bad}"):
            BenchmarkConfig(bootstrap_reps=bad)


def test_quick_help_lists_the_values_it_sets():
    text = build_parser().format_help()
    assert "<function" not in text and "seeds=[0]" in text.replace("\n", " ").replace("  ", " ")
