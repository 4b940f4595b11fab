"""Record rollouts: episodes of behaviour policies, every step tagged with policy id and log-prob.

:func:`record_rollouts` takes a checked :class:`~pplkit.record.config.RecordConfig` whole and
the inputs beside it (the env, the behaviours, the output file, an executor), steps
``config.num_envs`` environments in one process (multi-process vector envs are slower than
one env on a 2-core machine) with **one** batched policy forward per step for all of them,
and returns / writes a schema-v1 rollouts file. The pieces it puts together, one module each:

* :mod:`~pplkit.record.behaviours` — what is recorded (a policy-table row and its sampler);
* :mod:`~pplkit.record.checks` — what is refused before the first step;
* :mod:`~pplkit.record.seeding` — every episode's env seed and noise stream;
* :mod:`~pplkit.record.slot` — one env of the batch and its episode's buffers;
* :mod:`~pplkit.record.loop` — the batched stepping loop (and the units of an executor);
* :mod:`~pplkit.record.store` — where finished episodes go (the journal, or memory);
* :mod:`~pplkit.record.assemble` — the episodes as the file's columnar arrays.

Determinism: the same config and behaviours give bit-identical arrays, whether the run was
interrupted and resumed or not, or recorded as units of an executor
(:mod:`pplkit.record.loop`).

Crash safety. With an output path, each finished episode goes to the journal
(:mod:`pplkit.record.journal`); ``resume=True`` continues after the last complete episodes, and the
output file is assembled atomically from the journal at the end.

Memory. With an output path nothing grows with the number of episodes beyond the
per-episode table: the journal's chunks are streamed into the file in order, a few
megabytes at a time (:class:`pplkit.storage.h5.RowBlocks`), and the result's rollouts are
an on-disk view of the written file (``read_rollouts(out, lazy=True)``).

Frames (``record --render``). With a :class:`~pplkit.record.slot.FrameSource` each step's
state s_t is rendered before the step (and each episode's final observation after its last
step), in this process; the frames go into each episode's journal chunk (compressed) and are
streamed into the rollouts file as ``frames/*`` with the steps. The renderer itself comes
from :mod:`pplkit.render.live` (this package does not import the renderer: it is handed one).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.envs import EnvDescription, action_box, describe_env, make_env, observation_box
from pplkit.errors import PplkitError
from pplkit.executor import Executor
from pplkit.record.assemble import PolicyStats, assemble, policy_stats, recorded_frames
from pplkit.record.behaviours import Behaviour
from pplkit.record.checks import check_behaviours, check_sizes, check_spaces, check_time_limit
from pplkit.record.config import RecordConfig
from pplkit.record.journal import Journal
from pplkit.record.loop import EpisodeLoop, RecordProgress
from pplkit.record.seeding import NOISE_BLOCK, SEEDING
from pplkit.record.sim_state import SimStateSpec, sim_state_spec
from pplkit.record.slot import FrameSource
from pplkit.record.store import EpisodeStore, chunk_spec
from pplkit.storage.atomic import check_output_path
from pplkit.storage.images import Frames
from pplkit.storage.rollouts import Rollouts, read_rollouts, write_rollouts

LOG_PROB_UNITS = ("nats; density of the action sent to env.step, in env units (for a Box other than [-1, 1]: "
                  "SB3's log_prob of the scaled action minus sum(log((high - low) / 2)))")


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


def recording_manifest(desc: EnvDescription, behaviours: Sequence[Behaviour], episodes: int | None, steps: int | None,
                       seed: int, num_envs: int, sim: SimStateSpec | None = None,
                       frames: FrameSource | None = None) -> dict[str, Any]:
    """The journal's fingerprint of a recording; its ``args`` are the file's ``record_config`` attribute."""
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


def record_rollouts(
    config: RecordConfig,
    env: EnvDescription | str,
    behaviours: Sequence[Behaviour] | Behaviour,
    *,
    out: Path | str | None = None,
    resume: bool = False,
    progress: Callable[[RecordProgress], None] | None = None,
    command: str | None = None,
    executor: Executor | None = None,
    frames: FrameSource | None = None,
) -> RecordResult:
    """Record ``config.episodes`` episodes (or ≥ ``config.steps`` steps of whole episodes) per behaviour.

    Args:
        config: the recording's options, checked when it was built: ``episodes`` or ``steps``,
            ``seed`` (of every stream; it replaces the env's), ``max_episode_steps`` (the env's
            time limit unless ``None``), ``num_envs`` (envs stepped together, one batched
            forward per step), ``compression`` and ``sim_state`` (store each step's simulator
            state, MuJoCo envs only: :mod:`pplkit.record.sim_state`). Its ``policies``,
            ``kind`` and ``noise`` name the behaviours for
            :func:`~pplkit.record.config.resolve_behaviours`; this function records the
            ``behaviours`` it is given.
        env: env description or name.
        behaviours: what to record, in policy-table order (:func:`~pplkit.record.config.resolve_behaviours`,
            or the factories of :mod:`pplkit.record.behaviours`: ``zoo_behaviours``,
            ``behaviour_from_model``, ``random_behaviour``, ``callable_behaviour``).
        out: rollouts file to write (atomically, journaled for ``resume``); ``None`` = memory only.
        resume: continue the journal of an interrupted run with the same arguments.
        progress: called with a :class:`~pplkit.record.loop.RecordProgress` after each episode
            and every few steps.
        command: the command line stored in the file's provenance.
        executor: record the missing episodes as units of ``executor`` (:mod:`pplkit.executor`):
            chunks of whole batches of one policy (:func:`~pplkit.record.loop.record_chunk`),
            written to the journal here as they arrive; the output is the same file, bit for bit.
        frames: render every step's state and each episode's final observation while
            recording (``record --render``; :class:`pplkit.render.live.LiveFrames`), stored as
            ``frames/*`` in the file (``RecordResult.frames`` without ``out``). In this
            process only: not with ``executor``.
    """
    t_start = time.perf_counter()
    behaviours = [behaviours] if isinstance(behaviours, Behaviour) else list(behaviours)
    check_behaviours(behaviours)
    episodes, steps, seed = config.episodes, config.steps, config.seed
    num_envs = min(config.num_envs, episodes if episodes is not None else int(steps or 1))  # no envs that would stay idle
    if isinstance(env, str):
        env = describe_env(env)
    desc = dataclasses.replace(env, seed=seed, max_episode_steps=config.max_episode_steps or env.max_episode_steps)
    check_time_limit(desc)
    out_path = None if out is None else check_output_path(Path(out))
    if frames is not None and executor is not None:
        raise PplkitError("rendering while recording runs in this process, not as units of an executor",
                          "record without rendering and render the file afterwards (pplkit render, or a recipe's [images])")

    first_env = make_env(desc)  # also checks for a Box action space and a flat Box observation space
    check_spaces(first_env, desc, behaviours)
    if frames is not None:
        frames.check(first_env)
    obs_dim = int(observation_box(first_env.observation_space).shape[0])
    act_dim = int(action_box(first_env.action_space).shape[0])
    frame_size = frames.size if frames is not None else 0
    check_sizes(desc, behaviours, episodes, steps, obs_dim, act_dim, out_path, num_envs, frame_size)
    sim = sim_state_spec(first_env) if config.sim_state else None
    spec = chunk_spec(obs_dim, act_dim, sim.size if sim else 0, frame_size)
    manifest = recording_manifest(desc, behaviours, episodes, steps, seed, num_envs, sim, frames)

    with contextlib.ExitStack() as stack:
        journal = stack.enter_context(Journal.open(out_path, manifest, resume=resume)) if out_path is not None else None
        store = EpisodeStore(journal, spec, compressed=frames is not None)
        loop = EpisodeLoop(desc, behaviours, first_env, store, episodes=episodes, steps=steps, seed=seed,
                           num_envs=num_envs, progress=progress, sim=sim, frames=frames)
        if executor is None:
            loop.run()
        else:
            loop.run_units(executor)
        content = None
        frames_out = None
        if out_path is None:
            rollouts, image = assemble(loop.order(), store.get, behaviours, desc, first_env, obs_dim, sim=sim,
                                       frame_size=frame_size)
            if frames is not None:
                frames_out = recorded_frames(loop.order(), store, rollouts, image, frames, streamed=False)
            stats = policy_stats(rollouts, behaviours)
        else:
            assert journal is not None
            streamed, image = assemble(loop.order(), store.get, behaviours, desc, first_env, obs_dim,
                                       table=loop.episode_table, sim=sim, frame_size=frame_size)
            if frames is not None:
                frames_out = recorded_frames(loop.order(), store, streamed, image, frames, streamed=True)
            try:
                content = write_rollouts(out_path, streamed, compression=config.compression, command=command,
                                         extra_attrs={"record_config": manifest["args"], "log_prob_units": LOG_PROB_UNITS},
                                         frames=frames_out)
            except PplkitError as exc:  # full disk: the journal holds every episode, --resume only writes the file
                raise PplkitError(exc.what, f"{exc.hint or 'free disk space'}; the recorded episodes are kept in "
                                  f"{journal.folder}: rerun the same command with --resume to write the file") from exc
            journal.remove()
            rollouts = read_rollouts(out_path, lazy=True)
            stats = policy_stats(rollouts, behaviours)
            rollouts.close()  # reopened on the first read
            if frames is not None:
                from pplkit.storage.images import read_frames

                frames_out = read_frames(out_path, lazy=True, kinds=("rollouts",))

    return RecordResult(rollouts, out_path, content, stats, loop.resumed,
                        loop.recorded_steps, loop.loop_seconds, time.perf_counter() - t_start,
                        loop.loop_cpu_seconds, frames_out)


__all__ = ["LOG_PROB_UNITS", "RecordResult", "record_rollouts", "recording_manifest"]
