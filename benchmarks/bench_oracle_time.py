"""Time to an oracle: wall time until a checkpoint's confirmed success reaches the bar, per task.

In one run, one torch thread each:

* **where a step's time goes** (:func:`step_profile`), on the first live task;
* **bare SB3** ``SAC.learn`` steps/s on each live task over ``--bare-steps`` steps (same 256×256
  net): the pace of this machine now, the reference the other rows are read against; and the
  same with torch's fused Adam (a profile of a training step here put 18 % of it in the
  optimizer's per-tensor loop);
* **live trainings** on the ``--live`` tasks (default drawer-open-v3; ``--live all`` for the
  six), each stopped at the first 100-episode confirmation ≥ 0.95 or at ``--budget`` steps:
  - ``demos``: the shipped zoos' recipe (20 scripted episodes, half of each batch, cloning
    weight 0.4 with the ``mse+nll`` loss, fused Adam, screens of 20 episodes every 1,000 steps);
  - ``expert``: the same plus ``--expert-labels`` (DAgger-style labels on online states);
  - ``scratch``: stock SAC for as many steps as the first of the runs before it that reached
    the bar needed (the budget if none did): the same steps, with and without demos;
* the **shipped zoos**: when each one's own training first confirmed the bar, read from its
  ``evals.jsonl`` (that run's wall clock, often on a machine shared with another training).

The bar of the issue is ≥ 0.95 within 30 minutes of wall time on the 2-core machine.

Run: ``python -m benchmarks.bench_oracle_time [--live drawer-open-v3|all] [--variants demos,expert,scratch]
[--budget 40000] [--quick]`` (``make bench`` runs the default, about 8 minutes; ``make bench-oracle``
passes ``BENCH_ORACLE_ARGS``, e.g. ``--live all`` for every task, a few hours; ``--quick`` uses a
6,000-step budget, too few to reach the bar, and 300 bare steps).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

TASKS = ("bin-picking-v3", "button-press-v3", "door-open-v3", "drawer-open-v3", "plate-slide-v3", "sweep-into-v3")
VARIANTS = ("demos", "expert", "scratch")
BAR = 0.95
BAR_SECONDS = 30 * 60
ORACLES = Path(__file__).resolve().parents[1] / "datasets" / "oracles"
RECIPE: dict[str, Any] = dict(demos="scripted:20", demo_bc=0.4, demo_bc_loss="mse+nll", fused_adam=True)


def bare_steps_per_second(task: str, steps: int, fused: bool = False) -> float:
    from stable_baselines3 import SAC

    from pplkit.envs import describe_env, make_env

    kwargs = {"net_arch": [256, 256], **({"optimizer_kwargs": {"fused": True}} if fused else {})}
    model = SAC("MlpPolicy", make_env(describe_env(task, seed=0)), buffer_size=steps + 200, learning_starts=100,
                policy_kwargs=kwargs, seed=0, device="cpu", verbose=0)
    model.learn(200)  # warm-up: allocations, first gradient steps
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def step_profile(task: str, steps: int) -> dict[str, float]:
    """Milliseconds per environment step by part, for the shipped recipe plus expert labels.

    A ``DemoSAC`` as ``oracle train`` builds it (20 scripted demos, half of each batch, cloning
    weight 0.4 ``mse+nll``, fused Adam, expert labels) learns ``steps`` steps after 300 of
    warm-up, with timers wrapped around the env's step, the action sampling, the buffer's add
    (expert labels included) and samples, ``backward`` and the optimizers' steps; the SAC update
    and the cloning step are told apart by wrapping SB3's ``SAC.train``.
    """
    import stable_baselines3

    from pplkit.envs import describe_env, make_env
    from pplkit.oracle.demos import (
        DEFAULT_DEMO_SHARE,
        DEMO_SEED_OFFSET,
        collect_scripted_demos,
        parse_demos,
        scripted_policy,
    )
    from pplkit.oracle.replay import DemoSAC, install_demos, install_expert

    desc = describe_env(task, seed=0)
    model = DemoSAC("MlpPolicy", make_env(desc), buffer_size=steps + 1000, learning_starts=100, seed=0, device="cpu",
                    policy_kwargs={"net_arch": [256, 256], "optimizer_kwargs": {"fused": RECIPE["fused_adam"]}}, verbose=0)
    model.demo_bc, model.demo_bc_loss = RECIPE["demo_bc"], RECIPE["demo_bc_loss"]
    episodes = parse_demos(RECIPE["demos"]).episodes or 0
    install_demos(model, collect_scripted_demos(desc, episodes, seed=DEMO_SEED_OFFSET), DEFAULT_DEMO_SHARE)
    install_expert(model, scripted_policy(task))
    model.learn(300)  # warm-up: allocations, first gradient steps

    totals: dict[str, float] = {}
    phase = ["collect"]

    def timed(name: str, fn: Any, set_phase: str | None = None) -> Any:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            before = phase[0]
            if set_phase is not None:
                phase[0] = set_phase
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                key = name if set_phase is not None else f"{phase[0]}: {name}"
                totals[key] = totals.get(key, 0.0) + time.perf_counter() - start
                phase[0] = before
        return wrapper

    buffer, env = model.replay_buffer, model.get_env()
    assert env is not None
    env.step = timed("env.step", env.step)  # type: ignore[method-assign]
    model._sample_action = timed("actor forward (acting)", model._sample_action)  # type: ignore[method-assign]
    buffer.add = timed("buffer add + expert label", buffer.add)  # type: ignore[method-assign]
    for name in ("sample", "sample_demos", "sample_expert_labels"):
        setattr(buffer, name, timed("buffer samples", getattr(buffer, name)))
    for opt in (model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer):
        opt.step = timed("optimizer steps", opt.step)  # type: ignore[method-assign]
    sac_train, demo_train, backward = stable_baselines3.SAC.train, DemoSAC.train, torch.Tensor.backward
    stable_baselines3.SAC.train = timed("SAC update", sac_train, set_phase="SAC update")  # type: ignore[method-assign]
    DemoSAC.train = timed("train (SAC update + cloning)", demo_train, set_phase="cloning")  # type: ignore[method-assign]
    torch.Tensor.backward = timed("backward", backward)  # type: ignore[method-assign]
    try:
        start = time.perf_counter()
        model.learn(steps, reset_num_timesteps=False)
        wall = time.perf_counter() - start
    finally:
        stable_baselines3.SAC.train, DemoSAC.train, torch.Tensor.backward = sac_train, demo_train, backward
    parts = {k: v for k, v in totals.items() if ":" in k}
    sac = totals.get("SAC update", 0.0)
    cloning = totals.get("train (SAC update + cloning)", 0.0) - sac
    inside = {"SAC update": sac, "cloning": cloning}
    rows = {}
    for where, total in inside.items():
        mine = {k: v for k, v in parts.items() if k.startswith(where + ":")}
        rows.update(mine)
        rows[f"{where}: forwards, losses, Python"] = total - sum(mine.values())
    rows.update({k: v for k, v in parts.items() if k.startswith("collect:")})
    rows["collect: callbacks, bookkeeping"] = wall - sum(rows.values())
    return {k: 1000.0 * v / steps for k, v in rows.items()} | {"total": 1000.0 * wall / steps}


def first_confirmation(folder: Path, bar: float = BAR) -> tuple[int, float] | None:
    """(step, wall seconds) of the first confirmation at or over ``bar`` in a run's evals.jsonl."""
    path = folder / "evals.jsonl"
    if not path.is_file():
        return None
    for line in path.read_text().splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if r.get("phase") == "confirm" and r.get("value", 0) >= bar - 1e-9:
            return int(r["step"]), float(r["wall_time_s"])
    return None


def time_to_oracle(task: str, budget: int, variant: str) -> dict[str, Any]:
    """Train ``variant`` on ``task`` until the bar is confirmed or ``budget`` steps; what it took."""
    from pplkit.oracle.train import TrainConfig, train_oracle

    extra = {"demos": dict(RECIPE), "expert": dict(RECIPE, expert_labels=True), "scratch": {}}[variant]
    config = TrainConfig(env=task, steps=budget, seed=0, eval_every=1000, dense_every=0, eval_episodes=20,
                         confirm_episodes=100, checkpoint_every=budget, milestones=(1.0,), **extra)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        zoo = train_oracle(config, Path(tmp) / "run")
        wall = time.perf_counter() - start
        hit = first_confirmation(Path(tmp) / "run")
    return {"reached": hit is not None, "step": hit[0] if hit else None, "seconds": hit[1] if hit else None,
            "best": zoo.oracle.success_rate, "steps_run": zoo.meta["train_steps_done"], "wall": wall}


def cells(r: dict[str, Any] | None) -> str:
    if r is None:
        return "not run | — | —"
    if r["reached"]:
        return f"**yes** | {r['step']:,} | {r['seconds']:.0f}"
    return f"no (best {r['best']:.2f} in {r['steps_run']:,} steps) | — | {r['wall']:.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--live", default="drawer-open-v3", help="tasks trained live, comma-separated, or 'all'")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="of demos, expert, scratch")
    parser.add_argument("--budget", type=int, default=40_000, help="step budget of each live training")
    parser.add_argument("--bare-steps", type=int, default=1000)
    parser.add_argument("--quick", action="store_true", help="budget 6,000 steps, 300 bare steps")
    args = parser.parse_args()
    torch.set_num_threads(1)
    live = list(TASKS) if args.live == "all" else [t.strip() for t in args.live.split(",") if t.strip()]
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [t for t in live if t not in TASKS] + [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown task or variant: {', '.join(unknown)}")
    budget, bare_steps = (6000, 300) if args.quick else (args.budget, args.bare_steps)

    profile = step_profile(live[0] if live else "drawer-open-v3", bare_steps)
    print(f"where a training step's time goes: {live[0] if live else 'drawer-open-v3'}, the shipped recipe + expert "
          f"labels, fused Adam, {bare_steps:,} steps after 300 of warm-up, 1 torch thread")
    print()
    print("| part | ms per env step | share |")
    print("|---|---|---|")
    for part, ms in sorted(profile.items(), key=lambda kv: -kv[1]):
        if part != "total":
            print(f"| {part} | {ms:.2f} | {ms / profile['total']:.0%} |")
    print(f"| **total** | {profile['total']:.2f} ({1000 / profile['total']:.1f} steps/s) | 100% |")
    print()

    print(f"bare SB3 SAC (256×256, 1 torch thread), {bare_steps:,} steps after 200 of warm-up")
    print()
    print("| task | SB3 loop Adam steps/s | fused Adam steps/s |")
    print("|---|---|---|")
    for task in live:
        bare = bare_steps_per_second(task, bare_steps)
        fused = bare_steps_per_second(task, bare_steps, fused=True)
        print(f"| {task} | {bare:.1f} | {fused:.1f} ({fused / bare:.2f}×) |", flush=True)

    print()
    print(f"live: time to a confirmed {BAR:.2f} oracle (100 episodes), budget {budget:,} steps, seed 0; "
          "scratch: as many steps as the first run that reached the bar needed")
    print()
    print("| task | variant | reached | at step | wall s | within 30 min |")
    print("|---|---|---|---|---|---|")
    for task in live:
        needed = budget
        for variant in variants:
            steps = needed if variant == "scratch" else budget
            r = time_to_oracle(task, steps, variant)
            if variant != "scratch" and r["reached"] and needed == budget:
                needed = r["step"]
            within = "yes" if r["reached"] and r["seconds"] <= BAR_SECONDS else "no"
            print(f"| {task} | {variant} | {cells(r)} | {within} |", flush=True)

    print()
    print(f"Shipped zoos (datasets/oracles/*): the training's own first confirmation ≥ {BAR:.2f}, bar {BAR_SECONDS // 60} min wall")
    print()
    print("| zoo | first confirmed at step | wall s of that run | within 30 min |")
    print("|---|---|---|---|")
    for folder in sorted(p for p in ORACLES.iterdir() if (p / "zoo.json").is_file()):
        hit = first_confirmation(folder)
        if hit is None:
            print(f"| {folder.name} | never | — | no |")
        else:
            print(f"| {folder.name} | {hit[0]:,} | {hit[1]:.0f} | {'yes' if hit[1] <= BAR_SECONDS else 'no'} |")


if __name__ == "__main__":
    main()
