"""Bootstrap statistics of the paper's evaluation protocol, vectorised in numpy.

The paper (§5, "Evaluation") reports, per model and evaluation time, the mean evaluation
cost over the 2000 test trajectories and an **adjusted variance**:

1. draw ``n`` uniformly from ``{1, ..., S}`` (``S`` = number of trajectories), resample ``n``
   trajectories with replacement and take their mean;
2. repeat 1000 times and report the variance (``ddof=0``) of the 1000 means.

Because ``n`` is often small, this is *not* the variance of the sample mean: in expectation
it equals ``σ̂² · E[1/n] = σ̂² · H_S / S`` (``σ̂²`` the ``ddof=0`` variance of the data,
``H_S`` the ``S``-th harmonic number), about 8 times ``σ̂²/S`` for ``S = 2000``. We report it
because the paper does, next to a percentile 95% bootstrap confidence interval of the mean
(10,000 resamples of size ``S``), which is the interval to read.

Every function resamples whole trajectories: all columns (evaluation times) of a row of
``values [S, K]`` move together, and the draws depend only on ``S`` and the generator, so
two models evaluated on the same test states get the same resamples (common random numbers).

Draw order (fixed, so that a plain loop over the same draws reproduces the results
exactly, see ``tests/test_stats.py``): :func:`adjusted_variance` draws
``sizes = rng.integers(1, S + 1, size=R)`` and then ``rng.integers(0, S, size=sizes.sum())``
(the concatenated indices of the replicates, in order); :func:`bootstrap_ci` draws
``rng.integers(0, S, size=(chunk, S))`` per chunk of resamples.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

__all__ = [
    "SummaryStats",
    "adjusted_variance",
    "bootstrap_ci",
    "expected_adjusted_variance",
    "summarize",
]

#: resamples per chunk in :func:`bootstrap_ci` (bounds memory at ``chunk × S`` counts)
_CHUNK = 1000


def _as_2d(values: np.ndarray, name: str = "values") -> tuple[np.ndarray, bool]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 1:
        return arr[:, None], True
    if arr.ndim != 2:
        raise ValueError(
            f"{name} must have shape [S] or [S, K] (trajectories first); received shape "
            f"{arr.shape}."
        )
    if arr.shape[0] < 1:
        raise ValueError(f"{name} must hold at least one trajectory; received shape {arr.shape}.")
    return arr, False


def _rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def _segment_counts(indices: np.ndarray, segment: np.ndarray, n_seg: int, s: int) -> np.ndarray:
    """``counts[r, i]`` = how often trajectory ``i`` occurs among the indices of segment ``r``."""
    flat = segment.astype(np.int64) * s + indices.astype(np.int64)
    return np.bincount(flat, minlength=n_seg * s).reshape(n_seg, s).astype(np.float64)


def _adjusted_counts(s: int, n_replicates: int, gen: np.random.Generator):
    """Counts ``[R, S]`` and sizes ``[R]`` of the adjusted-variance replicates."""
    sizes = gen.integers(1, s + 1, size=n_replicates)
    indices = gen.integers(0, s, size=int(sizes.sum()))
    segment = np.repeat(np.arange(n_replicates), sizes)
    return _segment_counts(indices, segment, n_replicates, s), sizes


def _ci_counts(s: int, n_resamples: int, gen: np.random.Generator) -> np.ndarray:
    """Counts ``[R, S]`` of ``R`` resamples of size ``S`` (drawn in chunks of rows)."""
    out = np.empty((n_resamples, s), dtype=np.float64)
    for start in range(0, n_resamples, _CHUNK):
        r = min(_CHUNK, n_resamples - start)
        idx = gen.integers(0, s, size=(r, s))
        seg = np.broadcast_to(np.arange(r)[:, None], (r, s))
        out[start : start + r] = _segment_counts(idx.reshape(-1), seg.reshape(-1), r, s)
    return out


@functools.lru_cache(maxsize=2)
def _cached_adjusted_counts(s: int, n_replicates: int, seed: int):
    counts, sizes = _adjusted_counts(s, n_replicates, np.random.default_rng(seed))
    counts.setflags(write=False)
    sizes.setflags(write=False)
    return counts, sizes


@functools.lru_cache(maxsize=2)
def _cached_ci_counts(s: int, n_resamples: int, seed: int) -> np.ndarray:
    counts = _ci_counts(s, n_resamples, np.random.default_rng(seed))
    counts.setflags(write=False)
    return counts


def _adjusted_from_counts(arr: np.ndarray, counts: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    means = (counts @ arr) / sizes[:, None]
    return means.var(axis=0, ddof=0)


def _ci_from_counts(arr: np.ndarray, counts: np.ndarray, level: float):
    means = counts @ arr / arr.shape[0]
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha], axis=0)
    return low, high


def adjusted_variance(
    values: np.ndarray,
    n_replicates: int = 1000,
    rng: int | np.random.Generator | None = 0,
) -> np.ndarray | float:
    """The paper's bootstrap "adjusted variance" of the mean.

    ``n_replicates`` times: draw ``n ~ U{1..S}``, resample ``n`` trajectories with
    replacement, take their mean; return the variance (``ddof=0``) of those means.

    :param values: ``[S]`` or ``[S, K]``.
    :param n_replicates: ``R`` (the paper: 1000).
    :param rng: seed or generator (seeded for reproducibility).
    :return: a float for ``[S]`` input, else ``[K]``.
    """
    arr, flat = _as_2d(values)
    if n_replicates < 1:
        raise ValueError(f"n_replicates must be >= 1; received {n_replicates}.")
    counts, sizes = _adjusted_counts(arr.shape[0], n_replicates, _rng(rng))
    var = _adjusted_from_counts(arr, counts, sizes)
    return float(var[0]) if flat else var


def expected_adjusted_variance(values: np.ndarray) -> np.ndarray | float:
    """Exact expectation of :func:`adjusted_variance` over its random draws.

    With ``R`` replicates, ``E[adjusted variance] = (R−1)/R · σ̂² · H_S / S``, where ``σ̂²``
    is the ``ddof=0`` variance of the data and ``H_S = Σ_{n=1}^S 1/n`` (law of total
    variance: given ``n``, the resample mean has mean ``x̄`` and variance ``σ̂²/n``). This
    returns the ``R → ∞`` value ``σ̂² · H_S / S``.
    """
    arr, flat = _as_2d(values)
    s = arr.shape[0]
    harmonic = float(np.sum(1.0 / np.arange(1, s + 1)))
    out = arr.var(axis=0, ddof=0) * harmonic / s
    return float(out[0]) if flat else out


def bootstrap_ci(
    values: np.ndarray,
    n_resamples: int = 10_000,
    level: float = 0.95,
    rng: int | np.random.Generator | None = 0,
) -> tuple[np.ndarray, np.ndarray] | tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean (resamples of size ``S``).

    :param values: ``[S]`` or ``[S, K]``.
    :param n_resamples: number of resamples (default 10,000).
    :param level: coverage, in ``(0, 1)``.
    :param rng: seed or generator.
    :return: ``(low, high)``: floats for ``[S]`` input, else two ``[K]`` arrays; the
        ``(1−level)/2`` and ``(1+level)/2`` quantiles (numpy's default linear
        interpolation) of the resample means.
    """
    arr, flat = _as_2d(values)
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1); received {level}.")
    if n_resamples < 1:
        raise ValueError(f"n_resamples must be >= 1; received {n_resamples}.")
    low, high = _ci_from_counts(arr, _ci_counts(arr.shape[0], n_resamples, _rng(rng)), level)
    if flat:
        return float(low[0]), float(high[0])
    return low, high


@dataclass
class SummaryStats:
    """Protocol statistics of one quantity over the test trajectories.

    Lists have one entry per evaluation time (``K``) for time series, or one entry for a
    scalar such as ``J``. ``None`` entries mark statistics that are not finite (see
    ``nonfinite``, the number of trajectories with a non-finite value).
    """

    mean: list[float | None]
    adjusted_variance: list[float | None]
    ci_low: list[float | None]
    ci_high: list[float | None]
    n: int
    nonfinite: int = 0

    def to_dict(self) -> dict:
        return {
            "mean": self.mean,
            "adjusted_variance": self.adjusted_variance,
            "ci_low": self.ci_low,
            "ci_high": self.ci_high,
            "n": self.n,
            "nonfinite": self.nonfinite,
        }

    @classmethod
    def from_dict(cls, d: dict) -> SummaryStats:
        return cls(
            mean=list(d["mean"]),
            adjusted_variance=list(d["adjusted_variance"]),
            ci_low=list(d["ci_low"]),
            ci_high=list(d["ci_high"]),
            n=int(d["n"]),
            nonfinite=int(d.get("nonfinite", 0)),
        )

    @property
    def last(self) -> dict[str, float | None]:
        """The statistics at the last entry (e.g. ``eval(q_T)``)."""
        return {
            "mean": self.mean[-1],
            "adjusted_variance": self.adjusted_variance[-1],
            "ci_low": self.ci_low[-1],
            "ci_high": self.ci_high[-1],
        }


def _clean(x: np.ndarray) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in np.asarray(x, dtype=np.float64)]


def summarize(
    values: np.ndarray,
    n_replicates: int = 1000,
    n_resamples: int = 10_000,
    level: float = 0.95,
    seed: int = 0,
) -> SummaryStats:
    """Mean, adjusted variance and percentile CI of ``values [S]`` or ``[S, K]``.

    The adjusted variance uses ``default_rng(seed)`` and the CI ``default_rng(seed + 1)``,
    so every model evaluated with the same ``seed`` on the same ``S`` states gets identical
    resamples (the resample counts are cached per ``(S, seed)``, so summarising many models
    costs one matrix product each). Statistics that are not finite (a diverged trajectory)
    become ``None``.
    """
    arr, _ = _as_2d(values)
    if n_replicates < 1 or n_resamples < 1:
        raise ValueError(
            f"n_replicates and n_resamples must be >= 1; received {n_replicates}, {n_resamples}."
        )
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1); received {level}.")
    s = arr.shape[0]
    nonfinite = int((~np.isfinite(arr)).any(axis=1).sum())
    counts, sizes = _cached_adjusted_counts(s, n_replicates, seed)
    with np.errstate(all="ignore"):
        mean = arr.mean(axis=0)
        adj = _adjusted_from_counts(arr, counts, sizes)
        low, high = _ci_from_counts(arr, _cached_ci_counts(s, n_resamples, seed + 1), level)
    return SummaryStats(
        mean=_clean(mean),
        adjusted_variance=_clean(adj),
        ci_low=_clean(low),
        ci_high=_clean(high),
        n=int(s),
        nonfinite=nonfinite,
    )
