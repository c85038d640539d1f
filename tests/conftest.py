import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "disable")
# The same configurations on every CPU: grids whose SAC precision is 'auto' resolve to fp32
# (tests of the decision set TDTERM_BF16 themselves, or give the probe's result), and the
# estimates use the rates at hand without a 2-minute calibration; what tdterm measures about
# the machine is cached in a folder of this test session's.
os.environ.setdefault("TDTERM_BF16", "slow")
os.environ.setdefault("TDTERM_AUTO_CALIBRATE", "0")
if "TDTERM_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    os.environ["TDTERM_CACHE_DIR"] = tempfile.mkdtemp(prefix="tdterm-test-cache-")
    atexit.register(shutil.rmtree, os.environ["TDTERM_CACHE_DIR"], ignore_errors=True)
# Stable-Baselines3 makes a log folder on every learn(): this session's, not one each in /tmp.
os.environ.setdefault("SB3_LOGDIR", os.path.join(os.environ["TDTERM_CACHE_DIR"], "sb3-logs"))

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

# Small networks and an early start so that 2-episode runs exercise every update path.
SMALL = {
    "sac": {"hidden": 16, "batch_size": 16, "learning_starts": 20},
    "ppo": {"hidden": 16, "n_steps": 64, "minibatch_size": 32, "epochs": 2},
}


@pytest.fixture
def small():
    return SMALL


@pytest.fixture(scope="session")
def smoke_db(tmp_path_factory, worker_id):
    """The smoke preset, run once without interruption, one run a process (the reference
    path): the reference for many tests."""
    from helpers import built_once, checkpointed, tdterm

    def build(folder):
        proc = tdterm("run", "--preset", "smoke", "--db", folder / "smoke.db", "--workers", "2", "--stack", "1",
                      check=True)  # fmt: skip
        assert "8 runs, 8 new" in proc.stderr
        checkpointed(folder / "smoke.db")

    return built_once(tmp_path_factory, worker_id, "smoke", build) / "smoke.db"


TINY_PPO = (
    'name = "tiny"\nalgorithms = ["ppo"]\nhandlers = ["zero", "underest"]\ntasks = ["pendulum-mujoco"]\n'
    'signs = ["negative"]\nseeds = [0]\nepisodes = 3\ntest_episodes = 1\n'
    "[ppo]\nhidden = 16\nn_steps = 32\nminibatch_size = 16\nepochs = 2\n"
)


@pytest.fixture(scope="session")
def tiny_db(tmp_path_factory, worker_id):
    """A small finished database: two PPO runs of three episodes (the untrusted-input tests
    each craft a copy of it)."""
    from helpers import built_once, checkpointed, tdterm

    def build(folder):
        (folder / "tiny.toml").write_text(TINY_PPO)
        tdterm("run", folder / "tiny.toml", "--db", folder / "tiny.db", "--workers", "1", check=True)
        checkpointed(folder / "tiny.db")

    return built_once(tmp_path_factory, worker_id, "untrusted-tiny", build) / "tiny.db"


@pytest.fixture
def fresh_copy(tmp_path):
    """A private copy of a database file (its WAL checkpointed), for tests that change it."""
    import shutil
    import sqlite3

    def copy(db):
        con = sqlite3.connect(db)
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        con.close()
        target = tmp_path / f"copy-{db.name}"
        shutil.copy(db, target)
        return target

    return copy


@pytest.fixture
def pg_url():
    """A fresh database on the PostgreSQL server named by TDTERM_TEST_POSTGRES_URL (.ci/run
    starts Debian's postgresql on loopback and sets it)."""
    admin_url = os.environ.get("TDTERM_TEST_POSTGRES_URL")
    if not admin_url:
        pytest.skip("TDTERM_TEST_POSTGRES_URL is not set (.ci/run starts a server and sets it)")
    import uuid

    import sqlalchemy as sa

    name = f"tdterm_test_{uuid.uuid4().hex[:10]}"
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    url = sa.engine.make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    yield url
    with admin.connect() as conn:
        conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()
