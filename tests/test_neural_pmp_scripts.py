"""The NeuralPMP measurement scripts run end to end on tiny settings."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch

from pmp_agents.benchmark import neural_pmp_ablation, neural_pmp_budget, neural_pmp_speed
from tests.test_neural_pmp import TINY

TINY_NO_SEED = {k: v for k, v in TINY.items() if k != "seed"}


def test_budget_script_reports_validation_and_test_gaps():
    records = neural_pmp_budget.run(
        "Pendulum-cont", [0], [None], n_val=6, n_test=6, val_seed=12345, test_seed=0,
        overrides=TINY_NO_SEED,
    )  # fmt: skip
    (rec,) = records
    assert rec["counts"]["total"] > 0 and rec["counts"]["jacobians"] == 0
    assert np.isfinite(rec["gap_val"]) and np.isfinite(rec["gap_test"])
    assert rec["oracle_val"] <= rec["J_val"] * (1 + 1e-6)
    assert "| Pendulum-cont | default |" in neural_pmp_budget.summary(records)


def test_budget_script_takes_stored_oracle_means_only_for_the_same_states(tmp_path):
    path = tmp_path / "oracle.json"
    stored = {"env": "Pendulum-cont", "val": {"n": 6, "seed": 12345, "mean": 2.0},
              "test": {"n": 6, "seed": 0, "mean": 4.0}}  # fmt: skip
    path.write_text(json.dumps(stored))
    kw = dict(n_val=6, n_test=6, val_seed=12345, test_seed=0, overrides=TINY_NO_SEED)
    (rec,) = neural_pmp_budget.run("Pendulum-cont", [0], [None], **kw, oracle_means=path)
    assert (rec["oracle_val"], rec["oracle_test"]) == (2.0, 4.0)
    assert rec["gap_test"] == pytest.approx(rec["J_test"] / 4.0 - 1.0)
    assert rec["oracle"] == str(path)
    with pytest.raises(ValueError, match="n=6, seed=12345.*n=6, seed=1"):
        neural_pmp_budget.run(
            "Pendulum-cont", [0], [None], **dict(kw, val_seed=1), oracle_means=path
        )
    with pytest.raises(ValueError, match="'Pendulum-cont', not 'CartPole-cont'"):
        neural_pmp_budget.run("CartPole-cont", [0], [None], **kw, oracle_means=path)


def test_speed_rows_control_the_threads(monkeypatch):
    seen = []

    class Probe(neural_pmp_speed.NeuralPMP):
        def _learn(self, *args, **kwargs):
            seen.append(torch.get_num_threads())
            return super()._learn(*args, **kwargs)

    tiny = dict(TINY_NO_SEED, forward_iterations=1, warmup_iterations=1, backward_iterations=1)
    monkeypatch.setattr(neural_pmp_speed, "NeuralPMP", functools.partial(Probe, **tiny))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for row in ("shipped", "torch threads", "1 thread"):
            res = neural_pmp_speed.time_learn("Pendulum-cont", "ours", row, busy=False)
            assert res["learn_s"] > 0 and torch.get_num_threads() == 2  # restored
    finally:
        torch.set_num_threads(before)
    assert seen == [1, 2, 1]


def test_ablation_row_and_markdown():
    q0 = torch.zeros(3, 2, dtype=torch.float64) + 0.01
    row = neural_pmp_ablation.run_row("Pendulum-cont", TINY_NO_SEED, q0, seed=0)
    assert set(row["J"]) == set(neural_pmp_ablation.CONTROL_MODES)
    results = {"oracle": {"Pendulum-cont": 1.0}, "envs": {"Pendulum-cont": {"ours": [row]}}}
    text = neural_pmp_ablation.markdown(results)
    assert "### Pendulum-cont" in text and "ours (values)" in text


def test_default_tune_space_names_valid_fields_and_its_corners_validate():
    """Every knob of the default search space is a NeuralPMP argument, and both corners of
    each range (and every choice) build a valid model."""
    from pmp_agents import NeuralPMP
    from pmp_agents.tune import DEFAULT_SPACE

    for name, spec in DEFAULT_SPACE.items():
        ((kind, values),) = spec.items()
        assert kind in ("loguniform", "choice")
        for value in values:
            model = NeuralPMP("Pendulum-cont", seed=0, **{name: value})
            assert getattr(model.config, name, getattr(model, name, None)) == value


def test_plan_timing_compares_the_two_hessians_on_the_same_states():
    res = neural_pmp_speed.time_plan_hessians("Pendulum-cont", batch=4, repeats=1)
    assert res["n"] == 2 and res["closed form s"] > 0 and res["autograd s"] > 0
    assert res["max |dq|"] < 1e-8  # the two Hessians give the same plan


def test_speed_script_times_the_adjoint_against_autograd():
    before = torch.get_num_threads()
    try:
        out = neural_pmp_speed.main(
            ["--no-flows", "--rows", "--oracle-envs", "Pendulum-cont", "--direct-envs",
             "Pendulum-cont", "--plan-batch", "3"]
        )  # fmt: skip
    finally:
        torch.set_num_threads(before)
    assert set(out["adjoint"]) == {"oracle Pendulum-cont", "direct plan Pendulum-cont"}
    for res in out["adjoint"].values():
        assert res["adjoint s"] > 0 and res["autograd s"] > 0 and res["batch"] == 3
        assert res["max rel dJ"] < 1e-9  # the same optimisation, to round-off
