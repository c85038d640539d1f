"""Interval estimates over seeds (Agarwal et al., "Deep RL at the Edge of the Statistical
Precipice", NeurIPS 2021): the interquartile mean, the probability of improvement, and
percentile-bootstrap confidence intervals computed by ``scipy.stats.bootstrap``; and the
reports' underline test, one-sided Welch t-tests with Holm's adjustment.

The point estimates are plain Python (``tdterm report`` without ``--ci`` imports neither
NumPy nor SciPy); the intervals import both on first use.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Sequence

__all__ = [
    "BOOTSTRAP",
    "STATISTICS",
    "bootstrap_ci",
    "holm",
    "improvement_ci",
    "iqm",
    "one_sided_welch",
    "probability_of_improvement",
    "student_t_cdf",
]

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


# The report's underline test: one-sided Welch t-tests, Holm-adjusted (tdterm.results.report).


def holm(p_values: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values, in the input order."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i])
    adjusted = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted


def _incomplete_beta(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b), by its continued fraction
    (modified Lentz), on the side of x where it converges fast."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - _incomplete_beta(b, a, 1.0 - x)
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    tiny, eps = 1e-300, 1e-16
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    f = d
    for m in range(1, 500):
        for numerator in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            f *= c * d
        if abs(c * d - 1.0) < eps:
            break
    return math.exp(log_front) * f / a


def student_t_cdf(dof: float, t: float) -> float:
    """P(T <= t) for Student's t with ``dof`` (real, > 0) degrees of freedom."""
    tail = 0.5 * _incomplete_beta(dof / 2.0, 0.5, dof / (dof + t * t))
    return tail if t < 0 else 1.0 - tail


def one_sided_welch(sample: Sequence[float], reference: Sequence[float]) -> float:
    """p of Welch's t-test, alternative: mean(sample) < mean(reference).

    The same as scipy.stats.ttest_ind(sample, reference, equal_var=False, alternative="less")
    (the tests check it), with the t CDF computed here: importing SciPy would take a fifth of
    `tdterm report`'s start-up."""
    sample, reference = [float(x) for x in sample], [float(x) for x in reference]
    mean_s, mean_r = statistics.fmean(sample), statistics.fmean(reference)
    var_s, var_r = statistics.variance(sample, mean_s), statistics.variance(reference, mean_r)
    if var_s == 0 and var_r == 0:
        return 0.0 if mean_s < mean_r else 1.0
    a, b = var_s / len(sample), var_r / len(reference)
    t = (mean_s - mean_r) / math.sqrt(a + b)
    dof = (a + b) ** 2 / (a**2 / (len(sample) - 1) + b**2 / (len(reference) - 1))
    return student_t_cdf(float(dof), float(t))
