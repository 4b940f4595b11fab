"""Benchmark ``pplkit record`` against a raw ``env.step`` loop and a naive SB3 loop, one run.

On Meta-World ``button-press-v3`` (default 256×256 SAC, untrained: speed does not depend
on the weights) this measures, in the same process:

* raw — one env stepped with precomputed uniform actions (resets included): the ceiling;
* naive SB3 — one env, ``model.predict`` per step plus the log-prob of the predicted action
  (``get_action_dist_params`` + ``proba_distribution(...).log_prob``): what a hand-written
  recorder does;
* pplkit — :func:`pplkit.record.record_rollouts` with a ``sac`` policy, log-probs and
  distribution parameters included, ``--num-envs`` envs with one batched forward per step,
  journaling every episode and writing the HDF5 file.

The bar (benchmarks/README.md, "Speed bars") is pplkit's stepping loop ≥ 0.7 × raw. The end-to-end figure also
counts building the envs (~0.7 s each for Meta-World) and the file write.

Run: ``python -m benchmarks.bench_record [--episodes 16] [--num-envs 8] [--rounds 2] [--quick]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

BAR = 0.7


def raw_loop(task: str, n_steps: int, seed: int) -> tuple[float, float]:
    """(wall, CPU) steps/s of one env with precomputed actions (episodes reset as they end)."""
    from pplkit.envs import describe_env, make_env

    env = make_env(describe_env(task, seed=seed))
    actions = np.random.default_rng(seed).uniform(-1, 1, (n_steps, *env.action_space.shape)).astype(np.float32)
    env.reset()
    t, c = time.perf_counter(), time.process_time()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    rates = n_steps / (time.perf_counter() - t), n_steps / (time.process_time() - c)
    env.close()
    return rates


def naive_loop(task: str, model, n_steps: int, seed: int) -> tuple[float, float]:
    """(wall, CPU) steps/s of a per-step SB3 recorder: predict, then the log-prob of that action."""
    from pplkit.envs import describe_env, make_env

    env = make_env(describe_env(task, seed=seed))
    obs, _ = env.reset()
    actor = model.actor
    t, c = time.perf_counter(), time.process_time()
    for _ in range(n_steps):
        action, _ = model.predict(obs, deterministic=False)
        with torch.no_grad():
            obs_t = torch.as_tensor(obs, dtype=torch.float32)[None]
            mean, log_std, _ = actor.get_action_dist_params(obs_t)
            scaled = torch.as_tensor(model.policy.scale_action(action), dtype=torch.float32)[None]
            actor.action_dist.proba_distribution(mean, log_std).log_prob(scaled)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    rates = n_steps / (time.perf_counter() - t), n_steps / (time.process_time() - c)
    env.close()
    return rates


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Run the loops (raw and pplkit alternating) and print the table; return the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="button-press-v3")
    parser.add_argument("--episodes", type=int, default=16, help="episodes per pplkit round (500 steps each)")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--naive-steps", type=int, default=1000)
    parser.add_argument("--rounds", type=int, default=2, help="pplkit rounds, each between two raw rounds")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="1 round of 8 episodes, 500 naive steps")
    args = parser.parse_args(argv)
    if args.quick:
        args.episodes, args.naive_steps, args.rounds = min(args.episodes, 8), min(args.naive_steps, 500), 1

    from rich.console import Console
    from rich.table import Table
    from stable_baselines3 import SAC

    from pplkit.envs import describe_env, make_env
    from pplkit.record import RecordConfig, behaviour_from_model, record_rollouts

    torch.set_num_threads(1)  # all loops alike (the recorder pins one thread itself)
    model = SAC("MlpPolicy", make_env(describe_env(args.task, seed=args.seed)), buffer_size=1, seed=args.seed, device="cpu")
    behaviour = behaviour_from_model(model, "sac", policy_id="bench")

    # On a shared machine throughput drifts: alternate raw and pplkit rounds and compare
    # medians; CPU-time rates (process time) are less sensitive to other processes.
    n_raw = args.episodes * 500 // 2
    raws = [raw_loop(args.task, n_raw, args.seed)]
    ours, e2e = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.rounds):
            config = RecordConfig(policies=("bench",), episodes=args.episodes, seed=args.seed + i, num_envs=args.num_envs)
            result = record_rollouts(config, args.task, behaviour, out=Path(tmp) / f"bench{i}.h5")
            ours.append((result.steps_per_s, result.recorded_steps / result.loop_cpu_seconds))
            e2e.append(result.rollouts.n_steps / result.seconds)
            raws.append(raw_loop(args.task, n_raw, args.seed))
    naive = naive_loop(args.task, model, args.naive_steps, args.seed)
    raw = np.median(np.array(raws), axis=0)
    mine = np.median(np.array(ours), axis=0)
    end_to_end = float(np.median(e2e))

    table = Table(title=f"record throughput on {args.task}, steps/s (median of {len(raws)} raw / {len(ours)} pplkit rounds)")
    for col in ("loop", "steps", "steps/s", "× raw", "CPU steps/s", "CPU × raw"):
        table.add_column(col, justify="right" if col != "loop" else "left")
    table.add_row("raw env.step, precomputed actions", str(n_raw), f"{raw[0]:,.0f}", "1.00", f"{raw[1]:,.0f}", "1.00")
    table.add_row("naive SB3: predict + log-prob per step", str(args.naive_steps), f"{naive[0]:,.0f}",
                  f"{naive[0] / raw[0]:.2f}", f"{naive[1]:,.0f}", f"{naive[1] / raw[1]:.2f}")
    table.add_row(f"pplkit record (sac, {args.num_envs} envs, journaled)", str(result.recorded_steps), f"{mine[0]:,.0f}",
                  f"{mine[0] / raw[0]:.2f}", f"{mine[1]:,.0f}", f"{mine[1] / raw[1]:.2f}")
    table.add_row("pplkit record end to end (env build + write)", str(result.rollouts.n_steps), f"{end_to_end:,.0f}",
                  f"{end_to_end / raw[0]:.2f}", "", "")
    console = Console()
    console.print(table)
    ratio = float(mine[0] / raw[0])
    ok = ratio >= BAR
    console.print(f"bar: pplkit ≥ {BAR} × raw → [{'green' if ok else 'red'}]{'met' if ok else 'NOT met'}[/] "
                  f"({ratio:.2f}× wall, {mine[1] / raw[1]:.2f}× CPU time)")
    return {"raw": float(raw[0]), "naive": float(naive[0]), "pplkit": float(mine[0]), "end_to_end": end_to_end,
            "ratio": ratio, "cpu_ratio": float(mine[1] / raw[1])}


if __name__ == "__main__":
    main()
