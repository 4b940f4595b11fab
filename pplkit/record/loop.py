"""The recording loop: ``num_envs`` slots stepped together, one batched policy forward per step.

:class:`EpisodeLoop` records every wanted episode not already in its store, policy after
policy (:meth:`~EpisodeLoop.run`), or hands chunks of whole batches to an executor
(:meth:`~EpisodeLoop.run_units`, each unit a :func:`record_chunk`) and stores what comes back.

Determinism. Episode ``k`` always runs in batch row ``k mod num_envs`` and the forward always
has ``num_envs`` rows (idle rows are zeros), so floating point does not depend on what else is
in the batch; an episode's randomness is its own (:mod:`pplkit.record.seeding`) and its
log-probs are scored once from its stored arrays (:class:`~pplkit.record.slot.EpisodeSlot`).
Hence the same arguments give bit-identical episodes whether the run was interrupted and
resumed, or chunked over an executor, or not (``num_envs`` is one of the arguments: a
different batch size may change the last bit of a forward).

``episodes`` mode records episodes ``0 … episodes−1`` of each policy; ``steps`` mode the
fewest whole episodes, in index order, that hold at least ``steps`` steps (:func:`selected`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from pplkit.envs import EnvDescription, action_box, make_env, observation_box
from pplkit.executor import Executor, Unit, unit_count
from pplkit.record.behaviours import Behaviour
from pplkit.record.checks import longest_episode
from pplkit.record.sim_state import SimStateSpec, sim_state_spec
from pplkit.record.slot import EpisodeSlot, FrameSource
from pplkit.record.store import EPISODE_KEYS, EpisodeStore
from pplkit.threads import compute_threads

PROGRESS_EVERY = 64  # batch steps between progress callbacks (besides one per episode)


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


def selected(done_lengths: dict[int, int], episodes: int | None, steps: int | None) -> list[int] | None:
    """Episode indices that make up the output for one policy, or ``None`` if not complete yet."""
    if episodes is not None:
        wanted = list(range(episodes))
        return wanted if all(k in done_lengths for k in wanted) else None
    if steps is None:
        raise ValueError("selected() needs episodes or steps")
    total = 0
    for n, k in enumerate(sorted(done_lengths)):
        if k != n:
            return None
        total += done_lengths[k]
        if total >= steps:
            return list(range(n + 1))
    return None


class EpisodeLoop:
    """The stepping loop: ``num_envs`` slots, one batched policy forward per step, policy after policy.

    ``first`` (a multiple of ``num_envs``, episodes mode) skips the episodes before it: a
    chunk of a recording, each episode still in row ``k mod num_envs``.
    """

    def __init__(self, desc: EnvDescription, behaviours: list[Behaviour], first_env: gym.Env, store: EpisodeStore, *,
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
        self.obs_dim = int(observation_box(first_env.observation_space).shape[0])
        self.act_dim = int(action_box(first_env.action_space).shape[0])
        self.envs: list[gym.Env | None] = [first_env] + [None] * (num_envs - 1)
        self.slots: list[EpisodeSlot | None] = [None] * num_envs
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
        if self.episodes is None:
            raise ValueError("EpisodeLoop needs episodes or steps")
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
                if selected(lengths, None, self.steps) is None:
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

    def _slot(self, j: int) -> EpisodeSlot:
        """Slot ``j``, made (with its env) the first time it is asked for."""
        slot = self.slots[j]
        if slot is None:
            env = self.envs[j]
            if env is None:
                env = self.envs[j] = make_env(self.desc)
            slot = self.slots[j] = EpisodeSlot(env, self.obs_dim, self.act_dim, longest_episode(self.desc), self.sim,
                                               self.frames)
        return slot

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
                    noise_batch[j] = self._slot(j).noise_row()
            res = policy.sample(obs_batch, noise=noise_batch)
            log_prob = res.log_prob
            deferred = log_prob is None
            still: list[int] = []
            for j in active:
                slot = self._slot(j)
                ended = slot.step(res.actions[j], None if log_prob is None else log_prob[j], res.dist_mean[j],
                                  res.dist_log_std[j])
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

    def _finished(self, p: int, slot: EpisodeSlot, deferred: bool) -> int:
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
            chosen = selected(self.lengths[p], self.episodes, self.steps)
            if chosen is None:  # pragma: no cover - run() records until every wanted episode is done
                raise RuntimeError(f"recording of policy {self.behaviours[p].record.id} is incomplete")
            order += [(p, k) for k in chosen]
        return order


def record_chunk(desc: EnvDescription, behaviour: Behaviour, first: int, stop: int | None, steps: int | None,
                 seed: int, num_envs: int, sim_state: bool = True) -> dict[int, dict[str, np.ndarray]]:
    """Episodes ``first … stop−1`` of one behaviour (``steps`` mode: whole episodes until ``steps``), by index.

    One unit of a recording run by an executor; ``desc`` is the recording's env (seed and
    time limit set). ``first`` is a multiple of ``num_envs``, so each episode runs in the
    batch row it has in the whole recording and its arrays are bit-identical to it.
    """
    if first % num_envs:
        raise ValueError(f"chunk start {first} is not a multiple of num_envs {num_envs}")
    store = EpisodeStore(None, {})
    env = make_env(desc)
    recorder = EpisodeLoop(desc, [behaviour], env, store, episodes=stop, steps=steps, seed=seed,
                           num_envs=num_envs, progress=None, first=first, sim=sim_state_spec(env) if sim_state else None)
    recorder.run()
    return {k: arrays for (_, k), arrays in sorted(store.memory.items())}


__all__ = ["PROGRESS_EVERY", "EpisodeLoop", "RecordProgress", "record_chunk", "selected"]
