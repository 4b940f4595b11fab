"""The episode loop that evaluations, reference scores and scripted demonstrations share.

:func:`run_episodes` steps a few environments in lockstep, one ``act`` call per step for all
of those still running, and returns each episode's return, success and length. What differs
between its callers is passed in: how an env is reset for an episode (a seed, a restored
snapshot), how actions are chosen (a SAC checkpoint, uniform noise, Meta-World's scripted
expert) and what is kept of each step (``on_step``).

``pplkit record`` has a loop of its own (:mod:`pplkit.record.loop`): it captures the
simulator state and frame *before* each step, draws policy noise from per-episode streams in
fixed blocks and journals whole batches, none of which this loop needs to know about.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from pplkit.envs import step_success

if TYPE_CHECKING:  # annotations only: importing this module (an oracle config's, at --help) loads no gymnasium
    import gymnasium as gym

# act(observations (B, obs_dim), episode ids (B,)) → actions (B, act_dim) in the env's units
Act = Callable[[np.ndarray, np.ndarray], np.ndarray]
# reset(env index, episode id) → the episode's first observation
Reset = Callable[[int, int], np.ndarray]
# on_step(episode id, obs, action, next obs, reward, terminated, truncated, info)
OnStep = Callable[[int, np.ndarray, np.ndarray, np.ndarray, float, bool, bool, dict], None]


@dataclasses.dataclass(frozen=True)
class EpisodeStats:
    """Per episode, in episode order: ``returns`` (E,) float64 (undiscounted), ``successes``
    (E,) bool (any step reported ``info["success"]``), ``lengths`` (E,) int64 steps."""

    returns: np.ndarray
    successes: np.ndarray
    lengths: np.ndarray


def run_episodes(envs: Sequence[gym.Env], episodes: int, act: Act, reset: Reset, *, stop_at_success: bool = False,
                 max_steps: int | None = None, on_step: OnStep | None = None) -> EpisodeStats:
    """Run ``episodes`` episodes over ``envs``: episode k on env ``k % n``, env i's episodes one after another.

    The first episode of every env is reset before any step; a later one as soon as the
    previous one ends. An episode ends at termination, truncation, with ``stop_at_success``
    at its first success, or after ``max_steps`` steps (a guard for envs without a time limit).
    ``act`` sees the running envs in index order, so a caller drawing noise from one
    generator gets the same draws for the same episodes.
    """
    episodes = int(episodes)
    n = min(len(envs), episodes)
    returns = np.zeros(episodes, np.float64)
    successes = np.zeros(episodes, bool)
    lengths = np.zeros(episodes, np.int64)
    current = np.arange(n)  # the episode each env is running
    obs: list[Any] = [reset(i, i) for i in range(n)]
    active = np.ones(n, bool)
    ep_return = np.zeros(n)
    ep_length = np.zeros(n, np.int64)
    ep_success = np.zeros(n, bool)
    while active.any():
        idx = np.flatnonzero(active)
        actions = act(np.stack([obs[i] for i in idx]), current[idx])
        for j, i in enumerate(idx.tolist()):  # Python ints: env and slot indices
            nxt, reward, terminated, truncated, info = envs[i].step(actions[j])
            if on_step is not None:
                on_step(int(current[i]), obs[i], actions[j], nxt, float(reward), bool(terminated), bool(truncated), info)
            ep_return[i] += float(reward)
            ep_length[i] += 1
            ep_success[i] |= step_success(info)
            ended = (terminated or truncated or (stop_at_success and ep_success[i])
                     or (max_steps is not None and ep_length[i] >= max_steps))
            if ended:
                k = int(current[i])
                returns[k], successes[k], lengths[k] = ep_return[i], ep_success[i], ep_length[i]
                ep_return[i], ep_length[i], ep_success[i] = 0.0, 0, False
                if k + n < episodes:
                    current[i] = k + n
                    nxt = reset(i, k + n)
                else:
                    active[i] = False
            obs[i] = nxt
    return EpisodeStats(returns=returns, successes=successes, lengths=lengths)


__all__ = ["Act", "EpisodeStats", "OnStep", "Reset", "run_episodes"]
