"""Record rollouts: episodes of behaviour policies, every step tagged with policy id and log-prob.

:func:`record_rollouts` steps ``num_envs`` environments in one process (multi-process vector
envs are slower than one env on a 2-core machine) with **one** batched policy forward per
step for all of them, and returns / writes a schema-v1 rollouts file.

Determinism. Every episode draws its randomness from streams that depend only on
(``seed``, policy id, episode index within that policy) — see :func:`episode_streams`:
the env is re-seeded before each reset (``reset(seed=…)`` for Gymnasium envs, the env's own
``seed()`` for Meta-World, whose ``reset`` ignores seeds; all envs share the base
description, so they hold the same task list) and the policy's noise comes from a
per-episode ``torch.Generator`` in fixed blocks. Episode ``k`` always runs in batch row
``k mod num_envs`` and the forward always has ``num_envs`` rows (idle rows are zeros), so
floating point does not depend on what else is in the batch; log-probs are scored once per
finished episode from its stored arrays. Hence the same arguments give bit-identical arrays,
whether the run was interrupted and resumed or not (``num_envs`` is one of the arguments:
a different batch size may change the last bit of a forward). The same property lets a
chunk of whole batches of episodes be recorded elsewhere (:func:`record_chunk`, run as units
of an ``executor``) and journaled here with the arrays of a recording in one process.

Crash safety. With an output path, each finished episode goes to the journal
(:mod:`pplkit.record.journal`); ``resume=True`` continues after the last complete episodes, and the
output file is assembled atomically from the journal at the end.

Memory. With an output path nothing grows with the number of episodes beyond the
per-episode table: the journal's chunks are streamed into the file in order, a few
megabytes at a time (:class:`pplkit.storage.h5.RowBlocks`), and the result's rollouts are
an on-disk view of the written file (``read_rollouts(out, lazy=True)``).

Frames (``record --render``). With a :class:`FrameSource` each step's state s_t is rendered
before the step (and each episode's final observation after its last step), in this
process; the frames go into each episode's journal chunk (compressed) and are streamed into
the rollouts file as ``frames/*`` with the steps. The renderer itself comes from
:mod:`pplkit.render.live` (this package does not import the renderer: it is handed one).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch

from pplkit.data import portable_path
from pplkit.envs import EnvDescription, describe_env, episode_goal, has_success_signal, make_env, step_success
from pplkit.errors import PplkitError
from pplkit.executor import Executor, Unit, unit_count
from pplkit.oracle.zoo import Zoo
from pplkit.record.journal import Journal, journal_dir
from pplkit.record.policies import (
    BehaviourPolicy,
    CallablePolicy,
    RandomPolicy,
    behaviour_policy_id,
    make_policy,
)
from pplkit.record.sim_state import SimStateSpec, replay_reset, sim_state_spec
from pplkit.record.sim_state import capture as capture_sim_state
from pplkit.storage.atomic import check_output_path
from pplkit.storage.h5 import ArraySource, RowBlocks
from pplkit.storage.images import Frames
from pplkit.storage.rollouts import POLICY_KINDS, PolicyRecord, Rollouts, read_rollouts, write_rollouts
from pplkit.threads import compute_threads

NOISE_BLOCK = 256  # noise rows drawn per call from an episode's generator (fixed: part of the stream)
METAWORLD_MAX_STEPS = 500  # Meta-World raises past its own path length
SEEDING = "pplkit.record.episode_streams/1"
PROGRESS_EVERY = 64  # batch steps between progress callbacks (besides one per episode)
LOG_PROB_UNITS = ("nats; density of the action sent to env.step, in env units (for a Box other than [-1, 1]: "
                  "SB3's log_prob of the scaled action minus sum(log((high - low) / 2)))")


@dataclasses.dataclass(frozen=True)
class Behaviour:
    """A behaviour policy to record: its policy-table row and the sampler."""

    record: PolicyRecord
    policy: BehaviourPolicy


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


@dataclasses.dataclass
class RecordProgress:
    """Snapshot passed to the progress callback.

    ``episodes_total`` is ``None`` in ``steps`` mode (then ``steps_total`` is set). ``steps``
    and ``episodes_done`` count everything complete, resumed episodes included;
    ``steps_this_run`` / ``elapsed_s`` give the speed of this process.
    """

    policy: str
    episodes_done: int
    episodes_total: int | None
    steps: int
    steps_total: int | None
    steps_this_run: int
    elapsed_s: float
    resumed_episodes: int
    per_policy: dict[str, tuple[int, int]]  # id -> (episodes, successes)


@dataclasses.dataclass
class RecordResult:
    """Outcome of :func:`record_rollouts`.

    ``loop_seconds`` is the time spent stepping (env + policy; ``loop_cpu_seconds`` the
    process CPU time of it); ``seconds`` everything, env construction and the file write included. ``steps_per_s`` = steps recorded by this
    process / ``loop_seconds``. ``frames``: the rendered frames (``frames=``; on disk, lazily, with ``out``).
    """

    rollouts: Rollouts
    path: Path | None
    content_sha256: str | None
    stats: list[PolicyStats]
    resumed_episodes: int
    recorded_steps: int
    loop_seconds: float
    seconds: float
    loop_cpu_seconds: float = float("nan")
    frames: Frames | None = None

    @property
    def steps_per_s(self) -> float:
        """Steps recorded per second of stepping in this run."""
        return self.recorded_steps / self.loop_seconds if self.loop_seconds > 0 else float("nan")


class FrameSource(Protocol):
    """What ``record_rollouts`` renders frames with (:class:`pplkit.render.live.LiveFrames`).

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


# --------------------------------------------------------------------------- behaviours


def behaviour_from_model(
    model: Any,
    kind: str = "sac",
    *,
    policy_id: str = "sac",
    sigma: float = 0.3,
    checkpoint_path: str = "",
    checkpoint_sha256: str = "",
    train_step: int = -1,
    success_rate: float = float("nan"),
    success_episodes: int = 0,
    success_measure: str = "",
) -> Behaviour:
    """A behaviour of ``kind`` from any SB3 SAC model; ``policy_id`` is the checkpoint's id.

    The id in the file is derived from it (:func:`pplkit.record.policies.behaviour_policy_id`).
    """
    policy = make_policy(kind, model, sigma=sigma)
    record = PolicyRecord(
        id=behaviour_policy_id(policy_id, kind, sigma),
        kind=kind,
        checkpoint_path=checkpoint_path if kind != "random" else "",
        checkpoint_sha256=checkpoint_sha256 if kind != "random" else "",
        train_step=train_step if kind != "random" else -1,
        success_rate=success_rate if kind != "random" else float("nan"),
        success_episodes=success_episodes if kind != "random" else 0,
        success_measure=success_measure if kind != "random" else "",
        noise_sigma=float(sigma) if kind in ("gaussian-noise", "scripted") else float("nan"),
    )
    return Behaviour(record, policy)


def scripted_behaviour(desc: EnvDescription, sigma: float = 0.3, action_space: gym.Space | None = None) -> Behaviour:
    """Meta-World's scripted expert for ``desc``'s task with Gaussian action noise σ (kind ``scripted``)."""
    from pplkit.record.policies import ScriptedPolicy

    space = action_space if action_space is not None else make_env(desc).action_space
    policy = ScriptedPolicy(desc.env_id, space, sigma)
    record = PolicyRecord(id=behaviour_policy_id(desc.env_id, "scripted", sigma), kind="scripted",
                          checkpoint_path=f"metaworld.policies:{type(policy.expert).__name__}", noise_sigma=float(sigma))
    return Behaviour(record, policy)


def random_behaviour(action_space: gym.Space) -> Behaviour:
    """The ``random`` behaviour (uniform in the Box), id ``random``."""
    return Behaviour(PolicyRecord(id="random", kind="random"), RandomPolicy(action_space))


def callable_behaviour(
    fn: Callable[[np.ndarray], Any], action_space: gym.Space, policy_id: str, kind: str = "deterministic"
) -> Behaviour:
    """A behaviour from a function of a batch of observations (see :class:`CallablePolicy`)."""
    if kind not in POLICY_KINDS:
        raise PplkitError(f"unknown policy kind {kind!r}", f"use one of {', '.join(POLICY_KINDS)}")
    return Behaviour(PolicyRecord(id=policy_id, kind=kind), CallablePolicy(fn, action_space, kind))


def zoo_behaviours(
    zoo: Zoo, keys: Sequence[str], kind: str = "sac", sigma: float = 0.3, action_space: gym.Space | None = None
) -> list[Behaviour]:
    """Behaviours for zoo ids / aliases ``keys``, all of ``kind``; ``random`` is the uniform policy and
    ``scripted`` the task's scripted expert with noise ``sigma`` (``kind="scripted"``: every key must be it).

    Checkpoints stay inside the zoo folder and are verified against zoo.json's sha256, and
    are read without unpickling (:func:`pplkit.oracle.zoo_models.load_zoo_model`); one model is
    loaded per checkpoint file even if several entries share it.
    """
    from pplkit.oracle.zoo_models import load_zoo_model

    if kind == "random":
        raise PplkitError("--kind random needs no checkpoint", "pass --policies random instead")
    if kind == "scripted" and any(k != "scripted" for k in keys):
        raise PplkitError("--kind scripted records the task's scripted expert, not zoo checkpoints",
                          "pass --policies scripted, or mix it in: --policies 0.2,0.5,scripted --kind sac")
    cache: dict[Path, Any] = {}
    out = []
    for key in keys:
        if key in ("random", "scripted"):
            if action_space is None:
                action_space = make_env(zoo.env).action_space
            out.append(random_behaviour(action_space) if key == "random" else scripted_behaviour(zoo.env, sigma, action_space))
            continue
        entry = zoo.get(key)
        path = zoo.checkpoint_path(entry)
        if path not in cache:
            cache[path] = load_zoo_model(zoo, entry)[1]
        out.append(behaviour_from_model(
            cache[path], kind, policy_id=entry.id, sigma=sigma, checkpoint_path=portable_path(path),
            checkpoint_sha256=entry.sha256, train_step=entry.train_step,
            **_measured_success(entry),
        ))
    return out


def _measured_success(entry: Any) -> dict[str, Any]:
    """The policy table's success fields of a zoo entry: its held-out rate where it has one (the honest one)."""
    if entry.metric != "success_rate":
        return {"success_rate": float("nan"), "success_episodes": 0, "success_measure": ""}
    if entry.heldout_rate is not None:
        return {"success_rate": entry.heldout_rate, "success_episodes": entry.heldout_episodes, "success_measure": "heldout"}
    return {"success_rate": entry.success_rate, "success_episodes": entry.success_episodes, "success_measure": "confirmed"}


# --------------------------------------------------------------------------- seeding


def _policy_key(policy_id: str) -> int:
    return int.from_bytes(hashlib.sha256(policy_id.encode("utf-8")).digest()[:4], "little")


def episode_streams(seed: int, policy_id: str, episode: int) -> tuple[int, torch.Generator]:
    """The env seed (0 ≤ s < 2³¹) and policy-noise generator of episode ``episode`` of ``policy_id``.

    A function of (seed, policy id, episode index) only, so episodes do not depend on
    batching, order, or interruptions.
    """
    state = np.random.SeedSequence(seed, spawn_key=(_policy_key(policy_id), episode)).generate_state(3, np.uint32)
    generator = torch.Generator()
    generator.manual_seed((int(state[1]) << 32) | int(state[2]))
    return int(state[0]) & 0x7FFFFFFF, generator


# --------------------------------------------------------------------------- one episode slot


class _Slot:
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
        self.noise = None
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
        out = {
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


def _chunk_spec(obs_dim: int, act_dim: int, sim_dim: int = 0,
                frame_size: int = 0) -> dict[str, tuple[tuple[int, ...] | None, str]]:
    s = frame_size
    return {**({"sim_state": ((-1, sim_dim), "float64")} if sim_dim else {}),
        **({"frames": ((-1, s, s, 3), "uint8"), "final_frame": ((s, s, 3), "uint8")} if s else {}),
        "observations": ((-1, obs_dim), "float32"), "actions": ((-1, act_dim), "float32"),
        "rewards": ((-1,), "float32"), "terminations": ((-1,), "bool"), "truncations": ((-1,), "bool"),
        "success": ((-1,), "bool"), "log_prob": ((-1,), "float32"), "dist_mean": ((-1, act_dim), "float32"),
        "dist_log_std": ((-1, act_dim), "float32"), "seed": ((), "int64"), "return": ((), "float64"),
        "episode_success": ((), "bool"), "terminated": ((), "bool"), "truncated": ((), "bool"),
        "final_observation": ((obs_dim,), "float32"), "goal": ((-1,), "float32"), "length": ((), "int64"),
    }


# --------------------------------------------------------------------------- the recorder


def check_counts(episodes: int | None, steps: int | None, num_envs: int = 1, seed: int = 0) -> None:
    """Raise :class:`PplkitError` unless exactly one of ``episodes``/``steps`` is given and all are in range."""
    if (episodes is None) == (steps is None):
        raise PplkitError("give exactly one of episodes or steps", "e.g. --episodes 100 (per policy) or --steps 50000")
    if episodes is not None and episodes <= 0:
        raise PplkitError(f"episodes must be positive, got {episodes}", "pass --episodes N with N ≥ 1")
    if steps is not None and steps <= 0:
        raise PplkitError(f"steps must be positive, got {steps}", "pass --steps N with N ≥ 1")
    if num_envs <= 0:
        raise PplkitError(f"num_envs must be positive, got {num_envs}", "pass --num-envs 8 (envs stepped together)")
    if seed < 0:
        raise PplkitError(f"seed must be ≥ 0, got {seed}", "pass --seed 0")


def _check_inputs(episodes: int | None, steps: int | None, num_envs: int, seed: int, behaviours: Sequence[Behaviour]) -> None:
    check_counts(episodes, steps, num_envs, seed)
    if not behaviours:
        raise PplkitError("no behaviour policies to record", "pass --policies ID[,ID…]")
    ids = [b.record.id for b in behaviours]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise PplkitError(f"policy {dupes[0]!r} is listed twice", "list each behaviour policy once")


BYTES_PER_ENV = {"metaworld": 40 << 20, "gymnasium": 1 << 20}  # a Meta-World env (MuJoCo model and data) ≈ 40 MB
EPISODE_ROW_BYTES = 1024  # one episode's row of the in-memory episode table (Python objects), besides its observations


def _check_sizes(desc: EnvDescription, behaviours: Sequence[Behaviour], episodes: int | None, steps: int | None,
                 obs_dim: int, act_dim: int, out: Path | None, num_envs: int = 1, frame_size: int = 0) -> None:
    """Refuse a recording whose arrays (every episode at its time limit) cannot fit in memory or on disk."""
    from pplkit.sizes import check_disk, check_memory

    horizon = desc.max_episode_steps or (METAWORLD_MAX_STEPS if desc.source == "metaworld" else 1000)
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


def _check_spaces(env: gym.Env, desc: EnvDescription, behaviours: Sequence[Behaviour]) -> None:
    space = env.action_space
    obs_dim = int(env.observation_space.shape[0])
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


def _manifest(desc: EnvDescription, behaviours: Sequence[Behaviour], episodes: int | None, steps: int | None,
              seed: int, num_envs: int, sim: SimStateSpec | None = None,
              frames: FrameSource | None = None) -> dict[str, Any]:
    # Identity of each policy: id, kind, checkpoint hash, noise (not the path: a moved zoo
    # may resume; not the zoo's success measurement: it does not change the arrays).
    policies = [{"id": b.record.id, "kind": b.record.kind, "checkpoint_sha256": b.record.checkpoint_sha256,
                 "noise_sigma": None if np.isnan(b.record.noise_sigma) else b.record.noise_sigma} for b in behaviours]
    return {
        "format": 1,
        "args": {
            "env": {k: v for k, v in desc.to_dict().items() if k != "seed"},  # the seed is its own entry
            "policies": policies,
            "episodes": episodes, "steps": steps, "seed": seed, "num_envs": num_envs, "seeding": SEEDING,
            "noise_block": NOISE_BLOCK,
            "sim_state": sim.to_attrs() if sim else None,  # a resume must store the same states
            **({"render": frames.attrs} if frames is not None else {}),  # ... and the same frames
        },
    }


def _selected(done_lengths: dict[int, int], episodes: int | None, steps: int | None) -> list[int] | None:
    """Episode indices that make up the output for one policy, or ``None`` if not complete yet."""
    if episodes is not None:
        wanted = list(range(episodes))
        return wanted if all(k in done_lengths for k in wanted) else None
    total = 0
    for n, k in enumerate(sorted(done_lengths)):
        if k != n:
            return None
        total += done_lengths[k]
        if total >= steps:
            return list(range(n + 1))
    return None


class _Store:
    """Where finished episodes go: the journal (with an output file) or memory."""

    def __init__(self, journal: Journal | None, spec: dict[str, tuple[tuple[int, ...] | None, str]],
                 compressed: bool = False) -> None:
        self.journal = journal
        self.spec = spec
        self.compressed = compressed  # chunks with frames: they compress several times
        self.memory: dict[tuple[int, int], dict[str, np.ndarray]] = {}

    def done(self, n_policies: int) -> tuple[list[dict[int, int]], list[dict[int, bool]], dict[tuple[int, int], dict[str, np.ndarray]]]:
        """Lengths, success flags and episode-table rows (:data:`EPISODE_KEYS`) of the journaled episodes (resume)."""
        lengths: list[dict[int, int]] = [{} for _ in range(n_policies)]
        success: list[dict[int, bool]] = [{} for _ in range(n_policies)]
        table: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        if self.journal is None:
            return lengths, success, table
        for (p, k), path in sorted(self.journal.completed().items()):
            arrays = self.journal.load(path, self.spec) if p < n_policies else None
            if arrays is not None:  # an unreadable chunk was dropped: recorded again
                lengths[p][k] = int(arrays["length"])
                success[p][k] = bool(arrays["episode_success"])
                table[(p, k)] = {key: arrays[key] for key in EPISODE_KEYS}
        return lengths, success, table

    def put(self, p: int, k: int, arrays: dict[str, np.ndarray]) -> None:
        """Keep episode ``k`` of policy row ``p``."""
        if self.journal is not None:
            self.journal.append(p, k, arrays, compressed=self.compressed)
        else:
            self.memory[(p, k)] = arrays

    def get_one(self, p: int, k: int, key: str) -> np.ndarray:
        """Array ``key`` of episode ``k`` of policy row ``p`` (only that one read from its chunk)."""
        if self.journal is None:
            return self.memory[(p, k)][key]
        try:
            with np.load(self.journal.folder / f"p{p:03d}-e{k:07d}.npz", allow_pickle=False) as data:
                return data[key]
        except (OSError, ValueError, KeyError) as exc:
            raise PplkitError(f"journal chunk of policy {p} episode {k} vanished from {self.journal.folder}",
                              "another process touched the journal; rerun with --resume") from exc

    def get(self, p: int, k: int) -> dict[str, np.ndarray]:
        """The arrays of episode ``k`` of policy row ``p``."""
        if self.journal is None:
            return self.memory[(p, k)]
        arrays = self.journal.load(self.journal.folder / f"p{p:03d}-e{k:07d}.npz", self.spec)
        if arrays is None:
            raise PplkitError(f"journal chunk of policy {p} episode {k} vanished from {self.journal.folder}",
                              "another process touched the journal; rerun with --resume")
        return arrays


class _Recorder:
    """The stepping loop: ``num_envs`` slots, one batched policy forward per step, policy after policy.

    ``first`` (a multiple of ``num_envs``, episodes mode) skips the episodes before it: a
    chunk of a recording, each episode still in row ``k mod num_envs``.
    """

    def __init__(self, desc: EnvDescription, behaviours: list[Behaviour], first_env: gym.Env, store: _Store, *,
                 episodes: int | None, steps: int | None, seed: int, num_envs: int,
                 progress: Callable[[RecordProgress], None] | None, first: int = 0,
                 sim: SimStateSpec | None = None, frames: FrameSource | None = None) -> None:
        self.desc, self.behaviours, self.store = desc, behaviours, store
        self.sim = sim
        self.frames = frames
        self.episodes, self.steps, self.seed, self.num_envs = episodes, steps, seed, num_envs
        self.first = first
        self.progress = progress
        self.metaworld = desc.source == "metaworld"
        self.obs_dim = int(first_env.observation_space.shape[0])
        self.act_dim = int(first_env.action_space.shape[0])
        self.envs: list[gym.Env | None] = [first_env] + [None] * (num_envs - 1)
        self.slots: list[_Slot | None] = [None] * num_envs
        # per episode (policy row, index): its EPISODE_KEYS, what the file's episode table needs
        self.lengths, self.success, self.episode_table = store.done(len(behaviours))
        self.resumed = sum(len(d) for d in self.lengths)
        self.episodes_done = self.resumed
        self.steps_done = sum(sum(d.values()) for d in self.lengths)
        self.recorded_steps = 0
        self.loop_seconds = 0.0
        self.loop_cpu_seconds = 0.0
        self._t0 = 0.0

    def slots_needed(self) -> list[int]:
        """Batch rows that will run an episode (episode k runs in row k mod B)."""
        if self.steps is not None:
            return list(range(self.num_envs))
        rows = {k % self.num_envs for p in range(len(self.behaviours)) for k in range(self.first, self.episodes)
                if k not in self.lengths[p]}
        return sorted(rows)

    def run(self) -> None:
        """Record every wanted episode not already done."""
        for j in self.slots_needed():  # build the envs first (Meta-World: ~0.7 s each), outside the timed loop
            self._slot(j)
        with compute_threads(1):
            self._t0 = time.perf_counter()
            cpu0 = time.process_time()
            for p in range(len(self.behaviours)):
                self._run_policy(p)
            self.loop_seconds = time.perf_counter() - self._t0
            self.loop_cpu_seconds = time.process_time() - cpu0
        self._close_envs()

    def run_units(self, executor: Executor) -> None:
        """Record every wanted episode not already done as units of ``executor`` (:func:`record_chunk`)."""
        chunks = self._chunks(unit_count(executor, len(self.behaviours)))
        shared = {p: executor.share(self.behaviours[p]) for p in sorted({p for p, _, _ in chunks})}
        units = [
            Unit(f"record {self.behaviours[p].record.id} episodes {first}-{'' if stop is None else stop - 1}", record_chunk,
                 (self.desc, shared[p], first, stop, self.steps, self.seed, self.num_envs, self.sim is not None))
            for p, first, stop in chunks
        ]

        def keep(i: int, episodes: dict[int, dict[str, np.ndarray]]) -> None:
            p = chunks[i][0]
            for k, arrays in episodes.items():
                new = k not in self.lengths[p]
                length = self._keep(p, k, arrays)
                if new:
                    self.steps_done += length
                    self.recorded_steps += length
            self._report(self.behaviours[p].record.id)

        self._t0 = time.perf_counter()
        try:
            executor.run(units, on_result=keep)
        finally:
            self.loop_seconds = time.perf_counter() - self._t0
            self._close_envs()

    def _chunks(self, per_policy: int) -> list[tuple[int, int, int | None]]:
        """(policy row, first, stop) of the chunks with missing episodes: whole batches, ≤ ``per_policy`` per policy."""
        B = self.num_envs
        out: list[tuple[int, int, int | None]] = []
        for p, lengths in enumerate(self.lengths):
            if self.episodes is None:  # steps mode: how many episodes is not known ahead, one unit per policy
                if _selected(lengths, None, self.steps) is None:
                    out.append((p, 0, None))
                continue
            batches = -(-self.episodes // B)
            size = B * -(-batches // per_policy)  # whole batches per chunk
            for first in range(0, self.episodes, size):
                stop = min(self.episodes, first + size)
                if any(k not in lengths for k in range(first, stop)):
                    out.append((p, first, stop))
        return out

    def _close_envs(self) -> None:
        for env in self.envs:
            if env is not None:
                env.close()

    def _claim(self, p: int, next_k: list[int], total: int, j: int) -> int | None:
        """Next episode of slot j (j, j + B, …) not done yet and still wanted, or ``None``.

        In steps mode episode k is wanted while the done episodes before it hold fewer than
        ``steps`` steps; ``total`` (all done steps) bounds that sum and is checked first.
        """
        lengths = self.lengths[p]
        k = next_k[j]
        while True:
            if self.episodes is not None and k >= self.episodes:
                return None
            if self.steps is not None and total >= self.steps:
                if sum(v for kk, v in lengths.items() if kk < k) >= self.steps:
                    return None
            if k not in lengths:
                next_k[j] = k + self.num_envs
                return k
            k += self.num_envs

    def _slot(self, j: int) -> _Slot:
        if self.slots[j] is None:
            if self.envs[j] is None:
                self.envs[j] = make_env(self.desc)
            self.slots[j] = _Slot(self.envs[j], self.obs_dim, self.act_dim, self.desc.max_episode_steps or 1000, self.sim,
                                  self.frames)
        return self.slots[j]

    def _run_policy(self, p: int) -> None:
        pid, policy = self.behaviours[p].record.id, self.behaviours[p].policy
        B = self.num_envs
        next_k = [self.first + j for j in range(B)]
        total = sum(self.lengths[p].values())
        # Fixed batch of B rows, idle rows zero: a row's floats never depend on the others.
        obs_batch = np.zeros((B, self.obs_dim), np.float32)
        noise_batch = np.zeros((B, self.act_dim), np.float32) if policy.noise_kind else None
        active: list[int] = []
        for j in range(B):
            k = self._claim(p, next_k, total, j)
            if k is not None:
                obs_batch[j] = self._slot(j).start(k, self.seed, pid, policy, self.metaworld)
                active.append(j)
        n_batch = 0
        while active:
            if noise_batch is not None:
                for j in active:
                    noise_batch[j] = self.slots[j].noise_row()
            res = policy.sample(obs_batch, noise=noise_batch)
            deferred = res.log_prob is None
            still: list[int] = []
            for j in active:
                slot = self.slots[j]
                ended = slot.step(res.actions[j], None if deferred else res.log_prob[j], res.dist_mean[j], res.dist_log_std[j])
                self.recorded_steps += 1
                self.steps_done += 1
                if not ended:
                    obs_batch[j] = slot.current
                    still.append(j)
                    continue
                total += self._finished(p, slot, deferred)
                k = self._claim(p, next_k, total, j)
                if k is None:
                    obs_batch[j] = 0.0
                    if noise_batch is not None:
                        noise_batch[j] = 0.0
                    continue
                obs_batch[j] = slot.start(k, self.seed, pid, policy, self.metaworld)
                still.append(j)
            active = still
            n_batch += 1
            if n_batch % PROGRESS_EVERY == 0:
                self._report(pid)

    def _finished(self, p: int, slot: _Slot, deferred: bool) -> int:
        """Store the slot's finished episode; return its length."""
        length = self._keep(p, slot.episode, slot.finish(deferred))
        self._report(self.behaviours[p].record.id)
        return length

    def _keep(self, p: int, k: int, arrays: dict[str, np.ndarray]) -> int:
        """Store finished episode ``k`` of policy row ``p``; return its length."""
        if k not in self.lengths[p]:
            self.episodes_done += 1
        self.store.put(p, k, arrays)
        self.episode_table[(p, k)] = {key: arrays[key] for key in EPISODE_KEYS}
        self.lengths[p][k] = int(arrays["length"])
        self.success[p][k] = bool(arrays["episode_success"])
        return self.lengths[p][k]

    def _report(self, policy_id: str) -> None:
        if self.progress is None:
            return
        n = len(self.behaviours)
        self.progress(RecordProgress(
            policy=policy_id, episodes_done=self.episodes_done,
            episodes_total=None if self.episodes is None else self.episodes * n,
            steps=self.steps_done, steps_total=None if self.steps is None else self.steps * n,
            steps_this_run=self.recorded_steps, elapsed_s=time.perf_counter() - self._t0, resumed_episodes=self.resumed,
            per_policy={b.record.id: (len(self.success[i]), sum(self.success[i].values())) for i, b in enumerate(self.behaviours)},
        ))

    def order(self) -> list[tuple[int, int]]:
        """(policy row, episode) of the output's episodes, policy-major."""
        order: list[tuple[int, int]] = []
        for p in range(len(self.behaviours)):
            chosen = _selected(self.lengths[p], self.episodes, self.steps)
            if chosen is None:  # pragma: no cover - run() records until every wanted episode is done
                raise RuntimeError(f"recording of policy {self.behaviours[p].record.id} is incomplete")
            order += [(p, k) for k in chosen]
        return order


def record_rollouts(
    env: EnvDescription | str,
    behaviours: Sequence[Behaviour] | Behaviour,
    *,
    episodes: int | None = None,
    steps: int | None = None,
    seed: int = 0,
    max_episode_steps: int | None = None,
    num_envs: int = 8,
    out: Path | str | None = None,
    resume: bool = False,
    compression: str | None = None,
    progress: Callable[[RecordProgress], None] | None = None,
    command: str | None = None,
    executor: Executor | None = None,
    sim_state: bool = True,
    frames: FrameSource | None = None,
) -> RecordResult:
    """Record ``episodes`` episodes (or ≥ ``steps`` steps of whole episodes) per behaviour policy.

    Args:
        env: env description or name; its seed is replaced by ``seed`` and, if given, its
            time limit by ``max_episode_steps``.
        behaviours: what to record, in policy-table order (see :func:`zoo_behaviours`,
            :func:`behaviour_from_model`, :func:`random_behaviour`, :func:`callable_behaviour`).
        num_envs: envs stepped together, one batched policy forward per step.
        out: rollouts file to write (atomically, journaled for ``resume``); ``None`` = memory only.
        resume: continue the journal of an interrupted run with the same arguments.
        progress: called with a :class:`RecordProgress` after each episode and every few steps.
        executor: record the missing episodes as units of ``executor`` (:mod:`pplkit.executor`):
            chunks of whole batches of one policy (:func:`record_chunk`), written to the
            journal here as they arrive; the output is the same file, bit for bit.
        sim_state: store each step's simulator state (``steps/sim_state``, MuJoCo envs only;
            :mod:`pplkit.record.sim_state`) so that any step can be restored and rendered.
        frames: render every step's state and each episode's final observation while
            recording (``record --render``; :class:`pplkit.render.live.LiveFrames`), stored as
            ``frames/*`` in the file (``RecordResult.frames`` without ``out``). In this
            process only: not with ``executor``.
    """
    t_start = time.perf_counter()
    behaviours = [behaviours] if isinstance(behaviours, Behaviour) else list(behaviours)
    _check_inputs(episodes, steps, num_envs, seed, behaviours)
    num_envs = min(num_envs, episodes if episodes is not None else int(steps or 1))  # no envs that would stay idle
    if isinstance(env, str):
        env = describe_env(env)
    if max_episode_steps is not None and max_episode_steps <= 0:
        raise PplkitError(f"max_episode_steps must be positive, got {max_episode_steps}", "pass --max-episode-steps N with N ≥ 1")
    desc = dataclasses.replace(env, seed=seed, max_episode_steps=max_episode_steps or env.max_episode_steps)
    if desc.source == "metaworld" and desc.max_episode_steps is not None and desc.max_episode_steps > METAWORLD_MAX_STEPS:
        raise PplkitError(f"max_episode_steps {desc.max_episode_steps} exceeds Meta-World's {METAWORLD_MAX_STEPS}",
                          f"pass --max-episode-steps ≤ {METAWORLD_MAX_STEPS}")
    out_path = None if out is None else check_output_path(Path(out))
    if frames is not None and executor is not None:
        raise PplkitError("rendering while recording runs in this process, not as units of an executor",
                          "record without rendering and render the file afterwards (pplkit render, or a recipe's [images])")

    first_env = make_env(desc)  # also checks for a Box action space and a flat Box observation space
    _check_spaces(first_env, desc, behaviours)
    if frames is not None:
        frames.check(first_env)
    obs_dim = int(first_env.observation_space.shape[0])
    frame_size = frames.size if frames is not None else 0
    _check_sizes(desc, behaviours, episodes, steps, obs_dim, int(first_env.action_space.shape[0]), out_path, num_envs,
                 frame_size)
    sim = sim_state_spec(first_env) if sim_state else None
    spec = _chunk_spec(obs_dim, int(first_env.action_space.shape[0]), sim.size if sim else 0, frame_size)
    manifest = _manifest(desc, behaviours, episodes, steps, seed, num_envs, sim, frames)

    with contextlib.ExitStack() as stack:
        journal = stack.enter_context(Journal.open(out_path, manifest, resume=resume)) if out_path is not None else None
        store = _Store(journal, spec, compressed=frames is not None)
        recorder = _Recorder(desc, behaviours, first_env, store, episodes=episodes, steps=steps, seed=seed,
                             num_envs=num_envs, progress=progress, sim=sim, frames=frames)
        if executor is None:
            recorder.run()
        else:
            recorder.run_units(executor)
        content = None
        recorded_frames = None
        if out_path is None:
            rollouts, image = _assemble(recorder.order(), store.get, behaviours, desc, first_env, obs_dim, sim=sim,
                                        frame_size=frame_size)
            if frames is not None:
                recorded_frames = _frames_of(recorder.order(), store, rollouts, image, frames, streamed=False)
            stats = _stats(rollouts, behaviours)
        else:
            streamed, image = _assemble(recorder.order(), store.get, behaviours, desc, first_env, obs_dim,
                                        table=recorder.episode_table, sim=sim, frame_size=frame_size)
            if frames is not None:
                recorded_frames = _frames_of(recorder.order(), store, streamed, image, frames, streamed=True)
            try:
                content = write_rollouts(out_path, streamed, compression=compression, command=command,
                                         extra_attrs={"record_config": manifest["args"], "log_prob_units": LOG_PROB_UNITS},
                                         frames=recorded_frames)
            except PplkitError as exc:  # full disk: the journal holds every episode, --resume only writes the file
                raise PplkitError(exc.what, f"{exc.hint or 'free disk space'}; the recorded episodes are kept in "
                                  f"{journal.folder}: rerun the same command with --resume to write the file") from exc
            journal.remove()
            rollouts = read_rollouts(out_path, lazy=True)
            stats = _stats(rollouts, behaviours)
            rollouts.close()  # reopened on the first read
            if frames is not None:
                from pplkit.storage.images import read_frames

                recorded_frames = read_frames(out_path, lazy=True, kinds=("rollouts",))

    return RecordResult(rollouts, out_path, content, stats, recorder.resumed,
                        recorder.recorded_steps, recorder.loop_seconds, time.perf_counter() - t_start,
                        recorder.loop_cpu_seconds, recorded_frames)


def record_chunk(desc: EnvDescription, behaviour: Behaviour, first: int, stop: int | None, steps: int | None,
                 seed: int, num_envs: int, sim_state: bool = True) -> dict[int, dict[str, np.ndarray]]:
    """Episodes ``first … stop−1`` of one behaviour (``steps`` mode: whole episodes until ``steps``), by index.

    One unit of a recording run by an executor; ``desc`` is the recording's env (seed and
    time limit set). ``first`` is a multiple of ``num_envs``, so each episode runs in the
    batch row it has in the whole recording and its arrays are bit-identical to it.
    """
    if first % num_envs:
        raise ValueError(f"chunk start {first} is not a multiple of num_envs {num_envs}")
    store = _Store(None, {})
    env = make_env(desc)
    recorder = _Recorder(desc, [behaviour], env, store, episodes=stop, steps=steps, seed=seed,
                         num_envs=num_envs, progress=None, first=first, sim=sim_state_spec(env) if sim_state else None)
    recorder.run()
    return {k: arrays for (_, k), arrays in sorted(store.memory.items())}


# Per-episode scalars of a journal chunk, kept in memory while recording (the episode table).
EPISODE_KEYS = ("seed", "return", "episode_success", "terminated", "truncated", "final_observation", "goal", "length")
STEP_KEYS = ("observations", "actions", "rewards", "terminations", "truncations", "success", "log_prob", "dist_mean",
             "dist_log_std")


def _assemble(order: list[tuple[int, int]], get: Callable[[int, int], dict[str, np.ndarray]], behaviours: Sequence[Behaviour],
              desc: EnvDescription, env: gym.Env, obs_dim: int,
              table: dict[tuple[int, int], dict[str, np.ndarray]] | None = None,
              sim: SimStateSpec | None = None, frame_size: int = 0) -> tuple[Rollouts, Any]:
    """Concatenate episodes (policy-major, then episode index) into flat columnar arrays.

    Returns the rollouts and, with ``frame_size``, the ``(T, size, size, 3) uint8`` frames of
    the steps (an array, or a column of the same :class:`RowBlocks` as the steps), else ``None``.

    With ``table`` (the episodes' :data:`EPISODE_KEYS`, by (policy row, episode)), the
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
    act_dim = int(env.action_space.shape[0])
    widths = {"observations": obs_dim, "actions": act_dim, "dist_mean": act_dim, "dist_log_std": act_dim}
    dtypes: dict[str, Any] = {"terminations": bool, "truncations": bool, "success": bool}
    step_keys = STEP_KEYS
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
        columns = {key: ((T, widths[key]) if key in widths else (T,), dtypes.get(key, np.float32)) for key in step_keys}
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


def _frames_of(order: list[tuple[int, int]], store: _Store, rollouts: Rollouts, image: Any, source: FrameSource,
               streamed: bool) -> Frames:
    """The recorded frames: every step's (``image`` from :func:`_assemble`) and each episode's final view."""
    shape = (len(order), source.size, source.size, 3)
    if streamed:  # one small read per chunk: only its final frame
        final: Any = ArraySource(shape, np.uint8, lambda: (store.get_one(p, k, "final_frame")[None] for p, k in order))
    else:
        final = np.stack([store.get_one(p, k, "final_frame") for p, k in order]) if order else np.zeros(shape, np.uint8)
    return Frames(image=image, step_index=np.arange(rollouts.n_steps, dtype=np.int64), render=dict(source.attrs),
                  final_image=final)


def _stats(r: Rollouts, behaviours: Sequence[Behaviour]) -> list[PolicyStats]:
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


__all__ = [
    "Behaviour", "PolicyStats", "RecordProgress", "RecordResult", "behaviour_from_model", "callable_behaviour", "check_counts",
    "episode_streams", "journal_dir", "random_behaviour", "record_chunk", "record_rollouts", "zoo_behaviours",
]
