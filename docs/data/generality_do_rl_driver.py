"""Run `python -m pmp_agents.benchmark` on the README's DampedOscillator (a user class, not a
registered id) with the protocol of the DoubleIntegrator-cont RL run, without touching the repo.

Usage (from the repository root): python docs/data/generality_do_rl_driver.py [benchmark args]
(defaults: the run recorded in docs/data/generality_do_rl.json, written to results/do_rl/).

What it patches, in this process only:
  * gymnasium ids "DampedOscillator-cont" (entry point pmp_agents.envs.core:ControlEnv,
    kwargs {"problem": DampedOscillator}, as examples/custom_problem.py does) and
    "DampedOscillator-cont-time" (same + observe_time=True);
  * pmp_agents.envs.ENV_IDS["DampedOscillator-cont"] = DampedOscillator and
    VARIANT_IDS["DampedOscillator-cont-time"] = ("DampedOscillator-cont", {"observe_time": True});
  * pmp_agents.baselines.zoo.conf_file -> copies of the package's ppo.yml / sac.yml in
    results/do_rl/ with `DampedOscillator-cont: *pendulum` and
    `DampedOscillator-cont-time: *pendulum`
    appended (the untuned Pendulum-cont settings, as DoubleIntegrator-cont uses).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[2]
OUT = Path("results") / "do_rl"
sys.path.insert(0, str(ROOT / "examples"))

import gymnasium as gym  # noqa: E402
from custom_problem import DampedOscillator  # noqa: E402

import pmp_agents  # noqa: E402,F401  (registers the package ids)
import pmp_agents.baselines.zoo as zoo  # noqa: E402
import pmp_agents.envs as penvs  # noqa: E402

ID = "DampedOscillator-cont"

# 1. ids
penvs.ENV_IDS[ID] = DampedOscillator
penvs.VARIANT_IDS[f"{ID}-time"] = (ID, {"observe_time": True})
for env_id, fixed in ((ID, {}), (f"{ID}-time", {"observe_time": True})):
    if env_id not in gym.registry:
        gym.register(
            id=env_id,
            entry_point="pmp_agents.envs.core:ControlEnv",
            kwargs={"problem": DampedOscillator, **fixed},
        )

# 2. YAML copies with the two entries (aliases of the package's &pendulum anchor)
_orig_conf_file = zoo.conf_file
_confs: dict[str, str] = {}
for algo in ("ppo", "sac"):
    src = Path(_orig_conf_file(algo))
    text = src.read_text()
    if f"\n{ID}:" not in text:
        text = text.rstrip("\n") + (
            f"\n# added by generality_do_rl_driver.py (untuned Pendulum-cont settings)\n"
            f"{ID}: *pendulum\n{ID}-time: *pendulum\n"
        )
    OUT.mkdir(parents=True, exist_ok=True)
    dst = OUT / f"{algo}.yml"
    dst.write_text(text)
    _confs[algo] = str(dst)


def conf_file(algo: str) -> str:
    name = zoo._check_algo(algo)
    return _confs.get(name) or _orig_conf_file(name)


zoo.conf_file = conf_file

# sanity: the entries resolve to the Pendulum-cont ones
import yaml  # noqa: E402

for algo, path in _confs.items():
    tab = yaml.safe_load(open(path))
    assert tab[ID] == tab["Pendulum-cont"] == tab[f"{ID}-time"] == tab["DoubleIntegrator-cont"], (
        algo
    )
assert zoo.zoo_env_id(ID, observe_time=True) == (f"{ID}-time", {})
assert zoo.zoo_env_id(ID, observe_time=False) == (ID, {})

FULL = [
    "--env",
    ID,
    "--models",
    "ppo,ppo_time,sac,sac_time,zero,oracle",
    "--seeds",
    "0,1,2,3,4",
    "--budget",
    "137167",
    "--engine",
    "inline",
    "--out",
    str(OUT / "bench"),
    "--no-save-models",
]

if __name__ == "__main__":
    from pmp_agents.benchmark.__main__ import main

    argv = sys.argv[1:] or FULL
    print("generality_do_rl_driver.py argv:", argv, flush=True)
    sys.exit(main(argv))
