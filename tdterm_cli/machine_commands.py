"""``tdterm calibrate``: this machine's rates for the estimates; and the estimates' one way of
getting them (measured on first need, where this CPU has none)."""

from __future__ import annotations

import os

import typer

from tdterm.core.machine import bf16_speedup
from tdterm.grids.calibrate import busy, cache_path, cached, current_load
from tdterm.grids.calibrate import calibrate as measure
from tdterm.grids.calibrate import clear as forget
from tdterm.grids.estimate import rates

# TDTERM_AUTO_CALIBRATE=0: estimates from the rates at hand, never a measurement on first need.
AUTO_ENV = "TDTERM_AUTO_CALIBRATE"


def calibrate(
    workers: int = typer.Option(2, "--workers", min=1, help="Measure this many tasks at once (as a grid runs)."),
    show: bool = typer.Option(False, "--show", help="Show this CPU's cached rates, when and under what load."),
    clear: bool = typer.Option(False, "--clear", help="Forget this CPU's cached rates."),
) -> None:
    """Measure what a run of each task costs on this CPU (PPO; SAC stacked 8 at the precision
    'auto' resolves to here, and fp32 one a process), two at once as a grid runs them, in about
    2 minutes; cached per CPU (with the code version and the machine's load it was measured
    under) for --list-presets, status and the run header."""

    if show or clear:
        _show_or_clear(show, clear)
        return
    busy = busy_line()
    if busy:
        typer.echo(f"note: {busy}: measuring takes longer; the rates are CPU time, which the other work does not "
                   "lengthen", err=True)  # fmt: skip
    speedup = bf16_speedup(refresh=True)
    typer.echo(f"bf16 matrix products on this CPU: {speedup:.2f}x fp32's speed (measured)", err=True)
    doc = _measure(workers)
    _print_rates(doc)
    rates.cache_clear()
    typer.echo(f"calibrated in {doc['seconds']:.0f} s: {cache_path()}", err=True)


def _show_or_clear(show: bool, clear: bool) -> None:
    if show:
        doc = cached()
        if doc is None:
            typer.echo(f"no rates cached for this CPU ({cache_path()}): tdterm calibrate measures them")
        else:
            load = doc.get("load")
            said = "unknown" if load is None else f"{load:.1f} on {doc.get('cores', '?')} cores"
            typer.echo(f"{cache_path()}: measured on {doc.get('cpu', '?')} at {doc.get('measured_at', '?')} with code "
                       f"{doc.get('code_version', '?')}, in {doc.get('seconds', '?')} s; load as it began: {said}"
                       f"{' (busy: the rates may be low)' if doc.get('busy') and doc.get('clock') != 'cpu' else ''}"
                       f"{'; CPU time' if doc.get('clock') == 'cpu' else '; wall time'}")  # fmt: skip
            _print_rates(doc)
    if clear:
        typer.echo("cleared this CPU's rates" if forget() else "no rates cached for this CPU", err=True)


def _print_rates(doc: dict) -> None:
    for task, r in doc["tasks"].items():
        stacked = next((v for k, v in r.items() if k.endswith("-x8")), None)
        line = f"{task:16s} PPO {r['ppo']['train_steps_per_s']:7.0f} steps/s" if "ppo" in r else f"{task:16s}"
        if stacked:
            line += (
                f" | SAC {doc.get('precision', '?')} x8 {1 / stacked['update_s_per_step']:5.0f} update-steps/s a run"
            )
        if "sac-fp32-x1" in r:
            line += f" | SAC fp32 x1 {1 / r['sac-fp32-x1']['update_s_per_step']:5.0f} update-steps/s"
        typer.echo(line)


def _measure(workers: int) -> dict:
    return measure(workers=workers, on_task=lambda task, _: typer.echo(f"  measured {task}", err=True))


def busy_line() -> str:
    """Why a measurement now would be slow, or "": other work keeping at least half of this
    machine's cores busy (the processes that want a core now, current_load)."""

    load = current_load()
    if not busy(load):
        return ""
    return f"this machine is busy ({load:.1f} other processes running on {os.cpu_count() or 1} cores)"


def ensure_rates(*, reason: str) -> None:
    """Calibrate now where this CPU has no rates (unless $TDTERM_AUTO_CALIBRATE is 0), or only
    wall-clock ones measured while the machine was busy (they undercount it) -- the rates are
    CPU time, so a busy machine slows the measurement, not the rates; a calibration that fails
    leaves the shipped rates, with a warning."""

    doc = cached()
    if os.environ.get(AUTO_ENV, "1") == "0" or (doc is not None and (doc.get("clock") == "cpu" or not doc.get("busy"))):
        return
    busy = busy_line()
    if doc is not None and busy:  # wall-clock rates taken busy: measured again once it is idle
        typer.echo(f"not calibrating again: {busy} (tdterm calibrate measures in CPU time)", err=True)
        return
    typer.echo(
        f"calibrating: {reason} needs this CPU's rates"
        + (", last measured in wall time while the machine was busy" if doc is not None else ", measured once per CPU")
        + f" (about 2 minutes{', longer: ' + busy if busy else ''}; tdterm calibrate)",
        err=True,
    )
    try:
        _measure(min(2, os.cpu_count() or 1))
    except (RuntimeError, OSError) as exc:
        typer.echo(f"warning: calibration failed ({exc}); estimating from the shipped rates", err=True)
    rates.cache_clear()
