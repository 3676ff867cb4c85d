"""The example scripts run (shortened where they accept arguments) and write their outputs."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load_example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_lqr_uneven_example(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    result = _load_example("lqr_uneven").main(["--iterations", "15", "--out", str(tmp_path)])
    assert (tmp_path / "car_behaviour.png").stat().st_size > 0
    assert (tmp_path / "loss_curve.png").stat().st_size > 0
    assert "J*(Riccati)" in capsys.readouterr().out
    assert 0.0 <= result["gap"] < 0.5


def test_custom_problem_example():
    example = _load_example("custom_problem")
    result = example.main(quick=True, verbose=False)
    # gradient descent through the rollout beats zero control; the env reproduces −J
    assert result["optimised_J"] < result["pd_J"] < result["zero_J"]
    assert result["episode_minus_J_error"] < 1e-10
    pb = example.DampedOscillator(omega=3.0)
    assert pb.config()["omega"] == 3.0 and pb.spec_id.endswith(":DampedOscillator")


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # the benchmark's default engine starts a local Ray cluster
def test_compare_pendulum_example(tmp_path, capsys):
    results = _load_example("compare_pendulum").run(
        ["--quick", "--n-test", "60", "--out", str(tmp_path)]
    )
    rows = {r.key: r for r in results.envs[0].rows}
    assert all(r.ok for r in rows.values()), {k: r.error for k, r in rows.items() if not r.ok}
    assert rows["oracle"].mean_total_cost < rows["zero"].mean_total_cost
    assert (tmp_path / "results.md").exists() and (tmp_path / "Pendulum-cont.png").exists()
    assert "gap vs oracle" in capsys.readouterr().out


def test_train_pendulum_example(capsys):
    result = _load_example("train_pendulum").main(
        ["--forward-iterations", "8", "--backward-iterations", "2", "--n-test", "20"]
    )
    out = capsys.readouterr().out
    assert "true dynamics" in out and "learned flow" in out
    assert result["true_J"] > 0 and result["learned_flow_eval_T"] >= 0
