"""What this machine's CPU decides: which instruction sets its kernels run (the facts that
decide whether two runs can agree bit for bit), and whether its bf16 matrix products are
faster than fp32 ones (what ``precision = "auto"`` resolves by).

Torch-free at import. The facts need torch and threadpoolctl, imported when asked; the bf16
probe (about a second) is cached per CPU model, CPU flags and torch version in
:func:`cache_dir`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import platform
import stat
import time
from importlib import metadata
from pathlib import Path

__all__ = [
    "BF16_MIN_SPEEDUP",
    "NUMERIC_FLAGS",
    "bf16_speedup",
    "cache_dir",
    "cpu_flags",
    "cpu_model",
    "numerics",
    "resolve_precision",
    "write_json",
]

# The CPU flags that pick a kernel somewhere below torch, NumPy or a simulator: a run made
# where one of these differs runs other instructions (AVX-512 and AMX Intel against AVX2-only
# AMD: the case that made every shipped run of a Xeon differ on an EPYC).
NUMERIC_FLAGS = (
    "avx2",
    "fma",
    "avx512f",
    "avx512bw",
    "avx512vl",
    "avx512_vnni",
    "avx512_bf16",
    "amx_tile",
    "amx_bf16",
)
# bf16 is chosen only where its products are measured at least this much faster than fp32's:
# a margin over the probe's noise (an AMX Xeon measures several times; an AVX2-only EPYC
# 1/50).
BF16_MIN_SPEEDUP = 1.2
# TDTERM_BF16=fast|slow decides without the probe (a cluster whose nodes are known, tests).
BF16_ENV = "TDTERM_BF16"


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


def cache_dir() -> Path:
    """Where tdterm keeps what it measured about this machine: $TDTERM_CACHE_DIR, else
    $XDG_CACHE_HOME/tdterm, else ~/.cache/tdterm."""
    explicit = os.environ.get("TDTERM_CACHE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tdterm"


@functools.lru_cache(maxsize=1)
def cpu_flags() -> tuple[str, ...]:
    """The flags of :data:`NUMERIC_FLAGS` this CPU has (Linux's /proc/cpuinfo; empty elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    return tuple(flag for flag in NUMERIC_FLAGS if flag in have)
    except OSError:
        pass
    return ()


@functools.lru_cache(maxsize=1)
def numerics() -> dict:
    """The facts that decide a run's bits beside the package versions: the CPU flags, torch's
    CPU capability (the ATen kernels it dispatches to: AVX512, AVX2, DEFAULT) and NumPy's BLAS
    library with the kernel it picked (threadpoolctl)."""
    out: dict = {"cpu_flags": list(cpu_flags())}
    try:
        import torch

        out["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    except Exception:  # torch without the call: an older build
        out["torch_cpu_capability"] = None
    out["numpy_blas"] = _numpy_blas()
    return out


def _numpy_blas() -> str | None:
    try:
        import numpy  # noqa: F401  (loads its BLAS, which threadpoolctl then finds)
        from threadpoolctl import threadpool_info
    except ImportError:
        return None
    for info in threadpool_info():
        if info.get("user_api") == "blas" and "numpy" in str(info.get("filepath", "")):
            return " ".join(str(info.get(k)) for k in ("internal_api", "version", "architecture") if info.get(k))
    return None


def _probe_key() -> str:
    try:
        torch_version = metadata.version("torch")  # torch-free: a cached answer imports nothing
    except metadata.PackageNotFoundError:
        torch_version = None
    blob = json.dumps([cpu_model(), list(cpu_flags()), torch_version])
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _measure(size: int = 256, seconds: float = 0.25) -> float:
    """fp32 time over bf16 time of one ``size`` x ``size`` matrix product on one thread (the
    shape of SAC's default layers and batch)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g = torch.Generator().manual_seed(0)
        a, b = torch.randn(size, size, generator=g), torch.randn(size, size, generator=g)
        per = {}
        for dtype in (torch.float32, torch.bfloat16):
            x, y = a.to(dtype), b.to(dtype)
            x @ y  # warm-up: the kernel's first call pays its dispatch and packing
            n, start = 0, time.perf_counter()
            while n < 3 or time.perf_counter() - start < seconds:
                x @ y
                n += 1
            per[dtype] = (time.perf_counter() - start) / n
        return per[torch.float32] / per[torch.bfloat16]
    finally:
        torch.set_num_threads(threads)


def bf16_speedup(*, refresh: bool = False) -> float:
    """How many times faster this CPU's bf16 matrix products are than fp32's (below 1: slower),
    measured once per CPU model, flags and torch version and cached; $TDTERM_BF16 (``fast`` or
    ``slow``) answers without measuring."""
    forced = os.environ.get(BF16_ENV, "").strip().lower()
    if forced in ("fast", "slow"):
        return 10.0 if forced == "fast" else 0.1
    if forced:
        raise ValueError(f"{BF16_ENV} must be 'fast' or 'slow', got {forced!r}")
    path = cache_dir() / f"bf16-probe-{_probe_key()}.json"
    if not refresh:
        doc = read_cache(path)
        value = doc.get("speedup") if doc else None
        # A speed-up no CPU has (or not a number at all) is not believed: measured again.
        if isinstance(value, (int, float)) and not isinstance(value, bool) and MIN_PLAUSIBLE <= value <= MAX_PLAUSIBLE:
            return float(value)
    speedup = _measure()
    write_json(path, {"speedup": speedup, "cpu": cpu_model(), "cpu_flags": list(cpu_flags())})
    return speedup


def resolve_precision(requested: str, speedup: float | None = None) -> str:
    """``fp32`` or ``bf16`` for a requested precision: ``auto`` is bf16 where this CPU's bf16
    products measured at least :data:`BF16_MIN_SPEEDUP` times faster than fp32's (``speedup``,
    or :func:`bf16_speedup` when not given), fp32 elsewhere."""
    if requested != "auto":
        return requested
    if speedup is None:
        speedup = bf16_speedup()
    return "bf16" if speedup >= BF16_MIN_SPEEDUP else "fp32"


# The bf16 speed-ups a cached probe may say (AMX measured about 4-8x, AVX2-only CPUs 0.02x):
# outside them the cache is taken for damaged or planted and the probe runs again.
MIN_PLAUSIBLE, MAX_PLAUSIBLE = 1e-3, 32.0
MAX_CACHE_BYTES = 1 << 20


def read_cache(path: Path) -> dict | None:
    """A cache file's JSON object, or None where there is none to believe: missing, not a
    regular file (a FIFO would block the read), over :data:`MAX_CACHE_BYTES`, not JSON, not
    an object, or holding a number that is not finite (``1e400``, ``NaN``). Cache contents are
    data: nothing in one is ever imported or run, and each reader checks its own fields."""

    try:
        info = path.stat()
        if not stat.S_ISREG(info.st_mode) or info.st_size > MAX_CACHE_BYTES:
            return None
        with open(path, "rb") as f:
            raw = f.read(MAX_CACHE_BYTES + 1)
        doc = json.loads(raw, parse_constant=lambda name: math.nan)
    except (OSError, ValueError, RecursionError):
        return None

    def finite(value, depth=0) -> bool:
        if depth > 16:
            return False
        if isinstance(value, float):
            return math.isfinite(value)
        if isinstance(value, dict):
            return all(finite(v, depth + 1) for v in value.values())
        if isinstance(value, list):
            return all(finite(v, depth + 1) for v in value)
        return True

    return doc if isinstance(doc, dict) and finite(doc) else None


def write_json(path: Path, doc: dict) -> None:
    """Write atomically (a temporary file renamed over the target); a cache that cannot be
    written is only not cached."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        os.replace(tmp, path)
    except OSError:
        pass
