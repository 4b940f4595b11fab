"""Labelling: pplkit's per-step critic pass against CPL's per-segment procedure and a bare forward.

Part 1, work saved. Synthetic rollouts of button-press-v3 shape (obs 39, act 4, ``sac`` behaviour
policy with stored pre-tanh parameters; 200 episodes × 500 steps) labelled by the shipped
button-press-v3 oracle (``datasets/oracles/button-press-v3``, a 256×256 SB3 SAC, loaded as
``pplkit label --oracle`` loads it). 20,000 segments of 64 steps, N = 64 value samples, ``advantage``.

* CPL's procedure: V for every step of every segment — segments batched, each of their
  S·L steps (duplicates included) through the actor and N+1 critic evaluations, then
  Σ γ^k (Q − V) per segment;
* pplkit (:func:`pplkit.label.scores.compute_scores`): the distinct covered steps once, segment
  scores from discounted suffix sums.

Both draw the sampled actions from :class:`pplkit.label.step_noise.StepNoise` (keyed by step), so their
scores must agree to float32 rounding.

Part 2, speed of the critic pass. (state, action) pairs per second of the pass as ``pplkit label``
runs it — :func:`pplkit.label.critic.evaluate_values`, the function ``compute_scores`` calls, at
the default ``--batch-size`` 65,536 and N = 64 — against a bare ``model.critic(obs, act)``
forward of the same critic on batches of 16,384 pairs, in alternating rounds on the same pair
count (median), each with wall, user and system seconds (``resource.getrusage``) and minor page
faults. Then ``pplkit label --score advantage`` end to end through the CLI's own function
(:func:`pplkit.label.labeller.label_rollouts`) on 100 episodes × 500 steps with 5,000 segments
of 64, its critic pass timed the same way.

Threads: whatever ``pplkit label`` gets. The CLI never sets torch's thread count, so the pass
runs on torch's default: ``OMP_NUM_THREADS`` (or ``MKL_NUM_THREADS``) where set, else one thread
per physical core (2 on the 2-core development machine); this benchmark leaves it alone too
(``--threads`` overrides both).

What the system time was (found with ``getrusage`` page-fault counts, ``perf stat -e
page-faults`` and ``strace -c -f``): page faults. A batch of 65,536 pairs has (65,536, 256)
float32 hidden layers, 64 MiB each, four per batch (two layers × twin critics). glibc's malloc
serves blocks above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and hands them
back with ``munmap`` on free, so every batch took ~65,000 page faults of kernel-zeroed 4 KiB
pages — about one fault per (state, action) pair, a quarter to a third of the pass's CPU time as
system time (part 3 on the 2-core machine: 3,143,592 faults, 11.3 s sys of 46.4 s CPU). The
hidden layers now go into buffers reused from batch to batch
(:class:`pplkit.label.critic.Workspace`, ``torch.addmm(…, out=…)``: the same kernels on the same
shapes, bit-identical scores): 32,762 faults (the buffers' first touch), 0.1 s sys. Not the
cause: float64 → float32 copies (the observations are float32 already), StepNoise pages (64 KiB
each), thread oversubscription (futex waits cost wall time, not system time). The bare forward
keeps some of the same cost (16 MiB layers, malloc trims and re-faults them), so its own system
time is shown too.

Bars (benchmarks/README.md, "Speed bars"): ≥ 10× faster than CPL's procedure with the same scores;
the critic pass ≥ 0.9× the bare forward's (s, a)/s (wall clock, median of alternating rounds).

    python -m benchmarks.bench_label [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch


class ShapeEnv(gym.Env):
    """An env with button-press-v3's spaces, only so SB3 can build a SAC (never stepped)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (39,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)

    def reset(self, *, seed=None, options=None):  # noqa: ANN001 - gym signature
        return np.zeros(39), {}

    def step(self, action):  # noqa: ANN001
        return np.zeros(39), 0.0, False, False, {}


def synthetic_rollouts(episodes: int, steps: int, seed: int = 0):
    """Rollouts of button-press-v3 shape from one ``sac`` policy (random obs, params, rewards)."""
    from pplkit.envs import describe_env
    from pplkit.storage.rollouts import PolicyRecord, Rollouts

    rng = np.random.default_rng(seed)
    T = episodes * steps
    lengths = np.full(episodes, steps, dtype=np.int32)
    offsets = np.arange(episodes, dtype=np.int64) * steps
    mean = rng.normal(0, 0.5, (T, 4)).astype(np.float32)
    log_std = rng.uniform(-2, 0, (T, 4)).astype(np.float32)
    actions = np.tanh(mean + np.exp(log_std) * rng.normal(size=(T, 4))).astype(np.float32)
    trunc = np.zeros(T, bool)
    trunc[offsets + steps - 1] = True
    rewards = rng.normal(size=T).astype(np.float32)
    return Rollouts(
        observations=rng.normal(size=(T, 39)).astype(np.float32), actions=actions, rewards=rewards,
        terminations=np.zeros(T, bool), truncations=trunc, success=np.zeros(T, bool),
        episode=np.repeat(np.arange(episodes, dtype=np.int32), steps), timestep=np.tile(np.arange(steps, dtype=np.int32), episodes),
        policy=np.zeros(T, np.int32), log_prob=rng.normal(size=T).astype(np.float32), dist_mean=mean, dist_log_std=log_std,
        episode_offset=offsets, episode_length=lengths, episode_policy=np.zeros(episodes, np.int32),
        episode_seed=np.full(episodes, -1, np.int64), episode_return=rewards.reshape(episodes, steps).sum(1).astype(np.float64),
        episode_success=np.zeros(episodes, bool), episode_terminated=np.zeros(episodes, bool), episode_truncated=np.ones(episodes, bool),
        final_observation=np.zeros((episodes, 39), np.float32), goal=None,
        policies=[PolicyRecord(id="sac-synthetic", kind="sac")], env=describe_env("button-press-v3"),
        observation_space=ShapeEnv.observation_space, action_space=ShapeEnv.action_space, has_success=True,
    )


def cpl_per_segment(model, rollouts, segments, gamma: float, n: int, seed: int, batch_size: int) -> np.ndarray:
    """CPL's procedure: Q and V (N sampled actions) at every step of every segment, then Σ γ^k (Q − V)."""
    from pplkit.label.step_noise import STREAM_VALUE_ACTIONS, StepNoise

    noise = StepNoise(seed, STREAM_VALUE_ACTIONS, n, 4)
    L = segments.length
    per_batch = max(1, batch_size // ((n + 1) * L))  # segments per batch: same (s, a) batch size as ours
    weights = torch.tensor(gamma ** np.arange(L), dtype=torch.float64)
    out = np.zeros(segments.n_segments)
    with torch.inference_mode():
        for lo in range(0, segments.n_segments, per_batch):
            rows = segments.step_rows()[lo:lo + per_batch].reshape(-1)  # (S·L,) with duplicates
            S = len(rows) // L
            obs = torch.from_numpy(rollouts.observations[rows])
            mean, log_std, _ = model.actor.get_action_dist_params(obs)
            a = torch.tanh(mean[:, None] + log_std.exp()[:, None] * noise.draw(rows))
            acts = torch.cat([torch.from_numpy(rollouts.actions[rows])[:, None], a], dim=1).reshape(-1, 4)
            o = obs[:, None].expand(-1, n + 1, 39).reshape(-1, 39)
            q = torch.cat(model.critic(o, acts), dim=1).mean(dim=1).reshape(len(rows), n + 1).double()
            adv = (q[:, 0] - q[:, 1:].mean(dim=1)).reshape(S, L)
            out[lo:lo + S] = (adv @ weights).numpy()
    return out


def bare_forward(model, pairs: int, batch: int) -> float:
    """CPU seconds of ``model.critic(obs, act)`` over ``pairs`` random (state, action) pairs in batches of ``batch``."""
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn((batch, 39), generator=gen)
    act = torch.rand((batch, 4), generator=gen) * 2 - 1
    with torch.inference_mode():
        t = time.process_time()
        done = 0
        while done < pairs:
            n = min(batch, pairs - done)
            model.critic(obs[:n], act[:n])
            done += n
    return time.process_time() - t


ORACLE = Path(__file__).resolve().parent.parent / "datasets" / "oracles" / "button-press-v3"
BARE_BATCH = 16384


@dataclasses.dataclass
class Usage:
    """Wall, user and system seconds and minor page faults of one timed piece of work of ``pairs`` (s, a)."""

    pairs: int
    wall: float
    user: float
    sys: float
    faults: int

    @property
    def rate(self) -> float:
        """(s, a) per wall-clock second."""
        return self.pairs / self.wall

    @property
    def cpu_rate(self) -> float:
        """(s, a) per CPU second (user + system) of this process."""
        return self.pairs / max(self.user + self.sys, 1e-9)


class Meter:
    """``with Meter(pairs) as m: …`` → ``m.usage``: perf_counter and getrusage(RUSAGE_SELF) around the block."""

    def __init__(self, pairs: int) -> None:
        self.pairs = pairs
        self.usage: Usage | None = None

    def __enter__(self) -> Meter:
        self._r = resource.getrusage(resource.RUSAGE_SELF)
        self._t = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        t = time.perf_counter() - self._t
        r = resource.getrusage(resource.RUSAGE_SELF)
        self.usage = Usage(self.pairs, t, r.ru_utime - self._r.ru_utime, r.ru_stime - self._r.ru_stime,
                           r.ru_minflt - self._r.ru_minflt)


def label_threads() -> tuple[int, str]:
    """torch's thread count here and where it comes from — what ``pplkit label`` runs on (it never sets it)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        if os.environ.get(var):
            return torch.get_num_threads(), f"{var}={os.environ[var]}"
    return torch.get_num_threads(), "torch's default: one per physical core"


def bare_rounds(model, pairs: int, batch: int = BARE_BATCH) -> Usage:
    """``model.critic(obs, act)`` on ``pairs`` random (s, a) in batches of ``batch``, timed."""
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn((batch, 39), generator=gen)
    act = torch.rand((batch, 4), generator=gen) * 2 - 1
    with torch.inference_mode(), Meter(pairs) as m:
        done = 0
        while done < pairs:
            n = min(batch, pairs - done)
            model.critic(obs[:n], act[:n])
            done += n
    return m.usage


def pass_rounds(model, alpha: float, rollouts, steps: np.ndarray, config) -> Usage:
    """The critic pass of ``pplkit label`` at ``steps``: :func:`evaluate_values`, as ``estimate_steps`` calls it, timed."""
    from pplkit.actions import ActionScaler
    from pplkit.label.critic import evaluate_values

    unit = ActionScaler(rollouts.action_space).scale(rollouts.actions)
    with Meter(len(steps) * (config.value_samples + 1)) as m:
        evaluate_values(model, alpha, rollouts.observations, unit, steps, config)
    return m.usage


def value_batch(config) -> int:
    """States per batch of the critic pass."""
    from pplkit.label.critic import value_batch_states

    return value_batch_states(config)


def alternating(model, alpha: float, rollouts, config, states: int, rounds: int) -> tuple[list[Usage], list[Usage]]:
    """``rounds`` × (critic pass on ``states`` steps, bare forward on the same pair count), alternating."""
    steps = np.arange(states)
    pairs = states * (config.value_samples + 1)
    bare_rounds(model, BARE_BATCH)  # warm-up
    pass_rounds(model, alpha, rollouts, steps[:value_batch(config)], config)
    ours, bare = [], []
    for _ in range(rounds):
        ours.append(pass_rounds(model, alpha, rollouts, steps, config))
        bare.append(bare_rounds(model, pairs))
    return ours, bare


def label_end_to_end(oracle, episodes: int, steps: int, segments: int, length: int, seed: int) -> tuple[dict, Usage, Usage]:
    """``pplkit label --score advantage`` through the CLI's function on synthetic rollouts written to a file.

    Returns the file's ``critic_pass`` stats, the critic pass's usage (``estimate_steps``, the
    whole pass, timed around) and the whole call's.
    """
    import pplkit.label.scores as scores
    from pplkit.label.labeller import LabelConfig, label_rollouts
    from pplkit.storage.rollouts import write_rollouts

    rollouts = synthetic_rollouts(episodes, steps, seed)
    config = LabelConfig(scores=("advantage",), segments=segments, segment_length=length, value_samples=64, seed=seed)
    passes: list[Usage] = []
    inner = scores.estimate_steps

    def timed(*args, **kwargs):  # the whole critic pass, as compute_scores calls it
        with Meter(0) as m:
            out = inner(*args, **kwargs)
        m.usage.pairs = out.stats.critic_pairs
        passes.append(m.usage)
        return out

    with tempfile.TemporaryDirectory(prefix="bench-label-") as tmp:
        path = Path(tmp) / "rollouts.h5"
        write_rollouts(path, rollouts)
        scores.estimate_steps = timed
        try:
            with Meter(0) as whole:
                labels = label_rollouts(config, path, oracle, Path(tmp) / "labels.h5")
        finally:
            scores.estimate_steps = inner
    stats = labels.attrs["critic_pass"]
    whole.usage.pairs = stats["critic_pairs"]
    return stats, passes[0], whole.usage


def _row(name: str, u: Usage) -> str:
    return (f"{name:<44} {u.wall:>7.2f} {u.user:>7.2f} {u.sys:>7.2f} {u.faults:>10,} {u.pairs:>11,} "
            f"{u.rate:>12,.0f} {u.cpu_rate:>12,.0f}")


def _median_usage(us: list[Usage]) -> Usage:
    med = statistics.median
    return Usage(us[0].pairs, med(u.wall for u in us), med(u.user for u in us), med(u.sys for u in us),
                 int(med(u.faults for u in us)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="20 episodes × 250 steps, 1,000 segments (same step reuse)")
    parser.add_argument("--value-samples", type=int, default=64)
    parser.add_argument("--batch-size", type=int, default=65536, help="(state, action) pairs per critic forward")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: as pplkit label, torch's own count)")
    parser.add_argument("--skip-cpl", action="store_true", help="leave out part 1 (CPL's procedure, most of the run time)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from pplkit.label import LabelConfig
    from pplkit.label.critic import CriticConfig
    from pplkit.label.oracle_input import load_label_oracle
    from pplkit.label.scores import compute_scores
    from pplkit.label.segments import sample_segments

    threads, why = label_threads()
    if args.threads:
        why = "--threads"
    oracle = load_label_oracle(LabelConfig(scores=("advantage",)), ORACLE)  # as pplkit label --oracle loads it
    model = oracle.model
    episodes, steps, K, L = (20, 250, 1000, 64) if args.quick else (200, 500, 20000, 64)
    N = args.value_samples
    rollouts = synthetic_rollouts(episodes, steps, args.seed)
    config = CriticConfig(gamma=0.99, value_samples=N, batch_size=args.batch_size, seed=args.seed)
    print(f"oracle: {ORACLE.relative_to(ORACLE.parent.parent.parent)} ({oracle.id}, 256×256 SB3 SAC); torch {torch.__version__}, "
          f"{threads} threads ({why}); critic batch {args.batch_size:,} (s,a) = {value_batch(config):,} states × {N + 1}")
    ok = True

    if not args.skip_cpl:
        print(f"\n## 1. work saved: {episodes} episodes × {steps} steps (obs 39, act 4), {K:,} segments of {L}, N = {N}")
        segments = sample_segments(rollouts.episode_offset, rollouts.episode_length, rollouts.episode_policy,
                                   rollouts.policy_ids(), K, L, np.random.default_rng(args.seed))
        t, c = time.perf_counter(), time.process_time()
        scores, stats = compute_scores(["advantage"], rollouts, segments, model=model, alpha=0.0, config=config)
        ours_s, ours_cpu = time.perf_counter() - t, time.process_time() - c
        ours = scores["advantage"].values
        t, c = time.perf_counter(), time.process_time()
        ref = cpl_per_segment(model, rollouts, segments, 0.99, N, args.seed, args.batch_size)
        ref_s, ref_cpu = time.perf_counter() - t, time.process_time() - c
        ref_pairs = K * L * (N + 1)
        diff = float(np.max(np.abs(ours - ref)))
        scale = float(np.max(np.abs(ref)))
        print(f"\n{'method':<42} {'wall s':>8} {'CPU s':>8} {'(s,a) evaluated':>16} {'speed-up wall':>14} {'speed-up CPU':>13}")
        print(f"{'CPL per-segment (V at every segment step)':<42} {ref_s:>8.2f} {ref_cpu:>8.2f} {ref_pairs:>16,} {1.0:>14.2f} {1.0:>13.2f}")
        print(f"{'pplkit (distinct steps + suffix sums)':<42} {ours_s:>8.2f} {ours_cpu:>8.2f} {stats.critic_pairs:>16,} "
              f"{ref_s / ours_s:>14.2f} {ref_cpu / ours_cpu:>13.2f}")
        print(f"\ndistinct covered steps: {stats.value_states:,} of {rollouts.n_steps:,}; segment steps: {K * L:,} "
              f"({K * L / stats.value_states:.1f}× reuse)")
        print(f"max |score difference| vs CPL's procedure: {diff:.2e} (scores up to {scale:.2f})")
        # CPU time of this process: robust to other load on a shared machine (wall time shown too).
        speedup = ref_cpu / ours_cpu
        same = diff <= 1e-4 * max(1.0, scale)
        print(f"\nbar: same scores (≤ 1e-4 relative): {'met' if same else 'NOT met'}")
        print(f"bar: ≥ 10× faster than CPL's per-segment procedure: {speedup:.1f}× in CPU time ({ref_s / ours_s:.1f}× wall) — "
              f"{'met' if speedup >= 10 else 'NOT met'}")
        ok = same and speedup >= 10

    states = min(rollouts.n_steps, (2 if args.quick else 8) * value_batch(config))
    rounds = 3 if args.quick else 7
    print(f"\n## 2. speed of the critic pass: {rounds} alternating rounds of {states:,} states × {N + 1} = "
          f"{states * (N + 1):,} (s,a), {threads} threads")
    ours, bare = alternating(model, float(oracle.alpha), rollouts, config, states, rounds)
    ratios = [o.rate / b.rate for o, b in zip(ours, bare)]
    cpu_ratios = [o.cpu_rate / b.cpu_rate for o, b in zip(ours, bare)]
    ratio, cpu_ratio = statistics.median(ratios), statistics.median(cpu_ratios)
    head = (f"\n{'(median of rounds)':<44} {'wall s':>7} {'user s':>7} {'sys s':>7} {'faults':>10} {'(s,a)':>11} "
            f"{'(s,a)/s':>12} {'(s,a)/CPU s':>12}")
    print(head)
    print(_row("pplkit critic pass (evaluate_values)", _median_usage(ours)))
    print(_row(f"bare model.critic(obs, act), batch {BARE_BATCH:,}", _median_usage(bare)))
    print(f"ratio pass / bare per round: wall {', '.join(f'{r:.2f}' for r in ratios)} (median {ratio:.2f}); "
          f"CPU {', '.join(f'{r:.2f}' for r in cpu_ratios)} (median {cpu_ratio:.2f})")

    e_ep, e_steps, e_K = (20, 250, 1000) if args.quick else (100, 500, 5000)
    print(f"\n## 3. pplkit label --score advantage end to end (label_rollouts, the CLI's function): "
          f"{e_ep} episodes × {e_steps} steps, {e_K:,} segments of {L}, N = 64, {threads} threads")
    stats, critic, whole = label_end_to_end(oracle, e_ep, e_steps, e_K, L, args.seed)
    bare_rate = _median_usage(bare).rate
    print(head)
    print(_row("critic pass (estimate_steps)", critic))
    print(_row("whole label_rollouts call", whole))
    reported = stats["critic_pairs"] / stats["critic_seconds"]
    print(f"label reports: critic pass {stats['value_states']:,} distinct states, {stats['critic_pairs']:,} (s,a) in "
          f"{stats['critic_seconds']:.1f} s ({reported:,.0f}/s) = {reported / bare_rate:.2f}× the bare forward's median")
    print(f"page faults in the critic pass: {critic.faults:,} = {critic.faults / critic.pairs:.3f} per (s,a) "
          f"(fresh 64 MiB hidden layers every batch, before the reused buffers: ≈ 1 per (s,a), ~⅓ of the CPU as system time)")

    print(f"\nbar: critic pass ≥ 0.9× a bare critic(obs, act) forward of {BARE_BATCH:,} (wall (s,a)/s, median of rounds): "
          f"{ratio:.2f}× — {'met' if ratio >= 0.9 else 'NOT met'}")
    ok = ok and ratio >= 0.9
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
