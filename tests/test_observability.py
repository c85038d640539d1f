"""Inside a run: per-episode diagnostics, TensorBoard logs, saved policies, `tdterm evaluate`
(with video), provenance and `tdterm status --run`."""

import io
import json
import math
import os
import sqlite3

import pytest

from helpers import built_once, checkpointed, tdterm

TINY = (
    'algorithms = ["ppo", "sac"]\nhandlers = ["zero", "ignore", "underest"]\ntasks = ["pendulum-mujoco"]\n'
    'signs = ["negative"]\nseeds = [0]\nepisodes = 30\ntest_episodes = 3\n'
    "[ppo]\nhidden = 16\nn_steps = 64\nminibatch_size = 32\nepochs = 2\n"
    "[sac]\nhidden = 16\nbatch_size = 16\nlearning_starts = 30\n"
)


@pytest.fixture(scope="module")
def tiny_db(tmp_path_factory, worker_id):
    """Both learners, every handler, through the grid's subprocess workers, with TensorBoard logs."""
    pytest.importorskip("tensorboard", reason="the 'tensorboard' extra is not installed")

    def build(root):
        (root / "tiny.toml").write_text(TINY)
        tdterm("run", root / "tiny.toml", "--db", root / "tiny.db", "--workers", "2", "--tensorboard", root / "tb",
               check=True)  # fmt: skip
        checkpointed(root / "tiny.db")

    return built_once(tmp_path_factory, worker_id, "observability-tiny", build) / "tiny.db"


def _rows(db, sql):
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def test_diagnostics_are_stored_for_every_learner_and_handler_and_are_finite(tiny_db):
    rows = _rows(tiny_db, "select algorithm, handler, episodes, diagnostics from runs order by id")
    assert {(a, h) for a, h, _, _ in rows} == {(a, h) for a in ("ppo", "sac") for h in ("zero", "ignore", "underest")}
    for algorithm, handler, episodes, text in rows:
        d = json.loads(text)
        cols = d["columns"]
        assert d["episodes"] == episodes == len(cols["episode"])  # 30 episodes: every one kept
        value = "v_mean" if algorithm == "ppo" else "q_mean"
        expected = {"episode", "env_steps", "return", "length", value, "next_v_clamped", "target_clamped", "u_mean"}
        assert expected <= set(cols), (algorithm, handler)
        assert cols["env_steps"] == sorted(cols["env_steps"]) and sum(cols["length"]) == cols["env_steps"][-1]
        for name, values in cols.items():
            assert all(v is None or math.isfinite(v) for v in values), (algorithm, handler, name)
        assert any(v is not None for v in cols[value]), "the learner updated during the run"
        u = [v for v in cols["u_mean"] if v is not None]
        assert u, "every episode ends in termination here: the batches hold terminal transitions"
        if handler == "ignore":
            assert all(v == 0 for v in u)  # ignore takes nothing off the bootstrapped target
        if handler == "underest":
            assert all(v >= 0 for v in u) and max(u) > 0  # U~ is non-negative, and not always 0


def test_diagnostics_change_no_number_of_a_run(small):
    from tdterm.core.runs import RunConfig
    from tdterm.train.training import train, train_group

    for algorithm, overrides in (
        ("sac", small["sac"]),
        ("sac", {**small["sac"], "precision": "bf16"}),
        ("ppo", small["ppo"]),
    ):
        config = RunConfig(algorithm, "underest", "pendulum-mujoco", "negative", 3, 25, None, 3, overrides=overrides)
        on, off = train(config), train(config, diagnostics=False)
        assert on.diagnostics is not None and off.diagnostics is None
        assert on.test_returns == off.test_returns and on.learning_curve == off.learning_curve
        assert on.env_steps == off.env_steps
    # Stacked seeds too (SAC): diagnostics on in one group, off in the other.
    configs = [RunConfig("sac", "underest", "pendulum-mujoco", "negative", s, 25, None, 3, overrides=small["sac"])
               for s in (0, 1)]  # fmt: skip
    on, off = train_group(configs), train_group(configs, diagnostics=False)
    assert [r.test_returns for r in on] == [r.test_returns for r in off]
    assert on[0].diagnostics != on[1].diagnostics  # each member's own


def test_long_runs_are_compacted_by_the_stated_rule():
    from tdterm.core.diagnostics import POINTS, compact

    rows = [
        {"episode": i + 1, "env_steps": 3 * (i + 1), "return": float(i), "u_max": float(i % 7)} for i in range(1001)
    ]
    d = compact(rows)
    cols = d["columns"]
    assert d["episodes"] == 1001 and len(cols["episode"]) == POINTS and cols["episode"][-1] == 1001
    assert cols["env_steps"][-1] == 3003
    # Bins of 4 or 5 consecutive episodes (1001 = 250 * 4 + 1): the first bin has 5.
    assert cols["episode"][0] == 5 and cols["return"][0] == 2.0 and cols["u_max"][0] == 4.0
    assert compact(rows[:POINTS])["columns"]["return"] == [float(i) for i in range(POINTS)]


def test_event_files_of_a_grid_read_back_with_tensorboard(tiny_db):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folders = sorted((tiny_db.parent / "tb").iterdir())
    assert len(folders) == 6
    names = {f.name.rsplit("-", 1)[0] for f in folders}
    assert "sac-pendulum-mujoco-negative-underest-seed0" in names
    hashes = {h for (h,) in _rows(tiny_db, "select substr(config_hash, 1, 8) from runs")}
    assert {f.name.rsplit("-", 1)[1] for f in folders} <= hashes
    for folder in folders:
        events = EventAccumulator(str(folder))
        events.Reload()
        returns = events.Scalars("episode/return")
        assert len(returns) == 30 and [e.step for e in returns] == list(range(1, 31))
        assert "env_steps/u_mean" in events.Tags()["scalars"]


def test_evaluate_reproduces_the_stored_test_median_exactly(tiny_db):
    for run_id, median, returns in _rows(tiny_db, "select id, test_median, test_returns from runs"):
        out = json.loads(tdterm("evaluate", "--db", tiny_db, "--run", run_id, "--json", check=True).stdout)
        assert out["median"] == median and out["returns"] == json.loads(returns)
    text = tdterm("evaluate", "--db", tiny_db, "--run", 1, check=True).stdout
    assert "the same" in text
    other = json.loads(tdterm("evaluate", "--db", tiny_db, "--run", 1, "--seed", 99, "--json", check=True).stdout)
    assert other["returns"] != out["returns"] or other["median"] != median  # other episodes
    stochastic = tdterm("evaluate", "--db", tiny_db, "--run", 5, "--stochastic", "--episodes", 2, "--json", check=True)
    assert len(json.loads(stochastic.stdout)["returns"]) == 2


def test_evaluate_errors_are_one_line(tiny_db):
    for args, words in ((["--run", 99], "no run 99"), (["--run", 1, "--episodes", 0], "--episodes must be")):
        proc = tdterm("evaluate", "--db", tiny_db, *args)
        assert proc.returncode == 2 and words in proc.stderr and "Traceback" not in proc.stderr


def test_a_policy_loads_with_weights_only(tiny_db, tmp_path):
    import torch

    from tdterm.train.policy import Policy

    ((data,),) = _rows(
        tiny_db, "select data from policies where run_id = (select min(id) from runs where algorithm = 'sac')"
    )
    state = torch.load(io.BytesIO(data), weights_only=True)
    assert state["format"] == "tdterm-policy-1" and state["algorithm"] == "sac"
    assert state["observation_space"]["shape"] == [11] and state["action_space"]["low"] == [-1.0]
    assert state["config"]["handler"] in ("zero", "ignore", "underest")
    policy = Policy.load(data)
    assert policy(torch.zeros(11).numpy()).shape == (1,)
    # `train --policy-out` writes the same kind of file.
    out = tmp_path / "p.pt"
    tdterm("train", "--algo", "ppo", "--handler", "zero", "--task", "pendulum-mujoco", "--episodes", "3",
           "--test-episodes", "1", "--set", "hidden=8", "--policy-out", out, check=True)  # fmt: skip
    assert torch.load(out, weights_only=True)["algorithm"] == "ppo"


def test_status_run_shows_config_budget_timings_result_and_provenance(tiny_db):
    record = json.loads(tdterm("status", "--db", tiny_db, "--run", 2, "--json", check=True).stdout)
    assert record["budget"] == {"episodes": 30, "max_steps": None, "test_episodes": 3}
    assert record["result"]["test_median"] is not None and record["timings"]["train_seconds"] > 0
    assert record["handler_source"]["module"] == "tdterm.core.handlers" and record["policy_saved"] is True
    prov = record["provenance"]
    assert prov["python"].count(".") == 2 and prov["cpu"] and prov["os"]
    for name in ("torch", "numpy", "gymnasium", "mujoco", "pybullet", "pybullet-envs-gymnasium", "dm-control",
                 "shimmy"):  # fmt: skip
        assert name in prov["packages"]
    assert prov["packages"]["torch"].startswith("2.")
    text = tdterm("status", "--db", tiny_db, "--run", 2, check=True).stdout
    assert "provenance" in text and "config_hash" in text
    assert tdterm("status", "--db", tiny_db, "--run", 77).returncode == 2


@pytest.mark.parametrize("task", ["pendulum-mujoco", "pendulum-bullet", "cartpole-sparse", "swing-chain"])
def test_evaluate_video_writes_a_playable_mp4(task, tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="the 'video' extra is not installed")
    import imageio.v3 as iio

    from tdterm.core.task_table import get_task

    spec = tmp_path / "one.toml"
    spec.write_text(
        f'algorithms = ["ppo"]\nhandlers = ["zero"]\ntasks = ["{task}"]\nsigns = ["{get_task(task).signs[0]}"]\n'
        "seeds = [0]\nepisodes = 1\nmax_steps = 40\ntest_episodes = 1\n[ppo]\nhidden = 8\nn_steps = 16\n"
        "minibatch_size = 8\nepochs = 1\n"
    )
    db = tmp_path / "one.db"
    tdterm("run", spec, "--db", db, "--workers", "1", check=True)
    video = tmp_path / "first.mp4"
    env = {**os.environ, "MUJOCO_GL": "egl"}  # a process of its own: this one loaded MuJoCo without GL
    args = ("evaluate", "--db", db, "--run", 1, "--video", video, "--frames", 60, "--json")
    out = json.loads(tdterm(*args, env=env, check=True).stdout)
    frames = iio.imread(video, plugin="pyav") if _has_pyav() else iio.imread(video)
    assert len(frames) == out["video"]["frames"] > 1 and len(frames) <= 60
    assert frames.ndim == 4 and frames.shape[-1] == 3 and frames.std() > 1.0  # a picture, not a blank


def _has_pyav():
    try:
        import av  # noqa: F401
    except ImportError:
        return False
    return True


def test_db_compact_drops_only_the_full_curves(tiny_db, tmp_path):
    import shutil

    db = tmp_path / "copy.db"
    shutil.copy(tiny_db, db)
    before = tdterm("report", "--db", db, "--table", "1", "--format", "csv", check=True).stdout
    kept = _rows(db, "select id, test_median, test_returns, diagnostics from runs order by id")
    out = tdterm("db", "compact", "--db", db, check=True).stdout
    assert "dropped the full learning curves of 6 runs" in out
    assert _rows(db, "select count(*) from runs where learning_curve is not null") == [(0,)]
    assert _rows(db, "select id, test_median, test_returns, diagnostics from runs order by id") == kept
    assert _rows(db, "select count(*) from policies") == [(6,)]
    assert tdterm("report", "--db", db, "--table", "1", "--format", "csv", check=True).stdout == before
    tdterm("plot", "--db", db, "--out", tmp_path / "c.png", check=True)  # curves from the diagnostics
    assert "of 0 runs" in tdterm("db", "compact", "--db", db, check=True).stdout
