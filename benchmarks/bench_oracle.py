"""Benchmark ``pplkit oracle train`` against bare ``SAC.learn`` at the same settings, one run.

Same env, seed, network, torch threads and SB3 hyper-parameters everywhere; timings cover
``model.learn`` only (env and model construction excluded), in wall and process CPU time.

* **callback overhead (the bar, < 5 %)** — two identical SAC models in one process, one
  learning with pplkit's callback (:func:`pplkit.oracle.callback.make_callback`, evaluations
  and checkpoints scheduled beyond the budget), one with none, alternating in chunks of
  ``--chunk`` steps (order ABBA), so the load of other processes on this shared 2-core
  machine hits both alike;
* **train_oracle end to end** — the whole :func:`pplkit.oracle.train.train_oracle` with the
  evaluation schedule of the shipped oracle (``--eval-every``, ``--eval-episodes``): what
  periodic evaluation of the stochastic policy adds (a user choice, not callback overhead),
  against the bare rate of the same run;
* the callback's own cost per step between events (a loop of ``on_step`` calls).

Run: ``python -m benchmarks.bench_oracle [--steps 2000] [--chunk 250] [--task button-press-v3] [--quick]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

BAR = 0.05


def _sac(task: str, steps: int, seed: int, net: tuple[int, ...], learning_starts: int):
    from stable_baselines3 import SAC

    from pplkit.envs import describe_env, make_env

    env = make_env(describe_env(task, seed=seed))
    return SAC("MlpPolicy", env, buffer_size=steps, learning_starts=learning_starts,
               policy_kwargs={"net_arch": list(net)}, seed=seed, device="cpu", verbose=0)


def interleaved(task: str, steps: int, chunk: int, seed: int, net: tuple[int, ...], learning_starts: int,
                threads: int) -> dict[str, tuple[float, float]]:
    """(wall, CPU) seconds of ``learn`` per variant, ``bare`` and ``pplkit callback``, chunk by chunk."""
    from pplkit.oracle.callback import make_callback
    from pplkit.oracle.config import TrainConfig
    from pplkit.oracle.run import TrainingRun, TrainReporter

    config = TrainConfig(env=task, steps=steps, seed=seed, net=net, learning_starts=learning_starts,
                         eval_every=steps + 1, checkpoint_every=steps + 1, threads=threads)
    models = {"bare": _sac(task, steps, seed, net, learning_starts), "pplkit callback": _sac(task, steps, seed, net, learning_starts)}
    totals = {name: [0.0, 0.0] for name in models}
    with tempfile.TemporaryDirectory() as tmp:
        run = TrainingRun(config, Path(tmp), TrainReporter(), None, {})
        callback = make_callback(run)
        for k in range(steps // chunk):
            order = list(models) if k % 2 == 0 else list(models)[::-1]
            for name in order:
                t, cpu = time.perf_counter(), time.process_time()
                models[name].learn(total_timesteps=chunk, callback=callback if name != "bare" else None,
                                   reset_num_timesteps=(k == 0), progress_bar=False)
                totals[name][0] += time.perf_counter() - t
                totals[name][1] += time.process_time() - cpu
    return {name: (w, c) for name, (w, c) in totals.items()}


def ours_learn(task: str, steps: int, seed: int, net: tuple[int, ...], learning_starts: int,
               eval_every: int, eval_episodes: int, threads: int = 1) -> tuple[float, float, int]:
    """(wall, CPU) seconds of ``model.learn`` inside ``train_oracle`` (from run.json), evaluations done."""
    import json

    from pplkit.oracle.train import RUN_FILE, TrainConfig, train_oracle

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        config = TrainConfig(env=task, steps=steps, seed=seed, net=net, learning_starts=learning_starts,
                             eval_every=eval_every, eval_episodes=eval_episodes, confirm_episodes=0,
                             checkpoint_every=steps + 1, milestones=None, threads=threads)
        train_oracle(config, out)
        run = json.loads((out / RUN_FILE).read_text())
        evals = sum(1 for line in (out / "evals.jsonl").read_text().splitlines() if '"screen"' in line)
    return float(run["learn_seconds"]), float(run["learn_cpu_seconds"]), evals


def callback_seconds_per_step(task: str, calls: int = 200_000) -> float:
    """Seconds per ``on_step`` of our callback between scheduled events (its steady state)."""
    from stable_baselines3 import SAC

    from pplkit.envs import make_env
    from pplkit.oracle.callback import make_callback
    from pplkit.oracle.config import TrainConfig
    from pplkit.oracle.run import TrainingRun, TrainReporter

    config = TrainConfig(env=task, steps=10 * calls, eval_every=10 * calls, checkpoint_every=10 * calls, net=(16, 16))
    with tempfile.TemporaryDirectory() as tmp:
        run = TrainingRun(config, Path(tmp), TrainReporter(), None, {})
        model = SAC("MlpPolicy", make_env(run.desc), policy_kwargs={"net_arch": [16, 16]}, device="cpu")
        callback = make_callback(run)
        callback.init_callback(model)
        callback.on_training_start({}, {})
        t = time.perf_counter()
        for step in range(1, calls + 1):
            model.num_timesteps = step
            callback.on_step()  # includes the progress event every 200 steps
        return (time.perf_counter() - t) / calls


def main() -> None:
    from rich.console import Console
    from rich.table import Table

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="button-press-v3")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--chunk", type=int, default=250, help="steps per alternation of the interleaved A/B")
    parser.add_argument("--net", default="256,256")
    parser.add_argument("--learning-starts", type=int, default=100)
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads, the same for every variant")
    parser.add_argument("--quick", action="store_true", help="1,000 steps, 128x128")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.net, args.eval_every = 1000, "128,128", 500
    net = tuple(int(v) for v in args.net.split(","))
    import torch

    torch.set_num_threads(args.threads)  # the interleaved models use it; train_oracle sets the same count

    steps = args.steps - args.steps % args.chunk
    ab = interleaved(args.task, steps, args.chunk, args.seed, net, args.learning_starts, args.threads)
    (bare_wall, bare_cpu), (cb_wall, cb_cpu) = ab["bare"], ab["pplkit callback"]
    eval_wall, eval_cpu, n_evals = ours_learn(args.task, steps, args.seed, net, args.learning_starts, args.eval_every,
                                              args.eval_episodes, args.threads)
    per_call = callback_seconds_per_step(args.task)

    table = Table(title=f"oracle training on {args.task}: {steps} steps, SAC {args.net}, seed {args.seed}, "
                        f"{args.threads} thread(s)")
    for col in ("variant", "wall s", "steps/s", "wall overhead", "CPU s", "CPU overhead"):
        table.add_column(col)
    table.add_row("bare SAC.learn", f"{bare_wall:.1f}", f"{steps / bare_wall:.1f}", "—", f"{bare_cpu:.1f}", "—")
    table.add_row(f"SAC.learn + pplkit callback (interleaved, {args.chunk}-step chunks)", f"{cb_wall:.1f}",
                  f"{steps / cb_wall:.1f}", f"{cb_wall / bare_wall - 1:+.1%}", f"{cb_cpu:.1f}", f"{cb_cpu / bare_cpu - 1:+.1%}")
    table.add_row(f"train_oracle, {n_evals} evaluation(s) of {args.eval_episodes} episodes", f"{eval_wall:.1f}",
                  f"{steps / eval_wall:.1f}", f"{eval_wall / bare_wall - 1:+.1%}", f"{eval_cpu:.1f}",
                  f"{eval_cpu / bare_cpu - 1:+.1%}")
    console = Console()
    console.print(table)
    step_s = bare_cpu / steps
    console.print(f"callback between events: {per_call * 1e6:.2f} µs per step = {per_call / step_s:.4%} of a bare SAC step "
                  f"({step_s * 1e3:.1f} ms CPU)")
    overhead = max(cb_wall / bare_wall, cb_cpu / bare_cpu) - 1
    verdict = "meets" if overhead < BAR else "MISSES"
    console.print(f"callback overhead {overhead:+.1%} (worse of wall and CPU): {verdict} the bar (< {BAR:.0%}). "
                  "Evaluation cost is the schedule's, reported separately (single run: carries load noise).")


if __name__ == "__main__":
    main()
