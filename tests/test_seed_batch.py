"""SAC runs trained together in one process (stacked networks): seeds of one cell, members of several."""

import json
import re
import sqlite3

import numpy as np
import pytest
import torch

from helpers import kill, results, spawn_tdterm, tdterm, wait_for, worker_pids
from tdterm.core.runs import RunConfig
from tdterm.train.training import train, train_group

SAC = {"hidden": 16, "batch_size": 16, "learning_starts": 30}


def close(a, b):
    """Bit for bit: a member's numbers never depend on its companions."""
    return list(a) == list(b)


def _configs(seeds, episodes=12, **overrides):
    return [
        RunConfig(
            "sac",
            "underest",
            "pendulum-mujoco",
            "negative",
            s,
            episodes,
            test_episodes=3,
            overrides={**SAC, **overrides},
        )
        for s in seeds
    ]


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_seed_trained_with_others_gets_the_numbers_it_gets_alone(precision):
    configs = _configs([0, 1, 2], precision=precision)
    together = train_group(configs)
    for config, run in zip(configs, together):
        alone = train(config)
        assert run.env_steps > SAC["learning_starts"]  # the updates ran
        assert close(run.learning_curve, alone.learning_curve)
        assert close(run.test_returns, alone.test_returns)
        assert run.seed_group == [0, 1, 2] and alone.seed_group is None
    # Different seeds did learn different things (the members are not copies of each other).
    assert len({tuple(r.learning_curve) for r in together}) == 3


def test_each_seed_is_handed_over_when_it_is_done():
    handed = []
    configs = _configs([3, 4], episodes=6)
    out = train_group(configs, on_result=lambda m, r: handed.append((m, r.env_steps)))
    assert sorted(m for m, _ in handed) == [0, 1]
    # Members end at their own env step counts; the one with fewer steps is handed over first.
    steps = [r.env_steps for r in out]
    assert [s for _, s in handed] == sorted(steps)


def test_seeds_resume_from_their_own_checkpoints_in_any_grouping(tmp_path):
    configs = _configs([0, 1, 2], episodes=14)
    paths = [tmp_path / f"seed{c.seed}.pt" for c in configs]

    class Crash(Exception):
        pass

    def crash_late(member, episode, steps, ret):
        if member == 2 and episode == 11:
            raise Crash

    with pytest.raises(Crash):
        train_group(configs, checkpoint_paths=paths, checkpoint_every=4, progress=crash_late)
    saved = {p.name: torch.load(p, weights_only=True) for p in paths}
    assert {len(s["curve"]) for s in saved.values()} <= {4, 8, 12}
    copies = [tmp_path / f"copy-{p.name}" for p in paths]
    for p, c in zip(paths, copies):
        c.write_bytes(p.read_bytes())
    # Seed 1 resumes alone, seeds 0 and 2 together: each ends where an unbroken run ends.
    resumed = {1: train_group([configs[1]], checkpoint_paths=[paths[1]])[0]}
    for c, r in zip(
        [configs[0], configs[2]], train_group([configs[0], configs[2]], checkpoint_paths=[paths[0], paths[2]])
    ):
        resumed[c.seed] = r
    for config in configs:
        alone = train(config)
        again = resumed[config.seed]
        assert again.resumed_from_episode in (4, 8, 12)
        assert close(again.learning_curve, alone.learning_curve)
        assert close(again.test_returns, alone.test_returns)
    # Resumed in the grouping it ran in, each seed gets exactly the unbroken group's numbers.
    unbroken = train_group(configs)
    for again, whole in zip(train_group(configs, checkpoint_paths=copies), unbroken):
        assert again.resumed_from_episode is not None
        assert again.learning_curve == whole.learning_curve
        assert again.test_returns == whole.test_returns


def test_a_stop_checkpoints_each_member_at_its_episode_end_and_it_continues_unbroken(tmp_path):
    """``stop`` (what SIGTERM sets in a worker): every member saves at its next episode end,
    whatever the schedule, then Stopped; each continues to the unbroken numbers."""
    from tdterm.train.training import Stopped

    configs = _configs([0, 1, 2], episodes=14)
    paths = [tmp_path / f"seed{c.seed}.pt" for c in configs]
    asked = []

    def ask_at_seven(member, episode, steps, ret):
        if member == 1 and episode == 7:
            asked.append(True)

    with pytest.raises(Stopped) as stopped:
        # No scheduled checkpoint: every one on disk was taken on the stop.
        train_group(configs, checkpoint_paths=paths, progress=ask_at_seven, stop=lambda: bool(asked))
    assert sorted(stopped.value.members) == [0, 1, 2]
    saved = [torch.load(p, weights_only=True) for p in paths]
    assert len(saved[1]["curve"]) == 7 and all(7 <= len(s["curve"]) <= 8 for s in saved)
    resumed = train_group(configs, checkpoint_paths=paths)
    for again, whole in zip(resumed, train_group(configs)):
        assert again.resumed_from_episode in (7, 8)
        assert again.learning_curve == whole.learning_curve and again.test_returns == whole.test_returns
        assert again.diagnostics == whole.diagnostics


def test_a_stopped_ppo_run_continues_unbroken(tmp_path):
    from tdterm.train.training import Stopped

    config = RunConfig("ppo", "underest", "pendulum-mujoco", "negative", 3, 30, test_episodes=3,
                       overrides={"hidden": 16, "n_steps": 64, "minibatch_size": 32, "epochs": 2})  # fmt: skip
    path = tmp_path / "ppo.pt"
    asked = []
    with pytest.raises(Stopped):
        train(config, checkpoint_path=path, progress=lambda e, s, r: asked.append(e) if e == 11 else None,
              checkpoint_every=5, checkpoint_seconds=0, stop=lambda: bool(asked))  # fmt: skip
    assert len(torch.load(path, weights_only=True)["curve"]) == 11  # not the scheduled one at 10
    again, whole = train(config, checkpoint_path=path), train(config)
    assert again.resumed_from_episode == 11
    assert again.learning_curve == whole.learning_curve and again.test_returns == whole.test_returns


def test_only_runs_of_one_task_and_learner_setting_train_together():
    a = _configs([0])[0]
    for other, differ in (
        (RunConfig("sac", "underest", "reacher-mujoco", "negative", 1, 12, test_episodes=3, overrides=SAC), "task"),
        (
            RunConfig(
                "sac", "underest", "pendulum-mujoco", "negative", 1, 12, test_episodes=3, overrides={**SAC, "hidden": 8}
            ),
            "overrides",
        ),  # fmt: skip
    ):
        with pytest.raises(ValueError, match=f"must share .*; these differ in {differ}"):
            train_group([a, other])
    with pytest.raises(ValueError, match="lists a run twice"):
        train_group([a, a])


def test_a_stored_seed_group_reads_back_as_the_seeds_or_the_members_it_names():
    from tdterm.core.runs import StackMember, member_key, read_seed_group

    a, b = _configs([0, 1])
    other = RunConfig("sac", "zero", "pendulum-mujoco", "positive", 2, 12, test_episodes=3, overrides=SAC)
    stack = read_seed_group([member_key(a), member_key(other)])
    assert stack.seeds == () and len(stack) == 2
    assert stack.members[1] == StackMember("zero", "positive", 2, member_key(other)[3])
    cell = read_seed_group([a.seed, b.seed])
    assert cell.seeds == (0, 1) and cell.members == () and len(cell) == 2
    assert len(read_seed_group(None)) == 0 and len(read_seed_group([])) == 0
    bad_members = ([["zero", "positive", "2", "hash"]], r"of \[handler"), ([[1, 2, 3]], r"of \[handler")
    for bad, said in (({"a": 1}, "is not a list"), ([0, True], "of seeds"), ([0, [0]], "of seeds"), *bad_members):
        with pytest.raises(ValueError, match=said):
            read_seed_group(bad)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_member_of_a_stack_across_cells_gets_the_numbers_it_gets_alone(precision):
    """Handlers (with and without V(s)), signs, lambdas, seeds and budgets mixed in one stack."""
    o = {**SAC, "precision": precision}
    configs = [
        RunConfig("sac", "underest", "pendulum-mujoco", "negative", 0, 16, None, 3, overrides=o),
        RunConfig("sac", "zero", "pendulum-mujoco", "positive", 1, 12, None, 3, overrides=o),
        RunConfig("sac", "underest", "pendulum-mujoco", "positive", 0, 14, None, 3, lam=0.25, overrides=o),
        RunConfig("sac", "ignore", "pendulum-mujoco", "negative", 0, 16, None, 3, overrides=o),
    ]
    together = train_group(configs)
    for config, run in zip(configs, together):
        alone = train(config)
        assert run.learning_curve == alone.learning_curve and run.test_returns == alone.test_returns
        assert run.diagnostics == alone.diagnostics
        assert [config.handler, config.sign, config.seed] in [m[:3] for m in run.seed_group]
    # Stored in the order trained: the members that need V(s) (underest) first.
    assert [m[0] for m in together[0].seed_group] == ["underest", "underest", "zero", "ignore"]


def test_stacked_members_stay_bit_identical_over_many_updates():
    """Hundreds of updates on synthetic transitions: every member of a stack of five, mixed
    handlers, against itself alone (an Adam step over the whole stacked buffer once moved a
    member's last bias by an ulp after about a hundred updates)."""
    from tdterm.train.learners import SACLearner, learner_config, make_members
    from tdterm.train.learners.base import Transitions

    o = {"hidden": 16, "batch_size": 16, "learning_starts": 20}
    handlers = ["underest", "zero", "underest", "ignore", "underest"]
    k = len(handlers)
    # The stacked learner itself, its members unsorted (make_members would put underest first).
    stack = SACLearner(11, 2, handler=handlers, lam=[0.5] * k, seed=list(range(k)), config=learner_config("sac", o),
                       capacity_hint=1000)  # fmt: skip
    alone = [make_members("sac", 11, 2, handler=h, lam=0.5, seeds=[m], overrides=o, budget_steps=1000)
             for m, h in enumerate(handlers)]  # fmt: skip
    rng = np.random.default_rng(0)
    for _ in range(420):
        obs, nxt = (rng.standard_normal((k, 11)).astype(np.float32) for _ in range(2))
        act = rng.uniform(-1, 1, (k, 2)).astype(np.float32)
        rew = (rng.standard_normal(k) - 5).astype(np.float32)
        term, trunc = rng.random(k) < 0.1, np.zeros(k, bool)
        stack.observe(Transitions(obs, act, rew, nxt, term, trunc), np.ones(k, bool))
        for m, learner in enumerate(alone):
            one = slice(m, m + 1)
            learner.observe(
                Transitions(obs[one], act[one], rew[one], nxt[one], term[one], trunc[one]), np.ones(1, bool)
            )
    assert stack.updates[0] == 401
    reordered = make_members("sac", 11, 2, handler=handlers, lam=[0.5] * k, seeds=list(range(k)), overrides=o,
                             budget_steps=1000)  # fmt: skip
    assert reordered.order == [0, 2, 4, 1, 3]  # what the training loop gets: the V(s) readers grouped inside
    for m, learner in enumerate(alone):
        for net in ("actor", "critic", "target"):
            mine = getattr(stack, net).member_blocks(m)
            assert all(torch.equal(a, b) for a, b in zip(mine, getattr(learner, net).master)), (m, net)


@pytest.mark.parametrize("per_member", [False, True])
def test_member_adam_is_torch_adam_per_member_and_a_masked_member_stays_put(per_member):
    from tdterm.train.learners.stacked import MemberAdam, StackedMLP

    gens = [torch.Generator().manual_seed(s) for s in (0, 1)]
    net = StackedMLP(2, 2, [3, 5, 1], generators=gens)
    opt = MemberAdam([net], 2, lr=1e-2, per_member=per_member)
    # The reference: member 0's slices as plain tensors under torch.optim.Adam.
    ref = [b[0:2].clone().requires_grad_() for b in net.master]
    ref_opt = torch.optim.Adam(ref, lr=1e-2, fused=True)
    rng = torch.Generator().manual_seed(7)
    frozen = [b[2:4].clone() for b in net.master]
    for step in range(5):
        grads = [torch.randn(g.shape, generator=rng) for g in net.grads]
        for g, new in zip(net.grads, grads):
            g.copy_(new)
        for p, new in zip(ref, grads):
            p.grad = new[0:2].clone()
        opt.step([True, step < 2])  # member 1 steps twice, then is masked out
        ref_opt.step()
        if step == 1:
            frozen = [b[2:4].clone() for b in net.master]
            moments = opt.member_state(1)
    for block, p in zip(net.master, ref):
        assert torch.equal(block[0:2], p.detach())
    assert all(torch.equal(b[2:4], f) for b, f in zip(net.master, frozen))
    after = opt.member_state(1)
    assert after["step"] == moments["step"] == 2 and opt.member_state(0)["step"] == 5
    assert all(torch.equal(x, y) for x, y in zip(after["exp_avg"], moments["exp_avg"]))


def test_members_start_from_their_own_seed():
    from tdterm.train.learners import make_learner

    pair = make_learner("sac", 4, 2, handler="zero", lam=0.5, seed=[5, 6], overrides=SAC, capacity_hint=50)
    lone = make_learner("sac", 4, 2, handler="zero", lam=0.5, seed=6, overrides=SAC, capacity_hint=50)
    for a, b in zip(pair.actor.master, lone.actor.master):
        assert torch.equal(a[1], b[0]) and not torch.equal(a[0], a[1])
    obs = np.ones(4, np.float32)
    assert np.array_equal(pair.act_member(1, obs), lone.act_member(0, obs))


def test_grid_with_seed_batch_matches_the_grid_without(smoke_db, tmp_path):
    db = tmp_path / "batched.db"
    tdterm("run", "--preset", "smoke", "--db", db, "--workers", "2", "--seed-batch", "2", check=True)
    reference, batched = results(smoke_db), results(db)
    assert batched.keys() == reference.keys()
    for key, run in batched.items():
        assert run["status"] == "done"
        assert close([run["test_median"]], [reference[key]["test_median"]]), key
        assert close(run["curve"], reference[key]["curve"]), key
    groups = dict(sqlite3.connect(db).execute("select id, seed_group from runs where algorithm = 'sac'").fetchall())
    assert set(groups.values()) == {"[0, 1]"}  # SAC's two seeds shared a process
    ppo = sqlite3.connect(db).execute("select count(*) from runs where algorithm = 'ppo' and seed_group is null")
    assert ppo.fetchone()[0] == 4  # PPO runs one seed per process


def test_a_grid_stacks_sac_by_default_with_the_same_numbers(smoke_db, tmp_path):
    db = tmp_path / "default.db"
    proc = tdterm("run", "--preset", "smoke", "--db", db, "--workers", "2", check=True)
    # Four SAC runs and two workers: stacks of two, so that both workers have a process.
    assert "stacking up to 2 SAC runs" in proc.stderr
    # Not a terminal: a line per finished run says how far the grid is.
    assert ": done · grid 1/8 finished" in proc.stderr and "grid 8/8 finished, 0 running, 0 failed" in proc.stderr
    # With what is left at this driver's pace: the runs left times its seconds a finished run.
    lines = proc.stderr.splitlines()
    first = next(line for line in lines if ": done · grid 1/8 finished" in line)
    clocks = re.search(r"(\d+):(\d\d):(\d\d) elapsed · ≈ (\d+):(\d\d):(\d\d) left at this pace", first)
    h, m, sec, lh, lm, ls = map(int, clocks.groups())
    elapsed, left = 3600 * h + 60 * m + sec, 3600 * lh + 60 * lm + ls
    assert 7 * elapsed <= left < 7 * (elapsed + 1)
    assert "left at this pace" not in next(line for line in lines if "grid 8/8 finished" in line)
    reference, stacked = results(smoke_db), results(db)
    assert stacked.keys() == reference.keys()
    for key, run in stacked.items():
        assert run["test_returns"] == reference[key]["test_returns"] and run["curve"] == reference[key]["curve"], key
    groups = [
        json.loads(g) for (g,) in sqlite3.connect(db).execute("select seed_group from runs where algorithm = 'sac'")
    ]
    assert all(len(g) == 2 for g in groups)


def test_the_default_stack_follows_the_grid_and_the_workers():
    from tdterm.grids.estimate import DEFAULT_STACK, choose_stack

    assert DEFAULT_STACK == 8
    assert choose_stack(["sac"] * 240, 2) == 8  # big grids: the fastest size per run
    assert choose_stack(["sac"] * 4, 2) == 2  # small ones: still a process per worker
    assert choose_stack(["sac"] * 3, 2) == 2
    assert choose_stack(["sac"] * 5, 1) == 5
    assert choose_stack(["ppo"] * 50, 2) == 1  # PPO never stacks


def test_seed_batch_and_stack_together_are_refused(tmp_path):
    proc = tdterm("run", "--preset", "smoke", "--db", tmp_path / "x.db", "--stack", "4", "--seed-batch", "2")
    assert proc.returncode == 2 and "not both" in proc.stderr
    assert not (tmp_path / "x.db").exists()


def test_grid_with_a_stack_across_cells_matches_the_grid_without_and_verifies(smoke_db, tmp_path):
    db = tmp_path / "stacked.db"
    tdterm("run", "--preset", "smoke", "--db", db, "--workers", "2", "--stack", "4", check=True)
    reference, stacked = results(smoke_db), results(db)
    assert stacked.keys() == reference.keys()
    for key, run in stacked.items():
        assert run["status"] == "done"
        assert run["test_returns"] == reference[key]["test_returns"] and run["curve"] == reference[key]["curve"], key
        assert run["diagnostics"] == reference[key]["diagnostics"], key
    con = sqlite3.connect(db)
    groups = [json.loads(g) for (g,) in con.execute("select seed_group from runs where algorithm = 'sac'")]
    # All four SAC runs (two handlers x two seeds) shared one process; underest (needs V(s)) first.
    assert all(len(g) == 4 for g in groups) and [m[0] for m in groups[0]] == ["underest"] * 2 + ["zero"] * 2
    run_id = con.execute("select min(id) from runs where algorithm = 'sac'").fetchone()[0]
    out = tdterm("verify", "--db", db, "--run", run_id, check=True).stdout
    assert "match" in out
    proc = tdterm("run", "--preset", "smoke", "--db", tmp_path / "x.db", "--stack", "0")
    assert proc.returncode == 2 and "--stack must be at least 1" in proc.stderr


def test_a_killed_group_resumes_each_seed_from_its_checkpoint(tmp_path):
    spec = tmp_path / "cell.toml"
    spec.write_text(
        'algorithms = ["sac"]\nhandlers = ["underest"]\ntasks = ["pendulum-mujoco"]\n'
        'signs = ["negative"]\nseeds = [0, 1]\nepisodes = 120\ntest_episodes = 3\n'
        "[sac]\nhidden = 16\nbatch_size = 16\nlearning_starts = 30\n"
    )
    db = tmp_path / "cell.db"
    checkpoints = tmp_path / "ck"
    driver = spawn_tdterm(
        "run",
        spec,
        "--db",
        db,
        "--workers",
        "1",
        "--seed-batch",
        "2",
        "--checkpoint-every",
        "20",
        "--checkpoint-seconds",
        "0",
        "--checkpoint-dir",
        checkpoints,
    )
    wait_for(lambda: len(list(checkpoints.glob("*.pt"))) == 2, what="both seeds' checkpoints")
    (pid,) = wait_for(lambda: worker_pids(tmp_path), what="the worker")
    kill(pid)
    out, err = driver.communicate(timeout=600)
    assert driver.returncode == 0, err
    runs = results(db)
    from tdterm.grids.grid import load_spec

    configs = load_spec(spec).runs()
    unbroken = train_group(configs)  # the same grouping, never interrupted
    for config, whole in zip(configs, unbroken):
        (run,) = [r for k, r in runs.items() if k[4] == config.seed]
        assert run["status"] == "done" and run["attempts"] == 2
        assert run["resumed_from"] is not None and run["resumed_from"] % 20 == 0
        assert run["curve"] == whole.learning_curve and run["diagnostics"] == whole.diagnostics
        assert run["test_returns"] == whole.test_returns
    assert not list(checkpoints.glob("*.pt"))


def test_bad_seed_batch_is_exit_2(smoke_db):
    before = smoke_db.read_bytes()
    proc = tdterm("resume", "--db", smoke_db, "--seed-batch", "0")
    assert proc.returncode == 2 and "--seed-batch must be at least 1" in proc.stderr
    assert smoke_db.read_bytes() == before


def test_an_older_schema_is_upgraded_by_resume_and_named_by_reads(tmp_path):
    db = tmp_path / "old.db"
    tdterm("db", "upgrade", "--db", db, check=True)
    con = sqlite3.connect(db)
    for column in ("seed_group", "claim_token", "diagnostics", "handler_source", "provenance"):
        con.execute(f"alter table runs drop column {column}")
    con.execute("drop table policies")
    con.execute("drop table keys")
    con.execute("update alembic_version set version_num = '0001'")
    con.commit()
    con.close()
    proc = tdterm("status", "--db", db)
    assert proc.returncode == 2 and "older than this tdterm" in proc.stderr and "tdterm db upgrade" in proc.stderr
    tdterm("resume", "--db", db, check=True)
    assert sqlite3.connect(db).execute("select version_num from alembic_version").fetchone() == ("0006",)
