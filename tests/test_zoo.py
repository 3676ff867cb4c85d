"""PPO/SAC/NeuralPMP through rl-baselines3-zoo: YAML, variant ids, training, CLI, Optuna."""

from __future__ import annotations

import argparse
import json
import re

import numpy as np
import pytest
import torch
import yaml
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.utils import ALGOS

from pmp_agents.baselines import conf_file, load_sb3, train_sb3, zoo_env_id
from pmp_agents.baselines.__main__ import build_parser, main
from pmp_agents.envs import ENV_IDS, VARIANT_IDS, get_problem
from pmp_agents.evaluation import rollout_model
from tests.test_neural_pmp import TINY

#: the ids with tuned entries: the paper's envs and their variants (the issue-12 ids are untuned)
PAPER_IDS = ("Pendulum-cont", "CartPole-cont", "MountainCar-cont", "LQR-uneven")
ALL_IDS = [*PAPER_IDS, *(v for v, (base, _) in VARIANT_IDS.items() if base in PAPER_IDS)]
#: every registered id and variant: PPO and SAC have an entry for each (NeuralPMP: the paper's)
REGISTERED_IDS = [*ENV_IDS, *VARIANT_IDS]
TINY_PPO = {"n_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 2}
TINY_SAC = {"learning_starts": 50, "batch_size": 32}
TINY_NEURALPMP = {k: v for k, v in TINY.items() if k != "seed"}


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _zoo_entry(algo, env_id, tmp_path, config=None):
    """The YAML entry as the zoo reads it (``python -m rl_zoo3.train --conf-file``)."""
    config = config or conf_file(algo)
    manager = ExperimentManager(None, algo, env_id, str(tmp_path), config=config, device="cpu")
    return manager.read_hyperparameters()[0]


def _states(problem, n, seed=0):
    return problem.sample_initial_states(n, "test", np.random.default_rng(seed))


# ---------------------------------------------------------------- YAML and ids
@pytest.mark.parametrize("algo", ["ppo", "sac", "neuralpmp"])
def test_yaml_has_an_entry_per_id_read_by_the_zoo(algo, tmp_path):
    with open(conf_file(algo)) as fh:
        table = yaml.safe_load(fh)
    # NeuralPMP needs a quadratic control weight: LQR-uneven (r = 0) is DiscretePMP's
    ids = REGISTERED_IDS if algo != "neuralpmp" else [i for i in ALL_IDS if "LQR" not in i]
    assert set(table) == set(ids)
    for env_id in ids:
        params = _zoo_entry(algo, env_id, tmp_path)
        assert int(params["n_timesteps"]) > 0 and params["policy"]
        # a YAML env_kwargs would not reach the zoo's evaluation env: variants fix them in
        # the registered id instead
        assert "env_kwargs" not in params


def test_time_variants_share_the_settings(tmp_path):
    for algo in ("ppo", "sac"):
        for base in PAPER_IDS:
            assert _zoo_entry(algo, base, tmp_path) == _zoo_entry(algo, f"{base}-time", tmp_path)


def test_zoo_env_id_picks_the_registered_variant():
    long = {"horizon": 200.0, "dt": 1, "substeps": 2}
    assert zoo_env_id("MountainCar-cont", env_kwargs=long) == ("MountainCar-cont-T200", {})
    assert zoo_env_id("MountainCar-cont", True, long) == ("MountainCar-cont-T200-time", {})
    assert zoo_env_id("MountainCar-cont-T200", True) == ("MountainCar-cont-T200-time", {})
    assert zoo_env_id("Pendulum-cont", True, {"horizon": 2.0}) == (
        "Pendulum-cont-time",
        {"horizon": 2.0},
    )
    assert zoo_env_id("MountainCar-cont", env_kwargs={"horizon": 200}) == (
        "MountainCar-cont",
        {"horizon": 200},
    )
    with pytest.raises(ValueError, match="LQR-uneven, .* or a variant Pendulum-cont-time"):
        zoo_env_id("MountainCar-cont@T200")


def test_unknown_algo_and_missing_entry_say_what_to_do(tmp_path):
    with pytest.raises(ValueError, match="ppo, sac, neuralpmp"):
        train_sb3("dqn", "Pendulum-cont")
    conf = tmp_path / "ppo.yml"
    conf.write_text("CartPole-cont:\n  n_timesteps: 10\n  policy: MlpPolicy\n")
    with pytest.raises(ValueError, match="add an entry Pendulum-cont-time: to"):
        train_sb3("ppo", "Pendulum-cont", observe_time=True, config=str(conf))
    with pytest.raises(ValueError, match="total_timesteps must be >= 1"):
        train_sb3("ppo", "Pendulum-cont", total_timesteps=0)


def test_long_horizon_uses_its_own_entry():
    long = {"horizon": 200, "dt": 1, "substeps": 2}
    model = train_sb3(
        "ppo", "MountainCar-cont", env_kwargs=long, total_timesteps=1, overrides={"n_envs": 1}
    )
    assert model.pmp_hyperparams["env_id"] == "MountainCar-cont-T200"
    assert model.n_steps == 256 and model.get_env().get_attr("problem")[0].horizon == 200


# ---------------------------------------------------------------- training from Python
@pytest.mark.parametrize(
    ("algo", "observe_time", "overrides"),
    [("ppo", False, TINY_PPO), ("ppo", True, TINY_PPO), ("sac", True, TINY_SAC)],
)
def test_train_save_load_roundtrip(algo, observe_time, overrides, tmp_path):
    path = tmp_path / f"{algo}.zip"
    model = train_sb3(
        algo,
        "Pendulum-cont",
        observe_time=observe_time,
        seed=0,
        total_timesteps=200,
        save_path=path,
        tensorboard_log=str(tmp_path / "tb"),
        tb_log_name="smoke",
        overrides=overrides,
    )
    assert path.exists() and model.num_timesteps >= 200
    assert list((tmp_path / "tb").rglob("events.out.tfevents*"))
    assert model.observation_space.shape == (2 + observe_time,)
    used = model.pmp_hyperparams
    assert used["env_id"] == "Pendulum-cont" + "-time" * observe_time
    assert used["n_timesteps"] == 200 and used["batch_size"] == overrides["batch_size"]
    loaded = load_sb3(algo, path)
    obs = np.random.default_rng(0).normal(size=(7, 2 + observe_time)).astype(np.float32)
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]
    )
    problem = get_problem("Pendulum-cont")
    res = rollout_model(loaded, problem, _states(problem, 4), observe_time=observe_time)
    assert torch.all(torch.isfinite(res.total_cost))
    with pytest.raises(FileNotFoundError, match="zoo saves to"):
        load_sb3(algo, tmp_path / "missing.zip")


def test_same_seed_same_model_and_callback_runs():
    from stable_baselines3.common.callbacks import BaseCallback

    class Count(BaseCallback):
        calls = 0

        def _on_step(self) -> bool:
            Count.calls += 1
            return True

    kw = dict(seed=3, total_timesteps=128, overrides={**TINY_PPO, "n_steps": 32, "n_epochs": 1})
    m1 = train_sb3("ppo", "LQR-uneven", callback=Count(), **kw)
    m2 = train_sb3("ppo", "LQR-uneven", **kw)
    assert Count.calls == 64  # 2 envs x 32 steps
    obs = np.linspace(-2, 2, 9, dtype=np.float32)[:, None]
    np.testing.assert_array_equal(
        m1.predict(obs, deterministic=True)[0], m2.predict(obs, deterministic=True)[0]
    )


def test_env_kwargs_reach_train_and_eval_envs(tmp_path):
    model = train_sb3(
        "sac",
        "Pendulum-cont",
        observe_time=True,
        env_kwargs={"horizon": 0.5},
        total_timesteps=120,
        log_folder=tmp_path,
        eval_freq=60,
        n_eval_episodes=1,
        overrides=TINY_SAC,
    )
    assert model.get_env().get_attr("problem")[0].horizon == 0.5
    evals = np.load(tmp_path / "sac" / "Pendulum-cont-time_1" / "evaluations.npz")
    assert evals["ep_lengths"].ravel().tolist() == [10, 10]  # 0.5 / dt
    assert (tmp_path / "sac" / "Pendulum-cont-time_1" / "Pendulum-cont-time.zip").exists()


# ---------------------------------------------------------------- NeuralPMP in the zoo
def test_neuralpmp_is_a_zoo_algorithm(tmp_path):
    assert ALGOS["neuralpmp"].__name__ == "NeuralPMP"
    model = train_sb3(
        "neuralpmp",
        "Pendulum-cont",
        seed=0,
        total_timesteps=12_000,
        log_folder=tmp_path,
        overrides=TINY_NEURALPMP,
    )
    assert type(model).__name__ == "NeuralPMP" and model.num_timesteps <= 12_000
    saved = tmp_path / "neuralpmp" / "Pendulum-cont_1" / "Pendulum-cont.zip"
    loaded = load_sb3("neuralpmp", saved)
    problem = get_problem("Pendulum-cont")
    res = rollout_model(loaded, problem, _states(problem, 4))
    assert torch.all(torch.isfinite(res.total_cost))


def test_neuralpmp_from_the_cli_with_a_yaml_budget(tmp_path, capsys):
    conf = tmp_path / "neuralpmp.yml"
    entry = {"n_timesteps": 12_000, "policy": "HamiltonianPolicy", **TINY_NEURALPMP}
    conf.write_text(yaml.safe_dump({"Pendulum-cont": entry}))
    common = ["--algo", "neuralpmp", "--env", "Pendulum-cont", "-f", str(tmp_path)]
    main(["train", *common, "--conf-file", str(conf), "--seed", "0", "--eval-freq", "-1"])
    assert (tmp_path / "neuralpmp" / "Pendulum-cont_1" / "Pendulum-cont.zip").exists()
    assert main(["evaluate", *common, "--n-states", "8"]) == 0
    assert "neuralpmp Pendulum-cont" in capsys.readouterr().out.splitlines()[-1]


# ---------------------------------------------------------------- command line
_SPHINX = re.compile(r":(func|class|mod|meth|data|attr|param|return|raises):|``")


def test_help_is_plain_text_with_defaults(capsys):
    parser = build_parser()
    texts = [parser.format_help()]
    (commands,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for name, sub in commands.choices.items():
        if name in ("train", "enjoy"):
            continue  # the zoo's own parsers
        for action in sub._actions:
            assert action.help, f"{name} {action.option_strings} has no help"
        with pytest.raises(SystemExit):
            main([name, "--help"])
        texts.append(capsys.readouterr().out)
        assert "(default:" in texts[-1]
    for text in texts:
        assert not _SPHINX.search(text), text
    assert "pmp-baselines" in texts[0] and "examples:" in texts[0]
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    zoo_help = capsys.readouterr().out
    assert "neuralpmp" in zoo_help and "--conf-file" in zoo_help


def test_cli_train_enjoy_evaluate_with_the_zoo(tmp_path, capsys):
    common = ["--algo", "sac", "--env", "Pendulum-cont-time", "-f", str(tmp_path)]
    tiny = ["-params", "learning_starts:50", "batch_size:32"]
    main(["train", *common, "-n", "150", "--seed", "1", "--eval-freq", "-1", *tiny])
    run = tmp_path / "sac" / "Pendulum-cont-time_1"
    assert (run / "Pendulum-cont-time.zip").exists()
    assert "hyperparams/sac.yml" in (run / "Pendulum-cont-time" / "args.yml").read_text()
    main(["enjoy", *common, "-n", "40", "--no-render"])
    assert "Mean reward" in capsys.readouterr().out
    out = tmp_path / "eval.json"
    assert main(["evaluate", *common, "--n-states", "16", "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["observe_time"] and record["n_states"] == 16
    assert np.isfinite(record["mean_J"]) and record["num_timesteps"] >= 150
    with pytest.raises(SystemExit, match="no sac run for Pendulum-cont"):
        main(["evaluate", "--algo", "sac", "-f", str(tmp_path / "nowhere")])


def test_optuna_tuning_with_sqlite_storage(tmp_path, capsys):
    import optuna

    storage = f"sqlite:///{tmp_path / 'study.db'}"
    main(
        [
            "train",
            "--algo",
            "ppo",
            "--env",
            "Pendulum-cont-time",
            "-f",
            str(tmp_path),
            "-n",
            "256",
            "-params",
            "n_envs:1",
            "-optimize",
            "--n-trials",
            "2",
            "--n-startup-trials",
            "1",
            "--n-evaluations",
            "2",
            "--eval-episodes",
            "2",
            "--sampler",
            "tpe",
            "--pruner",
            "median",
            "--storage",
            storage,
            "--study-name",
            "ppo-pendulum",
            "--no-optim-plots",
            "--seed",
            "0",
            "--verbose",
            "0",
        ]
    )
    study = optuna.load_study(study_name="ppo-pendulum", storage=storage)
    assert len(study.trials) == 2
    states = {t.state for t in study.trials}
    assert states <= {optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED}
    assert list((tmp_path / "ppo").glob("report_Pendulum-cont-time_2-trials-256-tpe-median*.csv"))
