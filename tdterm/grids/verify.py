"""Re-execute stored runs from their stored configuration and check that today's code gives
the same numbers bit for bit (``tdterm verify``).

A run trained stacked with other seeds (SAC ``--seed-batch``) is re-executed with the same
group, in the same order (a stacked run computes what it computes alone, and re-running the
group checks that too).

A run made under other package versions or on a CPU with other numeric facts (instruction
sets, torch's kernels, NumPy's BLAS kernel: :func:`tdterm.core.provenance.bit_differences`) is not
expected to give the same bits: its verdict is ``not comparable`` with what differs, and it is
not re-run (``anyway=True`` re-runs it all the same). Whether such a run *replicates* is a
question of statistics: :mod:`tdterm.grids.replicate`.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from tdterm.core.provenance import bit_differences, provenance
from tdterm.core.resolve import check_run
from tdterm.core.runs import RunConfig, StackMember, check_group, read_seed_group
from tdterm.grids.estimate import run_seconds

__all__ = [
    "EXIT_DIFFERS",
    "EXIT_NOT_COMPARABLE",
    "Verdict",
    "cheapest",
    "cost",
    "group_of",
    "sample",
    "verify",
]

EXIT_DIFFERS = 1  # tdterm verify: some run gave other numbers where it was expected to match
EXIT_NOT_COMPARABLE = 3  # none differs, but some were made where bits cannot be expected to match


@dataclass
class Verdict:
    run_id: int
    label: str  # algorithm/handler task sign seed
    stored_code: str
    matches: bool
    differences: list[str] = field(default_factory=list)
    seconds: float = 0.0
    # What of its provenance differs from this machine's (empty: bit for bit is expected).
    not_comparable: list[str] = field(default_factory=list)
    rerun: bool = True  # False: not re-run, being not comparable

    @property
    def outcome(self) -> str:
        """``match``, ``DIFFERS`` or ``not comparable bit for bit``."""
        if self.not_comparable and not (self.rerun and self.matches):
            return "not comparable bit for bit"
        return "match" if self.matches else "DIFFERS"


def cost(run) -> float:
    """What re-running a run may cost, in seconds on one core: :func:`tdterm.grids.estimate.run_seconds`
    of its stored budget (what a re-run is allowed to train), times its group's size (a
    stacked run re-runs with its group). The row's own ``env_steps`` is not used: a re-run
    trains the budget, not what a row says it took."""

    try:
        group = len(read_seed_group(run.seed_group)) or 1
    except ValueError:
        group = 1
    try:
        config = RunConfig.from_dict(run.config)
    except (KeyError, TypeError, ValueError):
        return float("inf")  # not a configuration this code can run: last
    return run_seconds(config, group) * group


def cheapest(runs: Sequence, n: int) -> list:
    return sorted(runs, key=lambda r: (cost(r), r.id))[:n]


def sample(runs: Sequence, n: int, seed: int = 0) -> list:
    return sorted(random.Random(seed).sample(list(runs), min(n, len(runs))), key=lambda r: r.id)


def _first_difference(stored: Sequence[float], now: Sequence[float]) -> int | None:
    for i, (a, b) in enumerate(zip(stored, now)):
        if a != b and not (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)):
            return i
    return None if len(stored) == len(now) else min(len(stored), len(now))


def compare(run, result) -> list[str]:
    """What differs between a stored run and a fresh result (empty: bit for bit the same)."""
    out = []
    if result.diverged_episode != run.diverged_episode:
        out.append(f"diverged at episode {run.diverged_episode} then, {result.diverged_episode} now")
    if result.test_median != run.test_median:
        out.append(f"test median {run.test_median!r} then, {result.test_median!r} now")
    if list(result.test_returns or []) != list(run.test_returns or []):
        out.append("test returns differ")
    if run.learning_curve is not None:  # (tdterm db compact drops it; the diagnostics keep its points)
        curve, stored = list(result.learning_curve), list(run.learning_curve)
        first = _first_difference(stored, curve)
        if first is not None:
            out.append(
                f"learning curve differs from episode {first + 1} ({len(stored)} episodes then, {len(curve)} now)"
            )
    if run.diagnostics is not None and result.diagnostics != run.diagnostics:
        out.append("diagnostics differ")
    if result.env_steps != run.env_steps:
        out.append(f"env steps {run.env_steps} then, {result.env_steps} now")
    return out


def _member_run(store, run, key: StackMember):
    """The stored run of a stack member of ``run``'s stack."""

    from tdterm.results.store import Run  # noqa: PLC0415  (loads sqlalchemy on first use)

    handler, sign, seed, digest = key
    found = store.read(where=[
        Run.algorithm == run.algorithm, Run.task == run.task, Run.handler == handler, Run.reward_sign == sign,
        Run.seed == seed, Run.config_hash == digest])  # fmt: skip
    if store.malformed:
        raise LookupError(f"run {run.id} was trained with a run whose row is malformed: {store.malformed[0]}")
    member = found[0] if found else None
    if member is None:
        raise LookupError(
            f"run {run.id} was trained with {handler}/{sign} seed {seed} ({digest[:8]}), which is not stored"
        )
    return member


def group_of(store, run) -> list:
    """The stored runs ``run`` was trained with, itself among them, in their training order:
    its seed group (a cell's seeds) or its stack's members, or ``[run]``. A LookupError where
    its stored group is malformed or names a run that is not stored."""

    from tdterm.results.store import Run  # noqa: PLC0415  (loads sqlalchemy on first use)

    try:
        group = read_seed_group(run.seed_group)
    except ValueError as exc:
        raise LookupError(f"run {run.id}: its stored seed_group {exc}") from None
    if not group:
        return [run]
    if group.members:  # a stack across cells
        members = [_member_run(store, run, key) for key in group.members]
    else:
        seeds = list(group.seeds)
        rows = store.read(where=[
            Run.algorithm == run.algorithm, Run.handler == run.handler, Run.task == run.task,
            Run.reward_sign == run.reward_sign, Run.config_hash == run.config_hash, Run.seed.in_(seeds)])  # fmt: skip
        if store.malformed:
            raise LookupError(f"run {run.id} was trained with a run whose row is malformed: {store.malformed[0]}")
        by_seed = {r.seed: r for r in rows}
        missing = [s for s in seeds if s not in by_seed]
        if missing:
            raise LookupError(f"run {run.id} was trained with seeds {seeds}; seeds {missing} are not stored")
        members = [by_seed[s] for s in seeds]
    if run.id not in [m.id for m in members]:
        raise LookupError(f"run {run.id}: its stored seed_group does not hold the run itself")
    return members


def verify(
    store, runs: Sequence, *, on_verdict: Callable[[Verdict], None] | None = None, anyway: bool = False
) -> list[Verdict]:
    """Re-execute each of ``runs`` (done rows of ``store``, diverged ones included) and compare;
    a run whose provenance is not comparable with this machine's is not re-run unless ``anyway``."""

    from tdterm.train.training import train_group  # noqa: PLC0415  (loads numpy on first use)

    here = provenance()
    verdicts = []
    for run in runs:
        label = f"{run.algorithm}/{run.handler} {run.task} {run.reward_sign} seed {run.seed}"
        apart = bit_differences(run.provenance, here)
        if apart and not anyway:
            verdict = Verdict(run.id, label, run.code_version or "?", False, [], 0.0, apart, rerun=False)
            verdicts.append(verdict)
            if on_verdict is not None:
                on_verdict(verdict)
            continue
        group = group_of(store, run)
        started = time.perf_counter()
        try:
            configs = [RunConfig.from_dict(r.config) for r in group]
            check_group(configs)
            for config in configs:
                check_run(config)
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise LookupError(f"run {run.id}: its stored configuration cannot be re-run: {exc}") from None
        results = train_group(configs)
        result = results[[r.id for r in group].index(run.id)]
        differences = compare(run, result)
        verdict = Verdict(run.id, label, run.code_version or "?", not differences, differences,
                          round(time.perf_counter() - started, 1), apart)  # fmt: skip
        verdicts.append(verdict)
        if on_verdict is not None:
            on_verdict(verdict)
    return verdicts
