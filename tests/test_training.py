import json
import math
import subprocess
import sys

import pytest

from tdterm.core.handlers import HANDLERS, register_handler
from tdterm.core.runs import RunConfig
from tdterm.core.task_table import TASKS
from tdterm.train.learners import SACConfig, learner_config
from tdterm.train.training import train

TASK_SIGNS = [(name, sign) for name, spec in TASKS.items() for sign in spec.signs]


@pytest.mark.parametrize("algo", ["sac", "ppo"])
@pytest.mark.parametrize("task,sign", TASK_SIGNS)
def test_every_task_sign_and_learner_trains_two_episodes(algo, task, sign, small):
    config = RunConfig(algo, "underest", task, sign, seed=0, episodes=2, test_episodes=2, overrides=small[algo])
    result = train(config)
    assert result.status == "done"
    assert result.episodes == 2 and len(result.learning_curve) == 2
    assert len(result.test_returns) == 2
    assert result.test_median == pytest.approx(sorted(result.test_returns)[0] / 2 + sorted(result.test_returns)[1] / 2)
    assert result.env_steps >= 2
    assert all(math.isfinite(x) for x in result.learning_curve + result.test_returns)
    assert result.hyperparameters["hidden"] == 16


def test_returns_are_reported_on_the_original_reward(small):
    # reacher-mujoco positive: the learner sees r + 10, yet every original reward is < 0.
    result = train(
        RunConfig("ppo", "zero", "reacher-mujoco", "positive", 0, 2, test_episodes=2, overrides=small["ppo"])
    )
    assert all(r < 0 for r in result.learning_curve + result.test_returns)


def test_training_time_counts_env_resets_but_not_the_test(small, monkeypatch):
    import time

    from tdterm.train import training

    reset, rollout = training._Member.reset, training.rollout
    monkeypatch.setattr(training._Member, "reset", lambda self: (time.sleep(0.05), reset(self)))
    monkeypatch.setattr(training, "rollout", lambda *a, **k: (time.sleep(1.0), rollout(*a, **k))[1])
    result = train(
        RunConfig("ppo", "zero", "pendulum-mujoco", "negative", 0, 5, test_episodes=1, overrides=small["ppo"])
    )
    assert result.episodes == 5
    assert 4 * 0.05 <= result.train_seconds < 1.0  # the 4 resets between episodes, no test


def _cli_json(*args):
    out = subprocess.run(
        [sys.executable, "-m", "tdterm_cli", "train", *args, "--json"], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


def test_same_arguments_give_the_same_numbers():
    args = [
        "--algo",
        "sac",
        "--handler",
        "underest",
        "--task",
        "pendulum-bullet",
        "--sign",
        "negative",
        "--seed",
        "3",
        "--episodes",
        "6",
        "--test-episodes",
        "3",
        "--set",
        "hidden=16",
        "--set",
        "batch_size=16",
        "--set",
        "learning_starts=30",
    ]
    a, b = _cli_json(*args), _cli_json(*args)
    assert set(a) >= {"test_median", "test_returns", "episodes", "env_steps", "train_seconds", "learning_curve"}
    for key in ("test_median", "test_returns", "episodes", "env_steps", "learning_curve"):
        assert a[key] == b[key], key
    c = _cli_json(*[x if x != "3" else "4" for x in args])
    assert c["learning_curve"] != a["learning_curve"]


@pytest.mark.parametrize(
    "algo,extra", [("sac", {}), ("ppo", {"normalize_obs": False, "normalize_reward": False}), ("ppo", {})]
)  # PPO without normalization, and with today's defaults (observations and rewards normalized)
def test_resuming_from_a_checkpoint_gives_the_uninterrupted_result(algo, extra, small, tmp_path):
    config = RunConfig(
        algo, "underest", "pendulum-mujoco", "negative", 1, episodes=12, test_episodes=3,
        overrides={**small[algo], **extra},
    )  # fmt: skip
    whole = train(config)

    class Killed(Exception):
        pass

    def die_at_7(episode, steps, ret):
        if episode == 7:
            raise Killed

    path = tmp_path / "run.pt"
    with pytest.raises(Killed):
        train(config, progress=die_at_7, checkpoint_path=path, checkpoint_every=3)
    assert path.exists()
    resumed = train(config, checkpoint_path=path, checkpoint_every=3)
    assert resumed.learning_curve == whole.learning_curve
    assert resumed.test_returns == whole.test_returns
    assert resumed.env_steps == whole.env_steps


def test_divergence_is_reported_with_its_episode(small):
    # A factor this small makes any learned value count as far outside the bounds.
    overrides = {**small["sac"], "divergence_factor": 1e-9, "value_bounds": False}
    result = train(
        RunConfig("sac", "underest", "pendulum-mujoco", "negative", 0, 50, test_episodes=2, overrides=overrides)
    )
    assert result.status == "diverged"
    assert result.test_median is None
    assert result.diverged_episode == result.episodes >= 1
    assert "left the bounds" in result.diverged_reason


def test_a_registered_handler_reaches_the_learner_unchanged(small):
    calls = []

    def recording_zero(r, v, v2, gamma, lam):
        calls.append(r.shape)
        return r

    if "recording-zero" not in HANDLERS:
        register_handler("recording-zero", recording_zero, uses_value=False)
    train(
        RunConfig(
            "sac", "recording-zero", "pendulum-mujoco", "negative", 0, 10, test_episodes=1, overrides=small["sac"]
        )
    )
    assert calls and calls[0] == (1, 16)  # (seeds, batch)


def test_overrides_are_parsed_by_type_and_unknown_fields_fail():
    c = learner_config("sac", {"hidden": "32", "lr": "1e-3", "value_bounds": "false", "target_entropy": "none"})
    assert (c.hidden, c.lr, c.value_bounds, c.target_entropy) == (32, 1e-3, False, None)
    assert learner_config("sac") == SACConfig()
    with pytest.raises(ValueError, match="unknown SACConfig field 'hiden'"):
        learner_config("sac", {"hiden": "3"})
    with pytest.raises(ValueError, match="bad value 'many' for hidden"):
        learner_config("sac", {"hidden": "many"})
    with pytest.raises(ValueError, match="unknown algorithm 'dqn'"):
        learner_config("dqn")


@pytest.mark.parametrize(
    "args,message",
    [
        (["--algo", "dqn"], "unknown algorithm 'dqn'"),
        (["--handler", "bogus"], "unknown handler 'bogus'"),
        (["--task", "moon-lander"], "unknown task 'moon-lander'"),
        (["--sign", "positive", "--task", "walker-walk"], "offers the signs original"),
        (["--set", "hidden"], "--set expects field=value"),
        (["--episodes", "0"], "episodes must be a positive integer"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(args, message):
    base = {"--algo": "sac", "--handler": "zero", "--task": "pendulum-mujoco", "--sign": "original"}
    argv = []
    for key, value in base.items():
        if key not in args:
            argv += [key, value]
    proc = subprocess.run([sys.executable, "-m", "tdterm_cli", "train", *argv, *args], capture_output=True, text=True)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_precision_bf16_trains(algo, small):
    result = train(
        RunConfig(
            algo,
            "underest",
            "reacher-mujoco",
            "negative",
            0,
            3,
            test_episodes=2,
            overrides={**small[algo], "precision": "bf16"},
        )
    )
    assert result.status == "done"
    if algo == "ppo":
        assert result.env_steps >= small["ppo"]["n_steps"]  # at least one update ran
    with pytest.raises(ValueError, match="precision must be one of"):
        train(
            RunConfig(
                "sac", "zero", "pendulum-mujoco", "negative", 0, 1, overrides={**small["sac"], "precision": "fp8"}
            )
        )


def test_bf16_compute_copies_follow_the_fp32_master(small):
    import numpy as np
    import torch

    from tdterm.train.learners import make_learner
    from tdterm.train.learners.base import Transitions

    learner = make_learner(
        "sac",
        5,
        2,
        handler="underest",
        lam=0.5,
        seed=[0, 1],
        capacity_hint=100,
        overrides={**small["sac"], "precision": "bf16"},
    )
    rng = np.random.default_rng(0)
    for _ in range(40):
        learner.observe(
            Transitions(
                rng.standard_normal((2, 5)).astype(np.float32),
                rng.uniform(-1, 1, (2, 2)).astype(np.float32),
                -np.ones(2, np.float32),
                rng.standard_normal((2, 5)).astype(np.float32),
                rng.random(2) < 0.2,
                np.zeros(2, bool),
            ),
            np.ones(2, bool),
        )
    assert (learner.updates > 0).all()
    for net in (learner.actor, learner.critic, learner.target):
        assert net.flat.dtype == torch.float32 and net.flat_c.dtype == torch.bfloat16
        assert torch.equal(net.flat_c, net.flat[: net.split].to(torch.bfloat16))
        # The output layer computes on the fp32 master itself.
        assert all(
            p.dtype == torch.float32 and p.data_ptr() == m.data_ptr() for p, m in zip(net.params[-2:], net.master[-2:])
        )
    for opt in (learner.actor_opt, learner.critic_opt):
        assert all(t.dtype == torch.float32 for t in opt.exp_avg + opt.exp_avg_sq)


@pytest.mark.parametrize("truncation,flag", [("terminal", 1.0), ("bootstrap", 0.0)])
def test_time_limit_reaches_the_learner_as_set(truncation, flag, small, monkeypatch):
    """reacher-mujoco ends only at its 50-step limit: a termination for the handler in
    'terminal' mode (the paper), a bootstrapped truncation in 'bootstrap' mode."""
    from tdterm.train.learners.sac import SACLearner

    seen = []
    original = SACLearner.observe

    def spy(self, step, active):
        seen.append((bool(step.terminated[0]), bool(step.truncated[0])))
        original(self, step, active)

    monkeypatch.setattr(SACLearner, "observe", spy)
    train(
        RunConfig(
            "sac",
            "zero",
            "reacher-mujoco",
            "negative",
            0,
            2,
            test_episodes=1,
            truncation=truncation,
            overrides=small["sac"],
        )
    )
    assert len(seen) == 100
    ends = [i for i, (te, tr) in enumerate(seen) if te or tr]
    assert ends == [49, 99]
    assert all(seen[i] == ((True, False) if flag else (False, True)) for i in ends)


def test_stacked_ppo_step_equals_separate_networks():
    """One PPO minibatch step of the stacked policy/value network gives the weights the same
    step gives two separate nn.Linear networks under torch's Adam and clip_grad_norm_."""
    import numpy as np
    import torch
    from torch import nn

    from tdterm.train.learners import make_learner

    ppo = make_learner(
        "ppo",
        3,
        2,
        handler="underest",
        lam=0.5,
        seed=0,
        overrides={"hidden": 8, "n_steps": 32, "minibatch_size": 32, "epochs": 1, "max_grad_norm": 0.05},
    )

    def separate(row: int, out: int) -> nn.Sequential:
        layers = []
        weights, biases = ppo.net.master[0::2], ppo.net.master[1::2]
        for j, (w, b) in enumerate(zip(weights, biases)):
            lin = nn.Linear(w.shape[1], out if j == len(weights) - 1 else w.shape[2])
            with torch.no_grad():
                lin.weight.copy_(w[row].t()[: lin.out_features])
                lin.bias.copy_(b[row, 0, : lin.out_features])
            layers += [lin, nn.Tanh()]
        return nn.Sequential(*layers[:-1])

    policy, value = separate(0, 2), separate(1, 1)
    log_std = nn.Parameter(ppo.log_std.detach()[0].clone())
    params = [*policy.parameters(), *value.parameters(), log_std]
    opt = torch.optim.Adam(params, lr=ppo.config.lr, eps=ppo.config.adam_eps)
    rng = np.random.default_rng(1)
    for _ in range(32):
        obs = rng.standard_normal(3).astype(np.float32)
        action = ppo.act(obs)
        ppo.observe(
            obs,
            action,
            float(rng.standard_normal()),
            rng.standard_normal(3).astype(np.float32),
            bool(rng.random() < 0.1),
            False,
        )
    # The rollout ppo just learned from, replayed through the separate networks.
    r, c = ppo.rollout.tensors(), ppo.config
    from tdterm.core.handlers import td_target

    with torch.no_grad():
        v_all = value(torch.cat([r.obs, r.next_obs])).squeeze(-1)
    v, v_next = v_all.split(32)
    target = td_target(
        r.reward, v, v_next, r.terminated, gamma=c.gamma, handler="underest", lam=0.5, bounds=ppo.bounds()
    )
    delta, not_done, adv, running = (target - v).tolist(), (1 - r.done).tolist(), [0.0] * 32, 0.0
    for t in range(31, -1, -1):
        running = delta[t] + c.gamma * c.gae_lambda * not_done[t] * running
        adv[t] = running
    adv = torch.tensor(adv)
    returns = (adv + v).clamp(*ppo.bounds())
    order = torch.randperm(32, generator=torch.Generator().manual_seed(0 + 1))
    a = adv[order]
    a = (a - a.mean()) / (a.std() + 1e-8)
    mean, val = policy(r.obs[order]), value(r.obs[order]).squeeze(-1)
    log_prob = (-0.5 * ((r.action[order] - mean) / log_std.exp()).pow(2) - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
    ratio = (log_prob - r.log_prob[order]).exp()
    loss = -torch.min(ratio * a, ratio.clamp(0.8, 1.2) * a).mean() + 0.5 * (returns[order] - val).pow(2).mean()
    loss.backward()
    nn.utils.clip_grad_norm_(params, 0.05)
    opt.step()
    got = separate(0, 2), separate(1, 1)
    for mine, ref in zip([*got[0].parameters(), *got[1].parameters()], [*policy.parameters(), *value.parameters()]):
        torch.testing.assert_close(mine, ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ppo.log_std.detach()[0], log_std.detach(), rtol=1e-5, atol=1e-6)


def test_ppo_numpy_gradient_equals_autograd():
    """The hand-written fp32 minibatch gradient equals autograd's, on a minibatch where some
    ratios are clipped on either side, advantages have both signs and the entropy bonus is on."""
    import numpy as np
    import torch

    from tdterm.train.learners import make_learner

    ppo = make_learner("ppo", 4, 3, handler="zero", lam=0.5, seed=0, overrides={"hidden": 16, "ent_coef": 0.01})
    with torch.no_grad():  # move the policy away from its near-zero start
        for block in ppo.net.master:
            block.add_(0.3 * torch.randn(block.shape, generator=torch.Generator().manual_seed(2)))
        ppo.net.master[-2][1, :, 1:] = 0.0
        ppo.log_std.fill_(-0.4)
    rng = np.random.default_rng(3)
    batch = 48
    mb = np.concatenate(
        [
            rng.standard_normal((batch, 4)),
            rng.uniform(-1.5, 1.5, (batch, 3)),
            rng.normal(-2.5, 1.5, (batch, 1)),
            rng.standard_normal((batch, 1)),
            rng.standard_normal((batch, 1)),
        ],
        1,
    ).astype(np.float32)
    obs, action, old = (torch.from_numpy(x) for x in (mb[:, :4], mb[:, 4:7], mb[:, 7]))
    mean = ppo.net(obs.unsqueeze(0).expand(2, -1, -1))[0]
    log_prob = (-0.5 * ((action - mean) / ppo.log_std.exp()).pow(2) - ppo.log_std).sum(-1)
    ratio = (log_prob - 0.5 * np.log(2 * np.pi) * 3 - old).exp().detach()
    adv = torch.from_numpy(mb[:, 8])
    clipped = ((ratio > 1.2) & (adv > 0)) | ((ratio < 0.8) & (adv < 0))
    assert 3 <= int(clipped.sum()) <= batch - 3  # the case under test: both branches taken
    got_loss = ppo._numpy_gradient(mb, np.zeros(2))
    got = ppo.net.grad.clone(), ppo.log_std_grad.clone()
    ppo.net.grad.zero_()
    for p in ppo.net.params:
        p.grad = None
    want_loss = ppo._autograd_gradient(mb, np.zeros(2))
    assert got_loss == pytest.approx(want_loss, rel=1e-5)
    assert got[0].abs().max() > 0.01
    torch.testing.assert_close(got[0], ppo.net.grad, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(got[1], ppo.log_std_grad, rtol=1e-4, atol=1e-6)


def test_checkpoints_are_spaced_in_wall_time_and_change_no_number(small, tmp_path):
    """Due every episode, a checkpoint is skipped while less than checkpoint_seconds have
    passed since the last: a run of short episodes does not spend its time saving."""
    import tdterm.train.training as training

    config = RunConfig("ppo", "zero", "pendulum-mujoco", "negative", 0, 60, test_episodes=2, overrides=small["ppo"])
    saved = []
    real = training.save_checkpoint
    training.save_checkpoint = lambda path, state: (saved.append(len(state["curve"])), real(path, state))
    try:
        every = train(config, checkpoint_path=tmp_path / "a.pt", checkpoint_every=1)
        n_every = len(saved)
        saved.clear()
        spaced = train(config, checkpoint_path=tmp_path / "b.pt", checkpoint_every=1, checkpoint_seconds=3600.0)
    finally:
        training.save_checkpoint = real
    assert n_every == 59 and saved == []  # every episode but the last; none within the hour
    assert spaced.test_returns == every.test_returns and spaced.learning_curve == every.learning_curve
