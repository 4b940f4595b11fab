"""Benchmark ``pplkit render`` against a bare ``mujoco.Renderer`` loop on the same states, one run.

On Meta-World ``button-press-v3`` (scripted expert, episodes cut at ``--steps`` steps) this
records one rollouts file, then measures in the same run:

* bare — one fresh process that restores every recorded step (``restore_step``, one reset per
  episode) and renders it with a ``mujoco.Renderer`` at the same settings, timed over the loop
  only (no imports, env construction or file): the ceiling of one process;
* pplkit — :func:`pplkit.render.rollouts.render_rollouts` end to end with 1 and 2 worker
  processes: workers started, env built, every step and final observation rendered,
  journaled (compressed) and the images file written (gzip, one frame per chunk).

Bars (benchmarks/README.md): pplkit with 1 process ≥ 0.8 × bare; with 2 processes ≥ 0.8 ×
2 × bare (it scales with processes, on a machine with 2 free cores). Also printed: bytes per
frame on disk against the 12,288 raw bytes of a 64×64 RGB frame, and whether pplkit's frames
equal the bare loop's bit for bit.

Run: ``python -m benchmarks.bench_render [--episodes 16] [--steps 500] [--rounds 2] [--quick]`` (about 7 minutes
on 2 cores in software; ``--quick``: 4 episodes of 100 steps). A run has a fixed cost of about 1.5 s (workers
started and importing MuJoCo, the images file assembled from the journal) that the bare loop does not pay: at
6 episodes (3,006 frames) it is 10% of the 2-process wall clock, at 16 episodes 4%. The rounds alternate bare, 1 and 2 processes
and the best of each is kept; frames per CPU second (driver and workers together) are printed beside
frames/s, since a shared machine's load moves the wall clock but not the CPU a frame costs.
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
import time
from pathlib import Path

import numpy as np

BAR = 0.8


def bare_loop(rollouts: str, size: int, camera: str) -> tuple[float, float, int, str]:
    """In a process whose backend is set: (frames/s and frames per CPU second of restore + render, frames, sha256)."""
    import mujoco

    from pplkit.envs import make_env
    from pplkit.record.sim_state import SimStateSpec, restore_step
    from pplkit.storage.rollouts import read_rollouts

    r = read_rollouts(rollouts)
    env = make_env(r.env)
    spec = SimStateSpec.from_attrs(r.sim_state_spec)
    model = env.unwrapped.model
    model.vis.quality.offsamples = 0  # the fast settings: no multisampling, shadows or reflections
    renderer = mujoco.Renderer(model, size, size)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    states, obs, actions = np.asarray(r.sim_state), np.asarray(r.observations), np.asarray(r.actions)
    digest = hashlib.sha256()
    frames = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for e in range(r.n_episodes):
        lo, n = int(r.episode_offset[e]), int(r.episode_length[e])
        for t in range(n):
            restore_step(env, spec, states[lo + t], obs[lo + t], t, reset_seed=int(r.episode_seed[e]) if t == 0 else None)
            renderer.update_scene(env.unwrapped.data, camera=camera)
            digest.update(renderer.render().tobytes())
            frames += 1
        restore_step(env, spec, states[lo + n - 1], obs[lo + n - 1], n - 1)  # the final observation s_T
        env.step(actions[lo + n - 1])
        renderer.update_scene(env.unwrapped.data, camera=camera)
        digest.update(renderer.render().tobytes())
        frames += 1
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    return frames / seconds, frames / cpu, frames, digest.hexdigest()


def frames_digest(path: Path) -> str:
    """sha256 of an images file's frames in the bare loop's order (each episode's steps, then its final view)."""
    from pplkit.storage.images import read_images
    from pplkit.storage.rollouts import read_rollouts

    images = read_images(path, lazy=False)
    r = read_rollouts(images.rollouts["path"], lazy=True)
    digest = hashlib.sha256()
    for e in range(r.n_episodes):
        lo, n = int(r.episode_offset[e]), int(r.episode_length[e])
        for f in images.image[lo:lo + n]:
            digest.update(f.tobytes())
        digest.update(images.final_image[e].tobytes())
    return digest.hexdigest()


def _cpu() -> float:
    """CPU seconds of this process and of its children that have ended (the render workers, once joined)."""
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=16,
                        help="episodes to render (16 × 500 steps: 8,016 frames, so the run's fixed cost — workers "
                             "starting, the file assembled — is a few percent of it, as in a real render job)")
    parser.add_argument("--steps", type=int, default=500, help="steps per episode (time limit; Meta-World's own is 500)")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--camera", default="corner")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds of bare, 1 and 2 processes; best kept")
    parser.add_argument("--quick", action="store_true", help="4 episodes of 100 steps")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.steps = 4, 100

    from pplkit.envs import describe_env
    from pplkit.record import RecordConfig, record_rollouts, scripted_behaviour
    from pplkit.render.backend import choose_backend
    from pplkit.render.config import RenderConfig
    from pplkit.render.rollouts import render_rollouts
    from pplkit.render.units import worker_pool

    backend = choose_backend()
    bare: list[tuple[float, float]] = []  # (frames/s wall, frames per CPU second)
    runs: dict[int, list[tuple[float, float, object, str]]] = {1: [], 2: []}
    digests = set()
    with tempfile.TemporaryDirectory(prefix="pplkit-bench-render-") as tmp:
        folder = Path(tmp)
        desc = describe_env("button-press-v3", max_episode_steps=args.steps)
        rollouts = folder / "rollouts.h5"
        record_rollouts(RecordConfig(policies=("scripted",), episodes=args.episodes, seed=0, num_envs=2), desc,
                        scripted_behaviour(desc, sigma=0.3), out=rollouts)
        for _ in range(args.rounds):  # alternating, so that a busier minute of a shared machine hits all three
            with worker_pool(1, backend) as pool:
                rate, cpu_rate, n, digest = pool.submit(bare_loop, str(rollouts), args.size, args.camera).result()
            bare.append((rate, cpu_rate))
            digests.add(digest)
            for processes in (1, 2):
                out = folder / f"images-{processes}.h5"
                cpu0 = _cpu()
                res = render_rollouts(RenderConfig(size=args.size, camera=args.camera, quality="fast", backend=backend,
                                                   processes=processes), rollouts, out)
                cpu = _cpu() - cpu0
                runs[processes].append((res.frames_per_s, res.rendered_frames / cpu, res, frames_digest(out)))

    best_bare = max(bare)
    one, two = (max(runs[p], key=lambda run: run[0]) for p in (1, 2))
    raw = 3 * args.size * args.size
    res1, res2 = one[2], two[2]
    print(f"button-press-v3, {args.episodes} episodes × {args.steps} steps: {n} frames of {args.size}×{args.size} "
          f"(final observations included) from camera {args.camera}, backend {backend}, fast quality; "
          f"best of {args.rounds} alternating rounds")
    print()
    print(f"{'what':<46}{'frames/s':>9}{'vs bare':>9}{'bar':>6}  ok{'frames/CPU-s':>14}{'vs bare':>9}")
    rows = [
        ("bare mujoco.Renderer loop (restore + render)", best_bare[0], 1.0, best_bare[1], 1.0, None),
        ("pplkit render, 1 process (end to end)", one[0], one[0] / best_bare[0], one[1], one[1] / best_bare[1], BAR),
        ("pplkit render, 2 processes (end to end), /proc.", two[0], two[0] / (2 * best_bare[0]), two[1],
         two[1] / best_bare[1], BAR),
    ]
    for what, rate, ratio, cpu_rate, cpu_ratio, bar in rows:
        ok = "" if bar is None else ("yes" if ratio >= bar else "NO")
        print(f"{what:<46}{rate:>9.1f}{ratio:>8.2f}x{'' if bar is None else f'{bar:.2f}':>6}  {ok:<3}"
              f"{cpu_rate:>13.1f}{cpu_ratio:>8.2f}x")
    print()
    print(f"scaling: 2 processes / 1 process = {two[0] / one[0]:.2f}x wall clock")
    print(f"rendering phase only (workers started to last unit back): 1 process "
          f"{res1.rendered_frames / res1.render_seconds:.1f} frames/s, 2 processes "
          f"{res2.rendered_frames / res2.render_seconds:.1f} frames/s")
    print(f"every round (frames/s): bare {', '.join(f'{b[0]:.1f}' for b in bare)}; 1 process "
          f"{', '.join(f'{r[0]:.1f}' for r in runs[1])}; 2 processes {', '.join(f'{r[0]:.1f}' for r in runs[2])}")
    print(f"bytes per frame on disk: {res1.bytes_per_frame:,.0f} (raw {raw:,}: {raw / res1.bytes_per_frame:.1f}x "
          f"smaller); file {res1.file_bytes / 1e6:.2f} MB for {res1.n_frames + res1.n_final} frames")
    same = len(digests) == 1 and all(r[3] in digests for p in runs for r in runs[p]) and len(
        {r[2].content_sha256 for p in runs for r in runs[p]}) == 1
    print(f"frames equal the bare loop's bit for bit, and 1 and 2 processes write the same file: {'yes' if same else 'NO'}")
    print("frames/CPU-s counts every CPU second of the run (driver and workers; the bare loop's own), which a shared "
          "machine's load does not change; 2 processes want 2 free cores for their wall-clock rate")


if __name__ == "__main__":
    main()
