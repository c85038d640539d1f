"""Rich progress and summaries for the CLI (on stderr, so stdout stays for results)."""

from __future__ import annotations

import statistics
import time

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Column, Table

from tdterm.results.records import StatusCounts
from tdterm.results.report import short_count

err_console = Console(stderr=True)


def progress_columns() -> list:
    """Bars that never cut a number: the text columns wrap onto a second line when the
    terminal is narrow (80 columns), the counts and clocks keep their full width."""

    def wrapping(ratio: int) -> Column:
        return Column(ratio=ratio, overflow="fold", no_wrap=False)

    def whole(width: int) -> Column:
        return Column(no_wrap=True, min_width=width)

    return [
        TextColumn("[bold]{task.description}", table_column=wrapping(3)),
        BarColumn(bar_width=10, table_column=whole(10)),
        TextColumn("{task.fields[count]}", table_column=whole(4)),
        TextColumn("{task.fields[info]}", table_column=wrapping(4)),
        TimeElapsedColumn(table_column=whole(7)),
        TimeRemainingColumn(table_column=whole(7)),
    ]


def train_with_progress(config, tensorboard=None):
    """Train one run with a bar that counts whichever budget binds (episodes or env steps)."""
    from tdterm.train.training import train  # noqa: PLC0415  (loads numpy on first use)

    columns = progress_columns()
    sign = {"positive": "pos", "negative": "neg", "original": "orig"}.get(config.sign, config.sign)
    label = f"{config.algorithm}/{config.handler} {config.task} {sign} s{config.seed}"
    scale = GridReporter.SCALE
    with Progress(*columns, console=err_console, transient=False) as progress:
        bar = progress.add_task(label, total=scale, count="0%", info="")

        def on_episode(episode: int, steps: int, ret: float) -> None:
            fraction = episode / config.episodes
            info = f"ep {short_count(episode)}/{short_count(config.episodes)}"
            if config.max_steps:
                fraction = max(fraction, steps / config.max_steps)
                info += f" · {short_count(steps)}/{short_count(config.max_steps)} steps"
            else:
                info += f" · {short_count(steps)} steps"
            fraction = min(fraction, 1.0)
            progress.update(
                bar, completed=fraction * scale, count=f"{fraction * 100:.0f}%", info=f"{info} · last {ret:.1f}"
            )

        return train(config, progress=on_episode, tensorboard=tensorboard)


def summarize_returns(returns) -> str:
    """min, quartiles and max of the test returns (all of them are in --json)."""

    xs = sorted(returns)
    if len(xs) == 1:
        return f"{xs[0]:.1f} (one episode)"
    q1, q2, q3 = statistics.quantiles(xs, n=4, method="inclusive")
    return f"min {xs[0]:.1f} · quartiles {q1:.1f} / {q2:.1f} / {q3:.1f} · max {xs[-1]:.1f} ({len(xs)} episodes)"


def seconds(value: float) -> str:
    """Seconds with three significant digits (a two-episode run trains in milliseconds)."""
    return f"{value:.3g}" if value < 100 else f"{value:.0f}"


def clock(value: float) -> str:
    """Seconds as H:MM:SS."""
    whole = int(value)
    return f"{whole // 3600}:{whole // 60 % 60:02d}:{whole % 60:02d}"


def print_result(result) -> None:
    console = Console()
    table = Table(title="tdterm train", show_header=False)
    c = result.config
    table.add_row("run", f"{c['algorithm']} / {c['handler']} / {c['task']} / {c['sign']} / seed {c['seed']}")
    table.add_row("status", result.status)
    if result.status == "diverged":
        table.add_row("diverged", f"episode {result.diverged_episode}: {result.diverged_reason}")
    median = "—" if result.test_median is None else f"{result.test_median:.2f}"
    table.add_row("test median", f"{median} over {len(result.test_returns)} test episodes")
    if result.test_returns:
        table.add_row("test returns", summarize_returns(result.test_returns))
    table.add_row("episodes", str(result.episodes))
    table.add_row("env steps", str(result.env_steps))
    table.add_row("train seconds", seconds(result.train_seconds))
    curve = result.learning_curve
    tail = curve[-10:]
    table.add_row(f"training returns (last {len(tail)} of {len(curve)})", ", ".join(f"{r:.1f}" for r in tail))
    table.add_row("code version", result.code_version)
    console.print(table)


class GridReporter:
    """Live grid progress: the grid (done/running/failed, ETA) and each running run's progress.

    A run ends at its episode budget or its env-step budget, whichever comes first, so its bar
    shows the larger of the two fractions (the one that binds), with both counts beside it."""

    SCALE = 1000  # a run's bar counts thousandths of its budget

    def __init__(self, store):
        self.store = store
        self.bars = Progress(*progress_columns(), console=err_console, transient=False, refresh_per_second=4)
        self.grid_task = None
        self.run_tasks: dict[int, int] = {}
        self.budgets: dict[int, tuple[int, int | None, int]] = {}  # episodes, max steps, attempt
        self.labels: dict[int, str] = {}
        # Without a terminal (a log file, nohup, a cluster job) the live bars are drawn once at
        # the end: a line per finished run says how far the grid is meanwhile.
        self.log_lines = not err_console.is_terminal
        self.started_at = time.monotonic()
        self.last_counts: dict | None = None
        self.finished_before = 0  # runs finished when this driver started (its pace counts the others)

    def __enter__(self):
        self.bars.__enter__()
        counts = self.store.counts()
        self.finished_before = counts["done"] + counts["failed"]
        self.grid_task = self.bars.add_task("grid", total=sum(counts.values()), info="", count="")
        self.counts(counts)
        return self

    def __exit__(self, *exc):
        self.bars.__exit__(*exc)

    def started(self, run) -> None:
        sign = {"positive": "pos", "negative": "neg", "original": "orig"}.get(run.reward_sign, run.reward_sign)
        label = f"  run {run.id} {run.algorithm}/{run.handler} {run.task} {sign} s{run.seed}"
        self.labels[run.id] = label.strip()
        self.budgets[run.id] = (run.episodes_budget, run.max_steps, run.attempts)
        self.run_tasks[run.id] = self.bars.add_task(label, total=self.SCALE, count="0%", info="")
        self.progress(run.id, 0, 0)

    def progress(self, run_id: int, episodes: int, steps: int = 0) -> None:
        if run_id not in self.run_tasks:
            return
        budget, max_steps, attempt = self.budgets[run_id]
        fraction = episodes / budget if budget else 0.0
        info = f"ep {short_count(episodes)}/{short_count(budget)}"
        if max_steps:
            fraction = max(fraction, steps / max_steps)
            info += f" · {short_count(steps)}/{short_count(max_steps)} steps"
        if attempt > 1:
            info += f" · attempt {attempt}"
        fraction = min(fraction, 1.0)
        self.bars.update(
            self.run_tasks[run_id], completed=fraction * self.SCALE, count=f"{fraction * 100:.0f}%", info=info
        )

    def finished(self, run_id: int, status: str, detail: str = "") -> None:
        task = self.run_tasks.pop(run_id, None)
        self.budgets.pop(run_id, None)
        label = self.labels.pop(run_id, f"run {run_id}")
        if task is not None:
            self.bars.remove_task(task)
        if self.log_lines and status == "done":
            elapsed = time.monotonic() - self.started_at
            c = self.store.counts()
            total, finished = sum(c.values()), c["done"] + c["failed"]
            # What is left at the pace of this driver's own finished runs (the bar's ETA, in words).
            left = ""
            if self.finished_before < finished < total:
                pace = elapsed / (finished - self.finished_before)
                left = f" · ≈ {clock((total - finished) * pace)} left at this pace"
            err_console.print(
                f"{label}: done · grid {finished}/{total} finished, {c['running']} running, "
                f"{c['failed']} failed · {clock(elapsed)} elapsed{left}",
                markup=False,
                highlight=False,
                soft_wrap=True,
            )
        if status != "done":
            err_console.print(
                f"run {run_id}: {status}" + (f" ({detail})" if detail else ""), markup=False, highlight=False
            )

    def stopping(self, grace: float) -> None:
        err_console.print(
            f"stopping: each running run saves its checkpoint at its next episode end (at most {grace:.0f} s; "
            "Ctrl-C again stops at once, losing what each did since its last checkpoint)",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )

    def counts(self, counts: StatusCounts) -> None:
        if self.grid_task is None:
            return
        total = sum(counts.values())
        finished = counts["done"] + counts["failed"]
        self.bars.update(
            self.grid_task,
            total=total,
            completed=finished,
            count=f"{finished}/{total}",
            info=f"done {counts['done']} · running {counts['running']} · "
            f"pending {counts['pending']} · failed {counts['failed']}",
        )
