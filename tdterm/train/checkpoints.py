"""A run's checkpoints: saved atomically at episode ends, loaded only as plain data
(``torch.load(..., weights_only=True)``), refused -- and moved aside -- when they are not the
run's own."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from tdterm.core.files import atomic_write, remove_stale_temps
from tdterm.core.runs import RunConfig

__all__ = ["load_checkpoint", "save_checkpoint"]


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` to ``path`` (write, fsync, rename): a kill mid-write leaves the previous
    checkpoint whole."""
    import torch  # noqa: PLC0415  (torch loads on first use)

    path = Path(path)
    path.parent.mkdir(exist_ok=True)  # its folder, never a chain of them
    # A kill mid-write leaves the previous checkpoint intact (and a temporary file that the
    # next load clears).
    atomic_write(path, lambda f: torch.save(state, f))


def load_checkpoint(path: Path, config: RunConfig) -> dict | None:
    """The state saved at ``path`` for ``config``, or None: no checkpoint there, or one that is
    refused, with one line on stderr (the run then starts from scratch, which gives the result
    of an uninterrupted run).

    Checkpoints are loaded with ``weights_only=True``: tensors, numbers, strings and plain
    containers only, so a crafted file in a shared checkpoint folder cannot run code. A refused
    file is renamed to ``NAME.refused`` for inspection, so it is read once, not every attempt.
    """
    import torch  # noqa: PLC0415  (torch loads on first use)

    path = Path(path)
    remove_stale_temps(path)
    if not path.exists():
        return None
    reason = None
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:  # an UnpicklingError for anything but plain data, or a corrupt file
        reason = f"not a tdterm checkpoint that loads without running code ({type(exc).__name__})"
    else:
        if not isinstance(state, dict) or state.get("config") != config.to_dict():
            reason = "it belongs to another run"
    if reason is None:
        return state
    refused = path.with_name(path.name + ".refused")
    try:
        os.replace(path, refused)
    except OSError:
        refused = path
    sys.stderr.write(f"tdterm: refused checkpoint {path}: {reason}; moved to {refused.name}, starting from scratch\n")
    sys.stderr.flush()
    return None
