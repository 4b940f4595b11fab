"""Pre-flight checks of a recording: everything refused before the first step is taken.

The options themselves were checked when the :class:`~pplkit.record.config.RecordConfig` was
built; what is left ties them to the other inputs: the behaviours (at least one, each listed
once, acting in the env's Box on its observations: :func:`check_behaviours`,
:func:`check_spaces`), the env's time limit (:func:`check_time_limit`) and the room the
recording needs in memory and on disk (:func:`check_sizes`). :func:`longest_episode` is the
one definition of how long an episode can be when the env sets no limit of its own.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np

from pplkit.envs import EnvDescription, action_box, observation_box
from pplkit.errors import PplkitError
from pplkit.record.behaviours import Behaviour
from pplkit.sizes import check_disk, check_memory

METAWORLD_MAX_STEPS = 500  # Meta-World raises past its own path length; its episodes truncate there
UNLIMITED_EPISODE_STEPS = 1000  # the steps an episode is assumed to last when its env sets no time limit


def longest_episode(desc: EnvDescription) -> int:
    """Steps an episode of ``desc`` can last: its time limit, else Meta-World's 500, else 1,000 (an estimate)."""
    if desc.max_episode_steps:
        return desc.max_episode_steps
    return METAWORLD_MAX_STEPS if desc.source == "metaworld" else UNLIMITED_EPISODE_STEPS


def check_time_limit(desc: EnvDescription) -> None:
    """Refuse a Meta-World time limit past the task's own path length (Meta-World raises there)."""
    if desc.source == "metaworld" and desc.max_episode_steps is not None and desc.max_episode_steps > METAWORLD_MAX_STEPS:
        raise PplkitError(f"max_episode_steps {desc.max_episode_steps} exceeds Meta-World's {METAWORLD_MAX_STEPS}",
                          f"pass --max-episode-steps ≤ {METAWORLD_MAX_STEPS}")


def check_behaviours(behaviours: Sequence[Behaviour]) -> None:
    """Refuse an empty list of behaviours, or one that lists a policy id twice."""
    if not behaviours:
        raise PplkitError("no behaviour policies to record", "pass --policies ID[,ID…]")
    ids = [b.record.id for b in behaviours]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise PplkitError(f"policy {dupes[0]!r} is listed twice", "list each behaviour policy once")


BYTES_PER_ENV = {"metaworld": 40 << 20, "gymnasium": 1 << 20}  # a Meta-World env (MuJoCo model and data) ≈ 40 MB
EPISODE_ROW_BYTES = 1024  # one episode's row of the in-memory episode table (Python objects), besides its observations


def check_sizes(desc: EnvDescription, behaviours: Sequence[Behaviour], episodes: int | None, steps: int | None,
                obs_dim: int, act_dim: int, out: Path | None, num_envs: int = 1, frame_size: int = 0) -> None:
    """Refuse a recording whose arrays (every episode at its time limit) cannot fit in memory or on disk."""
    horizon = longest_episode(desc)
    per_policy = episodes * horizon if episodes is not None else int(steps or 0) + horizon
    # obs and next obs (float32), action (float32), log-prob (float64), reward, flags, episode index
    row = 4 * 2 * obs_dim + 4 * act_dim + 8 + 4 + 4 + 8 + 3 * frame_size * frame_size
    needed = float(len(behaviours)) * per_policy * row
    what = f"recording {len(behaviours)} × {episodes if episodes is not None else steps} {'episodes' if episodes is not None else 'steps'}"
    hint = "record fewer episodes (or steps) per call, or set --max-episode-steps"
    if out is None:
        check_memory(what, 2 * needed, hint)  # the episodes, then the arrays assembled from them
    else:  # journaled on disk, then streamed into the file: in memory only the per-episode table
        n_episodes = float(len(behaviours)) * (episodes if episodes is not None else per_policy // horizon + 1)
        check_memory(what, n_episodes * (EPISODE_ROW_BYTES + 8 * obs_dim), hint)
        check_disk(what, needed, out.parent, hint)
    check_memory(f"stepping {num_envs} environments together", float(num_envs) * BYTES_PER_ENV.get(desc.source, 1 << 20),
                 "pass a smaller --num-envs (8 is plenty on a few cores)")


def check_spaces(env: gym.Env, desc: EnvDescription, behaviours: Sequence[Behaviour]) -> None:
    """Refuse behaviours whose action Box or observation width is not ``env``'s."""
    space = action_box(env.action_space)
    obs_dim = int(observation_box(env.observation_space).shape[0])
    for b in behaviours:
        p = b.policy
        ps = p.action_space
        if ps.shape != space.shape or not (np.array_equal(ps.low, space.low) and np.array_equal(ps.high, space.high)):
            raise PplkitError(
                f"policy {b.record.id!r} acts in {ps}, environment {desc.env_id!r} has {space}",
                "record on the environment the policy was trained on",
            )
        model_obs = getattr(p, "obs_dim", obs_dim)
        if model_obs != obs_dim:
            raise PplkitError(
                f"policy {b.record.id!r} expects {model_obs}-dimensional observations, {desc.env_id!r} gives {obs_dim}",
                "record on the environment the policy was trained on",
            )


__all__ = ["METAWORLD_MAX_STEPS", "UNLIMITED_EPISODE_STEPS", "check_behaviours", "check_sizes", "check_spaces",
           "check_time_limit", "longest_episode"]
