"""What a run ran on: package versions, Python, CPU and OS, and the CPU's numeric facts
(:func:`tdterm.core.machine.numerics`), stored with each result; and what of it must be equal for
a re-run to give the same bits (:func:`bit_differences`)."""

from __future__ import annotations

import functools
import platform
import subprocess
from importlib import metadata
from pathlib import Path

from tdterm import __version__
from tdterm.core.machine import cpu_model, numerics

__all__ = ["PACKAGES", "bit_differences", "code_version", "provenance"]

# The distributions whose versions decide a run's numbers (None where not installed).
PACKAGES = (
    "tdterm",
    "torch",
    "numpy",
    "gymnasium",
    "mujoco",
    "pybullet",
    "pybullet-envs-gymnasium",
    "dm-control",
    "shimmy",
)


def _version(name: str):
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


@functools.lru_cache(maxsize=1)
def _cached() -> tuple:
    return (
        tuple((name, _version(name)) for name in PACKAGES),
        platform.python_version(),
        cpu_model(),
        platform.platform(),
    )


def provenance() -> dict:
    packages, python, cpu, system = _cached()
    return {"python": python, "packages": dict(packages), "cpu": cpu, "os": system, "numerics": numerics()}


def bit_differences(then: dict | None, now: dict) -> list[str]:
    """What differs between the provenance a run was made with and ``now`` that can change its
    numbers: the versions of :data:`PACKAGES` (tdterm's own code is what a re-run checks, so
    not it) and the CPU's numeric facts. A run stored before those facts were recorded is
    judged by its CPU's model name. Empty: a re-run here is expected to give the same bits."""
    if not isinstance(then, dict):
        return ["no provenance stored"]
    out = []
    old, new = then.get("packages") or {}, now.get("packages") or {}
    for name in PACKAGES:
        if name != "tdterm" and old.get(name) != new.get(name):
            out.append(f"{name} {old.get(name)} then, {new.get(name)} now")
    old_n, new_n = then.get("numerics"), now.get("numerics") or {}
    if isinstance(old_n, dict):
        for key in ("torch_cpu_capability", "numpy_blas"):
            if old_n.get(key) != new_n.get(key):
                out.append(f"{key} {old_n.get(key)} then, {new_n.get(key)} now")
        gone = sorted(set(old_n.get("cpu_flags") or []) - set(new_n.get("cpu_flags") or []))
        added = sorted(set(new_n.get("cpu_flags") or []) - set(old_n.get("cpu_flags") or []))
        if gone or added:
            out.append("CPU flags " + ", ".join([f"{f} then only" for f in gone] + [f"{f} now only" for f in added]))
    elif then.get("cpu") != now.get("cpu"):
        out.append(f"CPU {then.get('cpu')!r} then, {now.get('cpu')!r} now (no numeric facts stored then)")
    return out


def code_version() -> str:
    """The package version and, where the source is a git checkout, its commit (``.dirty``
    when tracked code -- the packages (their migrations too), pyproject.toml -- differs from it), so that
    every stored result names its code. Data files (a results database in the tree) do not
    count."""
    root = Path(__file__).resolve().parents[2]  # tdterm/core/provenance.py -> the checkout
    if not (root / ".git").exists():
        return __version__
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
        dirty = subprocess.run(
            [
                "git",
                "-C",
                str(root),
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
                "tdterm",
                "tdterm_cli",
                "pyproject.toml",
            ],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return __version__
    if not commit:
        return __version__
    return f"{__version__}+{commit}" + (".dirty" if dirty else "")
