"""Transitions (s, a, r, s', done) for refitting an oracle's critic: from rollouts files and from oracle episodes.

A :class:`Transitions` holds N rows in SB3's replay-buffer units, the units the critic is
trained and read in:

* ``actions`` in the policy's [−1, 1] units: recorded env-unit actions go through SB3's
  ``scale_action`` map, 2 (a − low) / (high − low) − 1 in float32, the identity on a
  [−1, 1] box — exactly what the labeller does (``pplkit.actions.ActionScaler.scale``),
  so the refit critic is fitted on the (s, a) pairs it will be asked about;
* ``dones`` = 1 only where the episode *terminated*. A time-limit truncation is not
  terminal (the task goes on), so the critic bootstraps through it, as SB3 does with
  ``handle_timeout_termination``;
* ``next_observations``: the next row's observation inside an episode, and the episode's
  ``episodes/final_observation`` (the observation after its last step) at its last row.

:func:`rollouts_transitions` reads every step of a pplkit rollouts file (its env must be the
oracle's); :func:`collect_oracle_transitions` runs fresh episodes of the oracle's own sampled
policy a = tanh(μ(s) + σ(s) ε) on a few envs in lockstep (one batched actor forward per
step; ε from a ``torch.Generator`` of its own, the envs seeded ``env_seed + i``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pplkit.distributions import squashed_sample
from pplkit.envs import EnvDescription, make_env
from pplkit.episodes import run_episodes
from pplkit.errors import PplkitError

MAX_EPISODE_STEPS = 10_000  # guard for envs without a time limit: no collected episode runs longer


@dataclasses.dataclass
class Transitions:
    """N transitions in SB3's replay-buffer units (see the module doc).

    Attributes:
        observations, next_observations: (N, obs_dim) float32.
        actions: (N, act_dim) float32 in [−1, 1].
        rewards: (N,) float32.
        dones: (N,) float32, 1.0 only at a termination (never at a time limit).
        episodes: how many episodes the rows come from.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    dones: np.ndarray
    episodes: int = 0

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @classmethod
    def concat(cls, parts: list[Transitions]) -> Transitions:
        """The rows of ``parts`` one after another."""
        def joined(field: str) -> np.ndarray:
            return np.concatenate([getattr(p, field) for p in parts])

        return cls(observations=joined("observations"), actions=joined("actions"), rewards=joined("rewards"),
                   next_observations=joined("next_observations"), dones=joined("dones"),
                   episodes=sum(p.episodes for p in parts))

    def packed(self) -> torch.Tensor:
        """One (N, 2·obs_dim + act_dim + 2) float32 tensor: s | a | s' | r | done (see :func:`unpack`)."""
        return torch.from_numpy(np.concatenate(
            [self.observations, self.actions, self.next_observations, self.rewards[:, None], self.dones[:, None]],
            axis=1).astype(np.float32, copy=False))


def unpack(rows: torch.Tensor, obs_dim: int, act_dim: int) -> tuple[torch.Tensor, ...]:
    """(s (B, obs_dim), a (B, act_dim), s' (B, obs_dim), r (B, 1), done (B, 1)) views of packed rows."""
    o, a = obs_dim, act_dim
    return rows[:, :o], rows[:, o:o + a], rows[:, o + a:2 * o + a], rows[:, 2 * o + a:2 * o + a + 1], rows[:, 2 * o + a + 1:]


def unit_actions(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Env-unit actions (N, act_dim) → [−1, 1] float32: SB3's ``scale_action``, the identity on a [−1, 1] box.

    The same float32 arithmetic as the labeller's ``ActionScaler.scale``.
    """
    actions = np.asarray(actions, dtype=np.float32)
    low, high = np.asarray(low, dtype=np.float32), np.asarray(high, dtype=np.float32)
    if np.all(low == -1.0) and np.all(high == 1.0):
        return actions
    return (2.0 * ((actions - low) / (high - low)) - 1.0).astype(np.float32)


def rollouts_transitions(path: Path | str, desc: EnvDescription, observation_space: Any, action_space: Any,
                         ) -> tuple[Transitions, dict[str, Any]]:
    """Every step of the rollouts file ``path`` as transitions, and its record for zoo.json.

    The file's env must be ``desc``'s (env ids compared) and its observations and actions
    the oracle's shapes; it must hold steps, ``episodes/final_observation`` and a
    ``content_sha256``. Raises :class:`PplkitError` naming what is wrong. The per-step
    columns are read one at a time (the simulator states and frames are never read).
    """
    from pplkit.storage.rollouts import read_rollouts

    path = Path(path)
    if not path.is_file():
        raise PplkitError(f"rollouts file {path} does not exist" if not path.exists() else f"rollouts {path} is not a file",
                          "pass ROLLOUTS.h5 files written by pplkit record")
    r = read_rollouts(path, lazy=True)
    try:
        if r.env.env_id != desc.env_id:
            raise PplkitError(f"rollouts {path} are of {r.env.env_id}, the zoo's oracle of {desc.env_id}",
                              "refit an oracle on rollouts of its own task")
        digest = r.attrs.get("content_sha256")
        if not isinstance(digest, str) or not digest:
            raise PplkitError(f"rollouts {path} have no content_sha256 attribute",
                              "pass a rollouts file written by pplkit record (its checksum goes into zoo.json)")
        if r.n_steps == 0:
            raise PplkitError(f"rollouts {path} hold no steps", "record some episodes first")
        if r.final_observation is None:
            raise PplkitError(f"rollouts {path} have no episodes/final_observation (s' of each episode's last step)",
                              "re-record them with pplkit record")
        obs_shape, act_shape = tuple(observation_space.shape), tuple(action_space.shape)
        if tuple(r.observations.shape[1:]) != obs_shape or tuple(r.actions.shape[1:]) != act_shape:
            raise PplkitError(f"rollouts {path} have observations {tuple(r.observations.shape[1:])} and actions "
                              f"{tuple(r.actions.shape[1:])}, the oracle {obs_shape} and {act_shape}",
                              "refit an oracle on rollouts of its own environment")
        obs = np.asarray(r.observations, dtype=np.float32)
        final = np.asarray(r.final_observation, dtype=np.float32)
        if final.shape != (r.n_episodes, *obs_shape):
            raise PplkitError(f"rollouts {path}: episodes/final_observation has shape {final.shape}, expected "
                              f"({r.n_episodes}, {', '.join(map(str, obs_shape))})", "the file is damaged; run pplkit validate")
        nxt = np.empty_like(obs)
        nxt[:-1] = obs[1:]
        ends = np.asarray(r.episode_offset, dtype=np.int64) + np.asarray(r.episode_length, dtype=np.int64) - 1
        nxt[ends] = final
        transitions = Transitions(
            observations=obs,
            actions=unit_actions(np.asarray(r.actions), action_space.low, action_space.high),
            rewards=np.asarray(r.rewards, dtype=np.float32),
            next_observations=nxt,
            dones=np.asarray(r.terminations, dtype=bool).astype(np.float32),
            episodes=r.n_episodes,
        )
        record = {"path": str(path.resolve()), "content_sha256": digest, "env_id": r.env.env_id, "n_steps": r.n_steps,
                  "n_episodes": r.n_episodes, "policies": r.policy_ids(),
                  "terminations": int(transitions.dones.sum()),
                  "truncations": None if r.episode_truncated is None else int(np.asarray(r.episode_truncated).sum())}
    finally:
        r.close()
    return transitions, record


def episode_horizon(desc: EnvDescription) -> int:
    """Steps of a full episode of ``desc``: its time limit (the description's, else the env's own: Gymnasium's
    registered one, Meta-World's ``max_path_length``)."""
    if desc.max_episode_steps is not None:
        return int(desc.max_episode_steps)
    env = make_env(desc)
    try:
        limit = (getattr(getattr(env, "spec", None), "max_episode_steps", None)
                 or getattr(env.unwrapped, "max_path_length", None))
    finally:
        env.close()
    return int(limit) if limit else MAX_EPISODE_STEPS


def collect_oracle_transitions(model: Any, desc: EnvDescription, *, env_seed: int, noise_seed: int,
                               min_steps: int | None = None, episodes: int | None = None,
                               num_envs: int = 8) -> tuple[Transitions, dict[str, Any]]:
    """Fresh episodes of ``model``'s sampled policy (a :class:`~pplkit.oracle.checkpoint.LoadedSAC`), and their record.

    Exactly one of ``episodes`` (that many) and ``min_steps`` (the fewest whole episodes
    with at least that many steps). Env i of ``num_envs`` is seeded ``env_seed + i``
    (Gymnasium envs also at their first reset), episode k runs on env k mod n; the actions'
    noise ε comes from ``torch.Generator().manual_seed(noise_seed)``. Episodes end at
    termination or the time limit, never at a success (SAC's own collection).
    """
    if (episodes is None) == (min_steps is None):
        raise ValueError("give exactly one of episodes and min_steps")
    if episodes is None:
        assert min_steps is not None
        episodes = max(1, math.ceil(min_steps / episode_horizon(desc)))
    n = max(1, min(int(num_envs), int(episodes)))
    envs = [make_env(desc.with_seed(env_seed + i)) for i in range(n)]
    seeded = desc.source == "gymnasium"
    started = [False] * n
    gen = torch.Generator().manual_seed(int(noise_seed))
    policy = model.policy
    space = model.action_space
    rows: dict[str, list[Any]] = {"obs": [], "act": [], "rew": [], "next": [], "done": []}

    def reset(i: int, _: int) -> np.ndarray:
        first = not started[i]
        started[i] = True
        return envs[i].reset(seed=env_seed + i if (first and seeded) else None)[0]

    @torch.no_grad()
    def act(obs: np.ndarray, _: np.ndarray) -> np.ndarray:
        mean, log_std, _ = policy.actor.get_action_dist_params(torch.as_tensor(obs, dtype=torch.float32))
        eps = torch.randn(mean.shape, generator=gen, dtype=mean.dtype)
        return policy.unscale_action(squashed_sample(mean, log_std, eps).numpy().astype(np.float64))

    def keep(k: int, obs: np.ndarray, action: np.ndarray, nxt: np.ndarray, reward: float, term: bool, trunc: bool,
             info: dict) -> None:
        rows["obs"].append(obs)
        rows["act"].append(action)
        rows["rew"].append(reward)
        rows["next"].append(nxt)
        rows["done"].append(term)

    total = 0
    returns: list[float] = []
    try:
        while True:
            stats = run_episodes(envs, episodes, act, reset, max_steps=MAX_EPISODE_STEPS, on_step=keep)
            total += episodes
            returns += [float(x) for x in stats.returns]
            if min_steps is None or len(rows["rew"]) >= min_steps:
                break
            episodes = max(1, math.ceil((min_steps - len(rows["rew"])) / max(1.0, float(np.mean(stats.lengths)))))
    finally:
        for env in envs:
            env.close()
    transitions = Transitions(
        observations=np.asarray(rows["obs"], dtype=np.float32),
        actions=unit_actions(np.asarray(rows["act"]), space.low, space.high),
        rewards=np.asarray(rows["rew"], dtype=np.float32),
        next_observations=np.asarray(rows["next"], dtype=np.float32),
        dones=np.asarray(rows["done"], dtype=np.float32),
        episodes=total,
    )
    record = {"episodes": total, "steps": len(transitions), "env_seeds": [int(env_seed), int(env_seed + n - 1)],
              "noise_seed": int(noise_seed), "num_envs": n, "policy": "sampled tanh(mu + sigma eps) of the oracle",
              "mean_return": float(np.mean(returns)), "terminations": int(transitions.dones.sum())}
    return transitions, record


__all__ = ["Transitions", "collect_oracle_transitions", "episode_horizon", "rollouts_transitions", "unit_actions", "unpack"]
