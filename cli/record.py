"""``pplkit record``: roll out behaviour policies from a zoo and write a rollouts file."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from pplkit.cli.errors import on_interrupt, resume_argv
from pplkit.cli.policies import POLICY_HELP, policy_keys
from pplkit.envs import describe_env, has_success_signal, make_env
from pplkit.errors import PplkitError
from pplkit.oracle.zoo import load_zoo, off_target
from pplkit.record.journal import journal_dir
from pplkit.record.recorder import (
    RecordProgress,
    check_counts,
    random_behaviour,
    record_rollouts,
    scripted_behaviour,
    zoo_behaviours,
)
from pplkit.storage.rollouts import POLICY_KINDS

console = Console()
err_console = Console(stderr=True)
COMPRESSIONS = ("none", "gzip", "lzf")
DEFAULT_NOISE = 0.3  # CPL's rollout noise


def record(
    policies: list[str] = typer.Option(
        [], "--policy", "--policies", help=f"{POLICY_HELP}; 'random' = uniform actions; "
                                           "'scripted' = Meta-World's scripted expert with --noise. Required."),
    out: Path = typer.Option(..., "--out", "-o", help="Rollouts file to write (HDF5)."),
    zoo: Path | None = typer.Option(None, "--zoo", help="Policy zoo folder (from pplkit oracle train)."),
    episodes: int | None = typer.Option(None, "--episodes", help="Episodes per policy."),
    steps: int | None = typer.Option(
        None, "--steps", help="Instead of --episodes: at least this many steps per policy, in whole episodes."),
    kind: str = typer.Option(
        "sac", "--kind",
        help="Behaviour kind for zoo policies: sac | gaussian-noise | deterministic; scripted = only the scripted expert."),
    noise: float | None = typer.Option(
        None, "--noise", help=f"σ of --kind gaussian-noise and of the scripted expert (default {DEFAULT_NOISE}, CPL's)."),
    seed: int = typer.Option(0, "--seed", help="Seed of every random stream (envs, policy noise)."),
    max_episode_steps: int | None = typer.Option(None, "--max-episode-steps", help="Time limit per episode (default: the env's)."),
    num_envs: int = typer.Option(8, "--num-envs", help="Envs stepped together in this process, one batched forward per step."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted recording of --out (same arguments)."),
    compression: str = typer.Option("none", "--compression", help="HDF5 compression: none | gzip | lzf."),
    task: str | None = typer.Option(None, "--task", "--env", help="Environment, for --policy random without a zoo."),
    sim_state: bool = typer.Option(True, "--sim-state/--no-sim-state",
                                   help="Store each step's simulator state (MuJoCo envs), so steps can be restored and rendered."),
    render: int | None = typer.Option(
        None, "--render", help="Also render every step (and final observation) at this size in pixels, into frames/* of --out."),
    camera: str | None = typer.Option(None, "--camera", help="Camera of --render (default corner; Meta-World: corner, topview, …)."),
) -> None:
    """Record rollouts of behaviour policies, every step tagged with policy id and exact log-prob.

    Example: pplkit record --zoo zoo/ --policy 0.2,0.5 --kind gaussian-noise --episodes 100 --out rollouts.h5
    (a scripted expert beside them: --policy 0.2,0.5,scripted --noise 0.3; --policies is the same option)

    Example: pplkit record --policy scripted --env button-press-v3 --episodes 10 --render 64 --camera corner --out rollouts.h5
    """
    frames = None
    if camera is not None and render is None:
        raise PplkitError("--camera applies to --render", "add --render 64, or drop --camera")
    if render is not None:
        # The OpenGL backend must be chosen before anything imports MuJoCo (it is read once, at import).
        from pplkit.render.live import LiveFrames
        from pplkit.render.rollouts import settings_for

        if not sim_state:
            raise PplkitError("--render needs the simulator states (--no-sim-state drops them)", "drop --no-sim-state")
        frames = LiveFrames(settings_for(render, camera or "corner"))
    if kind not in POLICY_KINDS:
        raise PplkitError(f"unknown --kind {kind!r}", f"use one of {', '.join(POLICY_KINDS)}")
    keys = policy_keys(policies, required=True)
    if noise is not None and kind not in ("gaussian-noise", "scripted") and "scripted" not in keys:
        raise PplkitError(f"--noise applies to --kind gaussian-noise and the scripted expert, not {kind}",
                          "drop --noise or pass --kind gaussian-noise")
    sigma = DEFAULT_NOISE if noise is None else noise
    if not sigma > 0:
        raise PplkitError(f"--noise must be positive, got {sigma}", "pass e.g. --noise 0.3")
    if compression not in COMPRESSIONS:
        raise PplkitError(f"unknown --compression {compression!r}", f"use one of {', '.join(COMPRESSIONS)}")
    check_counts(episodes, steps, num_envs, seed)

    if zoo is None:
        others = [k for k in keys if k not in ("random", "scripted")]
        if others:
            raise PplkitError(f"policy {others[0]!r} needs a zoo", "pass --zoo DIR, or record --policy random --env TASK")
        if task is None:
            raise PplkitError(f"--policy {','.join(keys)} without --zoo needs an environment",
                              "pass --env TASK, e.g. --env button-press-v3")
        desc = describe_env(task)
        space = make_env(desc).action_space
        behaviours = [random_behaviour(space) if k == "random" else scripted_behaviour(desc, sigma, space) for k in keys]
    else:
        if not zoo.exists():
            raise PplkitError(f"zoo folder {zoo} does not exist", "pass the --out folder of pplkit oracle train")
        z = load_zoo(zoo)
        desc = z.env
        if task is not None and describe_env(task).env_id != desc.env_id:
            raise PplkitError(f"--env {task} differs from the zoo's environment {desc.env_id}",
                              "drop --env; zoo policies record on their own env")
        behaviours = zoo_behaviours(z, keys, kind=kind, sigma=sigma)
        for warning in off_target(z, keys):
            err_console.print(f"warning: {warning}", soft_wrap=True)

    if resume and not journal_dir(out).exists():
        err_console.print(f"no journal of an interrupted recording of {out}: recording from the start")
    on_interrupt(f"finished episodes are kept in {journal_dir(out)}", resume_argv())
    success_signal = has_success_signal(desc)
    total = episodes * len(behaviours) if episodes is not None else (steps * len(behaviours) if steps is not None else None)
    columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[rate]}"), TextColumn("{task.fields[success]}"), TimeElapsedColumn()]
    # The bar starts with the first episode, so that an input error shows as one clean line.
    bar = Progress(*columns, console=err_console)
    unit = "episodes" if episodes is not None else "steps"
    task_id = bar.add_task(f"record ({unit})", total=total, rate="", success="")
    started = False

    def on_progress(p: RecordProgress) -> None:
        nonlocal started
        if not started:
            bar.start()
            started = True
        done = p.episodes_done if p.episodes_total is not None else min(p.steps, p.steps_total or p.steps)
        rate = f"{p.steps_this_run / p.elapsed_s:,.0f} steps/s" if p.elapsed_s > 0 else ""
        if success_signal:
            success = "  ".join(f"{pid}: {s}/{n}" for pid, (n, s) in p.per_policy.items() if n)
        else:
            success = "  ".join(f"{pid}: {n} ep" for pid, (n, s) in p.per_policy.items() if n)
        bar.update(task_id, completed=done, rate=rate, success=success)

    try:
        result = record_rollouts(
            desc, behaviours, episodes=episodes, steps=steps, seed=seed, max_episode_steps=max_episode_steps,
            num_envs=num_envs, out=out, resume=resume, compression=None if compression == "none" else compression,
            progress=on_progress, sim_state=sim_state, frames=frames,
        )
        if started:
            bar.update(task_id, completed=total)
    finally:
        if started:
            bar.stop()

    table = Table(title=f"recorded {out}")
    for col in ("policy", "kind", "episodes", "steps", "success", "mean return", "mean log-prob"):
        table.add_column(col, justify="left" if col in ("policy", "kind") else "right", overflow="fold")
    for s in result.stats:
        table.add_row(s.id, s.kind, str(s.episodes), str(s.steps),
                      f"{s.success_rate:.2f}" if success_signal else "—", f"{s.mean_return:.1f}",
                      "—" if s.mean_log_prob != s.mean_log_prob else f"{s.mean_log_prob:.3f}")
    console.print(table)
    resumed = f", {result.resumed_episodes} episodes resumed from the journal" if result.resumed_episodes else ""
    if result.frames is not None:
        console.print(f"{result.frames.n_frames} frames of {render}×{render} (+ {result.rollouts.n_episodes} final) from camera "
                      f"{camera or 'corner'} in frames/* of {out} ({frames.settings.backend if frames else ''})", soft_wrap=True)
    console.print(f"{result.rollouts.n_episodes} episodes, {result.rollouts.n_steps} steps on {desc.env_id}; "
                  f"{result.recorded_steps} steps recorded now at {result.steps_per_s:,.0f} steps/s{resumed}; "
                  f"content sha256 {result.content_sha256[:16]}…")


def register(app: typer.Typer) -> None:
    """Add ``record`` to the root app."""
    app.command("record")(record)
