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

Run: ``python -m benchmarks.bench_render [--episodes 8] [--steps 500] [--size 64] [--quick]`` (about 3 minutes on
2 cores with OSMesa; ``--quick``: 4 episodes of 100 steps)
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
import time
from pathlib import Path

import numpy as np

BAR = 0.8


def bare_loop(rollouts: str, size: int, camera: str) -> tuple[float, int, str]:
    """In a process whose backend is set: (frames/s of restore + render, frames, sha256 of the frames)."""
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
    t0 = time.perf_counter()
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
    seconds = time.perf_counter() - t0
    return frames / seconds, frames, digest.hexdigest()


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=500, help="steps per episode (time limit; Meta-World's own is 500)")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--camera", default="corner")
    parser.add_argument("--quick", action="store_true", help="4 episodes of 100 steps")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.steps = 4, 100

    from pplkit.envs import describe_env
    from pplkit.record.recorder import record_rollouts, scripted_behaviour
    from pplkit.render.backend import choose_backend
    from pplkit.render.frames import RenderSettings
    from pplkit.render.rollouts import render_rollouts
    from pplkit.render.units import worker_pool

    backend = choose_backend()
    with tempfile.TemporaryDirectory(prefix="pplkit-bench-render-") as tmp:
        folder = Path(tmp)
        desc = describe_env("button-press-v3", max_episode_steps=args.steps)
        rollouts = folder / "rollouts.h5"
        record_rollouts(desc, scripted_behaviour(desc, sigma=0.3), episodes=args.episodes, seed=0, num_envs=2, out=rollouts)
        with worker_pool(1, backend) as pool:
            bare_rate, n, bare_digest = pool.submit(bare_loop, str(rollouts), args.size, args.camera).result()
        settings = RenderSettings(size=args.size, camera=args.camera, fast=True, backend=backend)
        runs = {}
        for processes in (1, 2):
            out = folder / f"images-{processes}.h5"
            res = render_rollouts(rollouts, out, settings, processes=processes)
            runs[processes] = (res, frames_digest(out))

    one, two = runs[1][0], runs[2][0]
    rate1, rate2 = one.frames_per_s, two.frames_per_s
    raw = 3 * args.size * args.size
    print(f"button-press-v3, {args.episodes} episodes × {args.steps} steps: {n} frames of {args.size}×{args.size} "
          f"(final observations included) from camera {args.camera}, backend {backend}, fast quality")
    print()
    print(f"{'what':<44}{'frames/s':>10}{'vs bare':>10}{'bar':>8}  ok")
    rows = [
        ("bare mujoco.Renderer loop (restore + render)", bare_rate, 1.0, None),
        ("pplkit render, 1 process (end to end)", rate1, rate1 / bare_rate, BAR),
        ("pplkit render, 2 processes (end to end)", rate2, rate2 / (2 * bare_rate), BAR),
    ]
    for what, rate, ratio, bar in rows:
        ok = "" if bar is None else ("yes" if ratio >= bar else "NO")
        ratio_text = f"{ratio:.2f}x" if bar is None or "2 processes" not in what else f"{ratio:.2f}x/p"
        print(f"{what:<44}{rate:>10.1f}{ratio_text:>10}{'' if bar is None else f'{bar:.2f}':>8}  {ok}")
    print()
    print(f"scaling: 2 processes / 1 process = {rate2 / rate1:.2f}x")
    print(f"rendering phase only (workers started to last unit back): 1 process {one.rendered_frames / one.render_seconds:.1f}"
          f" frames/s, 2 processes {two.rendered_frames / two.render_seconds:.1f} frames/s")
    print(f"bytes per frame on disk: {one.bytes_per_frame:,.0f} (raw {raw:,}: {raw / one.bytes_per_frame:.1f}x smaller); "
          f"file {one.file_bytes / 1e6:.2f} MB for {one.n_frames + one.n_final} frames")
    same = runs[1][1] == bare_digest and runs[2][1] == bare_digest and one.content_sha256 == two.content_sha256
    print(f"frames equal the bare loop's bit for bit, and 1 and 2 processes write the same file: {'yes' if same else 'NO'}")
    print("ratios divide frames/s of the same run; 2 processes want 2 free cores (on a shared machine they get less)")


if __name__ == "__main__":
    main()
