"""What a run ran on: package versions, Python, CPU and OS (stored with each result)."""

from __future__ import annotations

import functools
import platform
from importlib import metadata

__all__ = ["PACKAGES", "cpu_model", "provenance"]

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


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux; else what platform says)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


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
    return {"python": python, "packages": dict(packages), "cpu": cpu, "os": system}
