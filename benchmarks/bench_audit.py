"""Benchmark the label audit's Monte-Carlo rollouts against a bare batched env loop, in one run.

On Meta-World ``drawer-open-v3`` with the shipped oracle, this records two scripted episodes,
picks ``--states`` of their steps, and times in alternating rounds:

* bare — the same rollouts with no policy: ``--envs`` envs in lockstep restore the same
  states and step exactly the actions the audit took (logged in a first, untimed run), so
  both loops visit the same states and pay the same physics;
* audit — :func:`pplkit.label.monte_carlo.run_value_job` on the same states: every rollout
  restores its state (``restore_step``), then follows the oracle's actor (numpy, row by row)
  for ``--horizon`` steps, ``--rollouts`` times per state, accumulating both returns.

Bar (benchmarks/README.md): audit ≥ 0.7 × bare env steps per second. The best round of each is
kept (a shared machine's busier minute hits both), and CPU seconds per 1,000 steps are printed
beside the wall-clock rates.

Run: ``python -m benchmarks.bench_audit [--states 16] [--rollouts 8] [--horizon 200] [--rounds 3] [--quick]``
(about 2 minutes on one core; ``--quick``: 4 states, 50 steps).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

BAR = 0.7
TASK = "drawer-open-v3"


def logged_actions(job, outputs: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    """The env actions the audit took, per wave (H, B, act_dim), rebuilt from the actor's logged outputs and the noise."""
    from pplkit.label.monte_carlo import rollout_noise

    tasks = [(r, k) for r in range(len(job.keys)) for k in range(job.rollouts)]
    B = max(1, min(job.envs, len(tasks)))
    waves, i = [], 0
    for lo in range(0, len(tasks), B):
        wave = tasks[lo:lo + B]
        noise = np.stack([rollout_noise(job.seed, int(job.keys[r]), k, job.horizon, job.actions.shape[1]) for r, k in wave])
        acts = []
        for t in range(job.horizon):
            mean, log_std = outputs[i]
            i += 1
            acts.append(np.tanh(mean + np.exp(log_std) * noise[:, t, :]))
        waves.append(np.stack(acts))
    return waves


def bare(job, waves: list[np.ndarray]) -> tuple[float, float, int]:
    """(seconds, CPU seconds, env steps) of the same rollouts with no policy: restore, then step the logged actions."""
    from pplkit.label.monte_carlo import _envs
    from pplkit.record.sim_state import SimStateSpec, replay_reset, restore_step

    spec = SimStateSpec.from_attrs(job.sim_state)
    tasks = [(r, k) for r in range(len(job.keys)) for k in range(job.rollouts)]
    B = max(1, min(job.envs, len(tasks)))
    envs = _envs(job.env_json, B)
    t0, c0 = time.perf_counter(), time.process_time()
    steps = 0
    for env in envs:
        replay_reset(env, job.episode_seed)
    for w, lo in enumerate(range(0, len(tasks), B)):
        wave = tasks[lo:lo + B]
        for i, (r, _k) in enumerate(wave):
            restore_step(envs[i], spec, job.states[r], job.observations[r], int(job.timesteps[r]))
            if job.advance[r]:
                envs[i].step(job.actions[r])
                steps += 1
        for t in range(job.horizon):
            for i in range(len(wave)):
                envs[i].step(waves[w][t, i])
                steps += 1
    return time.perf_counter() - t0, time.process_time() - c0, steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=16, help="restored states (spread over two episodes)")
    parser.add_argument("--rollouts", type=int, default=8, help="K rollouts per state")
    parser.add_argument("--horizon", type=int, default=200, help="H steps per rollout")
    parser.add_argument("--envs", type=int, default=8, help="envs in lockstep (both sides)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds; the best of each is kept")
    parser.add_argument("--quick", action="store_true", help="4 states, 50 steps, 2 rounds")
    args = parser.parse_args()
    if args.quick:
        args.states, args.horizon, args.rounds = 4, 50, 2

    import torch

    torch.set_num_threads(1)
    from pplkit.audit.config import AuditConfig
    from pplkit.data import oracles_dir
    from pplkit.envs import describe_env
    from pplkit.label.monte_carlo import ActorWeights, run_value_job, segment_states, value_jobs
    from pplkit.oracle.zoo_models import load_oracle
    from pplkit.record import RecordConfig, record_rollouts, scripted_behaviour
    from pplkit.storage.rollouts import read_rollouts

    oracle = load_oracle(oracles_dir() / TASK)
    config = AuditConfig(pairs=1, rollouts=args.rollouts, horizon=args.horizon, envs=args.envs)
    with tempfile.TemporaryDirectory(prefix="pplkit-bench-audit-") as tmp:
        desc = describe_env(TASK, max_episode_steps=200)
        path = Path(tmp) / "rollouts.h5"
        record_rollouts(RecordConfig(policies=("scripted",), episodes=2, seed=0, num_envs=2), desc,
                        scripted_behaviour(desc, sigma=0.3), out=path)
        r = read_rollouts(path)
        starts = np.linspace(0, r.n_steps - 2, args.states).astype(np.int64)
        states = segment_states(r, starts, 1)
        actor = ActorWeights.from_model(oracle.model)

        class Logging(ActorWeights):
            def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                out = super().__call__(obs)
                log.append(out)
                return out

        log: list[tuple[np.ndarray, np.ndarray]] = []
        logging_actor = Logging(actor.hidden, actor.mean, actor.log_std, actor.log_std_bounds)
        jobs = value_jobs(r, states, actor, oracle.alpha, 0.99, config)
        steps = sum(j.env_steps for j in jobs)
        actions = []  # the actions each job took: the bare loop steps exactly these, from the same states
        for job in jobs:
            log.clear()
            run_value_job(dataclasses.replace(job, actor=logging_actor))
            actions.append(logged_actions(job, list(log)))
        best = {"bare": (np.inf, np.inf), "audit": (np.inf, np.inf)}
        for _ in range(args.rounds):
            wall = cpu = 0.0
            for job, waves in zip(jobs, actions):
                w, c, n = bare(job, waves)
                wall, cpu = wall + w, cpu + c
                assert n == job.env_steps
            best["bare"] = min(best["bare"], (wall, cpu))
            t0, c0 = time.perf_counter(), time.process_time()
            done = sum(int(run_value_job(j)["env_steps"]) for j in jobs)
            best["audit"] = min(best["audit"], (time.perf_counter() - t0, time.process_time() - c0))
            assert done == steps
    rate = {k: steps / v[0] for k, v in best.items()}
    print(f"{TASK}: {len(starts)} states × {args.rollouts} rollouts × {args.horizon} steps = {steps:,} env steps, "
          f"{args.envs} envs in lockstep, best of {args.rounds} rounds, one thread")
    print()
    print("| loop | env steps/s | CPU s / 1k steps | × bare |")
    print("|---|---|---|---|")
    for k in ("bare", "audit"):
        print(f"| {k} | {rate[k]:,.0f} | {1000 * best[k][1] / steps:.3f} | {rate[k] / rate['bare']:.2f} |")
    ratio = rate["audit"] / rate["bare"]
    print()
    print(f"audit rollouts / bare env loop: {ratio:.2f}× (bar ≥ {BAR}×): {'met' if ratio >= BAR else 'NOT met'}")


if __name__ == "__main__":
    main()
