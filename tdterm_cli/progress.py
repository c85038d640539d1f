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
