"""Rich progress and summaries for the CLI (on stderr, so stdout stays for results)."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

err_console = Console(stderr=True)


def train_with_progress(config):
    from tdterm.training import train

    columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("episodes · {task.fields[steps]} steps · last return {task.fields[ret]}"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    label = f"{config.algorithm}/{config.handler} {config.task} {config.sign} seed {config.seed}"
    with Progress(*columns, console=err_console, transient=False) as progress:
        bar = progress.add_task(label, total=config.episodes, steps=0, ret="—")

        def on_episode(episode: int, steps: int, ret: float) -> None:
            progress.update(bar, completed=episode, steps=steps, ret=f"{ret:.1f}")

        return train(config, progress=on_episode)


def print_result(result) -> None:
    from rich.table import Table

    console = Console()
    table = Table(title="tdterm run", show_header=False)
    c = result.config
    table.add_row("run", f"{c['algorithm']} / {c['handler']} / {c['task']} / {c['sign']} / seed {c['seed']}")
    table.add_row("status", result.status)
    if result.status == "diverged":
        table.add_row("diverged", f"episode {result.diverged_episode}: {result.diverged_reason}")
    median = "—" if result.test_median is None else f"{result.test_median:.2f}"
    table.add_row("test median", f"{median} over {len(result.test_returns)} test episodes")
    if result.test_returns:
        table.add_row("test returns", ", ".join(f"{r:.1f}" for r in result.test_returns))
    table.add_row("episodes", str(result.episodes))
    table.add_row("env steps", str(result.env_steps))
    table.add_row("train seconds", f"{result.train_seconds:.1f}")
    curve = result.learning_curve
    tail = curve[-10:]
    table.add_row(f"training returns (last {len(tail)} of {len(curve)})", ", ".join(f"{r:.1f}" for r in tail))
    table.add_row("code version", result.code_version)
    console.print(table)


class GridReporter:
    """Live grid progress: the grid (done/running/failed, ETA) and each running run's episodes."""

    def __init__(self, store):
        self.store = store
        self.bars = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
            console=err_console, transient=False, refresh_per_second=4)
        self.grid_task = None
        self.run_tasks: dict[int, int] = {}

    def __enter__(self):
        self.bars.__enter__()
        counts = self.store.counts()
        self.grid_task = self.bars.add_task("grid", total=sum(counts.values()), info="")
        self.counts(counts)
        return self

    def __exit__(self, *exc):
        self.bars.__exit__(*exc)

    def started(self, run) -> None:
        label = f"  run {run.id} {run.algorithm}/{run.handler} {run.task} {run.reward_sign} s{run.seed}"
        self.run_tasks[run.id] = self.bars.add_task(label, total=run.episodes_budget,
                                                        info=f"attempt {run.attempts}")

    def progress(self, run_id: int, episodes: int) -> None:
        if run_id in self.run_tasks:
            self.bars.update(self.run_tasks[run_id], completed=episodes)

    def finished(self, run_id: int, status: str) -> None:
        task = self.run_tasks.pop(run_id, None)
        if task is not None:
            self.bars.remove_task(task)
        if status != "done":
            err_console.print(f"run {run_id}: {status}")

    def counts(self, counts: dict) -> None:
        if self.grid_task is None:
            return
        total = sum(counts.values())
        self.bars.update(self.grid_task, total=total, completed=counts["done"] + counts["failed"],
                             info=f"done {counts['done']} · running {counts['running']} · "
                                  f"pending {counts['pending']} · failed {counts['failed']}")
