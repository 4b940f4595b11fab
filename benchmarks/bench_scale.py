"""A build at CPL's scale, stage by stage: wall time, CPU time, peak memory and file sizes.

One Meta-World task (``button-press-v3``, the shipped zoo ``datasets/oracles/button-press-v3``),
CPL's sizes: 2,500 episodes × 500 steps (1.25 M steps) of the zoo's 50% checkpoint with
Gaussian action noise σ = 0.3 (``--kind gaussian-noise``, CPL's rollout policy), 20,000
segments of 64 steps, 10,000 sparse pairs labelled by CPL's ``advantage`` score
(Σ γ^k [Q − V], V from N = 64 oracle actions per state, the default), exported to one
dataset file and loaded lazily. Each stage runs as its own process — the CLI command
(``pplkit record``, ``pplkit label``, ``pplkit export hdf5``) and, for the load, a Python
process that opens ``pplkit.load(path, lazy=True)`` and samples batches — and
``os.wait4`` gives its rusage: peak resident memory (``ru_maxrss``) and CPU seconds.

The same build runs at 250 episodes (same 20,000 segments and 10,000 pairs: 125,000 steps
hold 109,250 distinct 64-step windows, so 20,000 distinct segments still fit, each step in
about ten of them), so the two sizes differ only in the number of episodes.

Bars:

* peak memory of every stage flat in the number of episodes: peak RSS at the large size ≤
  1.25 × at the small one (10× the episodes);
* ``pplkit record`` end to end (process start, env construction, stepping, journaling and
  writing the file: its wall time) ≥ 0.6 × a raw ``env.step`` loop with precomputed
  actions, measured in this run (median of rounds between the stages). The precomputed
  actions are the recorded ones, replayed from the episodes' seeds in one env (the same
  physics: Meta-World's contacts make a policy's trajectories dearer to simulate than the
  uniform random actions of bench_record's raw loop, which is shown too). On a shared
  machine wall rates drift; the CPU-time ratio (steps per CPU second of the record process
  against those of the replay) is shown beside the wall one.

Run: ``python -m benchmarks.bench_scale [--quick] [--sizes 250,2500] [--work DIR]``
(``make bench-scale``; about an hour on 2 cores at full size, the record of 1.25 M steps most of it). ``--quick``: 25 and 250
episodes, 2,000 segments, for testing the script.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
MEMORY_BAR = 1.25
RECORD_BAR = 0.6
STAGES = ("record", "label", "export", "load")

LOAD_CODE = """
import sys, time
import numpy as np
import pplkit
ds = pplkit.load(sys.argv[1], lazy=True)
rng = np.random.default_rng(0)
t = time.perf_counter()
n = 0
for _ in range(int(sys.argv[2])):
    batch = ds.sample(256, rng)
    n += len(batch["label"])
print(f"sampled {n} pairs in {time.perf_counter() - t:.3f} s")
"""


def run_stage(cmd: list[str], log: Path, env: dict[str, str]) -> dict[str, float]:
    """Run ``cmd`` as a child process; its wall time, CPU time (user + system) and peak RSS."""
    with open(log, "w") as out:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)  # reaped by wait4: tell Popen
    if proc.returncode != 0:
        raise SystemExit(f"stage failed (exit {proc.returncode}): {' '.join(cmd)}\n{log.read_text()[-3000:]}")
    return {"wall": wall, "user": usage.ru_utime, "sys": usage.ru_stime, "rss_mib": usage.ru_maxrss / 1024.0}


def build(episodes: int, args: argparse.Namespace, folder: Path, env: dict[str, str]) -> dict[str, object]:
    """Record, label, export and load one size; figures per stage."""
    folder.mkdir(parents=True, exist_ok=True)
    pplkit = [sys.executable, "-c", "from pplkit.cli.app import main; main()"]
    r, lb, d = folder / "rollouts.h5", folder / "labels.h5", folder / "dataset.h5"
    for path in (r, lb, d):
        path.unlink(missing_ok=True)
    shutil.rmtree(folder / ".rollouts.h5.parts", ignore_errors=True)
    cmds = {
        "record": [*pplkit, "record", "--zoo", str(args.zoo), "--policies", args.policy, "--kind", "gaussian-noise",
                   "--episodes", str(episodes), "--num-envs", str(args.num_envs), "--seed", "0", "--out", str(r)],
        "label": [*pplkit, "label", str(r), "--oracle", str(args.zoo), "--score", "advantage",
                  "--value-samples", str(args.value_samples), "--segments", str(args.segments), "--segment-length", "64",
                  "--pairing", "sparse", "--seed", "0", "--out", str(lb)],
        "export": [*pplkit, "export", "hdf5", str(lb), "--out", str(d)],
        "load": [sys.executable, "-c", LOAD_CODE, str(d), str(args.batches)],
    }
    stages = {}
    for name in STAGES:
        stages[name] = run_stage(cmds[name], folder / f"{name}.log", env)
        print(f"  {episodes} episodes, {name}: {stages[name]['wall']:.1f} s wall, {stages[name]['rss_mib']:.0f} MiB peak",
              flush=True)
    text = (folder / "record.log").read_text()
    loop = re.search(r"recorded now at ([\d,]+) steps/s", text)
    return {
        "episodes": episodes, "steps": episodes * 500, "stages": stages,
        "sizes": {"rollouts": r.stat().st_size, "labels": lb.stat().st_size, "dataset": d.stat().st_size},
        "record_loop": float(loop.group(1).replace(",", "")) if loop else float("nan"),
    }


def raw_rate(task: str, steps: int) -> tuple[float, float]:
    """(wall, CPU) steps/s of one env stepped with uniform random precomputed actions (bench_record's raw loop)."""
    from benchmarks.bench_record import raw_loop

    return raw_loop(task, steps, 0)


def replay_rate(rollouts: Path, steps: int) -> tuple[float, float]:
    """(wall, CPU) steps/s of one env replaying the first recorded episodes' actions (≥ ``steps`` steps) from their seeds.

    Meta-World's reset ignores seeds: the env is seeded with ``episodes/seed`` before
    ``reset()``, as the recorder did, so the replay simulates exactly the recorded physics.
    """
    import h5py

    from pplkit.envs import EnvDescription, make_env

    with h5py.File(rollouts, "r") as f:
        desc = EnvDescription.from_json(f.attrs["env_description"])
        lengths = f["episodes/length"][()]
        n = int(np.searchsorted(np.cumsum(lengths), steps) + 1)
        seeds, lengths = f["episodes/seed"][:n], lengths[:n]
        actions = f["steps/actions"][:int(lengths.sum())]
    env = make_env(desc)
    t, c = time.perf_counter(), time.process_time()
    lo = 0
    for seed, length in zip(seeds.tolist(), lengths.tolist()):
        if desc.source == "metaworld":
            env.unwrapped.seed(seed)
            env.reset()
        else:
            env.reset(seed=seed)
        for a in actions[lo:lo + length]:
            env.step(a)
        lo += length
    rates = lo / (time.perf_counter() - t), lo / (time.process_time() - c)
    env.close()
    return rates


def table(results: list[dict[str, object]], raw: tuple[float, float], uniform: tuple[float, float]) -> tuple[str, list[str]]:
    """The figures as a plain-text table and the bar lines; ``raw``/``uniform``: (wall, CPU) steps/s of the two raw loops."""
    small, large = results[0], results[-1]
    head = ["stage", *[f"{r['episodes']} ep: wall s / CPU s / peak MiB" for r in results], "peak × "]
    rows = []
    bars = []
    worst = 0.0
    for name in STAGES:
        cells = []
        for r in results:
            s = r["stages"][name]
            cells.append(f"{s['wall']:8.1f} / {s['user'] + s['sys']:8.1f} / {s['rss_mib']:6.0f}")
        growth = large["stages"][name]["rss_mib"] / small["stages"][name]["rss_mib"]
        worst = max(worst, growth)
        rows.append([name, *cells, f"{growth:.2f}"])
    for f in ("rollouts", "labels", "dataset"):
        rows.append([f"{f}.h5 size", *[f"{r['sizes'][f] / 1e6:,.1f} MB" for r in results], ""])
    lines = _columns(head, rows)
    rows = []
    for r in results:
        rec = r["stages"]["record"]
        e2e, e2e_cpu = r["steps"] / rec["wall"], r["steps"] / (rec["user"] + rec["sys"])
        rows.append([f"{r['episodes']} episodes", f"{e2e:,.0f}", f"{e2e / raw[0]:.2f}", f"{e2e_cpu:,.0f}", f"{e2e_cpu / raw[1]:.2f}",
                     f"{r['record_loop']:,.0f}", f"{r['record_loop'] / raw[0]:.2f}"])
    rows.append(["raw env.step, recorded actions replayed", f"{raw[0]:,.0f}", "1.00", f"{raw[1]:,.0f}", "1.00", "", ""])
    rows.append(["raw env.step, uniform random actions", f"{uniform[0]:,.0f}", f"{uniform[0] / raw[0]:.2f}",
                 f"{uniform[1]:,.0f}", f"{uniform[1] / raw[1]:.2f}", "", ""])
    lines += ["", "pplkit record end to end (process start, env build, stepping, journal, file write), steps/s:"]
    lines += _columns(["record", "wall steps/s", "× raw", "CPU steps/s", "CPU × raw", "stepping loop", "× raw"], rows)
    e2e_large = large["steps"] / large["stages"]["record"]["wall"]
    cpu_large = large["steps"] / (large["stages"]["record"]["user"] + large["stages"]["record"]["sys"])
    bars.append(f"bar: peak memory of every stage ≤ {MEMORY_BAR} × from {small['episodes']} to {large['episodes']} episodes: "
                f"worst {worst:.2f}× — {'met' if worst <= MEMORY_BAR else 'NOT met'}")
    bars.append(f"bar: record end to end ≥ {RECORD_BAR} × raw env.step of the same actions: {e2e_large / raw[0]:.2f}× wall "
                f"({cpu_large / raw[1]:.2f}× in CPU time) at {large['episodes']} episodes — "
                f"{'met' if e2e_large / raw[0] >= RECORD_BAR else 'NOT met'}")
    return "\n".join(lines), bars


def _columns(head: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(str(row[i])) if i < len(row) else 0 for row in [head, *rows]) for i in range(len(head))]
    return ["  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip() for row in [head, *rows]]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="button-press-v3")
    parser.add_argument("--zoo", type=Path, default=ROOT / "datasets" / "oracles" / "button-press-v3")
    parser.add_argument("--policy", default="0.5", help="zoo id or alias recorded with --kind gaussian-noise")
    parser.add_argument("--sizes", default="250,2500", help="episode counts, smallest first")
    parser.add_argument("--segments", type=int, default=20000)
    parser.add_argument("--value-samples", type=int, default=64)
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--batches", type=int, default=20, help="batches of 256 pairs sampled by the load stage")
    parser.add_argument("--raw-steps", type=int, default=20000)
    parser.add_argument("--work", type=Path, default=None, help="folder for the files (default: a temporary one)")
    parser.add_argument("--keep", action="store_true", help="keep the files")
    parser.add_argument("--quick", action="store_true", help="25 and 250 episodes, 2,000 segments, 5,000 raw steps")
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.segments, args.raw_steps = "25,250", 2000, 5000
    sizes = sorted(int(x) for x in args.sizes.split(","))
    env = {**os.environ, "COLUMNS": "120", "NO_COLOR": "1", "TERM": "dumb", "PYTHONPATH": str(ROOT)}
    work = args.work or Path(tempfile.mkdtemp(prefix="pplkit-bench-scale-"))
    print(f"{args.task}: {args.policy} with gaussian noise, {sizes} episodes × 500 steps, {args.segments} segments × 64, "
          f"{args.segments // 2} sparse pairs, score advantage (N = {args.value_samples}); files in {work}", flush=True)
    started = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cpu0 = os.times()
    uniform = [raw_rate(args.task, args.raw_steps)]
    replays = []
    results = []
    try:
        for n in sizes:
            results.append(build(n, args, work / f"e{n}", env))
            for _ in range(2 if n == sizes[-1] else 1):
                replays.append(replay_rate(work / f"e{n}" / "rollouts.h5", args.raw_steps))
                uniform.append(raw_rate(args.task, args.raw_steps))
    finally:
        if not args.keep and args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    raw = tuple(float(x) for x in np.median(np.array(replays), axis=0))
    uni = tuple(float(x) for x in np.median(np.array(uniform), axis=0))
    cpu1 = os.times()
    text, bars = table(results, raw, uni)
    print()
    print(f"CPL-scale build, {args.task} ({started}); raw env.step of the recorded actions {raw[0]:,.0f} steps/s wall, "
          f"{raw[1]:,.0f} per CPU s (median of {len(replays)} rounds of ≥ {args.raw_steps:,} steps: "
          f"{', '.join(f'{x[0]:,.0f}' for x in replays)}); of uniform random actions {uni[0]:,.0f} wall, {uni[1]:,.0f} CPU "
          f"({len(uniform)} rounds)")
    print(text)
    print("\n".join(bars))
    children = (cpu1.children_user + cpu1.children_system) - (cpu0.children_user + cpu0.children_system)
    print(f"CPU seconds of all stages: {children:,.0f}; of the raw loops (this process): "
          f"{(cpu1.user + cpu1.system) - (cpu0.user + cpu0.system):,.0f}")
    return 0 if all(b.endswith("met") and not b.endswith("NOT met") for b in bars) else 1


if __name__ == "__main__":
    sys.exit(main())
