"""One run in its own process: ``python -m tdterm.execution.worker SPEC.json``.

SPEC.json holds ``config`` (a RunConfig as a dict), ``result`` (where to write the result),
``checkpoint`` and ``checkpoint_every``. Progress goes as JSON lines to the file descriptor
named by ``--progress-fd``; stdout is sent to stderr at once, because pybullet's C library
writes to file descriptor 1 when it loads.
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


def run_spec(spec: dict, progress_fd: int | None = None) -> dict:
    from tdterm.training import RunConfig, train

    config = RunConfig.from_dict(spec["config"])
    parent = os.getppid()
    progress_file = os.fdopen(progress_fd, "w", buffering=1) if progress_fd is not None else None

    def on_episode(episode: int, steps: int, ret: float) -> None:
        if os.getppid() != parent:  # the driver is gone: stop rather than run unobserved
            raise SystemExit(3)
        if progress_file is not None:
            progress_file.write(json.dumps({"episode": episode, "steps": steps}) + "\n")

    checkpoint = Path(spec["checkpoint"]) if spec.get("checkpoint") else None
    result = train(config, progress=on_episode, checkpoint_path=checkpoint,
                   checkpoint_every=int(spec.get("checkpoint_every") or 0)).to_dict()
    if spec.get("result"):
        _write_atomic(Path(spec["result"]), json.dumps(result))
    if checkpoint is not None and checkpoint.exists():
        checkpoint.unlink()
    return result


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
