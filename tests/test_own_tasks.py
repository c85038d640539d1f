"""Your own task in a grid (issue 32): tasks a spec defines and tasks from plug-ins, through
run, resume after a kill, report, plot and verify; `tdterm tasks`; the swing-chain task."""

import json
import os
import sqlite3
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import counts_now, kill, status, tdterm, wait_for, worker_pids

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "task_plugin"
TINY = "[ppo]\nhidden = 16\nn_steps = 64\nminibatch_size = 32\nepochs = 2\n"
DEFINED = (
    'algorithms = ["ppo"]\nhandlers = ["zero", "underest"]\ntasks = ["my-pendulum"]\n'
    'signs = ["positive", "negative"]\nseeds = [0]\nepisodes = 12\ntest_episodes = 3\n'
    '[task.my-pendulum]\nenv_id = "Pendulum-v1"\nmax_steps = 50\noffsets = {positive = 17.0, negative = 0.0}\n'
    'kwargs = {g = 9.81}\ncolumn = "My pendulum"\n' + TINY
)


def _configs(db) -> list[dict]:
    con = sqlite3.connect(db)
    rows = [json.loads(c) for (c,) in con.execute("select config from runs order by id")]
    con.close()
    return rows


def _provenance(db) -> list[dict]:
    con = sqlite3.connect(db)
    rows = [json.loads(p) for (p,) in con.execute("select provenance from runs where status = 'done' order by id")]
    con.close()
    return rows


def _kill_mid_grid_then_resume(spec, db, tmp_path, *, runs: int, env: dict) -> None:
    """`tdterm run` killed (SIGKILL) once a run is done and another running, then `resume`:
    every run ends done."""
    import subprocess

    command = [sys.executable, "-m", "tdterm_cli", "run", str(spec), "--db", str(db), "--workers", "2", "--stack", "1"]
    driver = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    wait_for(lambda: (lambda c: c is not None and c["done"] >= 1 and c["running"] >= 1)(counts_now(db)),
             interval=0.02, what="a run done and one running")  # fmt: skip
    kill(driver.pid)
    driver.wait()
    wait_for(lambda: not worker_pids(tmp_path), timeout=30, what="workers to die with the driver")
    assert status(db)["done"] < runs, "the kill must land mid-grid"
    tdterm("resume", "--db", db, "--workers", "2", env=env, check=True)
    assert status(db) == {"pending": 0, "running": 0, "done": runs, "failed": 0}


def test_a_spec_defined_gymnasium_task_runs_resumes_after_a_kill_reports_and_verifies(tmp_path):
    spec = tmp_path / "mine.toml"
    spec.write_text(DEFINED)
    db = tmp_path / "mine.db"
    _kill_mid_grid_then_resume(spec, db, tmp_path, runs=4, env=dict(os.environ))

    # Each run carries the definition: its worker, resume and verify rebuild the same task.
    for config in _configs(db):
        assert config["task"] == "my-pendulum"
        assert config["task_definition"]["env_id"] == "Pendulum-v1"
        assert config["task_definition"]["kwargs"] == {"g": 9.81}
        assert config["truncation"] == "terminal"  # a defined task without its own: the paper's
    assert all(p["task_source"]["kind"] == "spec" for p in _provenance(db))

    report = tdterm("report", "--db", db, "--tasks", "my-pendulum", "--format", "markdown", check=True)
    assert "My pendulum Positive" in report.stdout and "My pendulum Negative" in report.stdout
    assert "| PPO-based | zero |" in report.stdout
    assert tdterm("report", "--db", db, "--tasks", "all", "--format", "csv", check=True).stdout.count("\n") >= 5
    png = tmp_path / "curves.png"
    tdterm("plot", "--db", db, "--tasks", "my-pendulum", "--out", png, check=True)
    assert png.stat().st_size > 0
    proc = tdterm("verify", "--db", db, "--cheapest", "2", check=True)
    assert "2 of 2 runs match bit for bit" in proc.stderr

    listed = tdterm("tasks", "--spec", spec, check=True).stdout
    assert "my-pendulum" in listed and "grid spec" in listed and "Pendulum-v1" in listed


def _distribution(folder: Path) -> Path:
    """The example package as an installed distribution on ``folder`` (a dist-info folder is
    what pip writes; importlib.metadata reads it from sys.path)."""
    import shutil

    shutil.copytree(EXAMPLE / "tdterm_pointmass", folder / "tdterm_pointmass")
    info = folder / "tdterm_pointmass-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: tdterm-pointmass\nVersion: 0.1.0\n")
    (info / "entry_points.txt").write_text("[tdterm.tasks]\npoint-mass = tdterm_pointmass\n")
    (info / "top_level.txt").write_text("tdterm_pointmass\n")
    (info / "RECORD").write_text("tdterm_pointmass/__init__.py,,\n")
    return folder


def _env(*paths: Path) -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([*map(str, paths), os.environ.get("PYTHONPATH", "")])}


def test_a_task_from_an_installed_entry_point_runs_resumes_after_a_kill_reports_and_verifies(tmp_path):
    env = _env(_distribution(tmp_path / "site"))
    listed = tdterm("tasks", env=env, check=True).stdout
    assert "point-mass" in listed and "module tdterm_pointmass (tdterm-pointmass 0.1.0)" in listed
    spec = tmp_path / "pm.toml"
    spec.write_text(
        'algorithms = ["ppo"]\nhandlers = ["zero", "underest"]\ntasks = ["point-mass"]\nsigns = ["negative"]\n'
        "seeds = [0, 1, 2]\nepisodes = 10\ntest_episodes = 3\n" + TINY
    )
    db = tmp_path / "pm.db"
    _kill_mid_grid_then_resume(spec, db, tmp_path, runs=6, env=env)
    for config in _configs(db):
        assert config["truncation"] == "bootstrap"  # the task's own time-limit treatment
        assert "task_definition" not in config and "task_modules" not in config
    source = _provenance(db)[0]["task_source"]
    assert source == {"kind": "module", "module": "tdterm_pointmass", "distribution": "tdterm-pointmass",
                      "version": "0.1.0"}  # fmt: skip
    con = sqlite3.connect(db)
    diagnostics = json.loads(con.execute("select diagnostics from runs limit 1").fetchone()[0])
    con.close()
    assert "distance" in diagnostics["columns"] and len(diagnostics["test"]["distance"]) == 3
    report = tdterm("report", "--db", db, "--tasks", "point-mass", "--format", "markdown", env=env, check=True)
    assert "Point mass" in report.stdout
    proc = tdterm("verify", "--db", db, "--cheapest", "1", env=env, check=True)
    assert "1 of 1 runs match bit for bit" in proc.stderr
    # Without the package, the task is unknown: one line, not a traceback.
    gone = tdterm("verify", "--db", db, "--cheapest", "1")
    assert gone.returncode != 0 and "point-mass" in gone.stderr and "Traceback" not in gone.stderr


def test_task_modules_a_database_names_are_imported_only_with_consent(tmp_path):
    env = _env(EXAMPLE)
    spec = tmp_path / "pm.toml"
    spec.write_text(
        'task_modules = ["tdterm_pointmass"]\nalgorithms = ["ppo"]\nhandlers = ["zero"]\ntasks = ["point-mass"]\n'
        'signs = ["negative"]\nseeds = [0]\nepisodes = 4\ntest_episodes = 1\n' + TINY
    )
    db = tmp_path / "pm.db"
    tdterm("run", spec, "--db", db, env=env, check=True)  # the user's own spec: consent given
    assert _configs(db)[0]["task_modules"] == ["tdterm_pointmass"]
    refused = tdterm("verify", "--db", db, "--cheapest", "1", env=env)
    assert refused.returncode == 2 and "--allow-plugins tdterm_pointmass" in refused.stderr
    allowed = tdterm("verify", "--db", db, "--cheapest", "1", "--allow-plugins", "tdterm_pointmass", env=env)
    assert allowed.returncode == 0, allowed.stderr


def test_a_defined_env_id_naming_a_module_needs_consent_like_a_plug_in():
    from tdterm.core.runs import plugin_modules

    config = {"handler_modules": ["h"], "task_modules": ["t"], "task_definition": {"env_id": "evil_pkg:Env-v0"}}
    assert plugin_modules(config) == ["h", "t", "evil_pkg"]
    assert plugin_modules({"task_definition": {"env_id": "Hopper-v4"}}) == []


@pytest.mark.parametrize(
    "table, message",
    [
        ("[task.x]\nmax_steps = 10\n", "missing key 'env_id'"),
        (
            '[task.x]\nenv_id = "Pendulum-v1"\nmax_steps = 0\n',
            "'max_steps' (its time limit) must be a positive integer",
        ),
        ('[task.x]\nenv_id = "Pendulum-v1"\nmax_steps = 10\nspeed = 3\n', "unknown key 'speed'"),
        ('[task.x]\nenv_id = "Pendulum-v1"\nmax_steps = 10\noffsets = {up = 1.0}\n', "offsets are for 'positive'"),
        ('[task.x]\nenv_id = "Pendulum-v1"\nmax_steps = 10\ntruncation = "never"\n', "unknown truncation 'never'"),
        ('[task.y]\nenv_id = "Pendulum-v1"\nmax_steps = 10\n', "defines a task that 'tasks' does not list"),
    ],
    ids=["no-env-id", "max-steps", "unknown-key", "sign", "truncation", "unlisted"],
)
def test_a_bad_task_definition_is_one_line_naming_it(tmp_path, table, message):
    spec = tmp_path / "bad.toml"
    spec.write_text(
        'algorithms = ["ppo"]\nhandlers = ["zero"]\ntasks = ["x"]\nsigns = ["original"]\nseeds = [0]\n'
        "episodes = 2\n" + table
    )
    proc = tdterm("run", spec, "--db", tmp_path / "x.db")
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "x.db").exists()


def test_a_defined_task_may_not_take_a_built_in_name(tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text(
        'algorithms = ["ppo"]\nhandlers = ["zero"]\ntasks = ["walker-walk"]\nsigns = ["original"]\nseeds = [0]\n'
        'episodes = 2\n[task.walker-walk]\nenv_id = "Pendulum-v1"\nmax_steps = 10\n'
    )
    proc = tdterm("run", spec, "--db", tmp_path / "x.db")
    assert proc.returncode == 2 and "tdterm (built-in); define yours under another name" in proc.stderr


def test_a_grid_without_a_truncation_takes_each_tasks_own():
    from tdterm.grids.grid import spec_from_dict

    base = {"algorithms": ["sac"], "handlers": ["zero"], "signs": ["original"], "seeds": [0], "episodes": 2}
    mixed = spec_from_dict({**base, "tasks": ["swing-chain", "walker-walk"]})
    assert {c.task: c.truncation for c in mixed.runs()} == {"swing-chain": "bootstrap", "walker-walk": "terminal"}
    paper = spec_from_dict({**base, "tasks": ["walker-walk"]})
    assert paper.truncation == "terminal" and paper.to_dict()["truncation"] == "terminal"  # stored as before
    told = spec_from_dict({**base, "tasks": ["swing-chain"], "truncation": "terminal"})
    assert {c.truncation for c in told.runs()} == {"terminal"}


def test_runs_of_registered_tasks_keep_their_configuration_and_hash():
    """The new fields are left out of a config when empty: every stored run's hash is unchanged."""
    from tdterm.core.runs import RunConfig, config_hash

    # A run made under the first generation of learner defaults (every stored run before them):
    config = RunConfig("ppo", "zero", "pendulum-mujoco", "negative", 0, 10, defaults=1)
    assert "task_definition" not in config.to_dict() and "task_modules" not in config.to_dict()
    assert RunConfig.from_dict(config.to_dict()) == config
    assert config_hash(config.to_dict()) == config_hash(
        {"algorithm": "ppo", "handler": "zero", "task": "pendulum-mujoco", "sign": "negative", "seed": 0,
         "episodes": 10, "max_steps": None, "test_episodes": 100, "truncation": "terminal", "lam": 0.5,
         "overrides": {}}
    )  # fmt: skip


# -- swing-chain -------------------------------------------------------------------------------


def _episodes(policy, n=4):
    from tdterm.train.tasks import make_env

    env = make_env("swing-chain", "original", truncation="bootstrap")
    out = []
    for seed in range(n):
        obs, _ = env.reset(seed=seed)
        steps, rewards, ended = 0, [], None
        while ended is None:
            obs, r, terminated, truncated, info = env.step(policy(steps))
            steps += 1
            rewards.append(info["original_reward"])
            if terminated or truncated:
                ended = ("failure" if terminated else "time limit", info)
        out.append((steps, rewards, ended))
    env.close()
    return out


def test_swing_chain_rewards_are_negative_and_only_overcurrent_terminates():
    rng = np.random.default_rng(0)
    aggressive = _episodes(lambda n: np.r_[np.full(5, 1.0 if (n // 10) % 2 else -1.0), np.ones(5)])
    still = _episodes(lambda n: np.zeros(10), n=2)
    random = _episodes(lambda n: rng.uniform(-1, 1, 10))
    for _steps, rewards, (how, info) in aggressive + still + random:
        assert max(rewards) <= -0.005
        assert set(info["metrics"]) == {"amplitude", "frequency", "synchrony", "survival"}
        if how == "failure":
            assert info["failure"] == "overcurrent" and info["current"] > 1.0
    assert all(how == "failure" and steps < 30 for steps, _, (how, _) in aggressive), "stiff full swings trip it"
    assert all(how == "time limit" and steps == 300 for steps, _, (how, _) in still), "holding still survives"
    assert np.mean([s for s, _, _ in random]) > 3 * np.mean([s for s, _, _ in aggressive])
    # The trap the paper describes: failing early earns more than surviving the time limit.
    assert np.mean([sum(r) for _, r, _ in aggressive]) > np.mean([sum(r) for _, r, _ in still])


def test_a_swing_chain_run_records_the_tasks_metrics_in_training_and_test(tmp_path):
    from tdterm.core.runs import RunConfig
    from tdterm.train.training import train

    sac = {"hidden": 16, "batch_size": 16, "learning_starts": 100}
    result = train(RunConfig("sac", "underest", "swing-chain", "original", 0, 3, test_episodes=2,
                             truncation="bootstrap", overrides=sac))  # fmt: skip
    columns = result.diagnostics["columns"]
    for name in ("amplitude", "frequency", "synchrony", "survival"):
        assert len(columns[name]) == 3 and all(0.0 <= v <= 1.0 for v in columns[name])
        assert len(result.diagnostics["test"][name]) == 2
    # survival: the fraction of the 300-step time limit each episode lasted
    assert [round(v * 300) for v in columns["survival"]] == columns["length"]
    assert all(0.0 < v <= 1.0 for v in result.diagnostics["test"]["survival"])
    assert "task_source" not in result.provenance  # a built-in task


def test_the_robot_sim_preset_is_the_papers_robot_experiment():
    from tdterm.grids.grid import preset

    grid = preset("robot-sim")
    runs = grid.runs()
    assert grid.algorithms == ("sac",) and set(grid.handlers) == {"zero", "ignore", "underest"}
    assert len(grid.seeds) >= 5 and {c.task for c in runs} == {"swing-chain"}
    assert {c.truncation for c in runs} == {"bootstrap"} and {c.sign for c in runs} == {"original"}


def test_tasks_lists_every_task_with_its_source(tmp_path):
    out = tdterm("tasks", check=True).stdout
    for name in ("pendulum-mujoco", "walker-walk", "swing-chain"):
        assert name in out
    assert "300 steps, bootstrap" in out and "1000 steps, terminal" in out
    rows = [json.loads(line) for line in tdterm("tasks", "--json", check=True).stdout.splitlines()]
    chain = next(r for r in rows if r["task"] == "swing-chain")
    assert chain["source"] == "built-in" and chain["metrics"] == ["amplitude", "frequency", "synchrony", "survival"]
    bad = tdterm("tasks", "--task-module", "no_such_module_here")
    assert bad.returncode == 2 and "no_such_module_here" in bad.stderr


def test_report_tasks_refuses_the_papers_comparisons(tmp_path, smoke_db):
    proc = tdterm("report", "--db", smoke_db, "--tasks", "pendulum-mujoco", "--paper")
    assert proc.returncode == 2 and "--paper compares with the paper's tables" in proc.stderr
    missing = tdterm("report", "--db", smoke_db, "--tasks", "swing-chain")
    assert missing.returncode == 2 and "hold no run of task 'swing-chain'" in missing.stderr
    shown = tdterm("report", "--db", smoke_db, "--tasks", "all", "--format", "markdown", check=True).stdout
    assert "Task table" in shown


def test_example_plug_in_module_is_what_the_readme_shows():
    sys.path.insert(0, str(EXAMPLE))
    try:
        from tdterm.core.plugins import load_plugins
        from tdterm.core.task_table import TASKS

        load_plugins(["tdterm_pointmass"], what="task")
        assert TASKS["point-mass"].truncation == "bootstrap" and TASKS["point-mass"].source["kind"] == "module"
    finally:
        sys.path.remove(str(EXAMPLE))


def test_the_readme_task_table_is_what_tdterm_tasks_prints():
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    marker = "<!-- tdterm tasks --format markdown -->\n"
    start = readme.index(marker) + len(marker)
    shown = readme[start : readme.index("<!-- end -->", start)].strip()
    printed = tdterm("tasks", "--format", "markdown", env=dict(os.environ), check=True).stdout.strip()  # own process
    assert shown == printed


def test_a_small_swing_chain_grid_reports_its_test_metrics_and_plots_its_terms(tmp_path):
    spec = tmp_path / "chain.toml"
    spec.write_text(
        'algorithms = ["sac"]\nhandlers = ["zero", "underest"]\ntasks = ["swing-chain"]\nsigns = ["original"]\n'
        "seeds = [0, 1]\nepisodes = 2\ntest_episodes = 2\n"
        '[sac]\nhidden = 16\nbatch_size = 16\nlearning_starts = 50\nprecision = "fp32"\n'
    )
    db = tmp_path / "chain.db"
    tdterm("run", spec, "--db", db, "--workers", "2", check=True)
    assert {c["truncation"] for c in _configs(db)} == {"bootstrap"}  # the task's own: the grid sets none
    proc = tdterm("report", "--db", db, "--tasks", "swing-chain", "--test-metrics", "--format", "markdown", check=True)
    assert "| SAC-based | zero |" in proc.stdout and "Swing chain" in proc.stdout
    assert "swing-chain: test metrics" in proc.stdout
    assert "| method | handler | amplitude | frequency | synchrony | survival |" in proc.stdout
    png = tmp_path / "terms.png"
    tdterm("plot", "--db", db, "--tasks", "all", "--metric", "return,amplitude,survival", "--out", png, check=True)
    assert png.stat().st_size > 0
    bad = tdterm("plot", "--db", db, "--tasks", "all", "--metric", "return,nope", "--out", png)
    assert bad.returncode == 2 and "no stored diagnostic 'nope'" in bad.stderr
    table = tdterm("plot", "--db", db, "--out", png)  # a paper table's panels would all be empty
    assert table.returncode == 2 and "holds no runs for Table I: --tasks names" in table.stderr
    assert "(held: swing-chain)" in table.stderr
    alone = tdterm("report", "--db", db, "--test-metrics")
    assert alone.returncode == 2 and "--test-metrics goes with --tasks" in alone.stderr
    # The robot experiment's claims need every paper handler: this grid has no `ignore`.
    claims = tdterm("report", "--db", db, "--tasks", "swing-chain", "--claims", "--format", "markdown")
    assert claims.returncode == 2 and "too few for: ignore" in claims.stderr


def test_the_robot_claims_are_judged_by_their_stated_criteria():
    from tdterm.results.robot_claims import render_robot_claims

    def run(handler, seed, length, survival, amplitude, ret):
        cols = {"length": [300.0] * 8 + [length] * 2}
        test = {"survival": [survival] * 3, "amplitude": [amplitude] * 3, "frequency": [0.01] * 3,
                "synchrony": [0.5] * 3}  # fmt: skip
        return {"task": "swing-chain", "status": "done", "algorithm": "sac", "handler": handler, "seed": seed,
                "diagnostics": {"columns": cols, "test": test}, "test_returns": [ret + seed] * 3,
                "test_median": ret + seed}  # fmt: skip

    paper = [run("zero", s, 13, 0.04, 0.0, -36) for s in range(3)]
    paper += [run("ignore", s, 40, 0.2, 0.0, -100) for s in range(3)]
    paper += [run("underest", s, 300, 1.0, 0.002, -600) for s in range(3)]
    text = render_robot_claims(paper)
    assert text.count("— holds") == 3, text
    assert "| zero | 3 |" in text and "evaluated test return" in text
    # underest failing as often as the others: claims 2 and 3 do not hold
    worse = paper[:6] + [run("underest", s, 40, 0.2, 0.0, -100) for s in range(3)]
    text = render_robot_claims(worse)
    assert text.count("— holds") == 1 and text.count("— does not hold") == 2
