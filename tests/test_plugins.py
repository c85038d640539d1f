"""Handler plug-ins (issue 15): from an entry point of an installed package and from a module a
spec names, in the driver and in every worker; their errors are one line naming the module."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import results, tdterm

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "handler_plugin"
TINY = {"hidden": 16, "n_steps": 32, "minibatch_size": 16, "epochs": 2}


def _module(folder: Path, name: str, handler: str, body: str = "return reward") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.py").write_text(
        "from tdterm.core.handlers import register_handler\n\n\n"
        f"def rule(reward, value, next_value, gamma, lam):\n    {body}\n\n\n"
        f"register_handler({handler!r}, rule, uses_value=False)\n"
    )
    return folder


def _distribution(folder: Path, dist: str, version: str, module: str, handler: str) -> Path:
    """An installed distribution on ``folder`` with a tdterm.handlers entry point (a dist-info
    folder is what pip writes; importlib.metadata reads it from sys.path)."""
    _module(folder, module, handler)
    info = folder / f"{dist.replace('-', '_')}-{version}.dist-info"  # the normalised name, as pip writes it
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
    (info / "entry_points.txt").write_text(f"[tdterm.handlers]\n{handler} = {module}\n")
    (info / "top_level.txt").write_text(f"{module}\n")
    (info / "RECORD").write_text(f"{module}.py,,\n")
    return folder


def _env(*paths: Path) -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([*map(str, paths), os.environ.get("PYTHONPATH", "")])}


def _spec(tmp_path, handlers, modules=None) -> Path:
    lines = [f"handlers = {json.dumps(handlers)}", 'algorithms = ["ppo"]', 'tasks = ["pendulum-mujoco"]',
             'signs = ["negative"]', "seeds = [0]", "episodes = 3", "test_episodes = 1",
             "[ppo]", *[f"{k} = {v}" for k, v in TINY.items()]]  # fmt: skip
    if modules is not None:
        lines.insert(0, f"handler_modules = {json.dumps(modules)}")
    path = tmp_path / "grid.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


EXECUTORS = pytest.mark.parametrize("executor", [[], ["--executor", "dask", "--local-cluster", "1"]],
                                    ids=["local", "dask"])  # fmt: skip


def _row_sources(db) -> dict:
    """handler -> the handler_source each of its stored runs records (set by the worker)."""
    import sqlite3

    rows = sqlite3.connect(db).execute("select handler, handler_source from runs").fetchall()
    return {handler: json.loads(source) for handler, source in rows}


@EXECUTORS
def test_a_spec_module_handler_runs_in_a_grid_and_its_source_is_recorded(tmp_path, executor):
    if executor:
        pytest.importorskip("distributed", reason="the 'dist' extra is not installed")
    plugins = _module(tmp_path / "plugins", "my_handlers", "halved", "return 0.5 * reward")
    db = tmp_path / "g.db"
    proc = tdterm("run", _spec(tmp_path, ["zero", "halved"], ["my_handlers"]), "--db", db, *executor, env=_env(plugins))
    assert proc.returncode == 0, proc.stderr
    runs = results(db)
    assert {key[1] for key in runs} == {"zero", "halved"}
    assert all(r["status"] == "done" for r in runs.values())
    import sqlite3

    spec = json.loads(sqlite3.connect(db).execute("select spec from grids").fetchone()[0])
    assert spec["handler_modules"] == ["my_handlers"]
    assert spec["handler_sources"]["halved"]["module"] == "my_handlers"
    assert spec["handler_sources"]["zero"]["module"] == "tdterm.core.handlers"
    rows = _row_sources(db)
    assert rows["halved"]["module"] == "my_handlers" and rows["zero"]["module"] == "tdterm.core.handlers"


@EXECUTORS
def test_an_entry_point_handler_runs_in_a_grid(tmp_path, executor):
    if executor:
        pytest.importorskip("distributed", reason="the 'dist' extra is not installed")
    site = _distribution(tmp_path / "site", "acme-handlers", "1.2.3", "acme_handlers", "acme")
    db = tmp_path / "g.db"
    proc = tdterm("run", _spec(tmp_path, ["acme"]), "--db", db, *executor, env=_env(site))
    assert proc.returncode == 0, proc.stderr
    import sqlite3

    spec = json.loads(sqlite3.connect(db).execute("select spec from grids").fetchone()[0])
    assert "handler_modules" not in spec  # found through the entry point alone
    assert spec["handler_sources"]["acme"] == {"module": "acme_handlers", "distribution": "acme-handlers",
                                               "version": "1.2.3"}  # fmt: skip
    assert [r["status"] for r in results(db).values()] == ["done"]
    assert _row_sources(db)["acme"] == spec["handler_sources"]["acme"]  # the worker found the same one


def test_an_entry_point_handler_reaches_train_and_names_its_distribution(tmp_path):
    site = _distribution(tmp_path / "site", "acme-handlers", "1.2.3", "acme_handlers", "acme")
    proc = tdterm("train", "--algo", "ppo", "--handler", "acme", "--task", "pendulum-mujoco", "--sign", "negative",
                  "--episodes", "2", "--test-episodes", "1", *sum((["--set", f"{k}={v}"] for k, v in TINY.items()), []),
                  "--json", env=_env(site))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    source = json.loads(proc.stdout)["handler_source"]
    assert source == {"module": "acme_handlers", "distribution": "acme-handlers", "version": "1.2.3"}


def test_a_handler_two_sources_define_is_an_error_naming_both(tmp_path):
    site = _distribution(tmp_path / "site", "acme-handlers", "1.2.3", "acme_handlers", "twice")
    other = _module(tmp_path / "other", "other_handlers", "twice")
    proc = tdterm("run", _spec(tmp_path, ["twice"], ["other_handlers"]), "--db", tmp_path / "g.db",
                  env=_env(site, other))  # fmt: skip
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "'twice' is defined twice" in lines[0] and "acme_handlers" in lines[0] and "other_handlers" in lines[0]
    assert "acme-handlers 1.2.3" in lines[0]
    assert not (tmp_path / "g.db").exists()


def test_a_plugin_that_fails_to_import_is_one_line_exit_2(tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "bad_handlers.py").write_text("raise RuntimeError('broken on purpose')\n")
    train = ["train", "--algo", "ppo", "--handler", "zero", "--task", "pendulum-mujoco", "--handler-module"]
    for args in (["run", _spec(tmp_path, ["zero"], ["bad_handlers"]), "--db", tmp_path / "g.db"],
                 [*train, "bad_handlers"], ["run", _spec(tmp_path, ["zero"], ["no_such_module"])]):  # fmt: skip
        proc = tdterm(*args, env=_env(broken))
        assert proc.returncode == 2, proc.stderr
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert "bad_handlers" in lines[0] or "no_such_module" in lines[0]
        assert "failed to import" in lines[0]


def test_the_driver_checks_a_plugin_spec_without_torch(tmp_path):
    plugins = _module(tmp_path / "plugins", "my_handlers", "halved")
    probe = (
        "import sys; from tdterm.grids.grid import load_spec; g = load_spec(sys.argv[1]); g.runs(); "
        "print(sorted(m for m in ('torch', 'gymnasium', 'mujoco') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", probe, str(_spec(tmp_path, ["halved"], ["my_handlers"]))],
                         capture_output=True, text=True, env=_env(plugins), check=True)  # fmt: skip
    assert out.stdout.strip() == "[]"


def test_the_example_plugin_registers_a_handler_that_underestimates():
    torch = pytest.importorskip("torch")
    sys.path.insert(0, str(EXAMPLE))
    try:
        from tdterm.core.plugins import load_handler_plugins

        load_handler_plugins(["tdterm_pessimistic"])
    finally:
        sys.path.remove(str(EXAMPLE))
    from tdterm.core.handlers import HANDLERS, td_target

    assert HANDLERS["pessimistic"].source["module"] == "tdterm_pessimistic"
    r = torch.tensor([-1.0, -1.0, 0.5])
    v, v_next = torch.tensor([-50.0, -60.0, 20.0]), torch.tensor([-60.0, -50.0, 25.0])
    done = torch.ones(3)
    got = td_target(r, v, v_next, done, gamma=0.99, handler="pessimistic", lam=0.5)
    under = td_target(r, v, v_next, done, gamma=0.99, handler="underest", lam=0.5)
    assert bool((got <= under + 1e-6).all()) and bool((got < under).any())  # never above underest
