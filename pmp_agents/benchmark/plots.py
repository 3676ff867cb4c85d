"""Figures and TensorBoard runs of a benchmark run (read from the results only).

:func:`plot_env`: eval cost over time per row (the paper's figure); :func:`plot_curves`:
learning curves, the gap to the oracle against counted ``f`` evaluations and against
training wall time, median and inter-quartile band over seeds; :func:`plot_profiles`: rliable
performance profiles; :func:`write_tensorboard`: one TensorBoard run per row.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from pmp_agents.benchmark.config import _slug
from pmp_agents.benchmark.results import EnvResult, RowResult

__all__ = ["curve_series", "plot_curves", "plot_env", "plot_profiles", "write_tensorboard"]

_FONT = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 9,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
}
_STYLES = ["-", "--", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1))]
_MARKERS = ["o", "s", "^", "D", "v", "P", "X", "*"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def env_seeds(env: EnvResult) -> set[int]:
    return {r.seed for r in env.rows if r.seed is not None}


# ======================================================================= plots
def _seed_groups(rows: list[RowResult], metric: str) -> list[list[RowResult]]:
    """Rows of one model (and, in the true dynamics, one control mode) over the seeds, in
    row order; the learned flow does not depend on the control mode (one row per seed)."""
    groups: dict[tuple, list[RowResult]] = {}
    for r in rows:
        key = (r.key,) if metric == "learned_flow" else (r.key, r.control_mode)
        members = groups.setdefault(key, [])
        if metric == "learned_flow" and any(x.seed == r.seed for x in members):
            continue
        members.append(r)
    return list(groups.values())


def _group_label(group: list[RowResult], metric: str) -> str:
    r = group[0]
    label = r.label
    if metric == "true_dynamics" and r.control_mode is not None:
        default = r.extra.get("default_control_mode") == r.control_mode
        label += f" [{r.control_mode}{' (default)' if default else ''}]"
    if len(group) > 1:
        label += f" ({len(group)} seeds)"
    return label


def plot_env(env: EnvResult, path) -> Path:
    """Eval cost over time per model, mean ± √(adjusted variance), like the paper's figure.

    Left: true dynamics (every model; one colour per model, one line style per control
    mode); right: learned flow (one line per Hamiltonian model: it does not depend on the
    control mode), if any. With several seeds a line is the mean over the seeds of their
    means, and its band the mean of their √(adjusted variance).
    """
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok = [r for r in env.rows if r.ok]
    flow_rows = [r for r in ok if r.learned_flow is not None]
    panels = [("true dynamics (all rows)", ok, "true_dynamics")]
    if flow_rows:
        panels.append(
            ("learned flow (Hamiltonian models, the paper's metric)", flow_rows, "learned_flow")
        )
    fig, axes = plt.subplots(1, len(panels), figsize=(6.8 * len(panels), 5.2), squeeze=False)
    t = np.asarray(env.time_grid)
    # tab10 without its grey (kept for zero/random control), then Dark2
    palette = [c for i, c in enumerate(plt.get_cmap("tab10").colors) if i != 7]
    palette += list(plt.get_cmap("Dark2").colors)
    fixed = {"zero": "0.45", "oracle": "black", "random": "0.7"}
    keys = [k for k in dict.fromkeys(r.key for r in ok) if k not in fixed]
    colours = {**{k: palette[i % len(palette)] for i, k in enumerate(keys)}, **fixed}
    styles = ["-", ":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1))]
    modes: dict[str, list] = {}
    for r in ok:
        modes.setdefault(r.key, [])
        if r.control_mode not in modes[r.key]:
            modes[r.key].append(r.control_mode)
    for ax, (title, rows, metric) in zip(axes[0], panels):
        all_vals = []
        for group in _seed_groups(rows, metric):
            means, sds = [], []
            for r in group:
                st = getattr(r, metric)["eval_cost"]
                means.append([np.nan if v is None else v for v in st.mean])
                var = np.array(
                    [np.nan if v is None else v for v in st.adjusted_variance], dtype=float
                )
                sds.append(np.sqrt(np.clip(var, 0.0, None)))
            mean = np.mean(np.asarray(means, dtype=float), 0)
            sd = np.mean(np.asarray(sds, dtype=float), 0)
            r = group[0]
            if r.key in ("oracle", "zero"):
                style = "--"
            elif metric == "learned_flow":
                style = "-"
            else:
                style = styles[modes[r.key].index(r.control_mode) % len(styles)]
            colour = colours[r.key]
            ax.plot(
                t, mean, linestyle=style, color=colour, label=_group_label(group, metric), lw=1.6
            )
            ax.fill_between(t, mean - sd, mean + sd, color=colour, alpha=0.12, lw=0)
            all_vals.append(mean[np.isfinite(mean)])
        vals = np.concatenate(all_vals) if all_vals else np.array([])
        pos = vals[vals > 0]
        if pos.size and pos.max() / max(pos.min(), 1e-300) > 100:
            ax.set_yscale("log")
            ax.set_ylim(bottom=max(pos.min() * 0.5, 1e-12))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("t")
        ax.set_ylabel("eval cost: mean ± √(adjusted variance)")
        ax.grid(alpha=0.3)
        ax.legend(
            fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False
        )
    n = ok[0].true_dynamics["eval_cost"].n if ok else 0
    seeds = len(env_seeds(env))
    over = f", mean over {seeds} training seeds" if seeds > 1 else ""
    fig.suptitle(f"{env.key}: eval cost over {n} test states{over}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


# ======================================================================= TensorBoard
def write_tensorboard(results, out) -> Path:
    """One run per env and row under ``out/tensorboard/eval/{env}/{row}``.

    Scalars (x axis = control index ``k``, time ``t = k·dt``):
    ``eval/true_dynamics/eval_cost_mean``, ``eval/true_dynamics/eval_cost_sqrt_adjusted_variance``,
    ``eval/learned_flow/eval_cost_mean`` (+ its spread) and, at ``k = 0``,
    ``eval/true_dynamics/total_cost_mean`` and ``eval/optimality_gap``.
    """
    from torch.utils.tensorboard import SummaryWriter

    root = Path(out) / "tensorboard" / "eval"
    for env in results.envs:
        for r in env.rows:
            if not r.ok:
                continue
            run = root / env.spec.slug / _slug(f"{r.key}_{r.control_mode or ''}_seed{r.seed}")
            if run.exists():
                shutil.rmtree(run)
            writer = SummaryWriter(log_dir=str(run))
            try:
                for metric in ("true_dynamics", "learned_flow"):
                    stats = getattr(r, metric)
                    if stats is None:
                        continue
                    st = stats["eval_cost"]
                    for k, (m, v) in enumerate(zip(st.mean, st.adjusted_variance)):
                        if m is not None:
                            writer.add_scalar(f"eval/{metric}/eval_cost_mean", m, k)
                        if v is not None:
                            writer.add_scalar(
                                f"eval/{metric}/eval_cost_sqrt_adjusted_variance",
                                float(np.sqrt(max(v, 0.0))),
                                k,
                            )
                j = r.mean_total_cost
                if j is not None:
                    writer.add_scalar("eval/true_dynamics/total_cost_mean", j, 0)
                if r.optimality_gap is not None:
                    writer.add_scalar("eval/optimality_gap", r.optimality_gap, 0)
                writer.add_text("row", f"{env.key}: {r.name} (seed {r.seed})", 0)
            finally:
                writer.close()
    return root


# ======================================================================= learning curves
def _oracle_curve_J(env: EnvResult) -> float | None:
    oracle = next((r for r in env.rows if r.key == "oracle" and r.ok), None)
    return None if oracle is None else oracle.extra.get("J_curve_states")


def _with_final_point(rows: list[RowResult]) -> list[tuple[list, list, list]]:
    """Each row's curve ``(budgets, J, wall)`` and, when every row has it and it lies past
    the grid, its final model on the curve states (``J_curve_states``) at the seeds' largest
    trained budget: the curve grid alone misses a learner whose budget ends between two of
    its points (PPO's 1.6 M between 0.96 M and 1.7 M)."""
    series = [
        (list(r.curve["budget"]), list(r.curve["J"]), list(r.curve["wall_time_s"])) for r in rows
    ]
    finals = [(r.extra.get("J_curve_states"), r.f_evals, r.train_time_s) for r in rows]
    if not all(j is not None and n for j, n, _ in finals):
        return series
    end = max(int(n) for _, n, _ in finals)
    if end <= max(b for s in series for b in s[0]):
        return series
    return [(b + [end], j + [jf], w + [t]) for (b, j, w), (jf, _, t) in zip(series, finals)]


def curve_series(env: EnvResult) -> dict[str, dict[str, np.ndarray]]:
    """Per learner: ``budget [P]``, ``gap [seeds, P]`` (J / J*_curve − 1, NaN where a seed
    did not reach a point) and ``wall [seeds, P]`` (training seconds). The last point is the
    final model where the grid stops before the learner's budget (:func:`_with_final_point`)."""
    j_star = _oracle_curve_J(env)
    by_key: dict[str, list[RowResult]] = {}
    for r in env.rows:
        if r.ok and r.curve and r.curve.get("budget"):
            by_key.setdefault(r.key, []).append(r)
    out = {}
    for key, rows in by_key.items():
        series = _with_final_point(rows)
        budgets = sorted({b for s in series for b in s[0]})
        col = {b: i for i, b in enumerate(budgets)}
        gap = np.full((len(rows), len(budgets)), np.nan)
        wall = np.full_like(gap, np.nan)
        for i, (bs, js, ws) in enumerate(series):
            for b, j, w in zip(bs, js, ws):
                if j is None:
                    continue
                gap[i, col[b]] = j / j_star - 1.0 if j_star and j_star > 0 else j
                wall[i, col[b]] = w
        out[key] = {
            "budget": np.asarray(budgets, float),
            "gap": gap,
            "wall": wall,
            "label": rows[0].label,
        }
    return out


def plot_curves(env: EnvResult, path) -> Path | None:
    """Gap to the oracle (log y) against ``f`` evaluations and against wall time (log x):
    median over seeds, inter-quartile band; every learner on the same axes."""
    series = curve_series(env)
    if not series:
        return None
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    floor = 1e-6
    with plt.rc_context(_FONT):
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), squeeze=False)
        colours = plt.get_cmap("tab10").colors
        drawn = [False, False]
        for i, s in enumerate(series.values()):
            gap = np.clip(s["gap"], floor, None)
            with np.errstate(all="ignore"):
                med = np.nanmedian(gap, axis=0)
                q1, q3 = np.nanpercentile(gap, 25, axis=0), np.nanpercentile(gap, 75, axis=0)
                wall = np.nanmedian(s["wall"], axis=0)
            n = gap.shape[0]
            style = dict(
                color=colours[i % 10],
                linestyle=_STYLES[i % len(_STYLES)],
                marker=_MARKERS[i % len(_MARKERS)],
                ms=4,
                lw=1.6,
            )
            label = f"{s['label']} ({n} seed{'s' if n > 1 else ''})"
            for j, (ax, x) in enumerate(zip(axes[0], (s["budget"], wall))):
                ok = np.isfinite(med) & np.isfinite(x) & (x > 0)
                drawn[j] = drawn[j] or bool(ok.any())
                ax.plot(x[ok], med[ok], label=label, **style)
                ax.fill_between(x[ok], q1[ok], q3[ok], color=style["color"], alpha=0.15, lw=0)
        j_star = _oracle_curve_J(env)
        zero = next((r for r in env.rows if r.key == "zero" and r.ok), None)
        j_zero = None if zero is None else zero.extra.get("J_curve_states")
        if j_star and j_zero and j_star > 0 and j_zero / j_star - 1 > floor:
            for ax in axes[0]:
                ax.axhline(j_zero / j_star - 1, color="0.45", ls=":", lw=1.2, label="zero control")
        xlabels = ("counted evaluations of f", "training wall time [s]")
        for ax, xlabel, has_data in zip(axes[0], xlabels, drawn):
            if has_data:  # (a log axis without positive data cannot be drawn)
                ax.set_xscale("log")
                ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("gap to the oracle, J / J* − 1")
            ax.grid(alpha=0.3, which="both")
        handles, labels = axes[0][0].get_legend_handles_labels()
        fig.suptitle(f"{env.key}: learning curves (median, inter-quartile band over seeds)")
        fig.tight_layout()
        # below the axes (after the layout, so the axis labels keep their room)
        fig.legend(
            handles, labels, loc="upper center", ncol=3, frameon=False, bbox_to_anchor=(0.5, 0.0)
        )
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
    return path


def plot_profiles(aggregates: dict | None, path) -> Path | None:
    """rliable performance profiles: fraction of runs with normalised score > τ, with CIs."""
    prof = (aggregates or {}).get("profile")
    if not prof:
        return None
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tau = np.asarray(prof["tau"])
    with plt.rc_context(_FONT):
        fig, ax = plt.subplots(figsize=(6.5, 4.5))
        colours = plt.get_cmap("tab10").colors
        for i, (key, p) in enumerate((k, v) for k, v in prof.items() if k != "tau"):
            c = colours[i % 10]
            ax.plot(tau, p["value"], color=c, linestyle=_STYLES[i % len(_STYLES)], label=key)
            ax.fill_between(tau, p["ci_low"], p["ci_high"], color=c, alpha=0.15, lw=0)
        ax.set_xlabel("normalised score τ  (0 = zero control, 1 = oracle)")
        ax.set_ylabel("fraction of runs with score > τ")
        ax.grid(alpha=0.3)
        ax.legend(frameon=False)
        fig.tight_layout()
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
    return path
