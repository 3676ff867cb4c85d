"""PPO, SAC (and NeuralPMP) on the control envs through rl-baselines3-zoo.

The zoo (``rl_zoo3``) reads the hyperparameters, builds the envs, trains, tunes with Optuna
and evaluates; this module only adds what it lacks:

- :func:`train_sb3`: the zoo's ``ExperimentManager`` behind the benchmark's call shape
  (``algo, env_id, observe_time=, seed=, total_timesteps=, env_kwargs=, callback=``),
  with a TensorBoard run name, a save path and no log folder unless asked for;
- :func:`zoo_env_id`: ``(env id, observe_time, env kwargs)`` → the registered id whose
  YAML entry holds the settings (``Pendulum-cont-time``, ``MountainCar-cont-T200``; the
  zoo keys its YAML by Gymnasium id, see :data:`pmp_agents.envs.VARIANT_IDS`);
- :func:`register_neuralpmp`: ``ALGOS["neuralpmp"] = NeuralPMP`` in the zoo, and
  :func:`run_zoo_script`, the zoo's ``train``/``enjoy`` scripts with it registered (their
  ``--algo`` choices are fixed before ``--gym-packages`` is imported, so
  ``python -m rl_zoo3.train --algo neuralpmp`` is refused by the zoo itself).

The YAML files are ``hyperparams/{ppo,sac,neuralpmp}.yml`` in this package (zoo format,
one entry per Gymnasium id); :func:`conf_file` gives their path for ``--conf-file``.
Importing this module imports ``rl_zoo3``, which replaces ``gymnasium.wrappers.TimeLimit``
by its own subclass (``rl_zoo3/gym_patches.py``); the envs of this package have no time
limit wrapper (they end themselves at ``T``), so they are not affected.

Typical use::

    from pmp_agents.baselines import train_sb3, load_sb3
    model = train_sb3("sac", "Pendulum-cont", observe_time=True, seed=0, save_path="sac.zip")
    model = load_sb3("sac", "sac.zip")
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.resources
import io
import math
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import yaml
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.utils import ALGOS
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.utils import set_random_seed

from pmp_agents.envs import ENV_IDS, VARIANT_IDS

__all__ = [
    "ALGOS",
    "BASELINE_ALGOS",
    "conf_file",
    "load_sb3",
    "register_neuralpmp",
    "yaml_timesteps",
    "run_zoo_script",
    "train_sb3",
    "zoo_env_id",
]

#: the algorithms with a YAML file in this package (the zoo's ``ALGOS`` has many more)
BASELINE_ALGOS = ("ppo", "sac", "neuralpmp")


def register_neuralpmp() -> None:
    """Add ``"neuralpmp"`` → :class:`pmp_agents.NeuralPMP` to the zoo's ``ALGOS`` (idempotent).

    The zoo builds every model as ``ALGOS[algo](env=..., seed=..., verbose=...,
    device=..., tensorboard_log=..., policy=..., **yaml_kwargs)``, which NeuralPMP accepts.
    """
    from pmp_agents.neural_pmp import NeuralPMP

    ALGOS.setdefault("neuralpmp", NeuralPMP)


register_neuralpmp()


def _check_algo(algo: str) -> str:
    name = str(algo).lower()
    if name not in BASELINE_ALGOS:
        raise ValueError(
            f"unknown algorithm {algo!r}; expected one of {', '.join(BASELINE_ALGOS)} (the "
            "algorithms with a YAML file in pmp_agents/baselines/hyperparams). To fix, pass "
            "algo='ppo' or algo='sac', or give conf_file= a zoo YAML of your own."
        )
    return name


def conf_file(algo: str) -> str:
    """Path of this package's zoo YAML for ``algo`` (``--conf-file`` of ``rl_zoo3.train``)."""
    name = _check_algo(algo)
    path = importlib.resources.files("pmp_agents.baselines") / "hyperparams" / f"{name}.yml"
    return str(path)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(float(a), float(b), rel_tol=1e-9)
    return a == b


def zoo_env_id(
    env_id: str, observe_time: bool = False, env_kwargs: dict[str, Any] | None = None
) -> tuple[str, dict[str, Any]]:
    """The registered id whose YAML entry applies, and the env kwargs it leaves to pass.

    The zoo picks a YAML entry by Gymnasium id only, so every setting with its own
    hyperparameters is a registered variant (:data:`pmp_agents.envs.VARIANT_IDS`): the most
    specific variant of ``env_id`` whose fixed kwargs all agree with ``observe_time`` and
    ``env_kwargs`` is chosen, and the kwargs it does not fix are returned for the env.

    :param env_id: a base id (``"MountainCar-cont"``) or a variant (``"Pendulum-cont-time"``).
    :param observe_time: append ``t/T`` to the observations.
    :param env_kwargs: problem kwargs, e.g. ``{"horizon": 200, "dt": 1, "substeps": 2}``.
    :return: ``(id, remaining kwargs)``, e.g. ``("MountainCar-cont-T200-time", {})``.
    :raises ValueError: an unknown id (the message lists the valid ones).
    """
    kwargs = dict(env_kwargs or {})
    if env_id in VARIANT_IDS:
        base, fixed = VARIANT_IDS[env_id]
        kwargs = {**fixed, **kwargs}
    elif env_id in ENV_IDS:
        base = env_id
    else:
        raise ValueError(
            f"unknown env id {env_id!r}; expected one of {', '.join(ENV_IDS)} or a variant "
            f"{', '.join(VARIANT_IDS)}. To fix, pick one of these (a long horizon is "
            "env_kwargs={'horizon': 200, ...} or the id 'MountainCar-cont-T200')."
        )
    if observe_time:
        kwargs["observe_time"] = True
    best, best_fixed = base, {}
    for variant, (variant_base, fixed) in VARIANT_IDS.items():
        if variant_base != base or len(fixed) <= len(best_fixed):
            continue
        if all(key in kwargs and _same(kwargs[key], val) for key, val in fixed.items()):
            best, best_fixed = variant, fixed
    rest = {k: v for k, v in kwargs.items() if k not in best_fixed}
    if not rest.get("observe_time", True):
        rest.pop("observe_time")
    return best, rest


def yaml_timesteps(
    algo: str,
    env_id: str,
    observe_time: bool = False,
    env_kwargs: dict[str, Any] | None = None,
    config: str | None = None,
) -> int:
    """The tuned ``n_timesteps`` (env steps) of the YAML entry :func:`train_sb3` would use."""
    zoo_id, _ = zoo_env_id(env_id, observe_time, env_kwargs)
    path = config or conf_file(_check_algo(algo))
    with open(path) as fh:
        table = yaml.safe_load(fh)
    if zoo_id not in table:
        raise ValueError(f"no entry {zoo_id!r} in {path}; entries: {', '.join(table)}.")
    return int(float(table[zoo_id]["n_timesteps"]))


@contextlib.contextmanager
def _quiet(verbose: int) -> Iterator[None]:
    """Silence the zoo's unconditional prints when ``verbose == 0``."""
    if verbose > 0:
        yield
    else:
        with contextlib.redirect_stdout(io.StringIO()):
            yield


def _as_list(callback: Any) -> list[Any]:
    if callback is None:
        return []
    return list(callback) if isinstance(callback, (list, tuple)) else [callback]


def train_sb3(
    algo: str,
    env_id: str,
    *,
    observe_time: bool = False,
    seed: int = 0,
    total_timesteps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    callback: Any = None,
    tensorboard_log: str | None = None,
    tb_log_name: str | None = None,
    save_path: str | Path | None = None,
    log_folder: str | Path | None = None,
    eval_freq: int = -1,
    n_eval_episodes: int = 5,
    config: str | None = None,
    verbose: int = 0,
    progress_bar: bool = False,
    overrides: dict[str, Any] | None = None,
) -> BaseAlgorithm:
    """Train ``algo`` on an env with the YAML hyperparameters, through the zoo.

    Same steps as ``python -m rl_zoo3.train --algo ALGO --env ID --gym-packages pmp_agents
    --conf-file CONF --seed SEED [-n N] [-params ...] [--env-kwargs ...]``.

    :param algo: ``"ppo"``, ``"sac"`` or ``"neuralpmp"``.
    :param env_id: a registered id (``"Pendulum-cont"``, ``"Pendulum-cont-time"``,
        ``"MountainCar-cont-T200"``).
    :param observe_time: append ``t/T`` to the observations (selects the ``-time`` entry).
    :param seed: seeds the model and the envs (env ``i`` gets ``seed + i``).
    :param total_timesteps: env steps (NeuralPMP: env queries); default the YAML's
        ``n_timesteps``.
    :param env_kwargs: problem kwargs; a registered variant that fixes them is preferred
        (``{"horizon": 200, "dt": 1, "substeps": 2}`` on MountainCar → its T200 entry).
    :param callback: SB3 callback(s), run after the zoo's own (evaluation, progress bar).
    :param tensorboard_log: TensorBoard folder (the zoo adds ``/{env id}``; None: no logs).
    :param tb_log_name: run name in it (default the algorithm class name).
    :param save_path: also save the trained model there (SB3 zip).
    :param log_folder: the zoo's log folder (``{log_folder}/{algo}/{id}_{n}/``: model, config,
        monitor files; loadable by ``rl_zoo3.enjoy``); None: a temporary one, deleted.
    :param eval_freq: the zoo's ``EvalCallback`` every that many steps (-1: none).
    :param n_eval_episodes: episodes per evaluation.
    :param config: another zoo YAML (default: :func:`conf_file`).
    :param verbose: 0 silences the zoo's prints and SB3's logs.
    :param progress_bar: show a progress bar.
    :param overrides: hyperparameters that replace the YAML's (the zoo's ``-params``).
    :return: the trained model; ``model.pmp_hyperparams`` holds the entry used, the id and
        the env kwargs.
    :raises ValueError: unknown algorithm or env, ``total_timesteps < 1``, no YAML entry.
    """
    name = _check_algo(algo)
    if total_timesteps is not None and int(total_timesteps) < 1:
        raise ValueError(
            f"total_timesteps must be >= 1 or None (the YAML's n_timesteps); received "
            f"{total_timesteps!r}."
        )
    zoo_id, kwargs = zoo_env_id(env_id, observe_time, env_kwargs)
    config = config or conf_file(name)
    set_random_seed(seed)  # as rl_zoo3.train does before building the manager
    with contextlib.ExitStack() as stack:
        folder = (
            str(log_folder) if log_folder else stack.enter_context(tempfile.TemporaryDirectory())
        )
        steps = int(total_timesteps or 0)
        args = argparse.Namespace(  # what the zoo saves as args.yml
            algo=name, env=zoo_id, seed=seed, n_timesteps=steps, env_kwargs=kwargs or None,
            hyperparams=overrides, conf_file=config, log_folder=folder,
        )  # fmt: skip
        with _quiet(verbose):
            manager = ExperimentManager(
                args, name, zoo_id, folder, tensorboard_log=tensorboard_log or "",
                n_timesteps=steps, eval_freq=eval_freq, n_eval_episodes=n_eval_episodes,
                hyperparams=dict(overrides or {}) or None, env_kwargs=kwargs or None, seed=seed,
                verbose=verbose, device="cpu", config=config, show_progress=progress_bar,
            )  # fmt: skip
            try:
                model, saved = manager.setup_experiment()  # type: ignore[misc]
            except ValueError as err:
                raise ValueError(
                    f"{err} (env {env_id!r}, observe_time={observe_time}, env_kwargs="
                    f"{env_kwargs}). To fix, add an entry {zoo_id}: to {config}."
                ) from err
        learn_kwargs = {"tb_log_name": tb_log_name} if tb_log_name else {}
        callbacks = [*manager.callbacks, *_as_list(callback)]
        model.learn(manager.n_timesteps, callback=callbacks or None, **learn_kwargs)
        if log_folder:
            with _quiet(verbose):
                manager.save_trained_model(model)
    model.pmp_hyperparams = {  # type: ignore[attr-defined]
        **dict(saved),
        "n_timesteps": manager.n_timesteps,
        "env_id": zoo_id,
        "env_kwargs": kwargs,
    }
    if save_path is not None:
        Path(save_path).parent.mkdir(parents=True, exist_ok=True)
        model.save(str(save_path))
    return model


def load_sb3(algo: str, path: str | Path, env: Any = None) -> BaseAlgorithm:
    """Load a model saved by :func:`train_sb3` or the zoo (CPU); ``env`` only to train on."""
    name = _check_algo(algo)
    p = Path(path)
    if not p.exists() and not p.with_suffix(".zip").exists():
        raise FileNotFoundError(
            f"no saved {name} model at {str(path)!r}. The zoo saves to "
            "{log_folder}/{algo}/{env id}_{n}/{env id}.zip; pass that file."
        )
    return ALGOS[name].load(str(path), env=env, device="cpu")


def run_zoo_script(script: str, argv: Sequence[str]) -> None:
    """Run the zoo's ``train`` or ``enjoy`` script on ``argv`` with NeuralPMP registered.

    Adds ``--gym-packages pmp_agents`` and, for ``train`` with ``--algo`` ppo, sac or
    neuralpmp, ``--conf-file`` :func:`conf_file` unless given; everything else is the zoo's
    (``--help`` prints its options).
    """
    import sys

    from rl_zoo3.enjoy import enjoy
    from rl_zoo3.train import train

    scripts = {"train": train, "enjoy": enjoy}
    if script not in scripts:
        raise ValueError(f"unknown zoo script {script!r}; expected one of {', '.join(scripts)}.")
    args = list(argv)
    pre = argparse.ArgumentParser(add_help=False)
    for flags in (["--algo"], ["-conf", "--conf-file"], ["--gym-packages"], ["-h", "--help"]):
        pre.add_argument(*flags, nargs="?", const=True)
    given, _ = pre.parse_known_args(args)
    if given.gym_packages is None and given.help is None:
        args += ["--gym-packages", "pmp_agents"]
    if script == "train" and given.conf_file is None and given.algo in (None, *BASELINE_ALGOS):
        args += ["--conf-file", conf_file(given.algo or "ppo")]
    old = sys.argv
    sys.argv = [f"rl_zoo3 {script}", *args]
    try:
        scripts[script]()
    finally:
        sys.argv = old
