"""A database from someone else, round two (issue 43): each test reproduces one finding of the
attack on 274a3a4 -- a crafted row, file or cache -- and checks that tdterm refuses it in one
line, importing, allocating and writing nothing it should not. A marker module ``auditmarker``
on $PYTHONPATH writes a file when it is imported: a test that finds the file has lost."""

import hashlib
import json
import os
import re
import shutil
import sqlite3
import stat

import pytest
from conftest import TINY_PPO

from helpers import checkpointed, tdterm
from tdterm.core.runs import RunConfig, config_hash, run_key


def _copy(db, folder, name="copy.db"):
    target = folder / name
    shutil.copy(db, target)
    return target


@pytest.fixture
def marker(tmp_path):
    """A folder holding auditmarker.py (which writes ``imported`` when imported), and the
    environment that puts it on $PYTHONPATH."""
    folder = tmp_path / "mods"
    folder.mkdir()
    flag = tmp_path / "imported"
    (folder / "auditmarker.py").write_text(f"open({str(flag)!r}, 'w').write('ran')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(folder), os.environ.get("PYTHONPATH", "")])}
    return env, flag


def _config(db, run_id):
    con = sqlite3.connect(db)
    config = json.loads(con.execute("select config from runs where id = ?", (run_id,)).fetchone()[0])
    con.close()
    return config


def _set(db, run_id, **columns):
    con = sqlite3.connect(db)
    for column, value in columns.items():
        con.execute(f"update runs set {column} = ? where id = ?", (value, run_id))
    con.commit()
    con.close()


def _one_line(proc):
    lines = proc.stderr.strip().splitlines()
    return len(lines) == 1 and "Traceback" not in proc.stderr


# -- 1: module names are read by one parser; only a list of names is one -----------------------


@pytest.mark.parametrize("stored", [{"auditmarker": 0}, "auditmarker"], ids=["object", "string"])
@pytest.mark.parametrize(
    "command",
    [["evaluate", "--run", "1"], ["verify", "--run", "1"], ["verify", "--replicate", "--cheapest", "1"], ["resume"]],
    ids=["evaluate", "verify", "replicate", "resume"],
)
def test_module_names_stored_as_an_object_or_a_string_are_refused_and_never_imported(
    tiny_db, tmp_path, marker, stored, command
):
    env, flag = marker
    db = _copy(tiny_db, tmp_path)
    for run_id in (1, 2):
        _set(db, run_id, config=json.dumps({**_config(db, run_id), "handler_modules": stored}))
    if command == ["resume"]:
        _set(db, 1, status="pending", test_median=None)
    proc = tdterm(*command, "--db", db, env=env, cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert re.search(r"run [12]:", proc.stderr) and "handler_modules must be a list of module names" in proc.stderr
    assert _one_line(proc) and not flag.exists()


def test_the_one_parser_of_module_names_refuses_every_shape_but_a_list_of_names():
    from tdterm.core.plugins import PluginError, module_names

    assert module_names(None) == () and module_names(["a.b", "c"]) == ("a.b", "c")
    for value in ({"a": 0}, "abc", 3, ["a b"], ["../x"], [""], [1], ["a" * 201], ["a", ["b"]]):
        with pytest.raises(PluginError, match="module names"):
            module_names(value)
    with pytest.raises(ValueError, match="handler_modules must be a list"):
        RunConfig.from_dict({**_tiny_config(), "handler_modules": {"auditmarker": 0}})


def _tiny_config():
    return RunConfig("ppo", "zero", "pendulum-mujoco", "negative", 0, 3).to_dict()


# -- 2: verify asks consent for every run a re-run trains: the seed group's members too ---------


def test_verify_asks_consent_for_the_other_members_of_a_seed_group(tiny_db, tmp_path, marker):
    env, flag = marker
    db = _copy(tiny_db, tmp_path)
    con = sqlite3.connect(db)
    con.row_factory = sqlite3.Row
    row = dict(con.execute("select * from runs where id = 1").fetchone())
    member = {**row, "id": 3, "seed": 5, "config": json.dumps({**json.loads(row["config"]), "seed": 5,
              "handler_modules": ["auditmarker"]})}  # fmt: skip
    con.execute(
        f"insert into runs ({', '.join(member)}) values ({', '.join('?' * len(member))})", list(member.values())
    )
    con.execute("update runs set seed_group = '[0, 5]' where id = 1")
    con.commit()
    con.close()
    proc = tdterm("verify", "--run", "1", "--db", db, "--anyway", env=env, cwd=tmp_path)
    assert proc.returncode == 2 and "--allow-plugins auditmarker" in proc.stderr, proc.stderr
    assert _one_line(proc) and not flag.exists()
    # With the consent given, the group is still not one (its members differ in their plug-ins):
    # said in one line, before anything is imported.
    proc = tdterm(
        "verify", "--run", "1", "--db", db, "--anyway", "--allow-plugins", "auditmarker", env=env, cwd=tmp_path
    )
    assert proc.returncode == 2 and "cannot be re-run" in proc.stderr and "handler_modules" in proc.stderr
    assert "Traceback" not in proc.stderr and not flag.exists()


# -- 3: the config hash covers a defined task and the plug-in modules ---------------------------

DEFINED = """name = "defined"
algorithms = ["ppo"]
handlers = ["zero"]
tasks = ["mine"]
signs = ["negative"]
seeds = [0]
episodes = 2
test_episodes = 1
[ppo]
hidden = 16
n_steps = 32
minibatch_size = 16
epochs = 1
[task.mine]
env_id = "{env}"
max_steps = 50
offsets = {{ positive = 0.0, negative = {offset} }}
"""


def test_a_changed_task_definition_is_a_new_run_not_the_old_result(tmp_path):
    spec, db = tmp_path / "defined.toml", tmp_path / "d.db"
    spec.write_text(DEFINED.format(env="InvertedDoublePendulum-v4", offset=-10.0))
    # (each in a process of its own, as a user runs them: one process keeps the first definition)
    assert "1 runs, 1 new" in tdterm("run", spec, "--db", db, "--workers", "1", check=True, subprocess_=True).stderr
    spec.write_text(DEFINED.format(env="InvertedPendulum-v4", offset=-1000.0))
    assert "1 runs, 1 new" in tdterm("run", spec, "--db", db, "--workers", "1", check=True, subprocess_=True).stderr
    rows = sqlite3.connect(db).execute("select config_hash, config from runs order by id").fetchall()
    assert len({h for h, _ in rows}) == 2
    assert [json.loads(c)["task_definition"]["env_id"] for _, c in rows] == ["InvertedDoublePendulum-v4",
                                                                            "InvertedPendulum-v4"]  # fmt: skip


def test_the_hash_of_a_run_without_a_definition_or_plug_ins_is_the_one_it_always_had():
    config = RunConfig("ppo", "zero", "pendulum-mujoco", "negative", 0, 3)
    legacy = config_hash({"episodes": 3, "max_steps": None, "test_episodes": 100, "truncation": "terminal",
                          "lam": 0.5, "hyperparameters": config.hyperparameters()})  # fmt: skip
    assert run_key(config)[5] == legacy
    plugged = RunConfig("ppo", "zero", "pendulum-mujoco", "negative", 0, 3, handler_modules=("a",))
    assert run_key(plugged)[5] != legacy


def test_db_upgrade_gives_a_stored_defined_task_run_its_new_hash(tmp_path):
    spec, db = tmp_path / "defined.toml", tmp_path / "d.db"
    spec.write_text(DEFINED.format(env="InvertedPendulum-v4", offset=-1000.0))
    tdterm("run", spec, "--db", db, "--workers", "1", check=True, subprocess_=True)
    checkpointed(db)
    con = sqlite3.connect(db)
    digest, config = con.execute("select config_hash, config from runs").fetchone()
    run = RunConfig.from_dict(json.loads(config))
    fields = ("episodes", "max_steps", "test_episodes", "truncation", "lam")
    legacy = config_hash({**{k: getattr(run, k) for k in fields}, "hyperparameters": run.hyperparameters()})
    assert legacy != digest == run_key(run)[5]
    con.execute("update runs set config_hash = ?", (legacy,))  # as 0005 stored it
    con.execute("update alembic_version set version_num = '0005'")
    con.commit()
    con.close()
    assert "0005 -> 0006" in tdterm("db", "upgrade", "--db", db, check=True, subprocess_=True).stdout
    assert sqlite3.connect(db).execute("select config_hash from runs").fetchone() == (digest,)


# -- what a stored task definition may do without consent --------------------------------------


def test_a_module_a_stored_task_definition_names_anywhere_needs_consent(tiny_db, tmp_path, marker):
    env, flag = marker
    db = _copy(tiny_db, tmp_path)
    definition = {"env_id": "GymV26Environment-v0", "max_steps": 50, "kwargs": {"env_id": "auditmarker:Env-v0"}}
    _set(db, 1, config=json.dumps({**_config(db, 1), "task_definition": definition}))
    for command in (["evaluate", "--run", "1"], ["verify", "--run", "1", "--anyway"]):
        proc = tdterm(*command, "--db", db, env=env, cwd=tmp_path)
        assert proc.returncode == 2 and "--allow-plugins auditmarker" in proc.stderr, proc.stderr
        assert _one_line(proc) and not flag.exists()


def test_a_database_tdterm_creates_is_its_makers_alone(tmp_path):
    spec, db = tmp_path / "tiny.toml", tmp_path / "new.db"
    spec.write_text(TINY_PPO)
    tdterm("run", spec, "--db", db, "--workers", "1", check=True)
    assert stat.S_IMODE(db.stat().st_mode) == 0o600


# -- 4: a row stuck in running: taken back, and a database from elsewhere gets its own secret ---


@pytest.mark.parametrize("heartbeat", ["2999-01-01 00:00:00.000000", "2020-01-01 00:00:00", "2020-01-01T00:00:00",
                                       "not a time"])  # fmt: skip
def test_a_running_row_with_a_crafted_heartbeat_is_taken_back(tiny_db, tmp_path, heartbeat):
    from tdterm.results.store import Store

    db = _copy(tiny_db, tmp_path)
    _set(db, 1, status="running", heartbeat_at=heartbeat, host="elsewhere", pid=1, claim_token="a" * 32)
    store = Store(str(db))
    assert store.recover_stale(stale_after=300) == [1]
    assert sqlite3.connect(db).execute("select status from runs where id = 1").fetchone() == ("pending",)


def test_a_shipped_database_with_a_running_row_gets_a_new_secret_and_a_forged_result_is_not_stored(tiny_db, tmp_path):
    from tdterm.grids.execution.seal import result_key, seal
    from tdterm.results.store import Store

    db = _copy(tiny_db, tmp_path)
    maker = Store(str(db)).result_secret()  # the maker's secret, which the file carries
    expected = sqlite3.connect(db).execute("select test_median from runs where id = 1").fetchone()[0]
    config, digest = (
        _config(db, 1),
        sqlite3.connect(db).execute("select config_hash from runs where id = 1").fetchone()[0],
    )
    token = "b" * 32
    _set(db, 1, status="running", heartbeat_at="2999-01-01 00:00:00", host="elsewhere", pid=1, claim_token=token,
         test_median=None, code_version=None)  # fmt: skip
    folder = tmp_path / "copy.db.checkpoints"
    folder.mkdir()
    forged = {"config": config, "hyperparameters": {}, "code_version": "forged", "status": "done",
              "test_median": 12345.0, "test_returns": [12345.0], "episodes": 3, "env_steps": 3, "train_seconds": 0.1,
              "learning_curve": [1.0]}  # fmt: skip
    (folder / f"run-1-{digest}.result.json").write_text(json.dumps(seal(forged, result_key(maker, 1, digest), token)))
    proc = tdterm("resume", "--db", db, "--workers", "1")
    assert proc.returncode == 0, proc.stderr
    median, version = sqlite3.connect(db).execute("select test_median, code_version from runs where id = 1").fetchone()
    assert version != "forged" and median == expected  # trained here, to its own result
    assert Store(str(db)).result_secret() != maker


# -- 5: every child process tdterm starts is started with -P -------------------------------------


def test_calibration_starts_its_children_so_that_a_tdterm_folder_in_the_working_folder_is_not_imported(
    tmp_path, monkeypatch
):
    import subprocess
    import sys

    import tdterm.grids.calibrate as calibrate

    started = []

    class Stop(Exception):
        pass

    def popen(argv, **kwargs):
        started.append(argv)
        raise Stop

    monkeypatch.setattr(calibrate.subprocess, "Popen", popen)
    with pytest.raises(Stop):
        calibrate.calibrate(["reacher-mujoco"], workers=1, cache=False, precision="fp32")
    assert started[0][:4] == [sys.executable, "-P", "-m", "tdterm.grids.calibrate"]
    monkeypatch.undo()  # (the module patched is subprocess itself)
    # What -P buys: a planted tdterm/ in the working folder is not the package the child imports.
    planted = tmp_path / "tdterm"
    planted.mkdir()
    flag = tmp_path / "imported"
    (planted / "__init__.py").write_text(f"open({str(flag)!r}, 'w').write('ran')\n")
    from tdterm.core.process import module_command

    subprocess.run(module_command("tdterm.core.task_table"), cwd=tmp_path, check=True, timeout=120)
    assert not flag.exists()


# -- 6, 9: a policy is bytes, every size checked before anything of its size is allocated -------


def _policy_state():
    import torch

    return {
        "format": "tdterm-policy-1", "algorithm": "ppo", "config": {}, "activation": "tanh", "head": "clip",
        "layers": [torch.zeros(3, 4), torch.zeros(1, 4), torch.zeros(4, 2), torch.zeros(1, 2)], "act_dim": 2,
        "observation_space": {"shape": [3], "low": [-1.0] * 3, "high": [1.0] * 3},
        "action_space": {"shape": [2], "low": [-1.0] * 2, "high": [1.0] * 2}, "log_std": torch.zeros(2),
    }  # fmt: skip


def _saved(state):
    import io

    import torch

    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def test_a_well_formed_small_policy_loads():
    from tdterm.train.policy import Policy

    policy = Policy.load(_saved(_policy_state()))
    assert policy.act_dim == 2 and policy([0.0, 0.0, 0.0]).shape == (2,)


@pytest.mark.parametrize(
    "craft, message",
    [(lambda s, t: s["layers"].__setitem__(0, t.zeros(1).expand(3, 10**6)), "dense"),  # stride 0, 3M numbers shown
     (lambda s, t: s.__setitem__("log_std", t.zeros(1).expand(10**9)), "log_std"),
     (lambda s, t: s.__setitem__("act_dim", 10**12), "act_dim"),
     (lambda s, t: s["layers"].__setitem__(1, [0.0] * 4), "bias"),
     (lambda s, t: s.__setitem__("obs_norm", {"mean": t.zeros(1, dtype=t.float64).expand(10**9),
                                              "var": t.zeros(3, dtype=t.float64), "clip": 10.0}), "obs_norm"),
     (lambda s, t: s.__setitem__("observation_space", {"shape": [10**6, 10**6], "low": [], "high": []}), "shape"),
     (lambda s, t: s["layers"].__setitem__(2, t.zeros(5, 2)), "layer 1")],
    ids=["stride-0", "log-std", "act-dim", "not-a-tensor", "obs-norm", "space", "chain"],
)  # fmt: skip
def test_a_crafted_policy_is_refused_before_it_allocates(craft, message):
    import resource

    import torch

    from tdterm.train.policy import Policy

    state = _policy_state()
    craft(state, torch)
    data = _saved(state)
    assert len(data) < 100_000
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ValueError, match="malformed policy file") as caught:
        Policy.load(data)
    assert message in str(caught.value)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # kB: nothing of its size


def test_a_compressed_archive_that_unpacks_to_gigabytes_is_refused_from_its_directory():
    import io
    import zipfile

    from tdterm.train.policy import MAX_POLICY_BYTES, Policy

    buffer = io.BytesIO()
    with (
        zipfile.ZipFile(io.BytesIO(_saved(_policy_state()))) as good,
        zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as bomb,
    ):
        for info in good.infolist():
            bomb.writestr(info.filename, good.read(info))
        bomb.writestr("archive/data/999", b"\0" * (MAX_POLICY_BYTES + 1))
    data = buffer.getvalue()
    assert len(data) < 1_000_000
    with pytest.raises(ValueError, match="unpacks to over"):
        Policy.load(data)


@pytest.mark.parametrize("stored", [b"\x00\x11\x22\x33", "/dev/zero", "policy.pt"], ids=["garbage", "device", "path"])
def test_evaluate_refuses_a_stored_policy_that_is_not_a_policy_file_in_one_line(tiny_db, tmp_path, stored):
    db = _copy(tiny_db, tmp_path)
    (tmp_path / "policy.pt").write_bytes(_saved(_policy_state()))
    con = sqlite3.connect(db)
    con.execute("update policies set data = ? where run_id = 1", (stored,))
    con.commit()
    con.close()
    proc = tdterm("evaluate", "--run", "1", "--db", db, cwd=tmp_path, timeout=60)
    assert proc.returncode == 2 and "run 1:" in proc.stderr, proc.stderr
    assert ("not bytes" if isinstance(stored, str) else "malformed policy file") in proc.stderr
    assert _one_line(proc)


# -- 7, 8: one row reader: a malformed row is a line naming its run and column ---------------------

MALFORMED = [
    ("config", "not json"), ("hyperparameters", "{"), ("started_at", "yesterday"), ("finished_at", "2026-13-45"),
    ("diagnostics", "[1, 2]"), ("episodes", "abc"), ("test_median", "abc"), ("test_returns", '{"a": 1}'),
    ("seed_group", '"x"'), ("provenance", "[]"),
]  # fmt: skip


@pytest.mark.parametrize("column, value", MALFORMED, ids=[c for c, _ in MALFORMED])
def test_a_malformed_column_is_named_and_its_run_left_out_by_every_read_only_command(tiny_db, tmp_path, column, value):
    db = _copy(tiny_db, tmp_path)
    _set(db, 1, **{column: value})
    said = f"run 1: its stored {column}"
    read_by_reports = column in ("config", "hyperparameters", "episodes", "test_median")
    for args in (["report", "--table", "1"], ["export", "--out", tmp_path / "x.csv"], ["status"]):
        proc = tdterm(*args, "--db", db)
        assert proc.returncode == 0 and "Traceback" not in proc.stderr, (args, proc.stderr)
        assert said in proc.stderr or not read_by_reports or args == ["status"], (args, proc.stderr)
    for args in (["status", "--run", "1"], ["evaluate", "--run", "1"], ["verify", "--run", "1"]):
        proc = tdterm(*args, "--db", db)
        assert proc.returncode == 2 and said in proc.stderr and "Traceback" not in proc.stderr, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) <= 2, (args, proc.stderr)


def test_db_merge_checks_every_column_it_copies_and_names_the_other_database(tiny_db, tmp_path):
    source = _copy(tiny_db, tmp_path, "source.db")
    _set(source, 1, diagnostics="[1, 2]")
    _set(source, 2, finished_at="not a time")
    target = tmp_path / "target.db"
    proc = tdterm("db", "merge", source, "--db", target)
    assert proc.returncode == 0, proc.stderr
    assert "run 1: its stored diagnostics is not a JSON object; left out" in proc.stderr
    assert "run 2: its stored finished_at is not a date and time; left out" in proc.stderr
    assert "0 runs added" in proc.stdout
    clean = _copy(tiny_db, tmp_path, "clean.db")
    con = sqlite3.connect(clean)
    con.execute("update policies set data = 'text, not a policy' where run_id = 1")
    con.commit()
    con.close()
    proc = tdterm("db", "merge", clean, "--db", target)
    assert proc.returncode == 0 and "run 1: its stored policy is not a policy file" in proc.stderr
    for args in (["status", "--run", "1"], ["report", "--table", "1"]):
        assert tdterm(*args, "--db", target).returncode == 0
    assert tdterm("evaluate", "--run", "1", "--db", target).returncode == 2  # (no policy: said, one line)


@pytest.mark.parametrize("page", [3, 4, 9, 14])
def test_a_database_with_a_damaged_page_is_one_line_in_every_command(tiny_db, tmp_path, page):
    db = _copy(tiny_db, tmp_path)
    with open(db, "r+b") as f:  # one page of the file overwritten (the pages that gave tracebacks)
        f.seek(page * 4096)
        f.write(b"\xa5" * 4096)
    for args in (["status"], ["status", "--run", "1"], ["report", "--table", "1"], ["export", "--out", tmp_path / "x"],
                 ["evaluate", "--run", "1"], ["verify", "--run", "1"], ["resume"]):  # fmt: skip
        proc = tdterm(*args, "--db", db, "--workers", "1") if args == ["resume"] else tdterm(*args, "--db", db)
        assert "Traceback" not in proc.stderr, (args, proc.stderr[-800:])
        assert proc.returncode in (0, 1, 2) and (proc.returncode == 0 or "error: " in proc.stderr), (args, proc.stderr)


# -- 10: two drivers: the key of a claim comes from the secret as it is after the claim ----------


def test_a_claim_is_sealed_with_the_secret_another_driver_renewed_before_it(tiny_db, tmp_path):
    from tdterm.grids.execution.driver import drive
    from tdterm.grids.execution.seal import result_key
    from tdterm.results.store import Store

    db = _copy(tiny_db, tmp_path)
    _set(db, 1, status="pending", test_median=None)
    store = Store(str(db), writable=True)  # as a driver opens it
    submitted = []

    class Reporter:
        renewed = None

        def counts(self, counts):
            if self.renewed is None:  # the second driver starts while this one runs nothing
                self.renewed = Store(str(db), writable=True).result_secret(renew=True)

        def started(self, run): ...
        def progress(self, *a): ...
        def finished(self, *a): ...
        def stopping(self, grace): ...

    class Executor:
        def submit(self, items):
            submitted.extend(items)
            raise KeyboardInterrupt  # enough: the claim's key is what this test reads

        def close(self): ...

    reporter = Reporter()
    with pytest.raises(KeyboardInterrupt):
        drive(store, Executor(), workers=1, reporter=reporter)
    run_id, digest, _, sealing = submitted[0]
    assert sealing["key"] == result_key(reporter.renewed, run_id, digest)


# -- 11: caches are data, each value checked --------------------------------------------------


@pytest.mark.parametrize("planted", ['{"speedup": "inf"}', '{"speedup": 1e400}', '{"speedup": 100}', "fifo", "[1]"])
def test_a_planted_bf16_probe_cache_is_not_believed(tmp_path, monkeypatch, planted):
    import tdterm.core.machine as machine

    monkeypatch.setenv("TDTERM_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv(machine.BF16_ENV, raising=False)
    path = machine.cache_dir() / f"bf16-probe-{machine._probe_key()}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    if planted == "fifo":
        os.mkfifo(path)
    else:
        path.write_text(planted)
    monkeypatch.setattr(machine, "_measure", lambda: 0.02)
    assert machine.bf16_speedup() == 0.02
    assert machine.resolve_precision("auto") == "fp32"


@pytest.mark.parametrize("rate", [0, -1, "fast", 1e400])
def test_a_planted_rates_cache_with_a_rate_no_estimate_can_divide_by_is_not_believed(tmp_path, monkeypatch, rate):
    import tdterm.grids.calibrate as calibrate

    monkeypatch.setenv("TDTERM_CACHE_DIR", str(tmp_path))
    path = calibrate.cache_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    good = {"tasks": {"reacher-mujoco": {"ppo": {"train_steps_per_s": 4000.0, "test_s_per_episode": 0.0}}}}
    path.write_text(json.dumps(good))
    assert calibrate.cached() == good
    bad = json.loads(json.dumps(good))
    bad["tasks"]["reacher-mujoco"]["ppo"]["train_steps_per_s"] = rate
    path.write_text(json.dumps(bad).replace("Infinity", "1e400"))
    assert calibrate.cached() is None


# -- 12: verify --cheapest ranks by what a re-run may train, not by what a row says it took --------


def test_verify_cheapest_ranks_a_run_by_its_budget_not_by_its_stored_env_steps():
    from types import SimpleNamespace

    from tdterm.grids.verify import cheapest

    honest = SimpleNamespace(id=1, config=RunConfig("ppo", "zero", "reacher-mujoco", "negative", 0, 10).to_dict(),
                             env_steps=500, seed_group=None)  # fmt: skip
    crafted = SimpleNamespace(id=2, config=RunConfig("ppo", "zero", "reacher-mujoco", "negative", 0, 10**8).to_dict(),
                              env_steps=1, seed_group=None)  # fmt: skip
    assert [r.id for r in cheapest([crafted, honest], 1)] == [1]


# -- 13: a refusal of consent writes nothing ---------------------------------------------------


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_refused_consent_leaves_the_database_exactly_as_it_was(tiny_db, tmp_path, marker):
    env, flag = marker
    db = _copy(tiny_db, tmp_path)
    config = {**_config(db, 1), "handler_modules": ["auditmarker"]}
    _set(db, 1, config=json.dumps(config), config_hash=run_key(RunConfig.from_dict(config))[5], status="pending")
    con = sqlite3.connect(db)
    con.execute("update alembic_version set version_num = '0005'")  # a schema resume would migrate
    con.commit()
    con.close()
    checkpointed(db)
    before = _digest(db)
    spec = tmp_path / "other.toml"
    spec.write_text(TINY_PPO.replace('name = "tiny"', 'name = "other"').replace("seeds = [0]", "seeds = [7]"))
    for args in (["run", spec], ["resume"]):
        proc = tdterm(*args, "--db", db, "--workers", "1", env=env, cwd=tmp_path)
        assert proc.returncode == 2 and "--allow-plugins auditmarker" in proc.stderr, proc.stderr
        checkpointed(db)
        assert _digest(db) == before and not flag.exists(), args
    assert sqlite3.connect(db).execute("select version_num from alembic_version").fetchone() == ("0005",)
