"""A training process's set-up: what every process that trains does first -- a grid's worker,
`tdterm train`, `tdterm verify`, a benchmark -- so that its numbers and its speed do not depend
on which one it is. (Flushing subnormals changes arithmetic: a process that trained without it
would give other numbers, which is why the training loop calls :func:`prepare_process` itself
rather than leaving it to the worker.)"""

from __future__ import annotations

import sys

__all__ = ["module_command", "prepare_process", "tune_malloc"]


def module_command(module: str, *args: str) -> list[str]:
    """The command line of a child Python process that runs ``module`` of tdterm: every child
    tdterm starts (a grid's worker, calibration's measurements) is started from it. ``-P``
    (Python 3.11+) keeps the working folder off ``sys.path``, so a ``tdterm/`` folder there (a
    checkout, or one planted beside a database) is never imported in place of the package."""
    safe = ["-P"] if sys.version_info >= (3, 11) else []
    return [sys.executable, *safe, "-m", module, *args]


def prepare_process() -> None:
    """One torch thread and one BLAS thread, glibc's freed memory kept, subnormals flushed to 0.
    Idempotent."""
    import torch
    from threadpoolctl import threadpool_limits

    tune_malloc()
    torch.set_num_threads(1)
    # NumPy's BLAS (acting, PPO's minibatches) too: by default it keeps a thread per core.
    # (Start the process with OMP_NUM_THREADS=1 as well, as the CLI and the grid's workers
    # do: a SAC update ran 8-12% slower without it, even with both limits set here.)
    threadpool_limits(1, user_api="blas")
    # Subnormal floats (Adam's second moments of tiny gradients) cost x86 cores a microcode
    # assist per operation: measured, fused Adam took 4x longer on a SAC run. Flush them to 0.
    torch.set_flush_denormal(True)


_MALLOC_TUNED = False


def tune_malloc() -> None:
    """Keep freed memory in the process instead of returning it to the kernel (glibc).

    An update allocates and frees activation tensors of a few MB each; above glibc's default
    mmap threshold each one is a fresh mmap whose pages fault in again on first touch.
    Measured on one SAC update: 15% of its time. A no-op where glibc is absent."""
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return
    _MALLOC_TUNED = True
    import ctypes  # noqa: PLC0415  (kept off the CLI's start-up path: every command imports this module)

    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD: glibc's largest (32 MiB on 64-bit)
        libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD
        libc.mallopt(-2, 64 << 20)  # M_TOP_PAD
    except (OSError, AttributeError):
        pass
