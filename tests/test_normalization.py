"""PPO's observation normalization and reward scaling (issue 33): the new fields at their
neutral values keep every stored run's identity; on, the learner reads normalized observations and
scaled (never shifted) rewards, its value bounds and handlers read the scaled reward, and
saved policies carry the statistics (checkpoints: tests/test_training.py)."""

import dataclasses

import numpy as np
import pytest

from tdterm.core.hyperparameters import DEFAULTS, config_dict
from tdterm.core.runs import RunConfig, run_key
from tdterm.train.evaluation import evaluate
from tdterm.train.learners import PPOConfig, learner_config
from tdterm.train.learners.normalize import ObservationNormalizer, RewardScaler, RunningMeanStd, ScalarMeanStd
from tdterm.train.policy import Policy
from tdterm.train.training import train

NEW_FIELDS = ("normalize_obs", "obs_clip", "normalize_reward", "reward_clip")


def _config(small, defaults=DEFAULTS, **overrides):
    return RunConfig("ppo", "underest", "pendulum-mujoco", "negative", 3, episodes=10, test_episodes=3,
                     overrides={**small["ppo"], **overrides}, defaults=defaults)  # fmt: skip


def test_the_new_fields_at_their_neutral_values_leave_stored_hyperparameters_and_hashes_as_they_were(small):
    off = _config(small, defaults=1)  # a run stored before the fields existed
    assert not set(NEW_FIELDS) & set(off.hyperparameters())
    explicit = _config(small, normalize_obs=False, normalize_reward=False, obs_clip=10.0, reward_clip=10)
    assert explicit.hyperparameters() == off.hyperparameters() and run_key(explicit) == run_key(off)
    on = _config(small, normalize_obs=True)
    assert on.hyperparameters()["normalize_obs"] is True and run_key(on) != run_key(off)
    assert config_dict(PPOConfig(obs_clip=5.0))["obs_clip"] == 5.0


@pytest.mark.parametrize("field,value", [("obs_clip", 0.0), ("reward_clip", -1.0), ("normalize_obs", "yes please")])
def test_the_fields_are_range_checked(field, value):
    with pytest.raises(ValueError, match=field):
        learner_config("ppo", {field: value})


def test_running_statistics_are_the_samples_mean_and_variance():
    rng = np.random.default_rng(0)
    xs = rng.normal([3.0, -2.0], [0.5, 4.0], size=(5000, 2))
    stats = RunningMeanStd(2)
    for x in xs:
        stats.update(x)
    np.testing.assert_allclose(stats.mean, xs.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats.var, xs.var(0), rtol=1e-3)


def test_the_scalar_statistics_are_numpys_to_the_bit_and_keep_its_state():
    """The reward's statistics in Python floats: the same float64 operations as RunningMeanStd
    on a 0-d array, so the same bits, and a state either loads."""
    rng = np.random.default_rng(4)
    fast, numpy_stats = ScalarMeanStd(), RunningMeanStd()
    for x in (rng.standard_normal(3000) * rng.uniform(0.01, 500, 3000)).astype(np.float32):
        fast.update(x)
        numpy_stats.update(x)
        assert (fast.mean, fast.var) == (float(numpy_stats.mean), float(numpy_stats.var))
    state = fast.state_dict()
    assert {k: (v.dtype, v.shape) for k, v in state.items() if k != "count"} == {
        k: (v.dtype, v.shape) for k, v in numpy_stats.state_dict().items() if k != "count"
    }
    other = ScalarMeanStd()
    other.load_state_dict(numpy_stats.state_dict())
    assert (other.mean, other.var, other.count) == (fast.mean, fast.var, fast.count)


def test_the_observation_scale_kept_between_calls_follows_every_change_of_the_statistics():
    norm = ObservationNormalizer(3, clip=10.0)
    obs = np.array([1.0, -2.0, 30.0], np.float32)
    before = norm(obs)
    norm.stats.update(obs * 4)
    after = norm(obs)
    assert not np.array_equal(before, after)
    expected = np.clip((obs.astype(np.float64) - norm.stats.mean) / np.sqrt(norm.stats.var + 1e-8), -10, 10)
    assert after.tobytes() == expected.astype(np.float32).tobytes()
    fresh = RunningMeanStd(3)
    norm.stats.load_state_dict(fresh.state_dict())  # back to the start: the kept scale with it
    assert norm(obs).tobytes() == before.tobytes()


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_reward_scaling_divides_by_a_positive_scale_and_keeps_the_sign(sign):
    scaler = RewardScaler(gamma=0.99, clip=10.0)
    rng = np.random.default_rng(1)
    for step in range(3000):
        raw = sign * float(rng.uniform(0.1, 5.0))
        scaled = scaler(raw, done=step % 200 == 199)
        assert np.sign(scaled) == sign
        unclipped = raw / np.sqrt(float(scaler.stats.var) + 1e-8)
        assert scaled == pytest.approx(max(min(unclipped, 10.0), -10.0), rel=1e-12)
    assert scaler(0.0, done=False) == 0.0  # scaled, never shifted


@pytest.mark.parametrize("sign", ["positive", "negative"])
def test_the_value_bounds_and_the_handler_read_the_scaled_reward(sign, small, monkeypatch):
    import tdterm.train.learners.ppo as ppo

    seen = {}
    real = ppo.td_target

    def spy(reward, value, next_value, terminated, **kw):
        seen.update(reward=reward.clone(), bounds=kw["bounds"], handler=kw["handler"])
        return real(reward, value, next_value, terminated, **kw)

    monkeypatch.setattr(ppo, "td_target", spy)
    config = learner_config("ppo", {**small["ppo"], "normalize_reward": True, "normalize_obs": True})
    learner = ppo.PPOLearner(3, 1, handler="underest", lam=0.5, seed=0, config=config)
    rng = np.random.default_rng(2)
    scale = 1.0 if sign == "positive" else -1.0
    raw = []
    for step in range(config.n_steps):
        obs = rng.normal(size=3).astype(np.float32)
        learner.act(obs)
        raw.append(scale * float(rng.uniform(1.0, 20.0)))
        learner.observe(obs, None, raw[-1], rng.normal(size=3), terminated=step % 16 == 15, truncated=False)
    scaled = seen["reward"].numpy()
    assert seen["handler"] == "underest" and len(scaled) == config.n_steps
    assert np.all(np.sign(scaled) == scale) and not np.allclose(scaled, raw, rtol=1e-3)
    # The bounds are the value range of the rewards the learner saw: the scaled ones.
    lo, hi = seen["bounds"]
    expected = (min(0.0, scaled.min()) / (1 - config.gamma), max(0.0, scaled.max()) / (1 - config.gamma))
    assert (lo, hi) == pytest.approx(expected, rel=1e-6)
    assert (hi == 0.0) if sign == "negative" else (lo == 0.0)


def test_the_saved_policy_normalizes_as_the_learner_did_and_reproduces_the_test(small):
    config = _config(small, normalize_obs=True, normalize_reward=True)
    whole = train(config)
    off = _config(small, normalize_obs=False, normalize_reward=False)
    assert whole.learning_curve != train(off).learning_curve  # normalization changes what is learned
    policy = Policy.load(whole.policy)
    assert policy.obs_norm is not None and policy.obs_norm["mean"].shape == (11,)
    assert evaluate(policy, config) == whole.test_returns
    without = dataclasses.replace(policy, obs_norm=None)
    assert evaluate(without, config) != whole.test_returns  # the statistics matter


def test_where_report_and_export_see_a_field_left_out_at_its_neutral_value(tmp_path):
    """A run at a field's neutral value stores no such field (its hash stays that of the runs
    before it); --where, report's hints and export still read it as the value it trained with."""
    import csv
    import io
    import json
    import sqlite3

    from helpers import tdterm

    spec = tmp_path / "two.toml"
    spec.write_text('algorithms = ["ppo"]\nhandlers = ["zero"]\ntasks = ["pendulum-mujoco"]\nsigns = ["negative"]\n'
                    'seeds = [0]\nepisodes = 3\ntest_episodes = 2\n[ppo]\nhidden = 16\nn_steps = 32\n'
                    'minibatch_size = 16\nepochs = 1\nnormalize_obs = [false, true]\n')  # fmt: skip
    db = tmp_path / "two.db"
    tdterm("run", spec, "--db", db, "--workers", "2", check=True)
    stored = [json.loads(h) for (h,) in sqlite3.connect(db).execute("select hyperparameters from runs order by id")]
    assert "normalize_obs" not in stored[0] and stored[1]["normalize_obs"] is True
    for wanted in ("false", "true"):
        out = tdterm("export", "--db", db, "--format", "csv", "--where", f"normalize_obs={wanted}", check=True).stdout
        rows = list(csv.DictReader(io.StringIO(out)))
        assert [r["normalize_obs"] for r in rows] == [wanted.capitalize()]
    mixed = tdterm("report", "--db", db, "--table", "1")
    assert (
        mixed.returncode == 2 and "ppo.normalize_obs=false" in mixed.stderr and "ppo.normalize_obs=true" in mixed.stderr
    )
