"""Compatibility names of the v1 single-file harness (it was split in v2).

The benchmark now lives in files with one-way imports::

    config   EnvSpec, BenchmarkConfig, the row registry (MODELS, MODEL_GROUPS)
    results  RowOutcome, RowResult, EnvResult, BenchmarkResults, load_results
    curves   the learning-curve callback and the f-evaluation budget unit
    run      RunContext, the family runners, register_model
    trial    one (env, family, seed) trial and its record under out/trials
    aggregate, plots, report   rliable aggregates, figures, markdown
    grid     run_benchmark: the Ray Tune grid (or the inline engine), assembly

Import from those modules; this one only re-exports their public names.
"""

from pmp_agents.benchmark.config import (
    DEFAULT_CONTROL_MODES,
    MODEL_GROUPS,
    MODELS,
    PAPER_ENVS,
    QUICK_SETTINGS,
    BenchmarkConfig,
    EnvSpec,
    ModelSpec,
    parse_models,
)
from pmp_agents.benchmark.grid import run_benchmark
from pmp_agents.benchmark.results import (
    SCHEMA,
    BenchmarkResults,
    EnvResult,
    RowOutcome,
    RowResult,
    load_results,
)
from pmp_agents.benchmark.run import FAMILIES, RunContext, register_model

__all__ = [
    "DEFAULT_CONTROL_MODES",
    "FAMILIES",
    "MODELS",
    "MODEL_GROUPS",
    "PAPER_ENVS",
    "QUICK_SETTINGS",
    "SCHEMA",
    "BenchmarkConfig",
    "BenchmarkResults",
    "EnvResult",
    "EnvSpec",
    "ModelSpec",
    "RowOutcome",
    "RowResult",
    "RunContext",
    "load_results",
    "parse_models",
    "register_model",
    "run_benchmark",
]
