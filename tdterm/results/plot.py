"""Figures: learning curves and diagnostics against env steps or episodes, performance profiles."""

from __future__ import annotations

import textwrap
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from tdterm.core.algorithms import ALGORITHMS
from tdterm.core.diagnostics import metric_names, series
from tdterm.core.handlers import PAPER_HANDLERS
from tdterm.core.stats import BOOTSTRAP
from tdterm.results.report import PAPER_TABLES, algorithm_label, table_name, task_columns
from tdterm.results.selection import by_value, value_text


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


# One column of a paper: the figure is drawn at this width, so its 8-pt text stays 8 pt there.
COLUMN_WIDTH_IN = 3.5
GRID_POINTS = 120  # the common x grid every run is put on


def _series(record, metric: str, x: str) -> tuple[np.ndarray, np.ndarray]:
    """A run's stored points of ``metric`` against ``x`` (``env_steps`` or ``episode``): from
    its diagnostics, or for ``return`` against episodes of a run stored without them, its
    learning curve."""

    diagnostics = record.get("diagnostics")
    if isinstance(diagnostics, dict):
        xs, ys = series(diagnostics, metric, x)
        return np.asarray(xs, float), np.asarray(ys, float)
    curve = record.get("learning_curve")
    if metric == "return" and x == "episode" and isinstance(curve, list) and curve:
        return np.arange(1, len(curve) + 1, dtype=float), np.asarray(curve, float)
    return np.empty(0), np.empty(0)


def _on_grid(xs: np.ndarray, ys: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """The run's values at the grid's x (linear between its points), NaN past its last point
    and before its first: a seed contributes only where it has data."""
    out = np.interp(grid, xs, ys)
    out[(grid < xs[0]) | (grid > xs[-1])] = np.nan
    return out


def _band(values: np.ndarray, band: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and band (SD, or a 95% percentile bootstrap interval of the mean over seeds) per x
    column of ``values`` (seeds x grid), over the seeds present in each column."""
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(values, axis=0)
        if band == "sd":
            sd = np.nanstd(values, axis=0)
            return mean, mean - sd, mean + sd
        n = values.shape[0]
        picks = rng.integers(0, n, (1000, n))
        resampled = np.nanmean(values[picks], axis=1)  # (1000, grid)
        low, high = np.nanpercentile(resampled, [2.5, 97.5], axis=0)
    return mean, low, high


def seed_curve(series, grid: np.ndarray, band: str = "sd", rng=None):
    """One handler's line from its seeds' ``series`` ((x, y) arrays each) on ``grid``: the mean
    and band over the seeds that have data at each x, NaN wherever fewer than half of them do
    (so that a line never turns into one seed's curve), and the x where seeds drop out (every
    seed's last point but the longest's)."""
    rng = np.random.default_rng(0) if rng is None else rng
    values = np.vstack([_on_grid(np.asarray(xs, float), np.asarray(ys, float), grid) for xs, ys in series])
    enough = np.sum(~np.isnan(values), axis=0) >= max(1, -(-len(series) // 2))
    mean, low, high = (np.where(enough, v, np.nan) for v in _band(values, band, rng))
    ends = sorted(float(xs[-1]) for xs, _ in series)[:-1]
    return mean, low, high, ends


def plot_learning_curves(
    runs, out: Path, *, table: int = 1, smooth: int = 10, x: str = "env_steps", metric: str | Sequence[str] = "return",
    band: str = "sd", dpi: int = 200, by: str | None = None, tasks: Sequence[str] | None = None,
) -> Path:  # fmt: skip
    """Curves of ``metric`` (a stored diagnostic, or a task's episode metric; ``return``: the
    training return on the original reward; a list of them: a row of panels each) against
    ``x`` (``env_steps`` or ``episode``): one panel per metric, algorithm and table column (or,
    with ``tasks``, per task and sign: :func:`tdterm.results.report.task_columns`), one line per handler.

    Each run's stored points are smoothed (a moving average of ``smooth`` points) and put on a
    common grid of the panel's x range; the mean over seeds is drawn only where at least half
    of the handler's seeds still have data, and a tick marks each x where a seed's data ends.
    ``band``: ``sd`` or ``ci`` (a 95% bootstrap interval of the mean over seeds). ``by`` (a
    swept key: lam, value_bounds, sac.hidden, ...) draws one line per handler and value. Drawn
    ``COLUMN_WIDTH_IN`` wide, two panels a row, 8-pt text."""
    import matplotlib  # noqa: PLC0415  (matplotlib loads on first use)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415  (matplotlib loads on first use)
    import matplotlib.ticker  # noqa: PLC0415  (matplotlib loads on first use)

    if tasks is None and table not in PAPER_TABLES:
        raise ValueError(f"unknown table {table!r}; known tables: 1, 2")
    if x not in ("env_steps", "episode"):
        raise ValueError(f"x must be env_steps or episode, got {x!r}")
    if band not in ("sd", "ci"):
        raise ValueError(f"band must be sd or ci, got {band!r}")
    metrics = [metric] if isinstance(metric, str) else list(metric)
    runs = _frame(runs, ["algorithm", "handler", "task", "reward_sign", "seed", "learning_curve", "diagnostics"])
    if tasks is not None:
        columns = task_columns(tasks, runs.to_dict("records"))
    else:
        columns = PAPER_TABLES[table]
        wanted = {(c.task, c.sign) for c in columns}
        if not any((t, s) in wanted for t, s in zip(runs["task"], runs["reward_sign"])):
            held = ", ".join(sorted(set(runs["task"]))) or "none"
            raise LookupError(
                f"the database holds no runs for {table_name(table)}: --tasks names the tasks to draw (held: {held})"
            )
    known = sorted({m for d in runs["diagnostics"] if isinstance(d, dict) for m in _metrics(d)})
    for name in metrics:
        if name != "return" and name not in known:
            raise LookupError(f"no stored diagnostic {name!r}; stored: {', '.join(known) or 'none'}")
    points = {}
    for index, record in runs.iterrows():
        for name in metrics:
            xs, ys = _series(record, name, x)
            if len(xs):
                points[(index, name)] = (xs, _smooth(ys, smooth))
    runs = runs.loc[sorted({i for i, _ in points})].copy()
    if by is not None:
        runs["handler"] = [f"{r['handler']} {by}={value_text(by_value(r, by))}" for _, r in runs.iterrows()]
    algorithms = [a for a in ALGORITHMS if a in set(runs["algorithm"])]
    if not algorithms:
        hint = (
            " (runs stored before diagnostics have curves against episodes only: --x episodes)"
            if x == "env_steps"
            else ""
        )
        where = f"Table {table}" if tasks is None else ", ".join(tasks)
        raise LookupError(f"the database holds no {', '.join(metrics)} curves for {where}{hint}")
    present = [c for c in columns if ((runs.task == c.task) & (runs.reward_sign == c.sign)).any()]
    panels = [(a, c, m) for m in metrics for a in algorithms for c in (present or columns)]
    ncols = min(2, len(panels))
    nrows = -(-len(panels) // ncols)
    width = COLUMN_WIDTH_IN
    fig, axes = plt.subplots(nrows, ncols, figsize=(width, 0.35 + 1.75 * nrows), squeeze=False, layout="constrained")
    rng = np.random.default_rng(0)
    seen: dict = {}
    # One algorithm and column, several metrics: each panel is titled by its metric, the
    # legend by the algorithm and column.
    single = len(metrics) > 1 and len({(a, c) for a, c, _ in panels}) == 1
    for k, (algorithm, column, name) in enumerate(panels):
        ax = axes[k // ncols][k % ncols]
        cell = runs[(runs.algorithm == algorithm) & (runs.task == column.task) & (runs.reward_sign == column.sign)]
        handlers = sorted(set(cell.handler), key=lambda h: (_handler_rank(h), h))
        cell = cell.loc[[i for i in cell.index if (i, name) in points]]
        top = max((points[(i, name)][0][-1] for i in cell.index), default=1.0)
        grid = np.linspace(0.0, top, GRID_POINTS)
        for handler in handlers:
            color = COLORS.get(handler) or (seen[handler][0] if handler in seen else f"C{(3 + len(seen)) % 10}")
            series = [points[(i, name)] for i in cell[cell.handler == handler].index]
            mean, low, high, ends = seed_curve(series, grid, band, rng)
            ax.plot(grid, mean, color=color, lw=1.0)
            ax.fill_between(grid, low, high, color=color, alpha=0.25, lw=0)
            if ends:
                ax.plot(ends, [0.0] * len(ends), "|", color=color, ms=5, mew=0.8,
                        transform=ax.get_xaxis_transform(), clip_on=False)  # fmt: skip
            seen.setdefault(handler, (color, set()))[1].add(len(series))
        title = (
            name
            if single
            else f"{algorithm_label(algorithm)} · {column.label}" + (f" · {name}" if len(metrics) > 1 else "")
        )
        ax.set_title(textwrap.fill(title, 26), fontsize=8)
        ax.tick_params(labelsize=8)
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(_short))
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(3))
        ax.xaxis.get_offset_text().set_fontsize(8)
        ax.yaxis.get_offset_text().set_fontsize(8)
        if k // ncols == nrows - 1 or k + ncols >= len(panels):
            ax.set_xlabel("env steps" if x == "env_steps" else "episode", fontsize=8)
        if k % ncols == 0 or len(metrics) > 1:
            ax.set_ylabel(name, fontsize=8)
        if not handlers:
            ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes, fontsize=8)
    for k in range(len(panels), nrows * ncols):
        axes[k // ncols][k % ncols].set_visible(False)
    handles = [plt.Line2D([], [], color=c, lw=1.2) for c, _ in seen.values()]
    labels = [f"{h} (n={'/'.join(str(n) for n in sorted(ns))})" for h, (_, ns) in seen.items()]
    what = "SD" if band == "sd" else "95% bootstrap CI of the mean"
    # Two entries a row while they fit the column's width at 8 pt (about 24 characters each).
    ncols = 1 if max((len(t) for t in labels), default=0) > 24 else min(2, len(labels))
    fig.legend(handles, labels, loc="outside upper center", ncols=ncols, fontsize=8, frameon=False,
               title=(f"{algorithm_label(panels[0][0])} · {panels[0][1].label}\n" if single else "")
               + f"mean ± {what} over seeds; | a seed's last point", title_fontsize=8)  # fmt: skip
    out = Path(out)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def _short(value: float, _position=None) -> str:
    """Tick labels that fit a narrow panel: 0, 50k, 1.5M."""
    for size, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(value) >= size:
            return f"{value / size:g}{suffix}"
    return f"{value:g}"


def _handler_rank(label: str) -> int:
    name = label.split(" ", 1)[0]
    return PAPER_HANDLERS.index(name) if name in PAPER_HANDLERS else len(PAPER_HANDLERS)


def _metrics(diagnostics: dict) -> list[str]:
    return metric_names(diagnostics)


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
    (:mod:`tdterm.core.stats`: scipy.stats.bootstrap, each column's seeds resampled on their own)."""
    import matplotlib  # noqa: PLC0415  (matplotlib loads on first use)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415  (matplotlib loads on first use)
    from scipy.stats import bootstrap, trim_mean  # noqa: PLC0415  (scipy loads on first use)

    frame = normalized_scores(runs, table)
    taus = np.linspace(0.0, 1.0, thresholds)
    algorithms = [a for a in ALGORITHMS if a in set(frame["algorithm"])]
    handlers = sorted(set(frame["handler"]), key=lambda h: (list(PAPER_HANDLERS) + [h]).index(h))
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
