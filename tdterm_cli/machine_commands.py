"""``tdterm calibrate``: this machine's rates for the estimates; and the estimates' one way of
getting them (measured on first need, where this CPU has none)."""

from __future__ import annotations

import os

import typer

# TDTERM_AUTO_CALIBRATE=0: estimates from the rates at hand, never a measurement on first need.
AUTO_ENV = "TDTERM_AUTO_CALIBRATE"


def calibrate(
    workers: int = typer.Option(2, "--workers", min=1, help="Measure this many tasks at once (as a grid runs)."),
) -> None:
    """Measure what a run of each task costs on this CPU (PPO; SAC stacked 8 at the precision
    'auto' resolves to here, and fp32 one a process), two at once as a grid runs them, in about
    2 minutes; cached per CPU and code version for --list-presets, status and the run header."""
    from tdterm.calibrate import cache_path
    from tdterm.estimate import rates
    from tdterm.machine import bf16_speedup

    busy = busy_line()
    if busy:
        typer.echo(f"warning: {busy}; the rates measured now will be low", err=True)
    speedup = bf16_speedup(refresh=True)
    typer.echo(f"bf16 matrix products on this CPU: {speedup:.2f}x fp32's speed (measured)", err=True)
    doc = _measure(workers)
    for task, r in doc["tasks"].items():
        stacked = next(v for k, v in r.items() if k.endswith("-x8"))
        typer.echo(
            f"{task:16s} PPO {r['ppo']['train_steps_per_s']:7.0f} steps/s | SAC {doc['precision']} x8 "
            f"{1 / stacked['update_s_per_step']:5.0f} update-steps/s a run | SAC fp32 x1 "
            f"{1 / r['sac-fp32-x1']['update_s_per_step']:5.0f} update-steps/s"
        )
    rates.cache_clear()
    typer.echo(f"calibrated in {doc['seconds']:.0f} s: {cache_path()}", err=True)


def _measure(workers: int) -> dict:
    from tdterm.calibrate import calibrate as measure

    return measure(workers=workers, on_task=lambda task, _: typer.echo(f"  measured {task}", err=True))


def busy_line() -> str:
    """Why a measurement now would be slow, or "": other work keeping at least half of this
    machine's cores busy (its 1-minute load average)."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        return ""
    cores = os.cpu_count() or 1
    if load < max(0.5 * cores, 1.0):
        return ""
    return f"this machine is busy (load average {load:.1f} on {cores} cores)"


def ensure_rates(*, reason: str) -> None:
    """Calibrate now where this CPU has no rates for this code (unless $TDTERM_AUTO_CALIBRATE
    is 0, or the machine is busy: rates measured beside other work would be cached as this
    CPU's and undercount it); a calibration that fails leaves the shipped rates, with a warning."""
    from tdterm.calibrate import cached
    from tdterm.estimate import rates

    if cached() is not None or os.environ.get(AUTO_ENV, "1") == "0":
        return
    busy = busy_line()
    if busy:
        typer.echo(f"not calibrating: {busy}; estimating from the shipped rates (tdterm calibrate when idle)", err=True)
        return
    typer.echo(
        f"calibrating: {reason} needs this CPU's rates, measured once per CPU and code version "
        "(about 2 minutes; tdterm calibrate)",
        err=True,
    )
    try:
        _measure(min(2, os.cpu_count() or 1))
    except (RuntimeError, OSError) as exc:
        typer.echo(f"warning: calibration failed ({exc}); estimating from the shipped rates", err=True)
    rates.cache_clear()
