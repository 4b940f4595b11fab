"""Assembly of a recording's file: the finished episodes as one columnar :class:`Rollouts`.

:func:`assemble` concatenates the episodes policy-major, then by episode index, into the
flat per-step arrays and the per-episode table of the rollouts schema (docs/SCHEMA.md): in
memory, or — with an output file — as :class:`~pplkit.storage.h5.RowBlocks` columns that
stream the journal's chunks into the file a few megabytes at a time.
:func:`recorded_frames` gathers ``record --render``'s frames the same way, and
:func:`policy_stats` sums what was recorded per policy (:class:`PolicyStats`, the command's
table) in blocks of rows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from pplkit.envs import EnvDescription, action_box, has_success_signal
from pplkit.record.behaviours import Behaviour
from pplkit.record.sim_state import SimStateSpec
from pplkit.record.slot import FrameSource
from pplkit.record.store import EpisodeStore
from pplkit.storage.h5 import ArraySource, RowBlocks
from pplkit.storage.images import Frames
from pplkit.storage.rollouts import Rollouts

STEP_KEYS = ("observations", "actions", "rewards", "terminations", "truncations", "success", "log_prob", "dist_mean",
             "dist_log_std")


@dataclasses.dataclass
class PolicyStats:
    """What was recorded for one behaviour policy (in the output)."""

    id: str
    kind: str
    episodes: int = 0
    steps: int = 0
    successes: int = 0
    return_sum: float = 0.0
    log_prob_sum: float = 0.0

    @property
    def success_rate(self) -> float:
        """Fraction of episodes with a success at any step."""
        return self.successes / self.episodes if self.episodes else float("nan")

    @property
    def mean_return(self) -> float:
        """Mean undiscounted episode return."""
        return self.return_sum / self.episodes if self.episodes else float("nan")

    @property
    def mean_log_prob(self) -> float:
        """Mean per-step log-prob (NaN for deterministic policies)."""
        return self.log_prob_sum / self.steps if self.steps else float("nan")


def assemble(order: list[tuple[int, int]], get: Callable[[int, int], dict[str, np.ndarray]], behaviours: Sequence[Behaviour],
              desc: EnvDescription, env: gym.Env, obs_dim: int,
              table: dict[tuple[int, int], dict[str, np.ndarray]] | None = None,
              sim: SimStateSpec | None = None, frame_size: int = 0) -> tuple[Rollouts, Any]:
    """Concatenate episodes (policy-major, then episode index) into flat columnar arrays.

    Returns the rollouts and, with ``frame_size``, the ``(T, size, size, 3) uint8`` frames of
    the steps (an array, or a column of the same :class:`RowBlocks` as the steps), else ``None``.

    With ``table`` (the episodes' :data:`~pplkit.record.store.EPISODE_KEYS`, by (policy row, episode)), the
    per-step arrays are not concatenated: they are :class:`~pplkit.storage.h5.RowBlocks`
    columns that read the episodes (``get``) one after the other while the file is written,
    so memory does not grow with the recording. The arrays are the same either way.
    """
    parts = [get(p, k) for p, k in order] if table is None else [table[(p, k)] for p, k in order]
    lengths = np.array([int(a["length"]) for a in parts], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if len(parts) else np.zeros(0, np.int64)
    policy_of_episode = np.array([p for p, _ in order], dtype=np.int32)
    E = len(parts)
    T = int(lengths.sum())
    act_dim = int(action_box(env.action_space).shape[0])
    widths = {"observations": obs_dim, "actions": act_dim, "dist_mean": act_dim, "dist_log_std": act_dim}
    dtypes: dict[str, Any] = {"terminations": bool, "truncations": bool, "success": bool}
    step_keys: tuple[str, ...] = STEP_KEYS
    if sim is not None:
        step_keys = (*STEP_KEYS, "sim_state")
        widths["sim_state"], dtypes["sim_state"] = sim.size, np.float64
    frame_shape = (frame_size, frame_size, 3)

    def cat(key: str, dtype: Any, width: int | None = None) -> np.ndarray:
        if not parts:
            return np.zeros((0,) if width is None else (0, width), dtype)
        return np.concatenate([a[key] for a in parts]).astype(dtype, copy=False)

    image: Any = None
    if table is None:
        steps: dict[str, Any] = {key: cat(key, dtypes.get(key, np.float32), widths.get(key)) for key in step_keys}
        if frame_size:
            image = np.concatenate([a["frames"] for a in parts]) if parts else np.zeros((0, *frame_shape), np.uint8)
        steps["episode"] = np.repeat(np.arange(E, dtype=np.int32), lengths)
        steps["timestep"] = (np.arange(T, dtype=np.int64) - np.repeat(offsets, lengths)).astype(np.int32)
        steps["policy"] = np.repeat(policy_of_episode, lengths)
    else:
        # name -> (shape, dtype) of each RowBlocks column
        columns: dict[str, tuple[tuple[int, ...], Any]] = {
            key: ((T, widths[key]) if key in widths else (T,), dtypes.get(key, np.float32)) for key in step_keys}
        columns.update({"episode": ((T,), np.int32), "timestep": ((T,), np.int32), "policy": ((T,), np.int32)})
        read_keys = (*step_keys, "frames") if frame_size else step_keys
        if frame_size:  # written in the same pass as the steps: one read of each chunk
            columns["frames"] = ((T, *frame_shape), np.uint8)

        def blocks() -> Any:
            for e, (p, k) in enumerate(order):
                a = get(p, k)
                n = int(lengths[e])
                block = {key: np.asarray(a[key]).astype(columns[key][1], copy=False) for key in read_keys}
                block["episode"] = np.full(n, e, dtype=np.int32)
                block["timestep"] = np.arange(n, dtype=np.int32)
                block["policy"] = np.full(n, p, dtype=np.int32)
                yield block

        source = RowBlocks(columns, blocks)
        steps = {key: source.column(key) for key in columns if key != "frames"}
        image = source.column("frames") if frame_size else None

    goals = [a["goal"] for a in parts]
    goal = np.stack(goals).astype(np.float32) if goals and goals[0].size else None
    return Rollouts(
        **steps,
        episode_offset=offsets, episode_length=lengths.astype(np.int32), episode_policy=policy_of_episode,
        episode_seed=np.array([int(a["seed"]) for a in parts], dtype=np.int64),
        episode_return=np.array([float(a["return"]) for a in parts], dtype=np.float64),
        episode_success=np.array([bool(a["episode_success"]) for a in parts], dtype=bool),
        episode_terminated=np.array([bool(a["terminated"]) for a in parts], dtype=bool),
        episode_truncated=np.array([bool(a["truncated"]) for a in parts], dtype=bool),
        final_observation=(np.stack([a["final_observation"] for a in parts]) if parts else np.zeros((0, obs_dim))).astype(np.float32),
        goal=goal,
        policies=[b.record for b in behaviours],
        env=desc, observation_space=env.observation_space, action_space=env.action_space,
        has_success=has_success_signal(desc),
        sim_state_spec=sim.to_attrs() if sim is not None else None,
    ), image


def recorded_frames(order: list[tuple[int, int]], store: EpisodeStore, rollouts: Rollouts, image: Any, source: FrameSource,
               streamed: bool) -> Frames:
    """The recorded frames: every step's (``image`` from :func:`assemble`) and each episode's final view."""
    shape = (len(order), source.size, source.size, 3)
    if streamed:  # one small read per chunk: only its final frame
        final: Any = ArraySource(shape, np.uint8, lambda: (store.get_one(p, k, "final_frame")[None] for p, k in order))
    else:
        final = np.stack([store.get_one(p, k, "final_frame") for p, k in order]) if order else np.zeros(shape, np.uint8)
    return Frames(image=image, step_index=np.arange(rollouts.n_steps, dtype=np.int64), render=dict(source.attrs),
                  final_image=final)


def policy_stats(r: Rollouts, behaviours: Sequence[Behaviour]) -> list[PolicyStats]:
    """What was recorded per policy; log-probs are summed in blocks of rows (an on-disk ``r`` is never read whole)."""
    P = len(behaviours)
    lp_sum = np.zeros(P, dtype=np.float64)
    finite = np.ones(P, dtype=bool)
    policy_steps = np.bincount(np.asarray(r.episode_policy, dtype=np.int64), weights=np.asarray(r.episode_length, np.float64),
                               minlength=P).astype(np.int64)
    import pplkit.storage.rollouts as rollouts_module

    block = rollouts_module.CHECK_BLOCK_ROWS
    for lo in range(0, r.n_steps, block):
        pol = np.asarray(r.policy[lo:lo + block], dtype=np.int64)
        lp = np.asarray(r.log_prob[lo:lo + block], dtype=np.float64)
        for p in np.unique(pol):
            values = lp[pol == p]
            finite[p] &= bool(np.all(np.isfinite(values)))
            lp_sum[p] += float(values.sum())
    out = []
    for p, b in enumerate(behaviours):
        eps = r.episode_policy == p
        out.append(PolicyStats(
            id=b.record.id, kind=b.record.kind, episodes=int(eps.sum()), steps=int(policy_steps[p]),
            successes=int(r.episode_success[eps].sum()), return_sum=float(r.episode_return[eps].sum()),
            log_prob_sum=float(lp_sum[p]) if policy_steps[p] and finite[p] else float("nan"),
        ))
    return out


__all__ = ["STEP_KEYS", "PolicyStats", "assemble", "policy_stats", "recorded_frames"]
