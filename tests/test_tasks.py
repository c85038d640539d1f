import sys

import numpy as np
import pytest

from tdterm.core.task_table import TASKS, MissingExtraError, reward_offset
from tdterm.train.tasks import make_env

TASK_SIGNS = [(name, sign) for name, spec in TASKS.items() for sign in spec.signs if spec.source["kind"] == "built-in"]


def test_registry_holds_the_papers_eight_tasks_and_the_robot_experiment():
    built_in = {n for n, s in TASKS.items() if s.source["kind"] == "built-in"}
    assert built_in == {
        "swing-chain",
        "swing-chain-v1",
        "pendulum-mujoco",
        "pendulum-bullet",
        "reacher-mujoco",
        "reacher-bullet",
        "cartpole-sparse",
        "finger-spin",
        "cheetah-run",
        "walker-walk",
    }
    assert [n for n, s in TASKS.items() if s.table == 1] == [
        "pendulum-mujoco",
        "pendulum-bullet",
        "reacher-mujoco",
        "reacher-bullet",
    ]
    assert {s.max_steps for n, s in TASKS.items() if s.table == 2} == {1000}
    assert TASKS["reacher-mujoco"].max_steps == 50 and TASKS["reacher-bullet"].max_steps == 150


def test_offsets_from_the_papers_appendix():
    assert reward_offset("pendulum-mujoco", "positive") == 0
    assert reward_offset("pendulum-bullet", "negative") == -10
    assert reward_offset("reacher-mujoco", "positive") == 10
    assert reward_offset("reacher-mujoco", "negative") == 0
    assert reward_offset("reacher-bullet", "positive") == 10
    assert reward_offset("reacher-bullet", "negative") == -10
    assert reward_offset("walker-walk", "original") == 0


@pytest.mark.parametrize("task,sign", [(n, s) for n, s in TASK_SIGNS if s != "original"])
def test_random_policy_rewards_have_the_signs_sign(task, sign):
    env = make_env(task, sign)
    env.action_space.seed(0)
    env.reset(seed=0)
    offset = reward_offset(task, sign)
    rewards = []
    for _ in range(400):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == pytest.approx(info["original_reward"] + offset)
        rewards.append(reward)
        if terminated or truncated:
            env.reset()
    rewards = np.array(rewards)
    assert (rewards > 0).all() if sign == "positive" else (rewards < 0).all()


def test_observations_are_flat_float32_and_actions_unit_box():
    for task in ("walker-walk", "reacher-bullet"):
        env = make_env(task, "original")
        obs, _ = env.reset(seed=0)
        assert obs.dtype == np.float32 and obs.ndim == 1
        assert obs.shape == env.observation_space.shape
        assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()


@pytest.mark.parametrize("truncation,terminated,truncated", [("terminal", True, False), ("bootstrap", False, True)])
def test_time_limit_policy(truncation, terminated, truncated):
    env = make_env("reacher-mujoco", "original", truncation=truncation)
    env.reset(seed=0)
    for step in range(1, 51):
        _, _, te, tr, info = env.step(env.action_space.sample())
        if te or tr:
            break
    assert step == 50
    assert (te, tr) == (terminated, truncated)
    assert info.get("time_limit", False) == (truncation == "terminal")


def test_dm_control_ends_only_at_the_time_limit():
    env = make_env("cartpole-sparse", "original", truncation="bootstrap")
    env.reset(seed=0)
    for step in range(1, 1001):
        _, _, te, tr, _ = env.step(env.action_space.sample())
        assert not te
        if tr:
            break
    assert step == 1000 and tr


@pytest.mark.parametrize(
    "task,sign,message",
    [
        ("nope", "original", "unknown task 'nope'"),
        ("cheetah-run", "positive", "offers the signs original, not 'positive'"),
        ("pendulum-mujoco", "sideways", "unknown sign 'sideways'"),
    ],
)
def test_bad_names_fail_clearly(task, sign, message):
    with pytest.raises(ValueError, match=message):
        make_env(task, sign)


def test_bad_truncation_fails_clearly():
    with pytest.raises(ValueError, match="unknown truncation 'never'"):
        make_env("pendulum-mujoco", "original", truncation="never")


def test_missing_extra_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pybullet_envs_gymnasium", None)  # import now fails
    with pytest.raises(MissingExtraError, match=r"pip install 'tdterm\[bullet\]'"):
        make_env("reacher-bullet", "positive")
