"""The truncation tail of policy-regret against ground truth recorded past the time limit.

PPL's penalty K_t = Σ_{l≥1} γ^l KL(β ‖ π*)_{t+l} needs the KL after a time-limited episode's
end, which a dataset does not hold. Here it is recorded: Pendulum-v1 with its time limit
raised to ``--long`` steps (default 1,200), labelled as if the limit were ``--horizon``
(default 200, Pendulum's own). For every episode and step t < T:

* truth: K_t from the recorded future up to ``--long`` (what is left after it is
  γ^(long − t) C ≤ 4e-5 C for γ = 0.99, negligible);
* ``zero``: K_t from the first T steps only, nothing after T (pplkit before label
  definitions 2);
* ``bootstrap`` (pplkit's default): the first T steps plus γ^(T−t) C, C = the mean KL of the
  episode's last W steps / (1 − γ), W = round(1/(1 − γ)) = 100 (:mod:`pplkit.label.truncation`).

The KL is pplkit's own (:func:`pplkit.label.critic.evaluate_kl`: closed form for ``sac``,
Monte-Carlo for ``gaussian-noise`` and ``random``). The oracle is a small SB3 SAC trained here
(64×64, ``--train-steps``); the behaviour policies are two of its earlier checkpoints (``sac``),
the oracle with Gaussian action noise σ = 0.3 (``gaussian-noise``) and ``random``. The error
is the mean absolute error of K over the last 100 steps before T, per policy and over all.

Bar: the bootstrap tail cuts the zero tail's mean absolute error at least 5×.

    python -m benchmarks.bench_truncation [--quick]
"""

from __future__ import annotations

import argparse
import copy
import sys
import time

import numpy as np
import torch


def train_oracle(steps: int, checkpoints: tuple[int, ...], seed: int):
    """A 64×64 SB3 SAC on Pendulum-v1 and copies of its policy at ``checkpoints`` steps (in memory)."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    from pplkit.envs import describe_env, make_env

    def fresh():
        env = make_env(describe_env("Pendulum-v1", seed=seed))
        return SAC("MlpPolicy", env, policy_kwargs=dict(net_arch=[64, 64]), learning_starts=500, seed=seed, device="cpu")

    model = fresh()
    saved: dict[int, object] = {}

    class Keep(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps in checkpoints:
                copy_ = fresh()
                copy_.policy.load_state_dict(copy.deepcopy(model.policy.state_dict()))
                copy_.policy.set_training_mode(False)
                saved[self.num_timesteps] = copy_
            return True

    model.learn(steps, callback=Keep())
    model.policy.set_training_mode(False)
    return model, saved


def measure(kl: np.ndarray, lengths: np.ndarray, horizon: int, gamma: float, window: int | None, last: int):
    """(truth, zero, bootstrap) K over the first ``horizon`` steps of each episode: three (E, horizon) arrays."""
    from pplkit.label.discounting import EpisodeLayout, future_kl
    from pplkit.label.truncation import tail_values

    E = len(lengths)
    long = int(lengths[0])
    truth = future_kl(kl, EpisodeLayout.from_lengths(lengths), gamma).reshape(E, long)[:, :horizon]
    cut_kl = kl.reshape(E, long)[:, :horizon].ravel()
    cut = EpisodeLayout.from_lengths([horizon] * E)
    zero = future_kl(cut_kl, cut, gamma).reshape(E, horizon)
    C = tail_values(cut_kl, cut.offset, cut.length, np.ones(E, bool), gamma, "bootstrap", window)
    boot = future_kl(cut_kl, cut, gamma, C).reshape(E, horizon)
    return truth, zero, boot


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="4,000 training steps, 4 episodes per policy")
    parser.add_argument("--train-steps", type=int, default=None, help="oracle training steps (default 8,000; quick 4,000)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per behaviour policy (default 12; quick 4)")
    parser.add_argument("--horizon", type=int, default=200, help="the time limit T the labels see")
    parser.add_argument("--long", type=int, default=1200, help="the time limit the episodes are recorded with")
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save", help="also write the per-step KL, episode lengths and policies to this .npz")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from pplkit.envs import describe_env
    from pplkit.label.critic import CriticConfig, evaluate_kl
    from pplkit.oracle.zoo_models import entropy_coefficient
    from pplkit.record import RecordConfig, behaviour_from_model, random_behaviour, record_rollouts

    steps = args.train_steps or (4000 if args.quick else 8000)
    episodes = args.episodes or (4 if args.quick else 12)
    checkpoints = (steps // 5, steps // 2)
    last = 100
    t0 = time.perf_counter()
    oracle, saved = train_oracle(steps, checkpoints, args.seed)
    alpha = entropy_coefficient(oracle)
    train_s = time.perf_counter() - t0
    behaviours = [behaviour_from_model(saved[c], "sac", policy_id=f"sac-step{c}") for c in checkpoints]
    behaviours.append(behaviour_from_model(oracle, "gaussian-noise", policy_id=f"sac-step{steps}-oracle", sigma=0.3))
    behaviours.append(random_behaviour(oracle.action_space))
    t0 = time.perf_counter()
    config = RecordConfig(policies=tuple(b.record.id for b in behaviours), episodes=episodes, seed=args.seed + 1,
                          max_episode_steps=args.long, num_envs=4)
    rec = record_rollouts(config, describe_env("Pendulum-v1"), behaviours)
    r = rec.rollouts
    assert np.all(r.episode_length == args.long) and not r.episode_terminated.any()
    kl = evaluate_kl(oracle, r, np.arange(r.n_steps), CriticConfig(gamma=args.gamma, kl_samples=64, seed=args.seed))
    record_s = time.perf_counter() - t0
    if args.save:
        np.savez(args.save, kl=kl, lengths=np.asarray(r.episode_length), episode_policy=np.asarray(r.episode_policy),
                 policy_ids=np.array(r.policy_ids()), gamma=args.gamma, horizon=args.horizon)
    print(f"Pendulum-v1, episodes recorded to {args.long} steps and labelled on the first T = {args.horizon}; "
          f"γ = {args.gamma}; oracle: 64×64 SAC, {steps} steps (α = {alpha:.3g}); {episodes} episodes per policy; "
          f"{train_s:.0f} s training, {record_s:.0f} s recording + KL")
    print(f"mean absolute error of K_t over t = T−{last} … T−1 against the recorded future (nats; × α for score units)\n")
    print(f"{'behaviour policy':<30} {'kind':<15} {'mean K (truth)':>14} {'MAE zero':>10} {'MAE bootstrap':>14} {'ratio':>7}")
    ep_policy = np.asarray(r.episode_policy)
    truth, zero, boot = measure(kl, np.asarray(r.episode_length), args.horizon, args.gamma, None, last)
    sl = slice(args.horizon - last, args.horizon)
    for p, rec_p in enumerate(r.policies):
        sel = ep_policy == p
        mz = np.abs(zero[sel, sl] - truth[sel, sl]).mean()
        mb = np.abs(boot[sel, sl] - truth[sel, sl]).mean()
        print(f"{rec_p.id:<30} {rec_p.kind:<15} {truth[sel, sl].mean():>14.3f} {mz:>10.3f} {mb:>14.3f} {mz / mb:>7.1f}")
    mz = np.abs(zero[:, sl] - truth[:, sl]).mean()
    mb = np.abs(boot[:, sl] - truth[:, sl]).mean()
    ratio = mz / mb
    print(f"{'all':<30} {'':<15} {truth[:, sl].mean():>14.3f} {mz:>10.3f} {mb:>14.3f} {ratio:>7.1f}")
    print(f"\nin score units (α = {alpha:.3g}): zero tail {alpha * mz:.3f}, bootstrap {alpha * mb:.3f} per step of K")
    print("\nwindow W of the bootstrap (all policies):", end="")
    for w in (25, 50, 100, 200):
        _, z, b = measure(kl, np.asarray(r.episode_length), args.horizon, args.gamma, w, last)
        print(f"  W={w}: {mz / np.abs(b[:, sl] - truth[:, sl]).mean():.1f}×", end="")
    print()
    ok = ratio >= 5
    print(f"\nbar: the bootstrap tail cuts the zero tail's mean absolute error ≥ 5× over the last {last} steps: "
          f"{ratio:.1f}× — {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
