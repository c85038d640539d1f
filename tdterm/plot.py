"""Learning curves: training return (original reward) against episodes, mean +- SD over seeds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .learners.registry import ALGORITHMS
from .report import HANDLER_ORDER, PAPER_TABLES, algorithm_label


def _smooth(curve: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(curve) < window:
        return curve
    kernel = np.ones(window) / window
    head = np.cumsum(curve[: window - 1]) / np.arange(1, window)
    return np.concatenate([head, np.convolve(curve, kernel, mode="valid")])


def _frame(runs, columns: list[str]) -> pd.DataFrame:
    """Done runs as a DataFrame (from records or a DataFrame), with at least ``columns``."""
    frame = runs if isinstance(runs, pd.DataFrame) else pd.DataFrame(list(runs))
    if "status" in frame:
        frame = frame[frame["status"] == "done"]
    for column in columns:
        if column not in frame:
            frame = frame.assign(**{column: pd.Series(dtype=object)})
    return frame


def plot_learning_curves(runs, out: Path, *, table: int = 1, smooth: int = 20) -> Path:
    """One panel per table column and algorithm, one line per handler (mean +- SD band).
    ``runs``: run records (with ``learning_curve``) or a DataFrame of them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if table not in PAPER_TABLES:
        raise ValueError(f"unknown table {table!r}; known tables: 1, 2")
    columns = PAPER_TABLES[table]
    runs = _frame(runs, ["algorithm", "handler", "task", "reward_sign", "seed", "learning_curve"])
    runs = runs[runs["learning_curve"].notna()]
    algorithms = [a for a in ALGORITHMS if a in set(runs["algorithm"])]
    if not algorithms:
        raise LookupError(f"the database holds no learning curves for Table {table}")
    # Columns nothing ran in are left out (all of them shown when none has runs).
    present = [c for c in columns if ((runs.task == c.task) & (runs.reward_sign == c.sign)).any()]
    columns = present or columns
    fig, axes = plt.subplots(
        len(algorithms), len(columns), figsize=(4.2 * len(columns), 3.2 * len(algorithms)), squeeze=False
    )
    colors = {"zero": "tab:red", "ignore": "tab:blue", "underest": "tab:green"}
    for i, algorithm in enumerate(algorithms):
        for j, column in enumerate(columns):
            ax = axes[i][j]
            cell = runs[(runs.algorithm == algorithm) & (runs.task == column.task) & (runs.reward_sign == column.sign)]
            handlers = [h for h in HANDLER_ORDER if h in set(cell.handler)] + sorted(
                set(cell.handler) - set(HANDLER_ORDER)
            )
            for handler in handlers:
                curves = [
                    _smooth(np.asarray(c, dtype=float), smooth) for c in cell[cell.handler == handler].learning_curve
                ]
                length = max(len(c) for c in curves)
                stacked = np.full((len(curves), length), np.nan)
                for k, c in enumerate(curves):
                    stacked[k, : len(c)] = c
                episodes = np.arange(1, length + 1)
                mean = np.nanmean(stacked, axis=0)
                sd = np.nanstd(stacked, axis=0)
                ax.plot(episodes, mean, color=colors.get(handler), label=f"{handler} (n={len(curves)})", lw=1.2)
                ax.fill_between(episodes, mean - sd, mean + sd, color=colors.get(handler), alpha=0.2, lw=0)
            ax.set_title(f"{algorithm_label(algorithm)}: {column.label}", fontsize=8)
            ax.tick_params(labelsize=7)
            if i == len(algorithms) - 1:
                ax.set_xlabel("episode", fontsize=8)
            if j == 0:
                ax.set_ylabel("training return", fontsize=8)
            if handlers:
                ax.legend(fontsize=6)
            else:
                ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes, fontsize=8)
    fig.suptitle(
        f"Learning curves, Table {table} (original reward, mean ± SD over seeds, {smooth}-episode moving average)",
        fontsize=9,
    )
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


COLORS = {"zero": "tab:red", "ignore": "tab:blue", "underest": "tab:green"}


def normalized_scores(runs, table: int) -> pd.DataFrame:
    """Each done run of the table's columns with ``score``: its test median min-max normalised
    over all the table's runs of its column (task and sign), so that columns compare."""
    columns = {(c.task, c.sign) for c in PAPER_TABLES[table]}
    frame = _frame(runs, ["algorithm", "handler", "task", "reward_sign", "seed", "test_median"])
    frame = frame[[(t, s) in columns for t, s in zip(frame["task"], frame["reward_sign"])]]
    frame = frame[frame["test_median"].notna()].copy()
    if frame.empty:
        raise LookupError(f"the database holds no finished runs for Table {'I' * table}")
    group = frame.groupby(["task", "reward_sign"])["test_median"]
    low, high = group.transform("min"), group.transform("max")
    span = (high - low).where(high > low, 1.0)
    frame["score"] = ((frame["test_median"] - low) / span).astype(float)
    return frame


def plot_profiles(runs, out: Path, *, table: int = 1, thresholds: int = 101) -> Path:
    """Per algorithm: performance profiles (the fraction of runs whose normalised score
    exceeds each threshold, one line per handler) and the interquartile mean of the
    normalised scores per handler, both with 95% stratified-bootstrap bands
    (:mod:`tdterm.stats`: scipy.stats.bootstrap, each column's seeds resampled on their own)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import bootstrap, trim_mean

    from .stats import BOOTSTRAP

    frame = normalized_scores(runs, table)
    taus = np.linspace(0.0, 1.0, thresholds)
    algorithms = [a for a in ALGORITHMS if a in set(frame["algorithm"])]
    handlers = sorted(set(frame["handler"]), key=lambda h: (HANDLER_ORDER + [h]).index(h))
    plt.rcParams.update({"font.size": 8})
    fig, axes = plt.subplots(len(algorithms), 2, figsize=(6.4, 2.6 * len(algorithms)), squeeze=False,
                             gridspec_kw={"width_ratios": [1.6, 1]})  # fmt: skip

    def interval(samples, statistic):
        if any(len(x) < 2 for x in samples):
            return None
        rng = np.random.default_rng(BOOTSTRAP["seed"])
        result = bootstrap(samples, statistic, n_resamples=BOOTSTRAP["resamples"], method=BOOTSTRAP["method"],
                           confidence_level=BOOTSTRAP["level"], vectorized=True, rng=rng)  # fmt: skip
        return result.confidence_interval

    for row, algorithm in enumerate(algorithms):
        profile_ax, iqm_ax = axes[row]
        for k, handler in enumerate(handlers):
            cell = frame[(frame["algorithm"] == algorithm) & (frame["handler"] == handler)]
            if cell.empty:
                continue
            samples = tuple(g["score"].to_numpy() for _, g in cell.groupby(["task", "reward_sign"]))
            color = COLORS.get(handler, f"C{k + 3}")

            def fraction_above(*xs, axis=-1, tau=0.0):
                return np.concatenate([np.moveaxis(x, axis, -1) for x in xs], axis=-1).__gt__(tau).mean(axis=-1)

            def iqm(*xs, axis=-1):
                return trim_mean(np.concatenate([np.moveaxis(x, axis, -1) for x in xs], axis=-1), 0.25, axis=-1)

            scores = np.concatenate(samples)
            profile = [(scores > t).mean() for t in taus]
            profile_ax.plot(taus, profile, color=color, label=f"{handler} (n={len(scores)})", lw=1.2)
            bands = [interval(samples, lambda *xs, axis=-1, t=t: fraction_above(*xs, axis=axis, tau=t)) for t in taus]
            if all(b is not None for b in bands):
                profile_ax.fill_between(taus, [b.low for b in bands], [b.high for b in bands], color=color,
                                        alpha=0.2, lw=0)  # fmt: skip
            point = float(trim_mean(scores, 0.25))
            ci = interval(samples, iqm)
            err = None if ci is None else [[point - ci.low], [ci.high - point]]
            iqm_ax.errorbar([point], [k], xerr=err, fmt="o", color=color, capsize=3, ms=4)
        profile_ax.set_title(f"{algorithm_label(algorithm)}: performance profile", fontsize=8)
        profile_ax.set_xlabel("normalised score τ (min-max per column)")
        profile_ax.set_ylabel("fraction of runs > τ")
        profile_ax.set_ylim(-0.02, 1.02)
        profile_ax.grid(alpha=0.3)
        profile_ax.legend(fontsize=7, loc="lower left")
        iqm_ax.set_title(f"{algorithm_label(algorithm)}: IQM", fontsize=8)
        iqm_ax.set_yticks(range(len(handlers)), handlers)
        iqm_ax.set_ylim(-0.6, len(handlers) - 0.4)
        iqm_ax.set_xlim(-0.02, 1.02)
        iqm_ax.set_xlabel("IQM of normalised scores")
        iqm_ax.grid(alpha=0.3, axis="x")
    fig.suptitle(f"Table {'I' * table}: bands and bars are {BOOTSTRAP['level']:.0%} {BOOTSTRAP['method']} "
                 f"bootstrap intervals ({BOOTSTRAP['resamples']} resamples, seed {BOOTSTRAP['seed']})",
                 fontsize=7)  # fmt: skip
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=200)
    plt.close(fig)
    return out
