"""A small PEBBLE-style loop: SB3 SAC learns Pendulum-v1 from a reward model trained on pplkit teacher answers.

The agent never sees the env's reward. Every ``--feedback-every`` env steps:

1. candidates: ``--candidates`` random pairs of ``--segment``-step windows of the episodes seen so far
   (states, actions and the env's rewards, which only the teacher reads);
2. query selection: the ``--queries`` pairs on which the reward-model ensemble disagrees most
   (:func:`pplkit.teacher.selection.disagreement`; uniform before the first model);
3. the teacher answers (:class:`pplkit.teacher.Teacher`, ``pplkit label``'s options: by default
   B-Pref's scripted teacher, ``reward`` scores, Bradley-Terry β = ``--beta``, ``--mistake-rate``;
   with ``--oracle ZOO_OR_ZIP`` any regret score, ``--score policy-regret`` reading the behaviour
   distribution from the current agent);
4. the ensemble (``--ensemble`` MLPs r̂(s, a), tanh output) is trained on every label so far with the
   Bradley-Terry cross-entropy of the segment sums, and the agent's replay buffer is relabelled
   with the ensemble mean (PEBBLE's relabelling);
5. SAC trains on for ``--feedback-every`` steps on r̂.

After each round the deterministic policy's *true* return is evaluated over ``--eval-episodes``.

    python examples/online_pbrl.py                         # 6,000 steps, about 2 minutes on 2 cores
    python examples/online_pbrl.py --steps 3000 --feedback-every 1000 --queries 32
    python examples/online_pbrl.py --oracle runs/pendulum-zoo --score policy-regret
"""

from __future__ import annotations

import argparse
import sys
import time

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

from pplkit.actions import ActionScaler
from pplkit.label import LabelConfig
from pplkit.record.policies import make_policy
from pplkit.teacher import SegmentPairs, Teacher, load_teacher
from pplkit.teacher.selection import disagreement, uniform


class RewardEnsemble:
    """``n`` MLPs r̂_e(s, a) (unit actions), trained with the Bradley-Terry loss on segment sums."""

    def __init__(self, obs_dim: int, act_dim: int, n: int, hidden: int, lr: float, seed: int) -> None:
        torch.manual_seed(seed)
        self.nets = [nn.Sequential(nn.Linear(obs_dim + act_dim, hidden), nn.LeakyReLU(), nn.Linear(hidden, hidden),
                                   nn.LeakyReLU(), nn.Linear(hidden, 1), nn.Tanh()) for _ in range(n)]
        self.opts = [torch.optim.Adam(net.parameters(), lr=lr) for net in self.nets]

    def member(self, e: int):  # noqa: ANN201 - a reward callable for pplkit.teacher.selection
        def reward(obs: np.ndarray, unit_act: np.ndarray) -> np.ndarray:
            x = torch.from_numpy(np.concatenate([obs, unit_act], axis=-1).astype(np.float32))
            with torch.no_grad():
                return self.nets[e](x)[..., 0].numpy()
        return reward

    def mean(self, obs: np.ndarray, unit_act: np.ndarray) -> np.ndarray:
        return np.mean([self.member(e)(obs, unit_act) for e in range(len(self.nets))], axis=0)

    def train(self, seg_a: np.ndarray, seg_b: np.ndarray, label: np.ndarray, epochs: int, batch: int,
              rng: np.random.Generator) -> float:
        """Fit every member on (segments a, b, P(a ≻ b)); returns the ensemble's accuracy on the decided labels."""
        xa, xb = torch.from_numpy(seg_a), torch.from_numpy(seg_b)
        y = torch.from_numpy(label.astype(np.float32))
        for net, opt in zip(self.nets, self.opts):
            for _ in range(epochs):
                order = torch.from_numpy(rng.permutation(len(y)))  # each member its own order (bootstrap-like)
                for lo in range(0, len(y), batch):
                    idx = order[lo:lo + batch]
                    logit = net(xa[idx]).sum(dim=(1, 2)) - net(xb[idx]).sum(dim=(1, 2))
                    loss = nn.functional.binary_cross_entropy_with_logits(logit, y[idx])
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
        with torch.no_grad():
            logit = torch.stack([net(xa).sum(dim=(1, 2)) - net(xb).sum(dim=(1, 2)) for net in self.nets]).mean(0)
        decided = y != 0.5
        return float(((logit > 0) == (y > 0.5))[decided].float().mean()) if decided.any() else float("nan")


class LearnedReward(gym.Wrapper):
    """Gives the agent r̂(s, a) and keeps what the teacher may read: states, actions, true rewards per episode."""

    def __init__(self, env: gym.Env, ensemble: RewardEnsemble) -> None:
        super().__init__(env)
        self.ensemble = ensemble
        self.scaler = ActionScaler(env.action_space)
        self.episodes: list[dict[str, np.ndarray]] = []
        self._obs: list[np.ndarray] = []
        self._act: list[np.ndarray] = []
        self._rew: list[float] = []
        self._last = None

    def reset(self, **kwargs):  # noqa: ANN003, ANN201
        obs, info = self.env.reset(**kwargs)
        self._last = obs
        return obs, info

    def step(self, action):  # noqa: ANN001, ANN201
        obs, reward, terminated, truncated, info = self.env.step(action)
        unit = self.scaler.scale(np.asarray(action, np.float32)[None])[0]
        self._obs.append(np.asarray(self._last, np.float32))
        self._act.append(np.asarray(action, np.float32))
        self._rew.append(float(reward))
        r_hat = float(self.ensemble.mean(np.asarray(self._last, np.float32)[None], unit[None])[0])
        self._last = obs
        if terminated or truncated:
            self.episodes.append({"obs": np.stack(self._obs), "act": np.stack(self._act), "rew": np.asarray(self._rew, np.float32),
                                  "terminated": np.array(bool(terminated))})
            self._obs, self._act, self._rew = [], [], []
        return obs, r_hat, terminated, truncated, info


def candidate_pairs(episodes: list[dict[str, np.ndarray]], n: int, length: int, rng: np.random.Generator) -> SegmentPairs:
    """``n`` pairs of random ``length``-step windows of the recorded episodes."""
    sides = {"observations": [], "actions": [], "rewards": []}
    for _ in range(2 * n):
        ep = episodes[int(rng.integers(len(episodes)))]
        t0 = int(rng.integers(len(ep["rew"]) - length + 1))
        sides["observations"].append(ep["obs"][t0:t0 + length])
        sides["actions"].append(ep["act"][t0:t0 + length])
        sides["rewards"].append(ep["rew"][t0:t0 + length])
    arrays = {k: np.stack(v).reshape(n, 2, length, *np.shape(v[0])[1:]) for k, v in sides.items()}
    return SegmentPairs(**arrays)


def evaluate(model, env_id: str, episodes: int, seed: int) -> float:  # noqa: ANN001
    env = gym.make(env_id)
    total = 0.0
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
    return total / episodes


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--steps", type=int, default=6000, help="env steps in all")
    p.add_argument("--feedback-every", type=int, default=1000, help="env steps between teacher rounds")
    p.add_argument("--queries", type=int, default=64, help="pairs asked per round")
    p.add_argument("--candidates", type=int, default=256, help="candidate pairs per round (disagreement picks --queries)")
    p.add_argument("--segment", type=int, default=25, help="steps per segment")
    p.add_argument("--score", default="reward", help="teacher score model (a regret score needs --oracle)")
    p.add_argument("--oracle", default=None, help="zoo folder, zoo.json or SAC zip for regret scores")
    p.add_argument("--beta", type=float, default=1.0, help="teacher's Bradley-Terry β (B-Pref's teacher_beta)")
    p.add_argument("--mistake-rate", type=float, default=0.0, help="teacher's ε (B-Pref's teacher_eps_mistake)")
    p.add_argument("--lr", type=float, default=3e-4, help="SAC's learning rate")
    p.add_argument("--ensemble", type=int, default=3)
    p.add_argument("--reward-epochs", type=int, default=30)
    p.add_argument("--eval-episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from stable_baselines3 import SAC

    rng = np.random.default_rng(args.seed)
    base = gym.make(args.env)
    obs_dim, act_dim = base.observation_space.shape[0], base.action_space.shape[0]
    ensemble = RewardEnsemble(obs_dim, act_dim, args.ensemble, 64, 3e-4, args.seed)
    env = LearnedReward(base, ensemble)
    model = SAC("MlpPolicy", env, policy_kwargs=dict(net_arch=[64, 64]), learning_rate=args.lr, learning_starts=200,
                seed=args.seed, device="cpu", verbose=0)
    # B-Pref's plain sums for reward; the regret scores keep their discount (policy-regret's KL tail needs γ < 1)
    config = LabelConfig(scores=(args.score,), gamma=1.0 if args.score == "reward" else 0.99, label="bradley-terry", beta=args.beta,
                         mistake_rate=args.mistake_rate, value_samples=16, seed=args.seed)
    teacher = load_teacher(config, args.oracle) if args.oracle else Teacher(config, action_space=base.action_space)
    behaviour = make_policy("sac", model) if args.score == "policy-regret" else None
    scaler = ActionScaler(base.action_space)
    seg_a = np.zeros((0, args.segment, obs_dim + act_dim), np.float32)
    seg_b, labels = seg_a.copy(), np.zeros(0, np.float32)

    start_return = evaluate(model, args.env, args.eval_episodes, 10_000)
    print(f"round 0: steps 0, labels 0, true return {start_return:.1f} (untrained policy)", flush=True)
    t0, done, rnd = time.perf_counter(), 0, 0
    while done < args.steps:
        chunk = min(args.feedback_every, args.steps - done)
        model.learn(chunk, reset_num_timesteps=False)
        done += chunk
        rnd += 1
        if len(env.episodes) == 0:
            continue
        cand = candidate_pairs(env.episodes, args.candidates, args.segment, rng)
        unit = dataclass_unit(cand, scaler)
        rows = (uniform(cand.n_pairs, args.queries, rng) if len(labels) == 0 else
                disagreement(unit, [ensemble.member(e) for e in range(args.ensemble)], args.queries))
        query = cand.take(rows)
        answer = teacher.label(query.with_behaviour(behaviour) if behaviour is not None else query)
        asked = unit.take(rows)
        sa = np.concatenate([asked.observations, asked.actions], axis=-1).astype(np.float32)  # (M, 2, L, D + A)
        keep = answer.keep
        seg_a, seg_b = np.concatenate([seg_a, sa[keep, 0]]), np.concatenate([seg_b, sa[keep, 1]])
        labels = np.concatenate([labels, answer.label[keep]])
        accuracy = ensemble.train(seg_a, seg_b, labels, args.reward_epochs, 64, rng)
        rb = model.replay_buffer  # PEBBLE: relabel every stored transition with the new r̂
        n = rb.size()
        rb.rewards[:n, 0] = ensemble.mean(rb.observations[:n, 0].astype(np.float32), rb.actions[:n, 0].astype(np.float32))
        ret = evaluate(model, args.env, args.eval_episodes, 10_000)
        print(f"round {rnd}: steps {done}, labels {len(labels)}, reward-model accuracy on them {accuracy:.2f}, "
              f"true return {ret:.1f}, {time.perf_counter() - t0:.0f} s", flush=True)
    final = evaluate(model, args.env, args.eval_episodes, 10_000)
    print(f"true return: {start_return:.1f} at the start, {final:.1f} after {args.steps} steps and {len(labels)} teacher labels")
    return 0


def dataclass_unit(pairs: SegmentPairs, scaler: ActionScaler) -> SegmentPairs:
    """The pairs with actions in the policy's [−1, 1] units (what the reward nets and the replay buffer use)."""
    import dataclasses

    unit = scaler.scale(np.asarray(pairs.actions, np.float32).reshape(-1, pairs.actions.shape[-1])).reshape(pairs.actions.shape)
    return dataclasses.replace(pairs, actions=unit.astype(np.float32))


if __name__ == "__main__":
    sys.exit(main())
