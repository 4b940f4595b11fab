"""One env of the recorder's batch and the episode it is recording: :class:`EpisodeSlot`.

A slot resets its env for an episode from the episode's streams (:mod:`pplkit.record.seeding`),
stores each step in growable per-step buffers — the simulator state and the frame of s_t
*before* the step changes it — and hands the finished episode over as the arrays of one
journal chunk (:data:`pplkit.record.store.EPISODE_KEYS` and the per-step arrays), its
log-probs scored once from the stored arrays, non-finite observations and rewards refused.
:class:`FrameSource` is what a slot renders with (``record --render``; the renderer comes from
:mod:`pplkit.render.live`, handed in: record does not import render).

Shapes (``T`` steps so far): ``obs (T, obs_dim)`` float32, ``actions``/``mean``/``log_std``
``(T, act_dim)`` float32, ``rewards``/``log_prob`` ``(T,)`` float32, flags ``(T,)`` bool,
``sim (T, sim_dim)`` float64, ``frames (T, size, size, 3)`` uint8.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from pplkit.envs import episode_goal, step_success
from pplkit.errors import PplkitError
from pplkit.record.policies import BehaviourPolicy
from pplkit.record.seeding import NOISE_BLOCK, episode_streams
from pplkit.record.sim_state import SimStateSpec, replay_reset
from pplkit.record.sim_state import capture as capture_sim_state


class FrameSource(Protocol):
    """What a recording renders frames with (:class:`pplkit.render.live.LiveFrames`).

    Attributes:
        size: frames are ``(size, size, 3) uint8``.
        attrs: the ``render`` attribute of the file (settings, backend, MuJoCo version).
    """

    size: int
    attrs: dict[str, Any]

    def check(self, env: gym.Env) -> None:
        """Raise :class:`~pplkit.errors.PplkitError` if ``env`` cannot be rendered (checked before any work)."""

    def renderer(self, env: gym.Env) -> Callable[[], np.ndarray]:
        """A function returning ``env``'s current state as one ``(size, size, 3) uint8`` frame."""


class EpisodeSlot:
    """One env of the batch and the episode it is recording (growable per-step buffers)."""

    def __init__(self, env: gym.Env, obs_dim: int, act_dim: int, capacity: int, sim: SimStateSpec | None = None,
                 frames: FrameSource | None = None) -> None:
        self.env = env
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.sim_spec = sim
        self.frame_size = frames.size if frames is not None else 0
        self.render = frames.renderer(env) if frames is not None else None
        self.episode = -1
        self._alloc(capacity)

    def _alloc(self, capacity: int) -> None:
        self.obs = np.empty((capacity, self.obs_dim), np.float32)
        self.actions = np.empty((capacity, self.act_dim), np.float32)
        self.rewards = np.empty(capacity, np.float32)
        self.term = np.empty(capacity, bool)
        self.trunc = np.empty(capacity, bool)
        self.success = np.empty(capacity, bool)
        self.log_prob = np.empty(capacity, np.float32)
        self.mean = np.empty((capacity, self.act_dim), np.float32)
        self.log_std = np.empty((capacity, self.act_dim), np.float32)
        self.sim = np.empty((capacity, self.sim_spec.size if self.sim_spec else 0), np.float64)
        s = self.frame_size
        self.frames = np.empty((capacity if s else 0, s, s, 3), np.uint8)

    def _grow(self) -> None:
        old = {k: getattr(self, k) for k in ("obs", "actions", "rewards", "term", "trunc", "success", "log_prob", "mean",
                                             "log_std", "sim", "frames")}
        self._alloc(2 * len(self.rewards))
        for k, v in old.items():
            getattr(self, k)[: len(v)] = v

    def start(self, episode: int, seed: int, policy_id: str, policy: BehaviourPolicy, metaworld: bool) -> np.ndarray:
        """Reset for ``episode``; return its first observation (obs_dim,) float32."""
        env_seed, self.generator = episode_streams(seed, policy_id, episode)
        obs = replay_reset(self.env, env_seed, metaworld)  # the reset a replay repeats (episodes/seed)
        self.reset_seed = env_seed
        self.policy = policy
        self.episode = episode
        self.t = 0
        self.ret = 0.0
        self.goal = episode_goal(self.env)
        self.noise: np.ndarray | None = None  # the current block of noise rows (NOISE_BLOCK, act_dim), if the policy draws any
        self.current = np.asarray(obs, dtype=np.float32)
        return self.current

    def noise_row(self) -> np.ndarray | None:
        """This step's noise row (act_dim,), from fixed-size blocks of the episode's generator."""
        i = self.t % NOISE_BLOCK
        if i == 0:
            self.noise = self.policy.draw_noise(NOISE_BLOCK, self.generator)
        return None if self.noise is None else self.noise[i]

    def step(self, action: np.ndarray, log_prob: float | None, mean: np.ndarray, log_std: np.ndarray) -> bool:
        """Step the env with ``action``, store the step; True when the episode ended.

        ``log_prob`` is ``None`` where the policy scores the whole episode in :meth:`finish`.
        """
        if self.t == len(self.rewards):
            self._grow()
        t = self.t
        self.obs[t] = self.current
        self.actions[t] = action
        if log_prob is not None:
            self.log_prob[t] = log_prob
        self.mean[t] = mean
        self.log_std[t] = log_std
        if self.sim_spec is not None:  # the state s_t was observed in, before the step changes it
            capture_sim_state(self.env, self.sim_spec, self.sim[t])
        if self.render is not None:  # the view of s_t, the state this step's action was chosen in
            self.frames[t] = self.render()
        nxt, reward, terminated, truncated, info = self.env.step(action)
        self.rewards[t] = reward
        self.term[t] = terminated
        self.trunc[t] = truncated
        self.success[t] = step_success(info)
        self.ret += float(reward)
        self.current = np.asarray(nxt, dtype=np.float32)
        self.t = t + 1
        return bool(terminated or truncated)

    def _refuse_nonfinite(self, T: int) -> None:
        """Refuse an episode whose env gave a NaN or ±inf observation or reward, naming the array and the first bad index.

        One vectorised ``np.isfinite`` over the episode's (T, obs_dim) observations and (T,)
        rewards at its end: about a microsecond per step, nothing beside a step of any env.
        """
        for name, values in (("observations", self.obs[:T]), ("rewards", self.rewards[:T]),
                             ("final observation", self.current[None])):
            bad = ~np.isfinite(values)
            if bad.any():
                first = tuple(int(i) for i in np.argwhere(bad)[0])
                at = f"step {first[0]}" + (f", dimension {first[1]}" if len(first) > 1 else "")
                env_id = getattr(getattr(self.env, "spec", None), "id", None) or "the environment"
                raise PplkitError(
                    f"{env_id} gave a non-finite value ({values[first]}) in {name} at {at} of episode {self.episode} "
                    f"({int(bad.sum())} such value{'s' if bad.sum() > 1 else ''} in the episode)",
                    "pplkit records finite observations and rewards only: fix the environment (or wrap it to clip "
                    "its observations)")

    def finish(self, deferred: bool) -> dict[str, np.ndarray]:
        """The finished episode as journal arrays; ``deferred``: score its log-probs now.

        Scoring an episode at once is one vectorised call instead of one per step, and its
        floats depend on the episode alone (not on the batch it was stepped in).
        """
        T = self.t
        self._refuse_nonfinite(T)
        if deferred:
            self.log_prob[:T] = self.policy.score(self.actions[:T], self.mean[:T], self.log_std[:T])
        goal = np.zeros(0, np.float32) if self.goal is None else np.asarray(self.goal, np.float32)
        # arrays, and numpy scalars for the per-episode values (0-d arrays once through the journal)
        out: dict[str, Any] = {
            "observations": self.obs[:T].copy(), "actions": self.actions[:T].copy(),
            "rewards": self.rewards[:T].copy(), "terminations": self.term[:T].copy(),
            "truncations": self.trunc[:T].copy(), "success": self.success[:T].copy(),
            "log_prob": self.log_prob[:T].copy(), "dist_mean": self.mean[:T].copy(),
            "dist_log_std": self.log_std[:T].copy(),
            "seed": np.int64(self.reset_seed), "return": np.float64(self.ret),
            "episode_success": np.bool_(self.success[:T].any()),
            "terminated": np.bool_(self.term[T - 1]), "truncated": np.bool_(self.trunc[T - 1]),
            "final_observation": self.current.copy(), "goal": goal, "length": np.int64(T),
        }
        if self.sim_spec is not None:
            out["sim_state"] = self.sim[:T].copy()
        if self.render is not None:
            out["frames"] = self.frames[:T].copy()
            out["final_frame"] = self.render()  # s_T: the env is still in the state its last step left
        self.episode = -1
        return out


__all__ = ["EpisodeSlot", "FrameSource"]
