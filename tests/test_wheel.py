"""The package installs whole: a wheel built from this tree, installed (not editable) into a
fresh environment, carries every data file tdterm reads -- the published tables, the shipped
rates, the migrations -- and works from a folder that is not the source tree."""

import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA_FILES = [
    "tdterm/data/published_tables.csv",
    "tdterm/data/rates.json",
    "tdterm/results/store/migrations/env.py",
    "tdterm/results/store/migrations/script.py.mako",
    "tdterm/results/store/migrations/versions/0001_initial.py",
    "tdterm/results/store/migrations/versions/0006_definition_in_hash.py",
]


def _run(*args, **kwargs):
    proc = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=600, **kwargs)
    assert proc.returncode == 0, f"{args} exited {proc.returncode}:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    return proc


def test_the_wheel_carries_every_data_file_and_works_installed_outside_the_source_tree(tmp_path):
    dist = tmp_path / "dist"
    # (no build isolation: this environment's setuptools builds it, with no download)
    _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", dist, ROOT)
    wheel = next(dist.glob("tdterm-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [f for f in DATA_FILES if f not in names]
    assert not missing, f"the wheel lacks {missing}"
    versions = {p.name for p in (ROOT / "tdterm/results/store/migrations/versions").glob("*.py")}
    assert {n.rsplit("/", 1)[-1] for n in names if "/migrations/versions/" in n} == versions

    env_dir = tmp_path / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", env_dir)
    python = env_dir / "bin" / "python"
    site = Path(_run(python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip())
    # The dependencies from this environment (a plain path: its .pth files -- this checkout's
    # editable install among them -- are not run), tdterm itself from the wheel alone.
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run(sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "-q", "--target", site, wheel)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["TDTERM_CACHE_DIR"] = str(tmp_path / "cache")
    where = _run(python, "-c", "import tdterm; print(tdterm.__file__)", cwd=work, env=env).stdout.strip()
    assert where.startswith(str(site)), where
    # The shipped rates as this CPU's calibration (so that --list-presets does not calibrate).
    cache = Path(_run(python, "-c", "from tdterm.grids.calibrate import cache_path; print(cache_path())",
                      cwd=work, env=env).stdout.strip())  # fmt: skip
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text((ROOT / "tdterm/data/rates.json").read_text())
    tdterm = [python, "-m", "tdterm_cli"]
    listed = _run(*tdterm, "run", "--list-presets", cwd=work, env=env).stdout
    assert "paper-table1" in listed and "table1-lite" in listed
    trained = _run(*tdterm, "train", "--algo", "ppo", "--handler", "underest", "--task", "reacher-mujoco",
                   "--sign", "negative", "--episodes", "2", "--test-episodes", "1", "--set", "n_steps=32",
                   "--set", "minibatch_size=16", "--json", cwd=work, env=env).stdout  # fmt: skip
    result = json.loads(trained.strip().splitlines()[-1])
    assert result["status"] == "done" and result["episodes"] == 2
    # The migrations come with it: a grid's database is made from them.
    spec = work / "tiny.toml"
    spec.write_text('name = "w"\nalgorithms = ["ppo"]\nhandlers = ["zero"]\ntasks = ["reacher-mujoco"]\n'
                    'signs = ["negative"]\nseeds = [0]\nepisodes = 2\ntest_episodes = 1\n'
                    '[ppo]\nn_steps = 32\nminibatch_size = 16\n')  # fmt: skip
    _run(*tdterm, "run", spec, "--db", work / "w.db", "--workers", "1", cwd=work, env=env)
    assert "0006" in _run(*tdterm, "db", "upgrade", "--db", work / "w.db", cwd=work, env=env).stdout
