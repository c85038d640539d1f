"""One stored run: ``tdterm status --run ID`` shows it whole, ``tdterm evaluate`` reruns its
saved policy (and films it)."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import typer

from tdterm.core.runs import MAX_SEED
from tdterm.core.task_table import MissingExtraError
from tdterm_cli.common import AllowPlugins, Db, check_out, consent_to_plugins, fail, open_store, printable, replacing

VIDEO_FPS = 30
VIDEO_HINT = "--video needs the 'video' extra: pip install 'tdterm[video]' (imageio with imageio-ffmpeg)"


def _get_run(store, run_id: int):
    try:
        run = store.run(run_id)
    except ValueError as exc:  # a malformed row: named, not a traceback
        raise fail(printable(str(exc)))
    if run is None:
        raise fail(f"no run {run_id} in {store.display_url}")
    return run


def _policy_saved(store, run_id: int):
    try:
        return store.policy(run_id) is not None
    except ValueError:
        return "malformed (not bytes)"


def run_record(store, run) -> dict:
    """Everything stored of a run but its curves and diagnostics' points."""
    diagnostics = run.diagnostics or {}
    return {
        "id": run.id,
        "grids": [printable(str(g.name)) for g in store.run_grids(run.id)],
        "algorithm": run.algorithm,
        "handler": run.handler,
        "task": run.task,
        "sign": run.reward_sign,
        "seed": run.seed,
        "config_hash": run.config_hash,
        "status": run.status,
        "attempts": run.attempts,
        "budget": {"episodes": run.episodes_budget, "max_steps": run.max_steps, "test_episodes": run.test_episodes},
        "config": run.config,
        "hyperparameters": run.hyperparameters,
        "code_version": run.code_version,
        "timings": {
            "started_at": run.started_at.isoformat() if run.started_at else None,
            "finished_at": run.finished_at.isoformat() if run.finished_at else None,
            "train_seconds": run.train_seconds,
        },
        "result": {
            "test_median": run.test_median,
            "episodes": run.episodes,
            "env_steps": run.env_steps,
            "diverged_episode": run.diverged_episode,
            "diverged_reason": run.diverged_reason,
            "resumed_from_episode": run.resumed_from_episode,
            "seed_group": run.seed_group,
        },
        "handler_source": run.handler_source,
        "provenance": run.provenance,
        "diagnostics": {"episodes": diagnostics.get("episodes"), "metrics": list(diagnostics.get("columns", {}))},
        "policy_saved": _policy_saved(store, run.id),
        "error_tail": run.error_tail,
    }


def show_run(store, run_id: int, *, as_json: bool) -> None:
    record = run_record(store, _get_run(store, run_id))
    if as_json:
        typer.echo(json.dumps(record, default=str))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"run {run_id} in {store.display_url}", show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value", overflow="fold")
    for key, value in record.items():
        if isinstance(value, dict):
            text = "\n".join(f"{k}: {v}" for k, v in value.items() if k != "packages")
            if key == "provenance" and value:
                text += "\n" + ", ".join(f"{k} {v}" for k, v in value.get("packages", {}).items() if v)
            value = text
        table.add_row(key, "" if value is None else printable(str(value)))
    Console().print(table)


def evaluate(
    db: Db = "experiments.db",
    run_id: int = typer.Option(..., "--run", help="The run's id (tdterm status, tdterm export)."),
    episodes: int | None = typer.Option(None, "--episodes", help="Episodes (default: the run's test episodes)."),
    seed: int | None = typer.Option(
        None, "--seed", help="Seed the episodes from this seed (default: the run's, as its test did)."
    ),
    video: Path | None = typer.Option(None, "--video", help="Write an MP4 of the first episode (off-screen)."),
    frames: int | None = typer.Option(None, "--frames", help="Film at most N frames (default: the whole episode)."),
    deterministic: bool = typer.Option(
        True, "--deterministic/--stochastic", help="The mean action (as the test) or samples of the policy."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    allow_plugins: AllowPlugins = None,
) -> None:
    """Rerun a stored run's saved policy: its returns and their median (on the run's own test
    seeds it gives the stored test median exactly), optionally filmed."""
    if episodes is not None and episodes < 1:
        raise fail(f"--episodes must be at least 1, got {episodes}")
    if frames is not None and frames < 1:
        raise fail(f"--frames must be at least 1, got {frames}")
    if seed is not None:
        if not 0 <= seed <= MAX_SEED:
            raise fail(f"--seed must be an integer in [0, {MAX_SEED}] (what a run's seed can be), got {seed}")
    if video is not None:
        # Checked before any episode runs: a name that cannot take an MP4 fails at once.
        if str(video) in ("", ".") or video.is_dir() or video.suffix.lower() != ".mp4":
            raise fail(f"--video must name an .mp4 file, got {str(video)!r}")
        check_out(video, "--video")

        if importlib.util.find_spec("imageio") is None or importlib.util.find_spec("imageio_ffmpeg") is None:
            raise fail(VIDEO_HINT)
        if video.parent and not video.parent.exists():
            raise fail(f"the folder of --video {str(video)!r} does not exist")
        # MuJoCo (and dm_control) render off-screen through EGL here; set before they load.
        os.environ["MUJOCO_GL"] = os.environ.get("TDTERM_MUJOCO_GL", "egl")
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    store = open_store(db, must_exist=True, allow_empty=False)
    run = _get_run(store, run_id)
    try:
        data = store.policy(run_id)
    except ValueError as exc:
        raise fail(str(exc))
    if data is None:
        why = "it has not finished" if run.status != "done" else "it was stored before policies were saved"
        raise fail(f"run {run_id} has no saved policy ({why})")
    from tdterm.train.evaluation import evaluate_stored, write_video  # noqa: PLC0415  (loads numpy on first use)

    consent_to_plugins(allow_plugins, [run.config], [run.id])
    try:
        done = evaluate_stored(data, run.config, episodes=episodes, seed=seed, deterministic=deterministic,
                               film=video is not None, max_frames=frames)  # fmt: skip
    except (MissingExtraError, ValueError, TypeError, KeyError) as exc:  # a plug-in, a config this code refuses
        raise fail(f"run {run_id}: {exc}")
    returns, median, shots = done.returns, done.median, done.frames
    if video is not None:
        with replacing(video) as tmp:
            try:
                write_video(tmp, shots, fps=VIDEO_FPS)
            except ValueError as exc:
                raise fail(str(exc))
    if as_json:
        out = {"run": run_id, "returns": returns, "median": median, "stored_test_median": run.test_median}
        if video is not None:
            out["video"] = {"path": str(video), "frames": len(shots)}
        typer.echo(json.dumps(out))
        return
    typer.echo(f"run {run_id} {run.algorithm}/{run.handler} {run.task} {run.reward_sign} seed {run.seed}")
    typer.echo("returns: " + " ".join(f"{r:.1f}" for r in returns))
    line = f"median {median:.4f} over {len(returns)} episodes"
    if done.own_test_episodes and run.test_median is not None:
        line += f" (stored test median {run.test_median:.4f}: {'the same' if median == run.test_median else 'DIFFERS'})"
    typer.echo(line)
    if video is not None:
        typer.echo(f"video: {video} ({len(shots)} frames of the first episode)")
