"""`tdterm report --disagreements`: each cell whose verdict is not the paper's, with its reading."""

from __future__ import annotations

from helpers import tdterm


def _diagnostics(start: float, end: float, points: int = 50) -> dict:
    """A stored curve rising linearly from ``start`` to ``end`` over 50k env steps."""
    steps = [1000 * (i + 1) for i in range(points)]
    returns = [start + (end - start) * i / max(1, points - 1) for i in range(points)]
    return {"rule": "test", "episodes": points, "columns": {"episode": list(range(1, points + 1)),
            "env_steps": steps, "return": returns}}  # fmt: skip


def _records(cells: dict, curves: dict) -> list[dict]:
    rows = []
    for (a, h, t, s), values in cells.items():
        for seed, v in enumerate(values):
            rows.append({"algorithm": a, "handler": h, "task": t, "reward_sign": s, "seed": seed, "test_median": v,
                         "status": "done", "episodes_budget": 100, "max_steps": 50_000, "test_episodes": 100,
                         "episodes": 100, "env_steps": 50_000, "diagnostics": curves.get((a, h, t, s))})  # fmt: skip
    return rows


def test_trend_is_the_last_fifth_against_the_fifth_before():
    from tdterm.results.disagreements import trend

    assert trend(_diagnostics(0.0, 100.0)) > 15.0  # rising: about 20 (a fifth of the rise)
    assert abs(trend(_diagnostics(50.0, 50.0))) < 1e-9
    assert trend(_diagnostics(100.0, 0.0)) < -15.0
    assert trend(None) is None
    assert trend(_diagnostics(0.0, 1.0, points=1)) is None  # no point in the fifth before the last


def test_each_disagreement_gets_the_first_reading_that_applies():
    from tdterm.results.disagreements import render_disagreements

    flat, rising = _diagnostics(300.0, 300.0), _diagnostics(0.0, 3000.0)
    cells = {
        # Agrees with the paper (zero collapses, underlined there too): not listed.
        ("sac", "zero", "pendulum-mujoco", "negative"): [35.0, 36.0, 35.5, 34.9],
        ("sac", "ignore", "pendulum-mujoco", "negative"): [8900.0, 8100.0, 9200.0, 8700.0],
        ("sac", "underest", "pendulum-mujoco", "negative"): [9000.0, 8000.0, 9300.0, 8800.0],
        # zero 5 below the others at the ceiling: underlined here, not in the paper.
        ("sac", "zero", "pendulum-mujoco", "positive"): [9353.0, 9354.0, 9352.0, 9353.5],
        ("sac", "ignore", "pendulum-mujoco", "positive"): [9358.0, 9359.0, 9358.5, 9358.0],
        ("sac", "underest", "pendulum-mujoco", "positive"): [9358.0, 9359.0, 9358.0, 9359.0],
        # Nothing learned (the paper's means span 1030.8-8002.7): ignore not underlined here.
        ("ppo", "zero", "pendulum-mujoco", "positive"): [300.0, 310.0, 290.0, 305.0],
        ("ppo", "ignore", "pendulum-mujoco", "positive"): [300.0, 305.0, 295.0, 310.0],
        ("ppo", "underest", "pendulum-mujoco", "positive"): [310.0, 300.0, 305.0, 300.0],
        # ignore (underlined in the paper) is the best here; zero collapses in both.
        ("ppo", "zero", "pendulum-bullet", "negative"): [139.0, 140.0, 138.0, 139.5],
        ("ppo", "ignore", "pendulum-bullet", "negative"): [6100.0, 6200.0, 6150.0, 6050.0],
        ("ppo", "underest", "pendulum-bullet", "negative"): [6100.0, 6000.0, 6200.0, 6050.0],
        # underest clearly worse here, not in the paper; zero (underlined there) lower but not clearly.
        ("sac", "zero", "reacher-mujoco", "positive"): [-6.5, -6.0, -6.8, -5.5],
        ("sac", "ignore", "reacher-mujoco", "positive"): [-6.0, -5.8, -6.2, -6.1],
        ("sac", "underest", "reacher-mujoco", "positive"): [-20.0, -21.0, -19.0, -20.0],
    }
    curves = {key: flat for key in cells}
    for h in ("zero", "ignore", "underest"):
        curves[("ppo", h, "pendulum-mujoco", "positive")] = rising
    text = render_disagreements(_records(cells, curves), 1)
    lines = {line.split("** — ")[0]: line for line in text.splitlines()}

    def reading(algorithm, task, sign, handler):
        key = f"- **{'SAC' if algorithm == 'sac' else 'PPO'}-based, {task} {sign}, `{handler}`"
        return lines.pop(key).split("** — ")[1]

    assert reading("sac", "pendulum-mujoco", "positive", "zero").startswith(
        "*at the ceiling*: a negligible gap: 5.4 below underest"
    )
    assert reading("ppo", "pendulum-mujoco", "positive", "ignore").startswith(
        "*budget too short*: nothing learned at this budget, curves still rising"
    )
    assert reading("ppo", "pendulum-bullet", "negative", "ignore").startswith(
        "*the learner is the standard one*: the paper's reading reversed"
    )
    worse = reading("sac", "reacher-mujoco", "positive", "underest")
    assert worse.startswith("*the learner is the standard one*: clearly worse here, its curves flat")
    assert "paper not underlined, -7.2 (0.8)" in worse
    same = reading("sac", "reacher-mujoco", "positive", "zero")
    assert same.startswith("*seed noise*: same direction, not significant: below ignore -6.0")
    assert "Last fifth of the budget against the fifth before: zero +0.0 (0 of 4 seeds rising)" in same
    assert lines == {}  # nothing else: the cells that agree are not listed


def test_a_group_with_one_seed_is_only_not_tested():
    from tdterm.results.disagreements import render_disagreements

    cells = {("sac", h, "pendulum-mujoco", "negative"): [9000.0] for h in ("zero", "ignore", "underest")}
    text = render_disagreements(_records(cells, {}), 1)
    assert (
        "`zero`** — *not tested*: fewer than 2 seeds for ignore, underest, zero. Here 9000.0 (n = 1), untested" in text
    )


def test_report_lists_the_disagreements(smoke_db):
    out = tdterm("report", "--db", smoke_db, "--table", "1", "--disagreements", check=True).stdout
    assert "Cells whose underline verdict is not the paper's, and why:" in out
    section = out.split("and why:")[1]
    assert section.strip().startswith("- ")
