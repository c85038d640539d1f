"""Generations of learner defaults: a stored run keeps the defaults it was made under, so that a
changed default (PPO's normalize_obs and normalize_reward in generation 2) makes new runs without touching how a stored
run trains, hashes, stacks or verifies."""

import json

import pytest

from tdterm.core.hyperparameters import BOOL, DEFAULTS, hp
from tdterm.core.resolve import budget_warnings
from tdterm.core.runs import RunConfig, check_group, run_key
from tdterm.train.policy import Policy
from tdterm.train.training import train


def _stored(algorithm="ppo", **overrides):
    """A run as a database made before generation 2 holds it: no "defaults" key."""
    return {"algorithm": algorithm, "handler": "zero", "task": "pendulum-mujoco", "sign": "negative", "seed": 1,
            "episodes": 4, "max_steps": None, "test_episodes": 2, "truncation": "terminal", "lam": 0.5,
            "overrides": overrides}  # fmt: skip


def test_a_stored_run_without_a_generation_trains_with_the_first_generations_defaults():
    old = RunConfig.from_dict(_stored())
    assert old.defaults == 1 and old.learner_overrides() == {"normalize_obs": False, "normalize_reward": False}
    assert not {"normalize_obs", "normalize_reward"} & set(old.hyperparameters())  # stored, as they were
    assert old.to_dict() == _stored()  # written back unchanged: its config and hash are the stored ones
    off = {"normalize_obs": False, "normalize_reward": False}
    explicit = RunConfig.from_dict({**_stored(**off), "defaults": DEFAULTS})
    assert explicit.defaults == 1 and run_key(explicit) == run_key(old)  # set by hand: trains alike
    half = RunConfig.from_dict({**_stored(normalize_obs=False), "defaults": DEFAULTS})
    assert half.defaults == DEFAULTS and half.hyperparameters()["normalize_reward"] is True


def test_a_new_run_has_todays_defaults_and_says_so():
    new = RunConfig("ppo", "zero", "pendulum-mujoco", "negative", 1, episodes=4, test_episodes=2)
    assert DEFAULTS >= 2 and new.defaults == DEFAULTS and new.to_dict()["defaults"] == DEFAULTS
    assert new.hyperparameters()["normalize_obs"] is True and new.hyperparameters()["normalize_reward"] is True
    assert RunConfig.from_dict(json.loads(json.dumps(new.to_dict()))) == new  # through a worker's spec
    # The same training as a generation-1 run that set the fields: the same key, and the same config.
    on = {"normalize_obs": True, "normalize_reward": True}
    assert run_key(new) == run_key(RunConfig.from_dict(_stored(**on)))
    assert RunConfig.from_dict({**_stored(**on), "defaults": DEFAULTS}).to_dict() == _stored(**on)
    assert run_key(new) != run_key(RunConfig.from_dict(_stored(normalize_obs=True)))
    assert run_key(new) != run_key(RunConfig.from_dict(_stored()))


def test_a_run_no_changed_default_touches_is_the_run_it_always_was():
    sac = RunConfig("sac", "zero", "pendulum-mujoco", "negative", 1, episodes=4, test_episodes=2)
    assert sac.defaults == 1 and sac.to_dict() == _stored("sac")


def test_each_generation_trains_with_its_own_defaults(small):
    tiny = {**small["ppo"], "n_steps": 32}
    old = RunConfig.from_dict({**_stored(**tiny), "episodes": 1})
    new = RunConfig.from_dict({**_stored(**tiny), "episodes": 1, "defaults": 2})
    for config, normalized in ((old, False), (new, True)):
        result = train(config, diagnostics=False)
        assert (Policy.load(result.policy).obs_norm is not None) is normalized
        assert result.hyperparameters == config.hyperparameters()
    big = {**_stored(), "episodes": 1}
    assert budget_warnings([RunConfig.from_dict(big)]) == budget_warnings([RunConfig.from_dict({**big, "defaults": 2})])
    assert budget_warnings([RunConfig.from_dict(big)])  # 1000 steps, before PPO's first update
    with pytest.raises(ValueError, match="defaults"):
        check_group([old, new])  # trained differently, so never stacked


@pytest.mark.parametrize("bad", [0, DEFAULTS + 1, "2", True, None])
def test_a_generation_out_of_range_is_refused(bad):
    with pytest.raises(ValueError, match="defaults must be a generation"):
        RunConfig.from_dict({**_stored(), "defaults": bad})


def test_a_changed_default_must_say_what_runs_had_before():
    with pytest.raises(ValueError, match="neutral"):
        hp(True, "doc", BOOL, since=2)


def test_tdterm_config_says_which_defaults_changed_and_what_they_were():
    from tdterm_cli.config_command import config_text

    for field in ("normalize_obs", "normalize_reward"):
        line = next(row for row in config_text("ppo", "markdown").splitlines() if row.startswith(f"| `{field}`"))
        assert "| `true` (since generation 2; before: false) |" in line
    assert "since generation" not in config_text("sac", "markdown")
    assert config_text("ppo").endswith(
        f"Defaults of generation {DEFAULTS}; a stored run keeps the generation it was made under."
    )
