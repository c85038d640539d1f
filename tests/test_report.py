import math
import sqlite3
import struct

import numpy as np
import pandas as pd
import pytest

from helpers import tdterm
from tdterm.core.stats import holm
from tdterm.results.report import load_published, summarize


def frame(cells):
    """cells: {(algorithm, handler, task, sign): [test medians]} -> one record per seed."""
    rows = []
    for (a, h, t, s), values in cells.items():
        for seed, v in enumerate(values):
            rows.append({"algorithm": a, "handler": h, "task": t, "reward_sign": s, "seed": seed, "test_median": v})
    return rows


def row(summary, handler):
    (r,) = [r for r in summary if r["handler"] == handler]
    return r


def underlined(summary):
    return [r["handler"] for r in summary if r["underline"]]


CELL = ("sac", "{}", "pendulum-mujoco", "negative")


def cells(**by_handler):
    return frame({(CELL[0], h, CELL[2], CELL[3]): v for h, v in by_handler.items()})


def test_clear_loser_is_underlined_and_the_reference_never():
    s = summarize(cells(zero=[35.0, 36.0, 35.5, 34.9], underest=[9000.0, 8000.0, 9300.0, 8800.0]))
    zero, under = row(s, "zero"), row(s, "underest")
    assert zero["underline"] and zero["p_value"] < 0.01
    assert not under["underline"] and math.isnan(under["p_value"])
    assert zero["n"] == 4 and zero["mean"] == pytest.approx(35.35)
    assert zero["sd"] == pytest.approx(np.std([35.0, 36.0, 35.5, 34.9], ddof=1))


def test_near_tie_is_not_underlined():
    s = summarize(cells(zero=[100.0, 120.0, 90.0], ignore=[101.0, 119.0, 92.0]))
    assert len(s) == 2 and underlined(s) == []


def test_holm_changes_a_verdict():
    # Each loser alone is clearly below the reference (one-sided p 0.040 and 0.029 < 0.05);
    # tested together, Holm doubles the smaller p (0.058) and both verdicts flip.
    from scipy import stats

    ref = [10.0, 11.0, 12.0, 10.5, 11.5]
    zero = [9.1, 9.9, 11.05, 9.45, 10.5]
    ignore = [9.0, 9.8, 10.95, 9.35, 10.4]
    p_zero = stats.ttest_ind(zero, ref, equal_var=False, alternative="less").pvalue
    p_ignore = stats.ttest_ind(ignore, ref, equal_var=False, alternative="less").pvalue
    assert p_ignore < p_zero < 0.05 < 2 * p_ignore
    assert row(summarize(cells(underest=ref, zero=zero)), "zero")["underline"]
    assert row(summarize(cells(underest=ref, ignore=ignore)), "ignore")["underline"]
    together = summarize(cells(underest=ref, zero=zero, ignore=ignore))
    assert underlined(together) == []
    assert row(together, "ignore")["p_value"] == pytest.approx(2 * p_ignore)
    assert row(together, "zero")["p_value"] == pytest.approx(2 * p_ignore)  # Holm keeps order


def test_holm_adjustment_by_hand():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5]) == [0.5]


def test_zero_variance_cases():
    s = summarize(cells(zero=[35.5, 35.5, 35.5], underest=[40.0, 40.0, 40.0]))
    assert row(s, "zero")["underline"] and row(s, "zero")["p_value"] == 0.0
    s = summarize(cells(zero=[40.0, 40.0], underest=[40.0, 40.0]))
    assert underlined(s) == []
    assert sorted(-1 if math.isnan(r["p_value"]) else r["p_value"] for r in s) == [-1, 1.0]


def test_a_handler_with_fewer_than_two_seeds_leaves_the_group_untested():
    s = summarize(cells(zero=[1.0], underest=[9000.0, 9100.0]))
    assert underlined(s) == [] and all(math.isnan(r["p_value"]) for r in s)
    assert math.isnan(row(s, "zero")["sd"])


def test_groups_are_separate_per_algorithm_task_and_sign():
    df = frame(
        {
            ("sac", "zero", "pendulum-mujoco", "negative"): [1.0, 1.1, 0.9],
            ("sac", "underest", "pendulum-mujoco", "negative"): [50.0, 51.0, 49.0],
            ("ppo", "zero", "pendulum-mujoco", "negative"): [50.0, 51.0, 49.0],
            ("ppo", "underest", "pendulum-mujoco", "negative"): [1.0, 1.1, 0.9],
        }
    )
    s = summarize(df)
    assert {(r["algorithm"], r["handler"]) for r in s if r["underline"]} == {("sac", "zero"), ("ppo", "underest")}


def test_runs_without_a_test_median_are_left_out_and_bad_input_is_named():
    rows = cells(zero=[35.0, 36.0, 35.2], underest=[9000.0, 9100.0, 8900.0])
    rows += [{**rows[0], "seed": 7, "test_median": None}, {**rows[0], "seed": 8, "test_median": float("nan")}]
    s = summarize(rows)
    assert row(s, "zero")["n"] == 3 and row(s, "zero")["underline"]
    with pytest.raises(ValueError, match="test_median"):
        summarize([{"algorithm": "sac", "handler": "zero", "task": "t", "reward_sign": "original", "seed": 0}])


def test_published_tables_ship_with_the_package():
    p = load_published()
    assert len(p) == 72
    (cell,) = [
        r
        for r in p
        if (r["algorithm"], r["handler"], r["task"], r["reward_sign"]) == ("ppo", "zero", "pendulum-mujoco", "negative")
    ]
    assert cell["mean"] == 35.6 and cell["underlined"] is True
    assert sum(r["underlined"] for r in p) not in (0, 72)


@pytest.mark.parametrize("fmt", ["rich", "markdown", "latex", "csv"])
def test_each_format_renders_the_smoke_database(smoke_db, fmt):
    proc = tdterm("report", "--db", smoke_db, "--table", "1", "--format", fmt, check=True)
    out = proc.stdout
    if fmt == "csv":
        table = pd.read_csv(__import__("io").StringIO(out))
        measured = table[table.n > 0]
        assert set(measured.task) == {"pendulum-mujoco"} and set(measured.reward_sign) == {"negative"}
        assert len(table) == 4 * 8 and {"underline", "p_value", "mean", "sd"} <= set(table.columns)
        return
    assert "20 episodes" in out and "2 seeds" in out and "3 test episodes" in out
    if fmt == "rich":  # columns where nothing ran are hidden, and named
        assert "Not shown, no runs: Pendulum Mujoco Positive" in out
    else:
        assert "—" in out or "---" in out  # cells nothing ran in
    if fmt == "markdown":
        assert "| PPO-based | zero |" in out and "Holm" in out
    if fmt == "latex":
        assert "\\begin{tabular}" in out and "\\textit{underest}" in out
    if fmt == "rich":
        assert "PPO-based" in out and "SAC-based" in out


def test_underline_markup_in_markdown_and_latex(tmp_path):
    """A database with a clear loser: markdown and LaTeX carry their underline markup."""

    db = tmp_path / "u.db"
    tdterm("db", "upgrade", "--db", db, check=True)
    _insert(db, {"zero": [35.0, 36.0, 35.2], "underest": [9000.0, 9100.0, 8900.0]})
    md = tdterm("report", "--db", db, "--format", "markdown", check=True).stdout
    assert "<u>35.4</u> (0.5)" in md and "9000.0 (100.0)" in md
    tex = tdterm("report", "--db", db, "--format", "latex", check=True).stdout
    assert "\\underline{35.4} (0.5)" in tex


def test_missing_seeds_show_n_and_paper_side_by_side(tmp_path):
    db = tmp_path / "n.db"
    tdterm("db", "upgrade", "--db", db, check=True)
    _insert(db, {"zero": [35.0, 36.0, None], "underest": [9000.0, 9100.0, 8900.0]})
    md = tdterm("report", "--db", db, "--format", "markdown", "--paper", check=True).stdout
    assert "n=2" in md
    assert "paper <u>35.5</u> (0.0)" in md  # the published SAC zero cell
    assert "Underline verdicts agree with the paper in 2 of 2 cells" in md


def _insert(db, medians):
    con = sqlite3.connect(db)
    for handler, values in medians.items():
        for seed, v in enumerate(values):
            con.execute(
                "insert into runs (algorithm, handler, task, reward_sign, seed, config_hash, episodes_budget, "
                "max_steps, test_episodes, config, hyperparameters, status, attempts, test_median, "
                "learning_curve) values ('sac', ?, 'pendulum-mujoco', 'negative', ?, 'h', 2000, null, 100, "
                "'{}', '{}', ?, 1, ?, ?)",
                (handler, seed, "done" if v is not None else "failed", v, "[1.0, 2.0, 3.0]"),
            )
    con.commit()
    con.close()


def test_plot_writes_a_png_that_opens(smoke_db, tmp_path):
    out = tmp_path / "curves.png"
    tdterm("plot", "--db", smoke_db, "--out", out, check=True)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    assert width > 400 and height > 200
    from matplotlib import image

    pixels = image.imread(out)
    assert pixels.shape[0] == height and pixels.std() > 0  # not a blank image


@pytest.mark.parametrize(
    "args,message",
    [(["--table", "3"], "unknown table 3"), (["--format", "html"], "unknown format 'html'")],
)
def test_report_bad_input(smoke_db, args, message):
    proc = tdterm("report", "--db", smoke_db, *args)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr


def test_report_on_a_file_that_is_not_a_database_and_on_an_empty_one(tmp_path):
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"\x00\x01 not sqlite" * 10)
    proc = tdterm("report", "--db", junk)
    assert proc.returncode == 2 and "not an SQLite database" in proc.stderr
    empty = tmp_path / "empty.db"
    tdterm("db", "upgrade", "--db", empty, check=True)
    proc = tdterm("report", "--db", empty, "--table", "1")
    assert proc.returncode == 2 and "holds no runs" in proc.stderr and "Traceback" not in proc.stderr
    proc = tdterm("plot", "--db", empty, "--out", tmp_path / "x.png")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


@pytest.mark.parametrize("seed", range(5))
def test_welch_matches_scipy_stats(seed):
    from scipy import stats

    from tdterm.core.stats import one_sided_welch

    rng = np.random.default_rng(seed)
    a, b = rng.normal(0, 1 + seed, 3 + seed), rng.normal(0.5, 1, 12)
    expected = stats.ttest_ind(a, b, equal_var=False, alternative="less").pvalue
    assert one_sided_welch(a, b) == pytest.approx(expected, rel=1e-9)


def test_student_t_cdf_matches_scipy():
    from scipy.special import stdtr

    from tdterm.core.stats import student_t_cdf

    for dof in (1.0, 1.3, 2.0, 5.5, 11.7, 30.0, 200.0):
        for t in (-40.0, -8.0, -3.0, -1.0, -0.1, 0.0, 0.5, 2.0, 6.0, 25.0):
            assert student_t_cdf(dof, t) == pytest.approx(float(stdtr(dof, t)), rel=1e-9, abs=1e-15), (dof, t)


def test_plot_is_one_paper_column_wide_and_takes_metric_x_and_band(smoke_db, tmp_path):
    for args in ([], ["--metric", "q_mean", "--band", "ci"], ["--x", "episodes", "--metric", "u_mean"]):
        out = tmp_path / "fig.png"
        tdterm("plot", "--db", smoke_db, "--out", out, *args, check=True)
        width, height = struct.unpack(">II", out.read_bytes()[16:24])
        assert width == 700 and height > 300  # 3.5 in at 200 dpi
    proc = tdterm("plot", "--db", smoke_db, "--out", tmp_path / "x.png", "--metric", "nope")
    assert proc.returncode == 2 and "no stored diagnostic 'nope'" in proc.stderr and "q_mean" in proc.stderr
    proc = tdterm("plot", "--db", smoke_db, "--out", tmp_path / "x.png", "--x", "time")
    assert proc.returncode == 2 and "--x must be env_steps or episodes" in proc.stderr


def test_a_mean_curve_needs_half_the_seeds_and_marks_where_they_drop_out():
    from tdterm.results.plot import seed_curve

    grid = np.linspace(0, 100, 11)
    long = (np.array([0.0, 100.0]), np.array([0.0, 10.0]))
    short = [(np.array([0.0, 40.0]), np.array([2.0, 2.0])), (np.array([0.0, 60.0]), np.array([4.0, 4.0]))]
    mean, low, high, ends = seed_curve([long, *short], grid)
    assert ends == [40.0, 60.0]
    assert mean[0] == pytest.approx(2.0) and mean[4] == pytest.approx((4.0 + 2.0 + 4.0) / 3)
    assert mean[6] == pytest.approx((6.0 + 4.0) / 2)  # two of three seeds: still drawn
    assert np.isnan(mean[7:]).all() and np.isnan(low[7:]).all()  # one seed of three: not a mean
    mean, low, high, _ = seed_curve([long, *short], grid, band="ci")
    assert (low[:7] <= mean[:7]).all() and (mean[:7] <= high[:7]).all()


def _records(cells):
    return [{**r, "status": "done", "episodes_budget": 100, "max_steps": None, "test_episodes": 100,
             "episodes": 100, "env_steps": 1000} for r in frame(cells)]  # fmt: skip


def test_claims_are_checked_group_by_group_from_the_underline_test():
    from tdterm.results.claims import FAILS, HOLDS, UNTESTABLE, check
    from tdterm.results.report import build_table

    collapse = {"zero": [35.0, 36.0, 35.5, 34.9], "ignore": [8900.0, 8100.0, 9200.0, 8700.0],
                "underest": [9000.0, 8000.0, 9300.0, 8800.0]}  # fmt: skip
    nothing = {
        "zero": [30.0, 31.0, 30.5, 29.0],
        "ignore": [33.0, 30.0, 31.0, 32.0],
        "underest": [30.0, 29.0, 31.0, 30.0],
    }
    runs = {("sac", h, "pendulum-mujoco", "negative"): v for h, v in collapse.items()}
    runs.update({("sac", h, "pendulum-bullet", "negative"): v for h, v in nothing.items()})
    runs.update({("sac", h, "reacher-mujoco", "positive"): [-9.0, -8.0] for h in collapse})
    runs[("sac", "ignore", "reacher-mujoco", "positive")] = [-9.0]  # one seed: no test
    verdicts = check(build_table(_records(runs), 1, paper=True))
    got = {(v.claim.text[:40], v.task, v.sign): v.verdict for v in verdicts}
    zero_claim = "with the negative reward `zero` does not learn"[:40]
    assert got[(zero_claim, "pendulum-mujoco", "negative")] == HOLDS
    # Nothing learned on pendulum-bullet (the paper's means there span 140.5 to ~10k): untestable.
    assert got[(zero_claim, "pendulum-bullet", "negative")] == UNTESTABLE
    learns = [v for v in verdicts if "learns Pendulum where" in v.claim.text and v.task == "pendulum-mujoco"]
    assert [v.verdict for v in learns] == [HOLDS]
    never = {v.task: v.verdict for v in verdicts if v.claim.text.startswith("`underest` is never")}
    assert never == {"pendulum-mujoco": HOLDS, "pendulum-bullet": UNTESTABLE, "reacher-mujoco": UNTESTABLE}
    ignore_fails = {v.task: v.verdict for v in verdicts if "SAC-based learner `ignore` fails" in v.claim.text}
    assert ignore_fails["pendulum-mujoco"] == HOLDS
    assert "fewer than 2 seeds for ignore" in next(v.evidence for v in verdicts if v.task == "reacher-mujoco")
    # Where zero is as good as the others, "zero is clearly worse" does not hold.
    even = {("sac", h, "pendulum-mujoco", "negative"): [9000.0, 9100.0, 8900.0] for h in collapse}
    (first,) = [v for v in check(build_table(_records(even), 1, paper=True)) if v.claim.text.startswith(zero_claim)]
    assert first.verdict == FAILS


def test_report_prints_the_claims(smoke_db):
    out = tdterm("report", "--db", smoke_db, "--table", "1", "--claims", check=True).stdout
    assert "The paper's claims, checked on this table" in out and "`underest` is never clearly worse" in out


def test_learned_is_judged_on_the_papers_scale_for_the_task_and_sign_over_both_algorithms():
    from tdterm.results.claims import HOLDS, UNTESTABLE, check, paper_scales
    from tdterm.results.report import build_table

    # SAC pendulum-bullet positive: the paper's SAC means there span 6665.9-9043.3 (midpoint
    # 7854.6); the column's, with PPO's, 1915.8-9043.3 (midpoint 5479.6). 7475 is learning.
    learned = {"zero": [7400.0, 7500.0, 7450.0], "ignore": [7300.0, 7475.0, 7400.0],
               "underest": [7475.0, 7480.0, 7470.0]}  # fmt: skip
    runs = {("sac", h, "pendulum-bullet", "positive"): v for h, v in learned.items()}
    table = build_table(_records(runs), 1, paper=True)
    assert paper_scales(table)[("pendulum-bullet", "positive")] == (1915.8, 9043.3)
    never = [v for v in check(table) if v.claim.text.startswith("`underest` is never")]
    assert [v.verdict for v in never] == [HOLDS]
    # Below the column's midpoint: nothing learned, whatever the group's own range.
    low = {h: [x / 3 for x in v] for h, v in learned.items()}
    runs = {("sac", h, "pendulum-bullet", "positive"): v for h, v in low.items()}
    (verdict,) = [v for v in check(build_table(_records(runs), 1, paper=True)) if v.claim.text.startswith("`underest`")]
    assert verdict.verdict == UNTESTABLE and "pendulum-bullet positive (1915.8–9043.3)" in verdict.evidence
