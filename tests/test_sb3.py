"""tdterm's handlers inside Stable-Baselines3 (issue 15): HandlerSAC and HandlerPPO give SB3
the handler's targets at terminal transitions, keep SB3's API (learn, callbacks, save/load)."""

import numpy as np
import pytest

sb3 = pytest.importorskip("stable_baselines3", reason="the 'sb3' extra is not installed")

import torch as th  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

from tdterm.core.handlers import td_target  # noqa: E402
from tdterm.train.integrations.sb3 import HandlerPPO, HandlerSAC  # noqa: E402
from tdterm.train.tasks import make_env  # noqa: E402


def small() -> dict:
    """Small networks, seeded; a fresh dict each call (SB3 adds its own keys to policy_kwargs)."""
    return {"policy_kwargs": {"net_arch": [16, 16]}, "device": "cpu", "seed": 0, "verbose": 0}


def _env(truncation="bootstrap"):
    # The learners' own time-limit policy is SB3's here: the env reports truncations as such.
    return make_env("reacher-mujoco", "negative", truncation="bootstrap")


class Counting(BaseCallback):
    def __init__(self):
        super().__init__()
        self.steps = 0

    def _on_step(self):
        self.steps += 1
        return True


@pytest.mark.parametrize("handler", ["underest", "zero"])
def test_handler_sac_hands_sb3_the_handlers_terminal_targets(handler):
    model = HandlerSAC("MlpPolicy", _env(), handler=handler, lam=0.5, truncation="terminal", learning_starts=60,
                       batch_size=32, **small())  # fmt: skip
    counter = Counting()
    model.learn(160, callback=counter)  # reacher ends every 50 steps: terminal transitions in the buffer
    assert counter.steps == 160 and model.replay_buffer.handle_timeout_termination is False
    raw = model.replay_buffer._get_samples(np.arange(model.replay_buffer.pos))  # every transition, SB3's code
    terminal = raw.dones.reshape(-1) > 0.5
    assert terminal.any() and not terminal.all()
    th.manual_seed(1)
    got = model.handler_targets(raw)
    th.manual_seed(1)  # the same sampled actions, by SB3's actor and target critics
    alpha = th.exp(model.log_ent_coef.detach())[0]
    with th.no_grad():

        def soft(obs):
            a, logp = model.actor.action_log_prob(obs)
            return th.cat(model.critic_target(obs, a), 1).min(1).values - alpha * logp

        v_next = soft(raw.next_observations[terminal])
        v = soft(raw.observations[terminal]) if handler == "underest" else v_next
    r = raw.rewards.reshape(-1)[terminal]
    want = td_target(r, v, v_next, th.ones_like(r), gamma=model.gamma, handler=handler, lam=0.5,
                     bounds=model.replay_buffer.reward_range_seen.bounds(model.gamma))  # fmt: skip
    th.testing.assert_close(got.rewards.reshape(-1)[terminal], want)
    th.testing.assert_close(got.rewards.reshape(-1)[~terminal], raw.rewards.reshape(-1)[~terminal])
    assert th.equal(got.dones, raw.dones)  # SB3's target r + (1 - done) gamma V' is then the handler's
    if handler == "zero":
        assert th.equal(got.rewards, raw.rewards)  # zero: y = r, SB3's own target at a termination


def test_bootstrap_keeps_sbs_timeouts_and_save_load_keeps_the_handler(tmp_path):
    model = HandlerSAC("MlpPolicy", _env(), handler="underest", lam=0.25, learning_starts=60, batch_size=32, **small())
    model.learn(120)
    assert model.replay_buffer.handle_timeout_termination is True
    sample = model.replay_buffer.sample(32)
    assert float(sample.dones.sum()) == 0.0  # reacher only ends at its time limit: no terminal transitions
    model.save(tmp_path / "sac")
    loaded = HandlerSAC.load(tmp_path / "sac", env=_env())
    assert (loaded.handler, loaded.lam, loaded.truncation, loaded.value_bounds) == ("underest", 0.25, "bootstrap", True)
    assert loaded.replay_buffer.algorithm is loaded
    obs = np.zeros(model.observation_space.shape, np.float32)
    assert np.allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.learn(40)  # and it trains on


def test_handler_ppo_replaces_terminal_rewards_before_sb3_stores_them():
    seen = []

    class Watch(BaseCallback):
        def _on_step(self):
            for idx in np.flatnonzero(self.locals["dones"]):
                seen.append((float(self.locals["rewards"][idx]), self.locals["infos"][idx].get("TimeLimit.truncated")))
            return True

    model = HandlerPPO("MlpPolicy", _env(), handler="underest", lam=0.5, truncation="terminal", n_steps=128,
                       batch_size=32, n_epochs=1, **small())  # fmt: skip
    model.learn(128, callback=Watch())
    assert len(seen) == 2  # two 50-step episodes ended in the rollout
    buffer = model.rollout_buffer
    ends = [i - 1 for i in range(1, buffer.buffer_size) if buffer.episode_starts[i, 0] == 1.0]
    stored = [float(buffer.rewards[i, 0]) for i in ends]
    assert np.allclose(stored, [r for r, _ in seen], atol=1e-5)
    assert all(truncated is False for _, truncated in seen)  # a termination: SB3 does not bootstrap it
    # underest targets at the ends are r + gamma V(s') - U~ <= r + gamma V(s'): never above ignore's
    plain = HandlerPPO("MlpPolicy", _env(), handler="zero", truncation="terminal", n_steps=128, batch_size=32,
                       n_epochs=1, **small())  # fmt: skip
    plain.learn(128)
    ends = [i - 1 for i in range(1, plain.rollout_buffer.buffer_size) if plain.rollout_buffer.episode_starts[i, 0]]
    assert all(-10.0 < plain.rollout_buffer.rewards[i, 0] < 0.0 for i in ends)  # zero: the env's own reward


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="unknown handler 'bogus'"):
        HandlerSAC("MlpPolicy", _env(), handler="bogus", **small())
    with pytest.raises(ValueError, match="unknown truncation"):
        HandlerPPO("MlpPolicy", _env(), truncation="never", **small())
    with pytest.raises(ValueError, match="lam must lie"):
        HandlerPPO("MlpPolicy", _env(), lam=2.0, **small())
    with pytest.raises(ValueError, match="targets must be 'terminal' or 'all'"):
        HandlerSAC("MlpPolicy", _env(), targets="some", **small())


def _learn(model, steps: int) -> None:
    model.set_random_seed(0)  # SB3 seeds at construction only: each model from the same RNG state
    model.learn(steps)


def _same_parameters(a, b) -> bool:
    return all(th.equal(x, y) for x, y in zip(a.policy.state_dict().values(), b.policy.state_dict().values()))


def test_zero_with_bootstrap_is_sb3_itself():
    """handler='zero', truncation='bootstrap': every target is SB3's, so training on the same
    seed gives SB3's weights exactly (pendulum-mujoco negative: episodes end by termination)."""
    env = lambda: make_env("pendulum-mujoco", "negative", truncation="bootstrap")  # noqa: E731
    ours = HandlerSAC("MlpPolicy", env(), handler="zero", learning_starts=50, batch_size=32, **small())
    theirs = sb3.SAC("MlpPolicy", env(), learning_starts=50, batch_size=32, **small())
    _learn(ours, 300)
    _learn(theirs, 300)
    assert float(ours.replay_buffer.dones[: ours.replay_buffer.pos].sum()) > 3  # terminal transitions were sampled
    assert _same_parameters(ours, theirs)
    ours = HandlerPPO("MlpPolicy", env(), handler="zero", n_steps=256, batch_size=64, n_epochs=2, **small())
    theirs = sb3.PPO("MlpPolicy", env(), n_steps=256, batch_size=64, n_epochs=2, **small())
    _learn(ours, 512)
    _learn(theirs, 512)
    assert np.array_equal(ours.rollout_buffer.returns, theirs.rollout_buffer.returns)
    assert _same_parameters(ours, theirs)
    # and a handler that changes the terminal targets changes the weights
    other = HandlerPPO("MlpPolicy", env(), handler="underest", n_steps=256, batch_size=64, n_epochs=2, **small())
    _learn(other, 512)
    assert not _same_parameters(other, theirs)


def test_all_targets_from_tdterm_are_sb3s_when_zero_and_unbounded(tmp_path):
    """targets='all': every target from td_target. With zero and no bounds that is SB3's own
    target on SB3's own sampled actions, so training gives SB3's weights exactly; with the
    bounds on, the non-terminal targets are clamped too and the weights part."""
    env = lambda: make_env("pendulum-mujoco", "negative", truncation="bootstrap")  # noqa: E731
    kwargs = dict(learning_starts=50, batch_size=32, **small())
    ours = HandlerSAC("MlpPolicy", env(), handler="zero", targets="all", value_bounds=False, **kwargs)
    theirs = sb3.SAC("MlpPolicy", env(), **kwargs)
    _learn(ours, 300)
    _learn(theirs, 300)
    assert _same_parameters(ours, theirs)
    bounded = HandlerSAC("MlpPolicy", env(), handler="zero", targets="all", value_bounds=True, **kwargs)
    _learn(bounded, 300)
    assert not _same_parameters(bounded, theirs)
    bounded.save(tmp_path / "m.zip")
    assert HandlerSAC.load(tmp_path / "m.zip").targets == "all"
