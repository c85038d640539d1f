"""Any machine: the precision 'auto' resolves to, the bf16 probe and its cache, this CPU's
calibrated rates behind the estimates, provenance that decides whether bits can match (verify's
'not comparable'), replication, read-only opening, and the locked environment."""

import json
import re
import shutil
import sqlite3
from pathlib import Path

import pytest

from helpers import tdterm

ROOT = Path(__file__).resolve().parent.parent
TINY_SAC = (
    'name = "tiny"\nalgorithms = ["sac"]\nhandlers = ["zero"]\ntasks = ["pendulum-mujoco"]\n'
    'signs = ["negative"]\nseeds = [0]\nepisodes = 2\ntest_episodes = 1\n'
    "[sac]\nhidden = 16\nbatch_size = 16\nlearning_starts = 20\n"
)


@pytest.mark.parametrize("speedup, expected", [(6.0, "bf16"), (1.25, "bf16"), (1.1, "fp32"), (0.02, "fp32")])
def test_auto_is_bf16_only_where_bf16_products_measured_faster(speedup, expected):
    from tdterm.core.machine import resolve_precision

    assert resolve_precision("auto", speedup) == expected
    assert resolve_precision("fp32", 6.0) == "fp32" and resolve_precision("bf16", 0.02) == "bf16"


@pytest.mark.parametrize("speedup, sac", [(6.0, "bf16"), (0.02, "fp32")], ids=["amx-like", "avx2-only"])
def test_a_preset_trains_sac_in_bf16_on_an_amx_like_cpu_and_fp32_on_an_avx2_only_one(speedup, sac):
    from tdterm.grids.grid import PRESETS, resolve_precisions, spec_from_dict

    data = PRESETS["table1-lite"]
    assert data["sac"]["precision"] == "auto" and "ppo" not in data
    learners = resolve_precisions({"sac": dict(data["sac"])}, data["algorithms"], speedup)
    grid = spec_from_dict({**data, "sac": learners["sac"]})
    runs = grid.runs()
    assert {r.overrides.get("precision") for r in runs if r.algorithm == "sac"} == {sac}
    assert {r.hyperparameters()["precision"] for r in runs if r.algorithm == "ppo"} == {"fp32"}
    # A grid that sets no precision: SAC's default is auto too, PPO's stays fp32.
    plain = resolve_precisions({}, ["ppo", "sac"], speedup)
    assert plain == {"sac": {"precision": sac}}


@pytest.mark.parametrize("probe, stored", [("fast", "bf16"), ("slow", "fp32")])
def test_a_new_grid_stores_the_precision_auto_resolved_to_where_it_was_created(tmp_path, probe, stored):
    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY_SAC)
    db = tmp_path / "tiny.db"
    env = {**__import__("os").environ, "TDTERM_BF16": probe}
    proc = tdterm("run", spec, "--db", db, "--workers", "1", env=env, check=True)
    assert f"precision: sac {stored}" in proc.stderr
    con = sqlite3.connect(db)
    (config, hyper), *_ = con.execute("select config, hyperparameters from runs").fetchall()
    assert json.loads(config)["overrides"]["precision"] == stored and json.loads(hyper)["precision"] == stored
    # Resumed where bf16 is slow, the bf16 runs left are said before training, with the factor.
    if stored == "bf16":
        con.execute("update runs set status = 'pending', test_median = null")
        con.commit()
        proc = tdterm("resume", "--db", db, "--workers", "1", env={**env, "TDTERM_BF16": "slow"}, check=True)
        assert re.search(r"warning: 1 of the 1 runs left train in bf16, .* 10\.0x slower than fp32", proc.stderr)
        assert "--precision fp32" in proc.stderr


def test_the_bf16_probe_measures_once_per_cpu_and_then_answers_from_its_cache(tmp_path, monkeypatch):
    from tdterm.core import machine

    monkeypatch.setenv("TDTERM_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("TDTERM_BF16", raising=False)
    measured = machine.bf16_speedup(refresh=True)
    assert measured > 0
    (cached,) = tmp_path.glob("bf16-probe-*.json")
    assert json.loads(cached.read_text())["speedup"] == measured
    cached.write_text(json.dumps({"speedup": 12.5}))
    assert machine.bf16_speedup() == 12.5  # the cache answers (a speed-up a CPU can have): no second measurement
    monkeypatch.setenv("TDTERM_BF16", "sometimes")
    with pytest.raises(ValueError, match="TDTERM_BF16 must be 'fast' or 'slow'"):
        machine.bf16_speedup()


def test_calibration_measures_this_cpu_caches_it_and_the_estimates_say_whose_rates_they_use(tmp_path, monkeypatch):
    from tdterm.grids import calibrate, estimate

    monkeypatch.setenv("TDTERM_CACHE_DIR", str(tmp_path))
    estimate.rates.cache_clear()
    try:
        assert estimate.rates()["source"] == "shipped" and "not on this CPU" in estimate.source()
        listed = tdterm("run", "--list-presets", check=True).stdout
        assert "the shipped rates, measured on" in listed and "tdterm calibrate" in listed
        tiny = calibrate.Sizes(ppo_steps=64, sac_random=20, sac_updates=(2, 6), all_signs=False)
        doc = calibrate.calibrate(["reacher-mujoco", "pendulum-mujoco"], sizes=tiny, workers=2)
        assert set(doc["tasks"]) == {"reacher-mujoco", "pendulum-mujoco"}
        assert doc["clock"] == "cpu"
        for row in doc["tasks"].values():
            assert set(row) == {"ppo", f"sac-{doc['precision']}-x8", "sac-fp32-x1"}
            assert row["ppo"]["train_steps_per_s"] > 0 and row["sac-fp32-x1"]["update_s_per_step"] > 0
            assert all(0 < learner["cpu_share"] <= 1 for learner in row.values())  # a share of a core
        assert calibrate.cached() == doc
        estimate.rates.cache_clear()
        assert estimate.rates()["source"] == "calibrated" and "measured on this CPU" in estimate.source()
        listed = tdterm("run", "--list-presets", check=True).stdout
        assert "rates measured on this CPU" in listed
    finally:
        estimate.rates.cache_clear()


def test_a_run_stores_the_numeric_facts_that_decide_its_bits(smoke_db):
    from tdterm.core.machine import numerics

    con = sqlite3.connect(smoke_db)
    stored = {
        json.dumps(json.loads(p)["numerics"], sort_keys=True) for (p,) in con.execute("select provenance from runs")
    }
    assert stored == {json.dumps(numerics(), sort_keys=True)}
    facts = numerics()
    assert facts["torch_cpu_capability"] and facts["numpy_blas"] and "avx2" in facts["cpu_flags"]


def test_verify_names_what_differs_as_not_comparable_and_anyway_reruns_it(smoke_db, fresh_copy):
    db = fresh_copy(smoke_db)
    con = sqlite3.connect(db)
    run_id, provenance = con.execute("select id, provenance from runs where algorithm = 'ppo' order by id").fetchone()
    other = json.loads(provenance)
    here = other["numerics"]  # made on this machine: another CPU's facts are written in
    capability = "AVX2" if here["torch_cpu_capability"] == "AVX512" else "AVX512"
    flags = [f for f in here["cpu_flags"] if f != "avx2"] + ["amx_fp8"]  # avx2: on every CPU tdterm runs on
    other["numerics"] = {**here, "torch_cpu_capability": capability, "cpu_flags": flags}
    other["packages"]["mujoco"] = "0.0.1"
    con.execute("update runs set provenance = ? where id = ?", (json.dumps(other), run_id))
    con.commit()
    proc = tdterm("verify", "--db", db, "--run", run_id)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert ": not comparable bit for bit" in proc.stdout and "DIFFERS" not in proc.stdout
    for text in ("mujoco 0.0.1 then", f"torch_cpu_capability {capability} then", "amx_fp8 then only", "avx2 now only"):
        assert text in proc.stdout
    assert "0 of 1 runs match bit for bit; 1 not comparable" in proc.stderr
    proc = tdterm("verify", "--db", db, "--run", run_id, "--anyway")
    assert proc.returncode == 0 and ": match" in proc.stdout  # made here after all: the bits agree


def test_a_run_stored_before_the_numeric_facts_is_judged_by_its_cpu_model():
    from tdterm.core.provenance import bit_differences, provenance

    now = provenance()
    old = {k: v for k, v in now.items() if k != "numerics"}
    assert bit_differences(old, now) == []
    assert bit_differences({**old, "cpu": "Another CPU"}, now) == [
        f"CPU 'Another CPU' then, {now['cpu']!r} now (no numeric facts stored then)"
    ]
    assert bit_differences(None, now) == ["no provenance stored"]


def test_replicate_reruns_whole_cells_and_compares_intervals_and_verdicts(smoke_db):
    proc = tdterm("verify", "--db", smoke_db, "--replicate", "--where", "algorithm=ppo", "--workers", "2")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # Re-run on the machine that made them, the cells reproduce their means exactly.
    assert proc.stdout.count(" yes") == 3 and "ppo/zero pendulum-mujoco negative" in proc.stdout
    assert "2 of 2 cells within their interval; 1 of 1 verdicts the same" in proc.stdout
    proc = tdterm("verify", "--db", smoke_db, "--replicate", "--cheapest", "1", "--seeds", "5")
    assert proc.returncode in (0, 1), proc.stderr  # a new seed may or may not land inside
    assert re.search(r"[01] of 1 cells within their interval; no group had every handler re-run", proc.stdout)
    for args, message in ((["--seeds", "x"], "--seeds must be"), (["--table", "3"], "--table must be 1 or 2"),
                          (["--where", "task=nothing"], "no finished cell")):  # fmt: skip
        bad = tdterm("verify", "--db", smoke_db, "--replicate", *args)
        assert bad.returncode == 2 and message in bad.stderr


def test_read_only_commands_leave_no_wal_or_shm_beside_a_database_they_only_read(tmp_path):
    db = tmp_path / "example.db"
    shutil.copy(ROOT / "examples" / "quick.db", db)
    assert db.read_bytes()[18:20] == b"\x02\x02"  # a WAL-mode database, as shipped
    for args in (["status"], ["report", "--table", "1"], ["export", "--out", tmp_path / "x.csv"]):
        tdterm(*args, "--db", db, check=True)
        assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("example.db")) == ["example.db"]


def test_the_lock_names_the_versions_the_shipped_databases_were_made_with():
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            pins[name.strip().lower()] = version.strip()
    for db in (ROOT / "experiments.db.example", ROOT / "examples" / "table2-lite.db", ROOT / "examples" / "quick.db"):
        con = sqlite3.connect(f"file:{db}?mode=ro&immutable=1", uri=True)
        for (text,) in con.execute("select distinct provenance from runs"):
            for name, version in json.loads(text)["packages"].items():
                if name != "tdterm" and version is not None:
                    assert pins[name.lower()] == version.split("+")[0], (db.name, name)


def test_a_busy_machine_calibrates_on_first_need_in_cpu_time(tmp_path, monkeypatch):
    """The rates are CPU time: a busy machine slows the measurement, not the rates, so one
    with no rates calibrates on first need anyway, and says the load."""
    import os

    from tdterm.grids import estimate
    from tdterm_cli import machine_commands

    monkeypatch.setenv("TDTERM_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(machine_commands.AUTO_ENV, "1")
    cores = os.cpu_count() or 1
    monkeypatch.setattr(machine_commands, "current_load", lambda: float(cores) + 1.0)
    measured = []
    monkeypatch.setattr(machine_commands, "_measure", lambda workers: measured.append(workers))
    estimate.rates.cache_clear()
    try:
        machine_commands.ensure_rates(reason="a test")
        assert len(measured) == 1
        monkeypatch.setattr(machine_commands, "current_load", lambda: 0.0)
        assert machine_commands.busy_line() == ""
    finally:
        estimate.rates.cache_clear()


def test_a_calibrations_times_are_the_cpu_time_of_the_measuring_process(monkeypatch):
    """cpu_timed: a call that waits (as a process does for a core another takes) has a share
    of a core near 0, so its wall time stands for almost no CPU time; a call's share is its CPU
    time over its wall time, at most a core."""
    import time

    from tdterm.grids import calibrate

    out, wall, share = calibrate.cpu_timed(lambda: time.sleep(0.3) or "slept")
    assert out == "slept" and wall >= 0.3 and share < 0.2
    clocks = {"wall": 100.0, "cpu": 10.0}
    monkeypatch.setattr(calibrate.time, "perf_counter", lambda: clocks["wall"])
    monkeypatch.setattr(calibrate.time, "process_time", lambda: clocks["cpu"])

    def work(wall, cpu):
        def call():
            clocks["wall"] += wall
            clocks["cpu"] += cpu

        return call

    assert calibrate.cpu_timed(work(2.0, 1.5))[1:] == (2.0, 0.75)  # 2 s waited for 1.5 s of a core
    assert calibrate.cpu_timed(work(2.0, 3.0))[1:] == (2.0, 1.0)  # threads: still a core at most


def test_the_estimate_stretches_measured_rates_by_each_workers_share_of_a_core():
    """Measured rates are CPU time on a core of its own: a worker beside other work takes
    longer by its share of a core; times this database's runs took are used as they were."""
    from tdterm.core.runs import RunConfig
    from tdterm.grids import estimate

    assert estimate.process_share(2, 0.0, cores=2) == 1.0
    assert estimate.process_share(1, 1.0, cores=2) == 1.0  # one worker beside one busy core
    assert estimate.process_share(1, 2.0, cores=2) == pytest.approx(2 / 3)
    assert estimate.process_share(4, 0.0, cores=2) == 0.5
    assert estimate.process_share(2, None, cores=2) == 1.0
    run = RunConfig("ppo", "zero", "pendulum-mujoco", "positive", 0, 10, max_steps=5000, test_episodes=2)
    other = RunConfig("ppo", "zero", "pendulum-mujoco", "positive", 1, 10, max_steps=5000, test_episodes=2)
    core, wall = estimate.grid_seconds([run, other], 2, 1)
    core_busy, wall_busy = estimate.grid_seconds([run, other], 2, 1, share=0.5)
    assert core_busy == pytest.approx(core) and wall_busy == pytest.approx(2 * wall)
    observed = {estimate.observed_key(run, 1): 0.01}  # 50 s a run, as they took
    assert estimate.grid_seconds([run], 1, 1, observed, share=0.5) == pytest.approx((50.0, 50.0))


def test_the_load_now_is_the_runnable_count_less_the_reader(tmp_path, monkeypatch):
    """Not the 1-minute average, which still counts work that has just ended."""
    import os

    from tdterm.grids import calibrate

    loadavg = tmp_path / "loadavg"
    loadavg.write_text("3.65 3.51 2.55 3/121 8659\n")  # two others running, and this reader
    assert calibrate.current_load(samples=3, interval=0.0, path=str(loadavg)) == 2.0
    loadavg.write_text("0.90 0.50 0.20 1/99 12\n")
    assert calibrate.current_load(samples=1, path=str(loadavg)) == 0.0
    monkeypatch.setattr(os, "getloadavg", lambda: (1.5, 0.0, 0.0))
    assert calibrate.current_load(path=str(tmp_path / "absent")) == 1.5  # no /proc: the average


def test_the_run_header_says_the_load_and_each_workers_share_of_a_core(tmp_path, monkeypatch, capsys):
    import os

    from tdterm.core.runs import RunConfig
    from tdterm.grids import estimate
    from tdterm_cli import grid_commands

    monkeypatch.setenv("TDTERM_CACHE_DIR", str(tmp_path))  # the shipped rates
    estimate.rates.cache_clear()
    config = RunConfig("ppo", "zero", "pendulum-mujoco", "positive", 0, 10**6, max_steps=5 * 10**6, test_episodes=2)

    class Store:
        def unfinished_configs(self):
            return [config.to_dict()]

        def timings(self):
            return []

    monkeypatch.setenv("TDTERM_AUTO_CALIBRATE", "0")
    cores = os.cpu_count() or 1
    monkeypatch.setattr(grid_commands, "current_load", lambda: 0.0)
    grid_commands._print_estimate(Store(), 1)
    quiet = capsys.readouterr().err
    assert "estimate: 1 runs left" in quiet and "of a core" not in quiet
    monkeypatch.setattr(grid_commands, "current_load", lambda: float(cores) + 1.0)
    grid_commands._print_estimate(Store(), 1)
    busy = capsys.readouterr().err
    share = cores / (cores + 2.0)
    assert f"({cores + 1.0:.1f} processes running on {cores} cores) each worker has ≈ {share:.2f} of a core" in busy
    hours = lambda text: float(re.search(r"≈ ([0-9.]+) h", text).group(1))  # noqa: E731
    assert hours(busy) == pytest.approx(hours(quiet) / share, rel=0.05)
    estimate.rates.cache_clear()


def _rates_doc(**extra):
    return {"cpu": "test CPU", "code_version": "0.1.0+0123456789ab", "precision": "fp32",
            "tasks": {"reacher-mujoco": {"ppo": {"train_steps_per_s": 4000.0, "test_s_per_episode": 0.0}}},
            **extra}  # fmt: skip


def test_this_cpus_rates_outlive_a_commit_and_each_estimate_names_the_code_they_were_measured_with(
    tmp_path, monkeypatch
):
    from tdterm.grids import calibrate, estimate

    monkeypatch.setenv("TDTERM_CACHE_DIR", str(tmp_path))
    calibrate.cache_path().write_text(json.dumps(_rates_doc(load=0.1, cores=2, busy=False)))
    estimate.rates.cache_clear()
    try:
        assert estimate.rates()["source"] == "calibrated"
        line = estimate.source()
        assert "measured on this CPU (test CPU)" in line and "at code 0.1.0+0123456789ab" in line
        assert "busy" not in line
    finally:
        estimate.rates.cache_clear()


def test_a_calibration_taken_on_a_busy_machine_is_said_and_measured_again_once_it_is_idle(tmp_path, monkeypatch):
    import os

    from tdterm.grids import calibrate, estimate
    from tdterm_cli import machine_commands

    cores = os.cpu_count() or 1
    assert calibrate.busy(float(cores)) and not calibrate.busy(0.1) and not calibrate.busy(None)
    monkeypatch.setenv("TDTERM_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(machine_commands.AUTO_ENV, "1")
    calibrate.cache_path().write_text(json.dumps(_rates_doc(load=float(cores), cores=cores, busy=True)))
    measured = []
    monkeypatch.setattr(machine_commands, "_measure", lambda workers: measured.append(workers))
    estimate.rates.cache_clear()
    try:
        assert "while the machine was busy" in estimate.source() and "may be low" in estimate.source()
        monkeypatch.setattr(machine_commands, "current_load", lambda: float(cores) + 1.0)
        machine_commands.ensure_rates(reason="a test")
        assert measured == []  # still busy: not measured beside other work
        monkeypatch.setattr(machine_commands, "current_load", lambda: 0.0)
        machine_commands.ensure_rates(reason="a test")
        assert len(measured) == 1  # idle now: measured again
        calibrate.cache_path().write_text(json.dumps(_rates_doc(load=0.0, cores=cores, busy=False)))
        machine_commands.ensure_rates(reason="a test")
        assert len(measured) == 1  # a quiet calibration is kept
        # One in CPU time taken busy is kept too, and said.
        doc = _rates_doc(load=float(cores), cores=cores, busy=True, clock="cpu")
        calibrate.cache_path().write_text(json.dumps(doc))
        estimate.rates.cache_clear()
        machine_commands.ensure_rates(reason="a test")
        assert len(measured) == 1
        assert "in CPU time, while the machine was busy" in estimate.source() and "may be low" not in estimate.source()
    finally:
        estimate.rates.cache_clear()


def test_calibrate_shows_and_clears_this_cpus_rates(tmp_path, monkeypatch):
    from tdterm.grids import calibrate

    monkeypatch.setenv("TDTERM_CACHE_DIR", str(tmp_path))
    shown = tdterm("calibrate", "--show", check=True).stdout
    assert "no rates cached for this CPU" in shown
    calibrate.cache_path().write_text(json.dumps(_rates_doc(load=1.5, cores=2, busy=True, measured_at="then")))
    shown = tdterm("calibrate", "--show", check=True).stdout
    assert "code 0.1.0+0123456789ab" in shown and "load as it began: 1.5 on 2 cores (busy" in shown
    assert "reacher-mujoco" in shown and "4000 steps/s" in shown
    assert "cleared this CPU's rates" in tdterm("calibrate", "--clear", check=True).stderr
    assert not calibrate.cache_path().exists()


def test_an_estimate_names_the_tasks_it_costs_at_the_generic_rate(monkeypatch):
    """A task no measured rate covers (one newer than this CPU's calibration) is costed at the
    algorithm's generic rate, and the estimate says so, naming it; an observed time covers it."""
    from tdterm.core.algorithms import ALGORITHMS
    from tdterm.core.runs import RunConfig
    from tdterm.grids import estimate

    doc = {"source": "calibrated", "tasks": {"pendulum-mujoco": {"ppo": {"train_steps_per_s": 1000.0,
                                                                       "test_s_per_episode": 0.5}}}}  # fmt: skip
    monkeypatch.setattr(estimate, "rates", lambda: doc)
    known = RunConfig("ppo", "zero", "pendulum-mujoco", "positive", 0, 10, max_steps=5000, test_episodes=2)
    new = RunConfig("sac", "zero", "swing-chain-v1", "original", 0, 1000, max_steps=5000, test_episodes=2)
    assert estimate.unmeasured([known, new], 8) == ["swing-chain-v1 (sac)"]
    assert estimate.run_seconds(known) == 5000 / 1000.0 + 2 * 0.5
    assert estimate.run_seconds(new, 8) == 5000 / ALGORITHMS["sac"].rate
    observed = {estimate.observed_key(new, 8): 0.01}
    assert estimate.unmeasured([known, new], 8, observed) == []


def test_a_calibration_says_the_processes_running_as_it_began_not_the_lagging_average(monkeypatch):
    """The busy flag a calibration records comes from current_load (the runnable processes now),
    not the 1-minute average, which still counts a grid that stopped just before."""
    import os
    from pathlib import Path

    from tdterm.grids import calibrate

    class Done:  # a child that finds the task's simulator missing: nothing measured, no time spent
        returncode = 0

        def poll(self):
            return 0

        def communicate(self):
            return "", ""

    real = calibrate.subprocess.Popen

    def popen(argv, **kwargs):
        if "tdterm.grids.calibrate" not in argv:  # (the code version's git, say)
            return real(argv, **kwargs)
        Path(argv[-2]).write_text(json.dumps({"missing": "not installed"}))
        return Done()

    cores = os.cpu_count() or 1
    monkeypatch.setattr(calibrate.subprocess, "Popen", popen)
    monkeypatch.setattr(os, "getloadavg", lambda: (float(cores) + 2.0, 0.0, 0.0))  # a grid that just ended
    monkeypatch.setattr(calibrate, "current_load", lambda: 0.0)
    doc = calibrate.calibrate(["reacher-mujoco"], workers=1, cache=False, precision="fp32")
    assert (doc["load"], doc["busy"]) == (0.0, False)
    monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    monkeypatch.setattr(calibrate, "current_load", lambda: float(cores) + 1.0)  # two others running now
    doc = calibrate.calibrate(["reacher-mujoco"], workers=1, cache=False, precision="fp32")
    assert (doc["load"], doc["busy"]) == (float(cores) + 1.0, True)
