"""Interval estimates over seeds (Agarwal et al., "Deep RL at the Edge of the Statistical
Precipice", NeurIPS 2021): the interquartile mean, the probability of improvement, and
percentile-bootstrap confidence intervals computed by ``scipy.stats.bootstrap``.

The point estimates are plain Python (``tdterm report`` without ``--ci`` imports neither
NumPy nor SciPy); the intervals import both on first use.
"""

from __future__ import annotations

import math
import statistics
from typing import Callable, Sequence

__all__ = ["BOOTSTRAP", "STATISTICS", "bootstrap_ci", "improvement_ci", "iqm", "probability_of_improvement"]

# The resampling every interval uses, printed under each table that shows one.
BOOTSTRAP = {"method": "percentile", "resamples": 2000, "seed": 0, "level": 0.95}


def iqm(values: Sequence[float]) -> float:
    """The interquartile mean: the mean of what is left after cutting int(n / 4) values from
    each end of the sorted sample (``scipy.stats.trim_mean(x, 0.25)``; for n < 4, the mean)."""
    xs = sorted(float(v) for v in values)
    k = int(0.25 * len(xs))
    return statistics.fmean(xs[k : len(xs) - k])


def median(values: Sequence[float]) -> float:
    return float(statistics.median(values))


STATISTICS: dict[str, Callable[[Sequence[float]], float]] = {"mean": statistics.fmean, "iqm": iqm, "median": median}


def probability_of_improvement(x: Sequence[float], y: Sequence[float]) -> float:
    """P(X > Y) for one draw of each: the Mann-Whitney statistic over all pairs, ties counting
    one half, divided by the number of pairs."""
    wins = sum((a > b) + 0.5 * (a == b) for a in x for b in y)
    return wins / (len(x) * len(y))


def _vectorized(name: str):
    import numpy as np

    if name == "mean":
        return lambda x, axis=-1: np.mean(x, axis=axis)
    if name == "median":
        return lambda x, axis=-1: np.median(x, axis=axis)
    if name == "iqm":
        from scipy.stats import trim_mean

        return lambda x, axis=-1: trim_mean(x, 0.25, axis=axis)
    raise ValueError(f"unknown statistic {name!r}; known: {', '.join(STATISTICS)}")


def _bootstrap(data, statistic, *, resamples: int, seed: int, method: str, level: float) -> tuple[float, float]:
    import numpy as np
    from scipy.stats import bootstrap

    result = bootstrap(data, statistic, n_resamples=resamples, vectorized=True, method=method,
                       confidence_level=level, rng=np.random.default_rng(seed))  # fmt: skip
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def bootstrap_ci(values: Sequence[float], statistic: str = "mean", **options) -> tuple[float, float]:
    """The ``level`` confidence interval of ``statistic`` (mean, iqm, median) over the seeds'
    values, from ``scipy.stats.bootstrap`` (``BOOTSTRAP``'s method, resamples and seed unless
    given); (nan, nan) for fewer than 2 values."""
    if len(values) < 2:
        return math.nan, math.nan
    import numpy as np

    opts = {**BOOTSTRAP, **options}
    return _bootstrap((np.asarray(values, float),), _vectorized(statistic), resamples=opts["resamples"],
                      seed=opts["seed"], method=opts["method"], level=opts["level"])  # fmt: skip


def improvement_ci(x: Sequence[float], y: Sequence[float], **options) -> tuple[float, float]:
    """The confidence interval of :func:`probability_of_improvement`, resampling each
    sample's seeds on its own (a stratified bootstrap); (nan, nan) below 2 values a side."""
    if len(x) < 2 or len(y) < 2:
        return math.nan, math.nan
    import numpy as np

    def statistic(a, b, axis=-1):
        a, b = np.moveaxis(a, axis, -1), np.moveaxis(b, axis, -1)
        greater = (a[..., :, None] > b[..., None, :]).mean(axis=(-2, -1))
        ties = (a[..., :, None] == b[..., None, :]).mean(axis=(-2, -1))
        return greater + 0.5 * ties

    opts = {**BOOTSTRAP, **options}
    return _bootstrap((np.asarray(x, float), np.asarray(y, float)), statistic, resamples=opts["resamples"],
                      seed=opts["seed"], method=opts["method"], level=opts["level"])  # fmt: skip
