"""Runs in their own process: ``python -m tdterm.execution.worker SPEC.json``.

SPEC.json holds ``runs`` -- one entry per run, each with ``config`` (a RunConfig as a dict),
``result`` (where to write its result) and ``checkpoint`` -- and ``checkpoint_every``.
Several runs in one spec are seeds of one grid cell, trained together (stacked SAC).
Progress goes as JSON lines to the file descriptor named by ``--progress-fd``; stdout is
sent to stderr at once, because pybullet's C library writes to file descriptor 1 when it
loads.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def run_spec(spec: dict, progress_fd: int | None = None) -> list[dict]:
    """Train the spec's runs -- one, or several seeds of one cell together -- writing each
    run's result file the moment that run is done."""
    from tdterm.training import RunConfig, train_group

    members = spec["runs"]
    configs = [RunConfig.from_dict(m["config"]) for m in members]
    parent = os.getppid()
    progress_file = os.fdopen(progress_fd, "w", buffering=1) if progress_fd is not None else None

    def on_episode(member: int, episode: int, steps: int, ret: float) -> None:
        if os.getppid() != parent:  # the driver is gone: stop rather than run unobserved
            raise SystemExit(3)
        if progress_file is not None:
            progress_file.write(json.dumps({"member": member, "episode": episode, "steps": steps}) + "\n")

    def on_result(member: int, result) -> None:
        entry = members[member]
        if entry.get("result"):
            _write_atomic(Path(entry["result"]), json.dumps(result.to_dict()))
        checkpoint = entry.get("checkpoint")
        if checkpoint and Path(checkpoint).exists():
            Path(checkpoint).unlink()

    checkpoints = [Path(m["checkpoint"]) if m.get("checkpoint") else None for m in members]
    results = train_group(configs, progress=on_episode, checkpoint_paths=checkpoints,
                          checkpoint_every=int(spec.get("checkpoint_every") or 0), on_result=on_result)
    return [r.to_dict() for r in results]


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("spec", type=Path)
    parser.add_argument("--progress-fd", type=int)
    args = parser.parse_args()
    sys.stdout.flush()
    os.dup2(2, 1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    run_spec(json.loads(args.spec.read_text()), args.progress_fd)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
