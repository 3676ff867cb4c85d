"""Stable-Baselines3 PPO and SAC on the control envs, with rl-zoo-style YAML hyperparameters.

The hyperparameters live in ``baselines/hyperparams/{algo}.yml`` (shipped as package data),
one entry per env id, in the format of the rl-baselines3-zoo::

    Pendulum-cont:
      n_timesteps: 30000
      policy: MlpPolicy
      n_envs: 1
      policy_kwargs: "dict(net_arch=[64, 64])"
      observe_time:            # overrides merged in when observe_time=True
        n_timesteps: 40000

Extra keys understood here (besides the algorithm's constructor kwargs): ``n_timesteps``,
``policy``, ``n_envs``, ``env_kwargs`` (problem kwargs such as ``horizon``/``dt``), and the
``observe_time`` override block. Entries named ``{env_id}@{variant}`` (e.g.
``MountainCar-cont@T200``) are separate settings for the same env id with their own
``env_kwargs``; :func:`load_hyperparams` picks them by name or by matching ``env_kwargs``.
Learning rates may be floats or ``"lin_<float>"`` (linear decay to 0, as in the zoo).

Typical use::

    from pmp_agents.baselines.sb3_runner import train_sb3, load_sb3
    model = train_sb3("sac", "Pendulum-cont", observe_time=True, seed=0, save_path="sac.zip")
    model = load_sb3("sac", "sac.zip")

or ``python -m pmp_agents.baselines train --algo sac --env Pendulum-cont --observe-time``.
"""

from __future__ import annotations

import copy
import importlib.resources
import math
from pathlib import Path
from typing import Any

import torch
import yaml
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv

from pmp_agents.envs import ENV_IDS, get_problem, make

__all__ = [
    "ALGOS",
    "load_hyperparams",
    "make_sb3_env",
    "train_sb3",
    "load_sb3",
    "split_variant",
]

#: algorithm name -> SB3 class
ALGOS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC}

#: keys of a YAML entry that are not constructor kwargs of the algorithm
_META_KEYS = ("n_timesteps", "policy", "n_envs", "env_kwargs", "env_id", "observe_time", "notes")


def _check_algo(algo: str) -> str:
    name = str(algo).lower()
    if name not in ALGOS:
        raise ValueError(
            f"unknown algorithm {algo!r}; valid algorithms: {', '.join(ALGOS)}. "
            "To fix, pass algo='ppo' or algo='sac'."
        )
    return name


def split_variant(env_id: str) -> tuple[str, str | None]:
    """``"MountainCar-cont@T200"`` → ``("MountainCar-cont", "T200")``; plain id → ``(id, None)``."""
    base, sep, variant = env_id.partition("@")
    return base, (variant if sep else None)


def _read_yaml(algo: str) -> dict[str, Any]:
    files = importlib.resources.files("pmp_agents.baselines") / "hyperparams" / f"{algo}.yml"
    with files.open("r", encoding="utf-8") as fh:
        data = yaml.safe_load(fh) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{algo}.yml must map env ids to settings; found {type(data).__name__}.")
    return data


def _kwargs_match(entry_kwargs: dict[str, Any], env_kwargs: dict[str, Any]) -> bool:
    """True if the two share at least one key and agree on every shared key."""
    common = set(entry_kwargs) & set(env_kwargs)
    if not common:
        return False
    for key in common:
        val, other = entry_kwargs[key], env_kwargs[key]
        if isinstance(val, (int, float)) and isinstance(other, (int, float)):
            if not math.isclose(float(val), float(other), rel_tol=1e-9):
                return False
        elif val != other:
            return False
    return True


def load_hyperparams(
    algo: str,
    env_id: str,
    observe_time: bool = False,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The tuned hyperparameters of ``algo`` on ``env_id`` from ``hyperparams/{algo}.yml``.

    :param algo: ``"ppo"`` or ``"sac"`` (case-insensitive).
    :param env_id: a registered id (``"Pendulum-cont"``) or a variant ``"id@name"``
        (``"MountainCar-cont@T200"``).
    :param observe_time: merge the entry's ``observe_time`` override block.
    :param env_kwargs: problem kwargs the env will be built with (e.g. ``{"horizon": 200,
        "dt": 1}``); with a plain id, a variant ``id@...`` whose ``env_kwargs`` match them is
        preferred over the plain entry.
    :return: a fresh dict with ``n_timesteps``, ``policy``, ``n_envs``, ``env_kwargs`` (dict),
        ``policy_kwargs`` (still a string if written as one) and the algorithm's kwargs.
    :raises ValueError: unknown algorithm or env id (the message lists the valid ones).
    """
    name = _check_algo(algo)
    table = _read_yaml(name)
    base, variant = split_variant(env_id)
    if base not in ENV_IDS:
        raise ValueError(
            f"unknown env id {env_id!r}; valid ids: {', '.join(ENV_IDS)} "
            f"(entries in {name}.yml: {', '.join(table)})."
        )
    key = env_id
    if variant is None and env_kwargs:
        for cand, entry in table.items():
            if split_variant(cand)[0] == base and _kwargs_match(
                dict(entry.get("env_kwargs") or {}), dict(env_kwargs)
            ):
                key = cand
                break
    if key not in table:
        raise ValueError(
            f"no {name.upper()} hyperparameters for {env_id!r} in {name}.yml; entries: "
            f"{', '.join(table)}. To fix, add an entry or pick one of these."
        )
    params = copy.deepcopy(table[key])
    overrides = params.pop("observe_time", None) or {}
    params.pop("notes", None)
    if observe_time:
        params.update(copy.deepcopy(overrides))
    params.setdefault("policy", "MlpPolicy")
    params.setdefault("n_envs", 1)
    params["env_kwargs"] = dict(params.get("env_kwargs") or {})
    if "n_timesteps" not in params:
        raise ValueError(f"entry {key!r} of {name}.yml has no n_timesteps.")
    params["n_timesteps"] = int(float(params["n_timesteps"]))
    return params


def _parse_policy_kwargs(value: Any) -> dict[str, Any]:
    """``policy_kwargs`` as a dict; strings like ``"dict(net_arch=[64, 64])"`` are evaluated
    with only ``dict`` and ``nn`` (``torch.nn``) in scope (the zoo's convention)."""
    if value is None:
        return {}
    if isinstance(value, dict):
        out = dict(value)
        act = out.get("activation_fn")
        if isinstance(act, str):
            out["activation_fn"] = getattr(torch.nn, act.split(".")[-1])
        return out
    if isinstance(value, str):
        try:
            out = eval(value, {"__builtins__": {}}, {"dict": dict, "nn": torch.nn})  # noqa: S307
        except Exception as err:
            raise ValueError(f"cannot parse policy_kwargs {value!r}: {err}") from err
        if not isinstance(out, dict):
            raise ValueError(f"policy_kwargs must evaluate to a dict; got {out!r}.")
        return out
    raise TypeError(f"policy_kwargs must be a dict or a string; received {type(value).__name__}.")


def _schedule(value: Any) -> Any:
    """``"lin_3e-4"`` → linear schedule from 3e-4 to 0; numbers pass through."""
    if isinstance(value, str) and value.startswith("lin_"):
        start = float(value[4:])
        return lambda progress_remaining: progress_remaining * start
    if isinstance(value, str):
        return float(value)
    return value


def make_sb3_env(
    env_id: str,
    observe_time: bool = False,
    n_envs: int = 1,
    seed: int | None = 0,
    env_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """A ``DummyVecEnv`` of ``n_envs`` monitored copies of ``env_id`` (no ``TimeLimit``).

    The envs end their episodes themselves with ``terminated=True`` at the horizon (SPEC §2:
    with ``truncated`` SB3 would bootstrap past the horizon). Env ``i`` is seeded ``seed + i``.

    :param env_id: registered id or ``"id@variant"`` (the variant part is ignored here; pass
        its ``env_kwargs``).
    :param env_kwargs: problem kwargs, e.g. ``{"horizon": 200, "dt": 1, "substeps": 2}``.
    """
    base, _ = split_variant(env_id)
    kwargs = dict(env_kwargs or {})
    make(base, observe_time=observe_time, **kwargs).close()  # validates id and kwargs early

    def _factory() -> Any:
        return make(base, observe_time=observe_time, **kwargs)

    return make_vec_env(_factory, n_envs=int(n_envs), seed=seed)


def build_sb3(
    algo: str,
    env_id: str,
    *,
    observe_time: bool = False,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
    tensorboard_log: str | None = None,
    verbose: int = 0,
    overrides: dict[str, Any] | None = None,
) -> tuple[BaseAlgorithm, dict[str, Any]]:
    """An untrained model with the YAML hyperparameters (``overrides`` win); returns
    ``(model, hyperparams)``."""
    name = _check_algo(algo)
    params = load_hyperparams(name, env_id, observe_time, env_kwargs)
    params.update(copy.deepcopy(overrides or {}))
    kwargs = dict(params["env_kwargs"])
    kwargs.update(env_kwargs or {})
    params["env_kwargs"] = kwargs
    env = make_sb3_env(env_id, observe_time, params["n_envs"], seed, kwargs)
    algo_kwargs = {k: v for k, v in params.items() if k not in _META_KEYS}
    algo_kwargs["policy_kwargs"] = _parse_policy_kwargs(algo_kwargs.get("policy_kwargs"))
    for key in ("learning_rate", "clip_range"):
        if key in algo_kwargs:
            algo_kwargs[key] = _schedule(algo_kwargs[key])
    if isinstance(algo_kwargs.get("train_freq"), list):
        algo_kwargs["train_freq"] = tuple(algo_kwargs["train_freq"])
    model = ALGOS[name](
        params["policy"],
        env,
        seed=seed,
        tensorboard_log=tensorboard_log,
        verbose=verbose,
        device="cpu",
        **algo_kwargs,
    )
    return model, params


def train_sb3(
    algo: str,
    env_id: str,
    *,
    observe_time: bool = False,
    seed: int = 0,
    total_timesteps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    tensorboard_log: str | None = None,
    tb_log_name: str | None = None,
    save_path: str | Path | None = None,
    verbose: int = 0,
    progress_bar: bool = False,
    overrides: dict[str, Any] | None = None,
) -> BaseAlgorithm:
    """Train SB3 ``algo`` on ``env_id`` with the YAML hyperparameters.

    :param algo: ``"ppo"`` or ``"sac"``.
    :param env_id: registered id or ``"id@variant"`` (see :func:`load_hyperparams`).
    :param observe_time: append ``t/T`` to the observations (and use the YAML's
        ``observe_time`` overrides).
    :param seed: seeds the model and the envs.
    :param total_timesteps: env steps; default the YAML's ``n_timesteps``.
    :param env_kwargs: problem kwargs (merged over the entry's ``env_kwargs``).
    :param tensorboard_log: TensorBoard directory (None: no logs).
    :param tb_log_name: run name inside ``tensorboard_log`` (default the algorithm name).
    :param save_path: save the trained model there (SB3 zip).
    :param overrides: hyperparameters that replace the YAML's (for tuning).
    :return: the trained model; ``model.pmp_hyperparams`` holds the settings used.
    """
    model, params = build_sb3(
        algo,
        env_id,
        observe_time=observe_time,
        seed=seed,
        env_kwargs=env_kwargs,
        tensorboard_log=tensorboard_log,
        verbose=verbose,
        overrides=overrides,
    )
    steps = int(params["n_timesteps"] if total_timesteps is None else total_timesteps)
    if steps < 1:
        raise ValueError(f"total_timesteps must be >= 1; received {total_timesteps!r}.")
    model.learn(
        total_timesteps=steps,
        tb_log_name=tb_log_name or _check_algo(algo).upper(),
        progress_bar=progress_bar,
    )
    model.pmp_hyperparams = params  # type: ignore[attr-defined]
    if save_path is not None:
        Path(save_path).parent.mkdir(parents=True, exist_ok=True)
        model.save(str(save_path))
    return model


def load_sb3(algo: str, path: str | Path, env: Any = None) -> BaseAlgorithm:
    """Load a model saved by :func:`train_sb3` (CPU). ``env`` is optional (predict only)."""
    name = _check_algo(algo)
    p = Path(path)
    if not p.exists() and not p.with_suffix(".zip").exists():
        raise FileNotFoundError(f"no saved {name.upper()} model at {str(path)!r}.")
    return ALGOS[name].load(str(path), env=env, device="cpu")


def env_problem(env_id: str, env_kwargs: dict[str, Any] | None = None):
    """The control problem of ``env_id`` (variant part ignored) built with ``env_kwargs``."""
    return get_problem(split_variant(env_id)[0], **dict(env_kwargs or {}))
