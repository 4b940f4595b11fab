"""Online teacher: one query of B-Pref's default size against the bare critic forward on the same (s, a).

A query of 128 pairs × 50 steps (B-Pref's ``mb_size`` and ``segment``) of button-press-v3 shape
(obs 39, act 4, ``sac`` behaviour parameters), labelled by :meth:`pplkit.teacher.Teacher.label`
with ``policy-regret`` (N = 64 value samples, Bradley-Terry τ = 1, mistakes 0.1), the oracle an
untrained 256×256 SB3 SAC, so it runs anywhere. The whole call is timed: laying the query out,
the actor and critic pass, the KL pass, the discounted sums, labels and flip probabilities.

Reference, same run: ``model.critic(obs, act)`` of the same critic on the same number of
(state, action) pairs (2·128·50·(N + 1)), in batches of the teacher's size. The two alternate in
rounds, timed in CPU seconds of this process (robust to other load); the ratio is the median
over rounds of (teacher (s, a)/s) / (bare (s, a)/s).

Bar (benchmarks/README.md, "Speed bars"): ≥ 0.5×.

    python -m benchmarks.bench_teacher [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch

from benchmarks.bench_label import ShapeEnv, bare_forward


def query(pairs: int, length: int, seed: int):
    """A query of button-press-v3 shape with ``sac`` behaviour parameters and random rewards."""
    from pplkit.teacher import SegmentPairs

    rng = np.random.default_rng(seed)
    shape = (pairs, 2, length)
    mean = rng.normal(0, 0.5, (*shape, 4)).astype(np.float32)
    log_std = rng.uniform(-2, 0, (*shape, 4)).astype(np.float32)
    actions = np.tanh(mean + np.exp(log_std) * rng.normal(size=(*shape, 4))).astype(np.float32)
    return SegmentPairs(observations=rng.normal(size=(*shape, 39)).astype(np.float32), actions=actions,
                        rewards=rng.normal(size=shape).astype(np.float32), dist_mean=mean, dist_log_std=log_std)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="3 rounds instead of 7 (same query size)")
    parser.add_argument("--pairs", type=int, default=128, help="pairs per query (B-Pref's mb_size)")
    parser.add_argument("--length", type=int, default=50, help="steps per segment (B-Pref's segment)")
    parser.add_argument("--value-samples", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from stable_baselines3 import SAC

    from pplkit.label import LabelConfig, ModelOracle
    from pplkit.teacher import Teacher

    model = SAC("MlpPolicy", ShapeEnv(), policy_kwargs=dict(net_arch=[256, 256]), seed=args.seed, device="cpu")
    model.policy.set_training_mode(False)
    config = LabelConfig(scores=("policy-regret",), value_samples=args.value_samples, label="bradley-terry",
                         temperature=1.0, mistake_rate=0.1, seed=args.seed)
    teacher = Teacher(config, ModelOracle(model, alpha=0.1))
    pairs = query(args.pairs, args.length, args.seed)
    n_sa = 2 * args.pairs * args.length * (args.value_samples + 1)
    print(f"query: {args.pairs} pairs × {args.length} steps (obs 39, act 4), policy-regret, N = {args.value_samples}, "
          f"256×256 SAC, torch {torch.__version__} ({torch.get_num_threads()} threads), batch {config.batch_size} (s,a)")

    teacher.label(pairs)  # warm-up (first-call allocations)
    bare_forward(model, config.batch_size, config.batch_size)
    rounds = 3 if args.quick else 7
    rows = []
    for _ in range(rounds):
        t, w = time.process_time(), time.perf_counter()
        answer = teacher.label(pairs)
        cpu, wall = time.process_time() - t, time.perf_counter() - w
        bare = bare_forward(model, n_sa, config.batch_size)
        rows.append((cpu, wall, bare, answer.stats))
    assert answer.stats.critic_pairs == n_sa, (answer.stats.critic_pairs, n_sa)
    cpu = statistics.median(r[0] for r in rows)
    wall = statistics.median(r[1] for r in rows)
    bare = statistics.median(r[2] for r in rows)
    ratio = statistics.median((n_sa / r[0]) / (n_sa / r[2]) for r in rows)
    critic = statistics.median(r[3].critic_seconds for r in rows)
    kl = statistics.median(r[3].kl_seconds for r in rows)

    print(f"\n{'what (median of ' + str(rounds) + ' alternating rounds)':<44} {'CPU s':>8} {'wall s':>8} {'(s,a)/CPU s':>14} {'ratio':>7}")
    print(f"{'bare model.critic(obs, act), same (s,a)':<44} {bare:>8.3f} {'':>8} {n_sa / bare:>14,.0f} {1.0:>7.2f}")
    print(f"{'Teacher.label, policy-regret (whole call)':<44} {cpu:>8.3f} {wall:>8.3f} {n_sa / cpu:>14,.0f} {ratio:>7.2f}")
    print(f"\n(s,a) per query: {n_sa:,} ({2 * args.pairs * args.length:,} states × {args.value_samples + 1} actions); "
          f"inside the call (wall): value pass {critic:.3f} s, KL pass {kl:.3f} s, the rest {max(wall - critic - kl, 0):.3f} s")
    print(f"labels: {int(answer.keep.sum())} answered, {int(answer.tie.sum())} ties, {int(answer.mistake.sum())} mistakes; "
          f"mean flip probability {float(np.mean(answer.flip_probability)):.3g}")
    ok = ratio >= 0.5
    print(f"\nbar: teacher throughput ≥ 0.5× the bare critic forward on the same (s,a): {ratio:.2f}× — {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
