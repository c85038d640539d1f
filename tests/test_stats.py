"""Reports that never pool configurations, and say how sure they are (issue 13): --where,
--grid and --by on databases holding several configurations; bootstrap intervals, IQM and the
probability of improvement against SciPy and hand-computed cases; summarize on a DataFrame."""

import json
import math
import re

import numpy as np
import pytest
import scipy.stats

from helpers import tdterm
from tdterm.core.stats import BOOTSTRAP, bootstrap_ci, improvement_ci, iqm, probability_of_improvement
from tdterm.grids.grid import spec_from_dict
from tdterm.results.report import improvements, render, summarize
from tdterm.results.store import Store

BASE = {"algorithms": ["ppo"], "handlers": ["zero", "underest"], "tasks": ["pendulum-mujoco"],
        "signs": ["negative"], "seeds": [0, 1, 2], "episodes": 4, "test_episodes": 2}  # fmt: skip


def _fill(db, spec: dict, value) -> dict:
    """Add the grid and finish its runs with test_median = value(run); {(handler, seed): median}."""
    store = Store(str(db))
    store.upgrade()
    store.add_grid(spec_from_dict(spec), code_version="test")
    given = {}
    while (run := store.claim(host="t", pid=1, max_attempts=3)) is not None:
        median = value(run)
        store.finish(run.id, {"code_version": "test", "test_median": median, "test_returns": [median, median],
                              "learning_curve": [0.0, median], "episodes": 4, "env_steps": 40,
                              "train_seconds": 0.1})  # fmt: skip
        given[(run.handler, run.seed)] = median
    store.dispose()
    return given


def _cell(markdown: str, handler: str) -> str:
    row = next(line for line in markdown.splitlines() if line.startswith(f"| PPO-based | {handler} |"))
    return row.split("|")[4].strip()  # Pendulum Mujoco Negative


@pytest.mark.parametrize(
    "other,where",
    [({"lam": 0.25}, ("lam=0.25", "lam=0.5")),
     ({"ppo": {"hidden": 32}}, ("hidden=32", "hidden=64")),
     ({"ppo": {"hidden": 32}}, ("ppo.hidden=32", "ppo.hidden=64"))],
)  # fmt: skip
def test_two_configurations_are_never_pooled_and_where_picks_each(tmp_path, other, where):
    db = tmp_path / "two.db"
    first = _fill(db, {**BASE, "name": "paper"}, lambda r: 100.0 + 10 * r.seed + (r.handler == "zero"))
    second = _fill(db, {**BASE, **other, "name": "other"}, lambda r: 5000.0 + r.seed)
    proc = tdterm("report", "--db", db, "--format", "markdown")
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr  # one line
    assert "2 configurations" in lines[0] and "grid paper" in lines[0] and "grid other" in lines[0]
    assert "--where" in lines[0] and "never averages" in lines[0]
    key = where[0].split("=")[0]
    assert f"{key}=" in lines[0]
    for pick, given in ((where[1], first), (where[0], second)):
        text = tdterm("report", "--db", db, "--format", "markdown", "--where", pick, check=True).stdout
        for handler in ("zero", "underest"):
            values = [v for (h, _), v in given.items() if h == handler]
            want = f"{np.mean(values):.1f} ({np.std(values, ddof=1):.1f})"
            assert _cell(text, handler).replace("<u>", "").replace("</u>", "") == want
    by_grid = tdterm("report", "--db", db, "--format", "markdown", "--grid", "other", check=True).stdout
    assert _cell(by_grid, "zero") == "5001.0 (1.0)"
    # plot refuses the same way, and picks the same way
    refused = tdterm("plot", "--db", db, "--out", tmp_path / "c.png")
    assert refused.returncode == 2 and "configurations" in refused.stderr
    tdterm("plot", "--db", db, "--out", tmp_path / "c.png", "--where", where[1], check=True)
    assert (tmp_path / "c.png").stat().st_size > 1000
    # export keeps every run, each row naming its configuration
    rows = tdterm("export", "--db", db, check=True).stdout.splitlines()
    header = rows[0].split(",")
    assert len(rows) == 1 + 12 and {"lam", "truncation", "config_hash", "hidden", "test_returns"} <= set(header)
    status = tdterm("status", "--db", db, check=True).stdout
    assert "paper" in status and "other" in status and "configurations (2)" in status


def test_a_where_key_or_grid_that_is_not_there_is_one_line(tmp_path):
    db = tmp_path / "one.db"
    _fill(db, {**BASE, "name": "paper"}, lambda r: 1.0)
    for args, message in ((["--where", "colour=red"], "no run has that key"), (["--where", "lam"], "KEY=VALUE"),
                          (["--grid", "nope"], "no grid named 'nope'")):  # fmt: skip
        proc = tdterm("report", "--db", db, *args)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    proc = tdterm("report", "--db", db, "--where", "lam=0.3")
    assert proc.returncode == 2 and "no runs matching" in proc.stderr


def test_a_lambda_sweep_reports_one_row_per_lambda(tmp_path):
    db = tmp_path / "sweep.db"
    spec = {**BASE, "handlers": ["underest"], "lam": [0.0, 0.5, 1.0], "name": "sweep"}
    given = {}
    store = Store(str(db))
    store.upgrade()
    store.add_grid(spec_from_dict(spec), code_version="t")
    while (run := store.claim(host="t", pid=1, max_attempts=3)) is not None:
        lam = run.config["lam"]
        median = 1000 * lam + run.seed
        given.setdefault(lam, []).append(median)
        result = {"code_version": "t", "test_median": median, "test_returns": [median], "learning_curve": [0.0],
                  "episodes": 4, "env_steps": 40, "train_seconds": 0.1}  # fmt: skip
        store.finish(run.id, result)
    assert tdterm("report", "--db", db).returncode == 2  # three configurations in one cell
    text = tdterm("report", "--db", db, "--format", "markdown", "--by", "lam", check=True).stdout
    for lam, values in given.items():
        assert (
            _cell(text, f"underest lam={lam:g}")
            .replace("<u>", "")
            .replace("</u>", "")
            .startswith(f"{np.mean(values):.1f} (")
        )
    order = [line.split("|")[2].strip() for line in text.splitlines() if line.startswith("| PPO-based")]
    assert order == ["underest lam=0", "underest lam=0.5", "underest lam=1"]
    assert "<u>" in _cell(text, "underest lam=0")  # clearly worse than lam=1 (Welch + Holm)


def test_the_bootstrap_interval_is_scipys_on_the_same_resamples():
    sample = [9357.4, 9359.9, 1235.1, 27.0, 5210.3, 8800.0]
    for name, statistic in (("mean", np.mean), ("iqm", lambda x, axis: scipy.stats.trim_mean(x, 0.25, axis=axis)),
                            ("median", np.median)):  # fmt: skip
        want = scipy.stats.bootstrap((np.array(sample),), statistic, n_resamples=BOOTSTRAP["resamples"],
                                     method="percentile", rng=np.random.default_rng(BOOTSTRAP["seed"]))  # fmt: skip
        low, high = bootstrap_ci(sample, name)
        assert (low, high) == (want.confidence_interval.low, want.confidence_interval.high)
        assert low < high
    assert BOOTSTRAP["resamples"] >= 2000
    assert all(math.isnan(v) for v in bootstrap_ci([1.0], "mean"))
    # another seed gives another (but close) interval: the seed is used
    assert bootstrap_ci(sample, "mean", seed=1) != bootstrap_ci(sample, "mean")


def test_iqm_is_scipys_trimmed_mean():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 4, 5, 8, 12, 13):
        x = rng.normal(size=n).tolist()
        assert iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25), rel=1e-12)


def test_probability_of_improvement_by_hand():
    # x = 3, 5, 5; y = 5, 1: pairs (3,5) 0, (3,1) 1, (5,5) 1/2, (5,1) 1, (5,5) 1/2, (5,1) 1 -> 4 / 6
    assert probability_of_improvement([3, 5, 5], [5, 1]) == pytest.approx(4 / 6)
    assert probability_of_improvement([1, 2], [3, 4]) == 0.0
    assert probability_of_improvement([2, 2], [2, 2]) == 0.5
    u = scipy.stats.mannwhitneyu([3, 5, 5], [5, 1]).statistic
    assert probability_of_improvement([3, 5, 5], [5, 1]) == pytest.approx(u / 6)
    low, high = improvement_ci([3, 5, 5, 6], [5, 1, 2])
    assert 0.0 <= low <= probability_of_improvement([3, 5, 5, 6], [5, 1, 2]) <= high <= 1.0


def _records():
    out = []
    for handler, values in (("zero", [26.9, 27.0, 26.8]), ("underest", [9357.4, 9359.9, 1235.1]),
                            ("ignore", [35.1, 35.2, 35.0])):  # fmt: skip
        for seed, v in enumerate(values):
            out.append({"algorithm": "ppo", "handler": handler, "task": "pendulum-mujoco", "reward_sign": "negative",
                        "seed": seed, "test_median": v, "status": "done", "config_hash": "c1"})  # fmt: skip
    return out


def test_summarize_gives_the_same_on_a_dataframe_and_on_its_records():
    import pandas as pd

    records = _records()
    frame = pd.DataFrame(records)
    for kwargs in ({}, {"ci": True}):
        assert json.dumps(summarize(frame, **kwargs), default=str) == json.dumps(summarize(records, **kwargs),
                                                                                 default=str)  # fmt: skip
    cells = {c["handler"]: c for c in summarize(records, ci=True)}
    assert cells["underest"]["iqm"] == pytest.approx(np.mean([9357.4, 9359.9, 1235.1]))  # n=3: no trimming
    assert cells["underest"]["ci_low"] <= cells["underest"]["mean"] <= cells["underest"]["ci_high"]
    assert cells["zero"]["median"] == 26.9
    mixed = records + [{**records[0], "config_hash": "c2", "seed": 9}]
    with pytest.raises(LookupError, match="2 configurations"):
        summarize(mixed)


def test_improvements_name_the_best_other_handler():
    rows = {r["handler"]: r for r in improvements(_records())}
    assert rows["underest"]["other"] == "ignore" and rows["underest"]["p"] == 1.0
    assert rows["zero"]["other"] == "underest" and rows["zero"]["p"] == 0.0
    assert rows["ignore"]["other"] == "underest"
    text = render(_records(), 1, "markdown", ci=True, stat="iqm")
    assert "P(underest > ignore) = 1.00" in text and "percentile bootstrap" in text and "2000 resamples" in text
    assert re.search(r"\| PPO-based \| underest \| — \| 6650\.8 \[\d+\.\d, \d+\.\d\]", text)


def test_report_ci_and_the_profile_plot_on_the_example_database(tmp_path):
    text = tdterm("report", "--db", "examples/quick.db", "--table", "1", "--ci", "--format", "markdown",
                  check=True).stdout  # fmt: skip
    assert "[95% CI]" in text and "P(underest > ignore)" in text
    for suffix in (".png", ".svg"):
        out = tmp_path / f"profile{suffix}"
        tdterm("plot", "--db", "examples/quick.db", "--profile", "--out", out, check=True)
        assert out.stat().st_size > 5000


def test_a_report_names_each_algorithms_budget_and_where_scopes_a_run_key(tmp_path):
    db = tmp_path / "budgets.db"
    spec = {**BASE, "algorithms": ["ppo", "sac"], "name": "b", "max_steps": 300_000,
            "budget": {"sac": {"max_steps": 60_000}}}  # fmt: skip
    _fill(db, spec, lambda r: 10.0 + r.seed)
    text = tdterm("report", "--db", db, "--format", "markdown", check=True).stdout
    assert "PPO-based 4 episodes or 300000 env steps (pendulum-mujoco)" in text
    assert "SAC-based 4 episodes or 60000 env steps (pendulum-mujoco)" in text
    only_sac = tdterm("report", "--db", db, "--format", "markdown", "--where", "sac.max_steps=60000", check=True)
    assert "| SAC-based |" in only_sac.stdout and "| PPO-based |" in only_sac.stdout  # PPO's runs pass
    none = tdterm("report", "--db", db, "--format", "markdown", "--where", "max_steps=60000", check=True)
    assert "| PPO-based |" not in none.stdout
