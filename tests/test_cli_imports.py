"""The read-only commands answer without loading torch, any simulator or pandas."""

import json
import subprocess
import sys

import pytest

HEAVY = [
    "torch",
    "mujoco",
    "pybullet",
    "pybullet_envs_gymnasium",
    "dm_control",
    "shimmy",
    "gymnasium",
    "stable_baselines3",
    "distributed",
    "pandas",
    "numpy",
    "scipy",
    "matplotlib",
]  # and no data-frame stack: report and export are plain Python

PROBE = """
import json, sys
watch = json.loads(sys.argv[2])
sys.argv = ["tdterm"] + json.loads(sys.argv[1])
from tdterm_cli.app import main
try:
    main()
except SystemExit:
    pass
heavy = [m for m in watch if m in sys.modules]
print("HEAVY=" + json.dumps(heavy), file=sys.stderr)
"""


def loaded_heavy_modules(args):
    proc = subprocess.run(
        [sys.executable, "-c", PROBE, json.dumps(args), json.dumps(HEAVY)], capture_output=True, text=True, timeout=120
    )
    line = [text for text in proc.stderr.splitlines() if text.startswith("HEAVY=")]
    assert line, proc.stderr
    return json.loads(line[-1][len("HEAVY=") :]), proc


@pytest.mark.parametrize(
    "args",
    [
        ["--help"],
        ["status", "--db", "{db}"],
        ["status", "--db", "{db}", "--json"],
        ["report", "--db", "{db}", "--table", "1"],
        ["report", "--db", "{db}", "--format", "markdown", "--paper"],
        ["export", "--db", "{db}"],
    ],
)
def test_read_only_commands_import_no_torch_or_simulator(smoke_db, args):
    args = [a.format(db=smoke_db) for a in args]
    heavy, proc = loaded_heavy_modules(args)
    assert heavy == [], f"{args} imported {heavy}"
    assert "Traceback" not in proc.stderr


def test_checking_a_grid_loads_no_torch():
    """The grid's driver validates every run's configuration (hyperparameter overrides
    included) without the learners' torch: workers load it, the driver does not."""
    probe = """
import sys
from tdterm.grids.grid import preset
from tdterm.core.resolve import check_run
from tdterm.core.runs import RunConfig
preset("paper-table1")
overrides = {"hidden": "32", "precision": "bf16"}
check_run(RunConfig("sac", "underest", "walker-walk", "original", 0, 5, overrides=overrides))
print(sorted(m for m in ("torch", "mujoco", "dm_control", "pybullet") if m in sys.modules))
"""
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]"
