"""One run: seed -> train N episodes -> test the deterministic policy -> a result record.

Protocol (paper, section IV): train for a number of episodes, then report the median
return of 100 test episodes on the task's original reward. Every source of randomness is
seeded from the run's seed: each training episode's env reset is seeded from (seed,
episode), test episodes from (seed, test index), so a run resumed from a checkpoint at an
episode boundary ends with the result an uninterrupted run gives.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tdterm.core.diagnostics import compact
from tdterm.core.handlers import get_handler
from tdterm.core.process import prepare_process
from tdterm.core.provenance import code_version, provenance
from tdterm.core.resolve import check_run, run_task
from tdterm.core.runs import RunConfig, RunResult, check_group, episode_seed, is_one_cell, member_key
from tdterm.train.checkpoints import load_checkpoint, save_checkpoint
from tdterm.train.evaluation import add_metrics, rollout
from tdterm.train.learners import Diverged, make_members
from tdterm.train.learners.base import Transitions
from tdterm.train.tensorboard import RunWriters

__all__ = ["GroupOptions", "Stopped", "train", "train_group"]


ProgressFn = Callable[[int, int, float], None]  # (episodes done, env steps, last return)
GroupProgressFn = Callable[[int, int, int, float], None]  # (member, episodes, env steps, return)


def train(
    config: RunConfig,
    *,
    progress: ProgressFn | None = None,
    checkpoint_path: Path | None = None,
    checkpoint_every: int = 0,
    checkpoint_seconds: float = 0.0,
    diagnostics: bool = True,
    tensorboard: Path | None = None,
    stop: Callable[[], bool] | None = None,
) -> RunResult:
    """Train and test one run. With ``checkpoint_path``, state is saved every
    ``checkpoint_every`` episodes (at most once in ``checkpoint_seconds`` of wall time) and a
    run finding a checkpoint there continues from it. ``diagnostics``, ``tensorboard`` and
    ``stop``: as :func:`train_group`."""
    member_progress = None if progress is None else (lambda m, e, s, r: progress(e, s, r))
    return train_group(
        [config],
        progress=member_progress,
        checkpoint_paths=None if checkpoint_path is None else [checkpoint_path],
        checkpoint_every=checkpoint_every,
        checkpoint_seconds=checkpoint_seconds,
        diagnostics=diagnostics,
        tensorboard=tensorboard,
        stop=stop,
    )[0]


class Stopped(Exception):
    """:func:`train_group` stopped when asked to (its ``stop``): each run not yet done was
    checkpointed at its episode end and can continue from there (``members``: their places
    in the group)."""

    def __init__(self, members: Sequence[int]):
        super().__init__(f"stopped when asked to; members {list(members)} saved at their episode ends")
        self.members = list(members)


class _Member:
    """One seed's bookkeeping in the lockstep loop."""

    def __init__(self, config: RunConfig, env):
        self.config, self.env = config, env
        self.curve: list[float] = []
        self.diagnostics: list[dict] = []  # one row per episode (tdterm.core.diagnostics)
        self.env_steps, self.train_seconds, self.start_episode = 0, 0.0, 0
        self.obs = None
        self.episode_return = 0.0
        self.episode_steps = 0
        self.metrics = dict.fromkeys(run_task(config).metrics, 0.0)  # this episode's sums
        self.diverged: tuple[int, str] | None = None
        self.done = False

    def budget_left(self) -> bool:
        return self.config.max_steps is None or self.env_steps < self.config.max_steps

    def reset(self) -> None:
        self.obs, _ = self.env.reset(seed=episode_seed(self.config.seed, len(self.curve)))
        self.episode_return = 0.0
        self.episode_steps = 0
        self.metrics = dict.fromkeys(self.metrics, 0.0)


def train_group(
    configs: Sequence[RunConfig],
    *,
    progress: GroupProgressFn | None = None,
    checkpoint_paths: Sequence[Path | None] | None = None,
    checkpoint_every: int = 0,
    on_result: Callable[[int, RunResult], None] | None = None,
    diagnostics: bool = True,
    tensorboard: Path | None = None,
    checkpoint_seconds: float = 0.0,
    stop: Callable[[], bool] | None = None,
) -> list[RunResult]:
    """Train and test several runs in one process, in lockstep: seeds of one grid cell, or
    runs of one task and learner setting from several cells (:func:`check_group`).

    Every member steps its own environment once per iteration and one batched update then
    serves all of them (SAC; PPO's seeds take turns). Each member is checkpointed on its own,
    at its own episode boundaries, to its own path, and continues from there: any subset of
    seeds can be resumed together. A member that reaches its budget is tested at once and
    handed to ``on_result`` while the others go on. A member due a checkpoint (every
    ``checkpoint_every`` episodes) skips it while less than ``checkpoint_seconds`` of wall time
    have passed since its last one: runs of short episodes (an agent that ends each episode at
    once) would otherwise spend more time saving than training. When a checkpoint is taken
    changes no number of the run.

    ``diagnostics`` records the learner's diagnostics per episode (they change no number of
    the run); ``tensorboard`` (a folder) also writes them live as TensorBoard event files,
    one subfolder per run (:func:`tdterm.train.tensorboard.run_folder`).

    ``stop`` (asked at each episode end): once it returns True, each member still training is
    checkpointed at its next episode end (where it has a checkpoint path), whatever the
    schedule, and steps no more; when none is left, :class:`Stopped` is raised (members done
    by then were handed to ``on_result``). A member continues from that checkpoint as from
    any other, to the numbers of an unbroken run.
    """
    check_group(configs)
    for config in configs:
        check_run(config)
    options = GroupOptions(progress, checkpoint_paths, checkpoint_every, checkpoint_seconds, on_result,
                           diagnostics, tensorboard, stop)  # fmt: skip
    return _train_group(configs, options)


@dataclass(frozen=True)
class GroupOptions:
    """How :func:`train_group` trains a group (its keyword arguments, as documented there)."""

    progress: GroupProgressFn | None = None
    checkpoint_paths: Sequence[Path | None] | None = None
    checkpoint_every: int = 0
    checkpoint_seconds: float = 0.0
    on_result: Callable[[int, RunResult], None] | None = None
    diagnostics: bool = True
    tensorboard: Path | None = None
    stop: Callable[[], bool] | None = None


def _train_group(configs: Sequence[RunConfig], options: GroupOptions) -> list[RunResult]:
    o = options
    progress, checkpoint_paths, checkpoint_every, checkpoint_seconds = (
        o.progress, o.checkpoint_paths, o.checkpoint_every, o.checkpoint_seconds)  # fmt: skip
    on_result, diagnostics, tensorboard, stop = o.on_result, o.diagnostics, o.tensorboard, o.stop
    import torch  # noqa: PLC0415  (torch loads on first use)

    from tdterm.train.tasks import make_env  # noqa: PLC0415  (loads gymnasium on first use)

    prepare_process()  # one thread, malloc kept, subnormals flushed: every training process alike
    torch.manual_seed(configs[0].seed)
    n = len(configs)
    paths = list(checkpoint_paths) if checkpoint_paths is not None else [None] * n
    if len(paths) != n:
        raise ValueError(f"{n} runs but {len(paths)} checkpoint paths")
    last_saved = [time.perf_counter()] * n  # when each member's last checkpoint was written
    c0 = configs[0]
    spec = run_task(c0)
    members = [_Member(config, make_env(spec, config.sign, truncation=config.truncation)) for config in configs]
    space = members[0].env
    obs_dim = int(np.prod(space.observation_space.shape))
    act_dim = int(np.prod(space.action_space.shape))
    one_cell = is_one_cell(configs)
    learner = make_members(
        c0.algorithm,
        obs_dim,
        act_dim,
        handler=c0.handler if one_cell else [c.handler for c in configs],
        lam=c0.lam if one_cell else [c.lam for c in configs],
        seeds=[c.seed for c in configs],
        overrides=c0.learner_overrides(),
        budget_steps=max(c.max_steps or c.episodes * spec.max_steps for c in configs),
    )

    learner.set_diagnostics(diagnostics)
    for m, (member, path) in enumerate(zip(members, paths)):
        state = load_checkpoint(path, member.config) if path is not None else None
        if state is not None:
            learner.load_member(m, state["learner"])
            member.curve = list(state["curve"])
            # (A checkpoint from before diagnostics has none: its episodes get empty rows.)
            member.diagnostics = list(state.get("diagnostics") or [{} for _ in member.curve])
            member.env_steps, member.train_seconds = state["env_steps"], state["train_seconds"]
            member.start_episode = len(member.curve)
    writers = None
    if tensorboard is not None:
        writers = RunWriters(tensorboard, configs)

    results: list[RunResult | None] = [None] * n
    active = np.ones(n, bool)
    # What each result records of its group: the seeds (one cell), or each member's key, in the
    # order the learner holds its members (a Reordered learner's inner order).
    held = [configs[m] for m in getattr(learner, "order", range(n))]
    group: list = [c.seed for c in held] if one_cell else [member_key(c) for c in held]

    def finish(m: int) -> None:
        member = members[m]
        member.done = True
        active[m] = False
        learner.retire(m)
        result = results[m] = _result(member, lambda o: learner.act_member(m, o), group)
        if member.diverged is None:
            result.policy = learner.member_policy(m, member.env, member.config.to_dict())
        member.env.close()
        if writers is not None:
            writers.close(m)
        if on_result is not None:
            on_result(m, result)

    for m, member in enumerate(members):
        if len(member.curve) >= member.config.episodes or not member.budget_left():
            finish(m)
        else:
            member.reset()

    obs = np.zeros((n, obs_dim), np.float32)
    next_obs = np.zeros((n, obs_dim), np.float32)
    rewards = np.zeros(n, np.float32)
    terminated = np.zeros(n, bool)
    truncated = np.zeros(n, bool)
    live = [m for m in range(n) if active[m]]  # the members still training
    parked: list[int] = []  # members stopped (on ``stop``) at a checkpointed episode end
    while live:
        # Training time: a member's clock runs through every step of the lockstep loop and
        # the episode ends' bookkeeping and env resets; checkpoints and tests stop it.
        started = time.perf_counter()
        for m in live:
            obs[m] = members[m].obs
        actions = learner.act(obs, active)
        infos: list = [None] * n
        for m in live:
            o, r, te, tr, infos[m] = members[m].env.step(actions[m])
            next_obs[m], rewards[m], terminated[m], truncated[m] = o, r, te, tr
        learner.observe(Transitions(obs, actions, rewards, next_obs, terminated, truncated), active)
        untimed = 0.0
        ending, parking = [], False
        for m in live:
            member = members[m]
            member.episode_return += infos[m]["original_reward"]
            if member.metrics:
                add_metrics(member.metrics, infos[m])
            member.env_steps += 1
            member.episode_steps += 1
            member.obs = next_obs[m].copy()
            if terminated[m] or truncated[m] or not member.budget_left():
                ending.append(m)
        finishing = []
        for m in ending:
            member = members[m]
            member.curve.append(member.episode_return)
            episode = len(member.curve)
            if diagnostics:
                row = {
                    "episode": episode,
                    "env_steps": member.env_steps,
                    "return": member.episode_return,
                    "length": member.episode_steps,
                    **learner.episode_diagnostics(m),
                    # The task's episode metrics: sums over the episode / its time limit.
                    **{k: v / spec.max_steps for k, v in member.metrics.items()},
                }
                member.diagnostics.append(row)
                if writers is not None:
                    writers.write(m, row)
            try:
                learner.check_divergence(m)
            except Diverged as exc:
                member.diverged = (episode, str(exc))
                finishing.append(m)
                continue
            if progress is not None:
                progress(m, episode, member.env_steps, member.episode_return)
            if episode >= member.config.episodes or not member.budget_left():
                finishing.append(m)
                continue
            path = paths[m]
            due = path is not None and checkpoint_every > 0 and episode % checkpoint_every == 0
            stopping = stop is not None and stop()
            if path is not None and (stopping or (due and time.perf_counter() - last_saved[m] >= checkpoint_seconds)):
                saving = time.perf_counter()
                save_checkpoint(
                    path,
                    {
                        "config": member.config.to_dict(),
                        "learner": learner.member_state(m),
                        "curve": member.curve,
                        "diagnostics": member.diagnostics,
                        "env_steps": member.env_steps,
                        "train_seconds": member.train_seconds,
                    },
                )
                last_saved[m] = time.perf_counter()
                untimed += last_saved[m] - saving
            if stopping:
                active[m] = False
                parked.append(m)
                parking = True
                continue
            member.reset()
        elapsed = time.perf_counter() - started - untimed
        for m in live:
            members[m].train_seconds += elapsed
        for m in finishing:
            finish(m)
        if finishing or parking:
            live = [m for m in live if active[m]]
    if parked:
        for m in parked:
            members[m].env.close()
            if writers is not None:
                writers.close(m)
        raise Stopped(parked)
    return results  # type: ignore[return-value]


def _result(member: _Member, policy: Callable[[np.ndarray], np.ndarray], group: list) -> RunResult:
    config = member.config
    test_returns: list[float] = []
    test_median: float | None = None
    test_metrics: dict = {}
    if member.diverged is None:
        test_returns = rollout(policy, config, metrics=test_metrics)[0]
        test_median = float(statistics.median(test_returns))
    diverged = member.diverged
    diagnostics = compact(member.diagnostics)
    if test_metrics and diagnostics is not None:
        # The task's metrics over the test episodes, one value an episode (rounded as the rest).
        diagnostics["test"] = {k: [float(f"{x:.6g}") for x in v] for k, v in test_metrics.items()}
    return RunResult(
        config=config.to_dict(),
        hyperparameters=config.hyperparameters(),
        code_version=code_version(),
        status="done" if diverged is None else "diverged",
        test_median=test_median,
        test_returns=test_returns,
        episodes=len(member.curve),
        env_steps=member.env_steps,
        train_seconds=round(member.train_seconds, 3),
        learning_curve=member.curve,
        diverged_episode=diverged[0] if diverged else None,
        diverged_reason=diverged[1] if diverged else None,
        resumed_from_episode=member.start_episode or None,
        seed_group=group if len(group) > 1 else None,
        handler_source=get_handler(config.handler).source,
        diagnostics=diagnostics,
        provenance=_provenance(config),
    )


def _provenance(config: RunConfig) -> dict:
    """The machine and software a result came from; for a task that is not built in, where the
    task came from (its module, distribution and version, or the spec's definition)."""
    out = provenance()
    source = run_task(config).source
    if source.get("kind") != "built-in":
        out = {**out, "task_source": dict(source)}
    return out
