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


def plot_learning_curves(runs: pd.DataFrame, out: Path, *, table: int = 1, smooth: int = 20) -> Path:
    """One panel per table column and algorithm, one line per handler (mean +- SD band)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if table not in PAPER_TABLES:
        raise ValueError(f"unknown table {table!r}; known tables: 1, 2")
    columns = PAPER_TABLES[table]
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
