"""Live TensorBoard event files of a run's per-episode diagnostics (the ``tensorboard`` extra).

``tdterm run --tensorboard DIR`` and ``tdterm train --tensorboard DIR`` write one folder per
run, named by its grid point (:func:`run_folder`), so that ``tensorboard --logdir DIR`` shows a
grid while it trains. Each episode's row of :mod:`tdterm.core.diagnostics` becomes scalars under
``episode/`` (x: the episode) and ``env_steps/`` (x: the env steps). The results database
stays the record of truth; these files are for watching.
"""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Sequence
from pathlib import Path

from tdterm.core.runs import run_key

__all__ = [
    "EXTRA_HINT",
    "RunWriters",
    "available",
    "run_folder",
]

EXTRA_HINT = "TensorBoard logs need the 'tensorboard' extra: pip install 'tdterm[tensorboard]'"


def available() -> bool:
    """Whether the writer's package is installed (checked without importing torch)."""

    return importlib.util.find_spec("tensorboard") is not None


def run_folder(config) -> str:
    """``ALGO-TASK-SIGN-HANDLER-seedN-HASH``: one grid point; HASH, the first 8 characters of
    its stored ``config_hash``, tells sweeps apart."""

    name = f"{config.algorithm}-{config.task}-{config.sign}-{config.handler}-seed{config.seed}"
    return re.sub(r"[^A-Za-z0-9_.=-]", "_", name) + "-" + run_key(config)[-1][:8]


class RunWriters:
    """One ``SummaryWriter`` per member of a training group."""

    def __init__(self, root: Path, configs: Sequence):
        try:
            from torch.utils.tensorboard import SummaryWriter  # noqa: PLC0415  (torch loads on first use)
        except ImportError as exc:  # torch's writer needs the tensorboard package
            raise ImportError(EXTRA_HINT) from exc
        self.writers: list[SummaryWriter | None] = [
            SummaryWriter(str(Path(root) / run_folder(c)), flush_secs=10) for c in configs
        ]

    def write(self, m: int, row: dict) -> None:
        writer = self.writers[m]
        if writer is None:
            return
        episode, steps = row["episode"], row["env_steps"]
        for name, value in row.items():
            if name in ("episode", "env_steps") or value is None:
                continue
            writer.add_scalar(f"episode/{name}", value, episode)
            writer.add_scalar(f"env_steps/{name}", value, steps)

    def close(self, m: int) -> None:
        writer = self.writers[m]
        if writer is not None:
            writer.close()
            self.writers[m] = None
