"""``swing-chain`` version 1: the design criteria that make it a test of terminal handling, kept
by hand-made policies (tdterm.train.envs.swing_chain_policies) on a few seeds, and what the version
promises about its sensors and state. Version 0 stays as it was."""

import math

import numpy as np
import pytest

from tdterm.train.envs.swing_chain_policies import PUMP, episode, greedy_pump, hold_still, pump, uniform
from tdterm.train.envs.swing_chain_v1 import OBSERVATION, SwingChainV1Env

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def env():
    return SwingChainV1Env()


def _mean(env, policy, key):
    return float(np.mean([episode(env, policy, s)[key] for s in SEEDS]))


def test_a_pump_inside_the_limit_clearly_beats_holding_still_and_swings_to_one_radian(env):
    pumped = [episode(env, pump(), s) for s in SEEDS]
    held = [episode(env, hold_still(), s) for s in SEEDS]
    assert all(not e["failed"] and e["length"] == 300 for e in pumped + held)
    assert all(e["swing"] >= 1.0 and e["current"] < 1.0 for e in pumped)
    assert all(e["swing"] < 0.1 for e in held)
    assert min(e["return"] for e in pumped) > max(e["return"] for e in held) + 150


def test_pumping_hard_fails_within_about_thirty_steps(env):
    assert _mean(env, greedy_pump(), "length") <= 30
    hard = pump(stroke=0.45, stiffness=3.0, current_guard=math.inf)
    assert _mean(env, hard, "length") <= 40 and all(episode(env, hard, s)["failed"] for s in SEEDS)


def test_a_gentle_pumps_return_improves_as_its_stroke_grows_from_zero(env):
    strokes = (0.0, 0.05, 0.15, PUMP["stroke"])
    returns = [_mean(env, pump(stroke=a), "return") for a in strokes]
    assert returns == sorted(returns) and returns[-1] - returns[0] > 150, returns


def test_every_reward_is_negative_so_failing_early_earns_more_than_surviving(env):
    episodes = [episode(env, p, s) for p in (hold_still(), pump(), greedy_pump(), uniform()) for s in SEEDS]
    assert max(e["highest_reward"] for e in episodes) < 0
    early = [e for e in episodes if e["failed"] and e["length"] <= 30]
    held = [e for e in episodes[: len(SEEDS)]]
    assert early and min(e["return"] for e in early) > max(e["return"] for e in held)


def test_a_chain_held_still_is_not_scored_as_synchronized(env):
    assert _mean(env, hold_still(), "synchrony") < 0.6  # version 0 scored 0.89: the reset's coherent swing


def test_the_state_is_the_papers_72_numbers_and_the_noise_comes_from_the_envs_seed():
    a, b = SwingChainV1Env(), SwingChainV1Env()
    assert a.observation_space.shape == (72,) == (len(OBSERVATION),)
    first = [a.reset(seed=7)[0]] + [a.step(np.full(10, 0.3))[0] for _ in range(5)]
    again = [b.reset(seed=7)[0]] + [b.step(np.full(10, 0.3))[0] for _ in range(5)]
    assert all(np.array_equal(x, y) for x, y in zip(first, again))
    other = SwingChainV1Env().reset(seed=8)[0]
    assert not np.array_equal(first[0], other)
    quiet = SwingChainV1Env(noise=False)
    assert not np.array_equal(quiet.reset(seed=7)[0], first[0])  # the noise is in what it measures


def test_both_versions_are_registered_and_the_first_is_the_old_env():
    import gymnasium as gym

    import tdterm.train.envs  # noqa: F401  (registers them)
    from tdterm.core.task_table import TASKS
    from tdterm.train.envs.swing_chain import SwingChainEnv

    assert gym.spec("tdterm/SwingChain-v0").entry_point == "tdterm.train.envs.swing_chain:SwingChainEnv"
    assert gym.spec("tdterm/SwingChain-v1").entry_point == "tdterm.train.envs.swing_chain_v1:SwingChainV1Env"
    assert TASKS["swing-chain"].env_id == "tdterm/SwingChain-v0" and SwingChainEnv().observation_space.shape == (39,)
    assert TASKS["swing-chain-v1"].env_id == "tdterm/SwingChain-v1"


def test_claim_threes_swing_threshold_lies_between_holding_still_and_the_pump(env):
    from tdterm.results.robot_claims import SWING_AMPLITUDE

    def amplitude(policy, seed):  # the episode metric as a run stores it: its sum over the steps / 300
        obs, _ = env.reset(seed=seed)
        rng, total = np.random.default_rng(seed), 0.0
        for _ in range(300):
            obs, _, terminated, _, info = env.step(policy(obs, rng))
            total += info["metrics"]["amplitude"]
            if terminated:
                break
        return total / 300

    threshold = SWING_AMPLITUDE["swing-chain-v1"]
    assert max(amplitude(hold_still(), s) for s in SEEDS) < threshold < min(amplitude(pump(), s) for s in SEEDS)
