"""The rollouts file: recorded episodes, every step tagged with its behaviour policy.

:class:`Rollouts` holds the arrays (flat, columnar, D4RL style: episode ``i`` is rows
``episode_offset[i] : episode_offset[i] + episode_length[i]`` of every ``steps/*`` array);
:func:`write_rollouts` / :func:`read_rollouts` move it to and from HDF5. ``read_rollouts(path,
lazy=True)`` keeps the per-step arrays on disk (:class:`pplkit.storage.views.DiskArray`,
read by the rows asked for) and only the per-episode and policy tables in memory, so a
file of any number of steps can be labelled, checked and copied in bounded memory.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from pplkit.envs import EnvDescription
from pplkit.errors import DatasetFileError, PplkitError

if TYPE_CHECKING:  # annotations only: gymnasium is imported where an env is made
    import gymnasium as gym
from pplkit.storage.images import Frames, check_frames
from pplkit.storage.reader import read_arrays
from pplkit.storage.sources import is_source
from pplkit.storage.spaces import space_from_json, space_to_json
from pplkit.storage.views import DiskArray, close_views
from pplkit.storage.writer import write_h5

# Rows per block of the consistency checks (check_rollouts) over per-step columns.
CHECK_BLOCK_ROWS = 1 << 18

POLICY_KINDS = ("sac", "gaussian-noise", "random", "deterministic", "scripted")


@dataclasses.dataclass(frozen=True)
class PolicyRecord:
    """One row of the policy table: a behaviour policy that produced steps.

    ``train_step`` is -1, ``success_rate`` NaN and ``noise_sigma`` NaN where they do not apply.
    ``success_measure`` says which evaluation ``success_rate`` comes from: ``heldout`` (fresh
    episodes that played no part in choosing the checkpoint), ``confirmed`` (the episodes it
    was chosen on: biased toward its target), or ``""`` (unknown, or files before it).
    """

    id: str
    kind: str
    checkpoint_path: str = ""
    checkpoint_sha256: str = ""
    train_step: int = -1
    success_rate: float = float("nan")
    success_episodes: int = 0
    noise_sigma: float = float("nan")
    success_measure: str = ""

    def __post_init__(self) -> None:
        if self.kind not in POLICY_KINDS:
            raise PplkitError(f"unknown policy kind {self.kind!r}", f"use one of {', '.join(POLICY_KINDS)}")
        if not self.id:
            raise PplkitError("a behaviour policy needs a non-empty id")


def policies_to_arrays(policies: list[PolicyRecord], group: str = "policies") -> dict[str, np.ndarray]:
    """Columns of the policy table (``policies/id`` …)."""
    return {
        f"{group}/id": np.array([p.id for p in policies], dtype=object),
        f"{group}/kind": np.array([p.kind for p in policies], dtype=object),
        f"{group}/checkpoint_path": np.array([p.checkpoint_path for p in policies], dtype=object),
        f"{group}/checkpoint_sha256": np.array([p.checkpoint_sha256 for p in policies], dtype=object),
        f"{group}/train_step": np.array([p.train_step for p in policies], dtype=np.int64),
        f"{group}/success_rate": np.array([p.success_rate for p in policies], dtype=np.float64),
        f"{group}/success_episodes": np.array([p.success_episodes for p in policies], dtype=np.int64),
        f"{group}/noise_sigma": np.array([p.noise_sigma for p in policies], dtype=np.float64),
        f"{group}/success_measure": np.array([p.success_measure for p in policies], dtype=object),
    }


def policies_from_arrays(arrays: dict[str, np.ndarray], group: str = "policies") -> list[PolicyRecord]:
    """Inverse of :func:`policies_to_arrays`."""
    n = len(arrays[f"{group}/id"])
    measure = arrays.get(f"{group}/success_measure")  # optional: absent in files before held-out checks
    return [
        PolicyRecord(
            id=str(arrays[f"{group}/id"][i]),
            kind=str(arrays[f"{group}/kind"][i]),
            checkpoint_path=str(arrays[f"{group}/checkpoint_path"][i]),
            checkpoint_sha256=str(arrays[f"{group}/checkpoint_sha256"][i]),
            train_step=int(arrays[f"{group}/train_step"][i]),
            success_rate=float(arrays[f"{group}/success_rate"][i]),
            success_episodes=int(arrays[f"{group}/success_episodes"][i]),
            noise_sigma=float(arrays[f"{group}/noise_sigma"][i]),
            success_measure="" if measure is None else str(measure[i]),
        )
        for i in range(n)
    ]


def policies_frame(policies: list[PolicyRecord]) -> pd.DataFrame:
    """The policy table as a DataFrame (one row per policy, indexed by row number)."""
    return pd.DataFrame([dataclasses.asdict(p) for p in policies])


@dataclasses.dataclass
class Rollouts:
    """Recorded episodes in memory.

    Per step (``T`` rows): ``observations (T, obs_dim) float32``, ``actions (T, act_dim)
    float32``, ``rewards (T,) float32``, ``terminations``/``truncations``/``success (T,) bool``,
    ``episode``/``timestep``/``policy (T,) int32``, ``log_prob (T,) float32`` (nats),
    ``dist_mean``/``dist_log_std (T, act_dim) float32``.
    Per episode (``E`` rows): ``episode_offset (E,) int64``, ``episode_length (E,) int32``,
    ``episode_policy (E,) int32``, ``episode_seed (E,) int64``, ``episode_return (E,) float64``,
    ``episode_success``/``episode_terminated``/``episode_truncated (E,) bool``,
    ``final_observation (E, obs_dim) float32``, ``goal (E, goal_dim) float32`` or ``None``.
    MuJoCo envs: ``sim_state (T, sim_dim) float64``, the simulator state when each
    observation was made, laid out as ``sim_state_spec`` says
    (:class:`pplkit.record.sim_state.SimStateSpec` attributes); ``None`` otherwise.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    success: np.ndarray
    episode: np.ndarray
    timestep: np.ndarray
    policy: np.ndarray
    log_prob: np.ndarray
    dist_mean: np.ndarray
    dist_log_std: np.ndarray
    episode_offset: np.ndarray
    episode_length: np.ndarray
    episode_policy: np.ndarray
    episode_seed: np.ndarray
    episode_return: np.ndarray
    episode_success: np.ndarray
    episode_terminated: np.ndarray
    episode_truncated: np.ndarray
    final_observation: np.ndarray
    goal: np.ndarray | None
    policies: list[PolicyRecord]
    env: EnvDescription
    observation_space: gym.Space
    action_space: gym.Space
    has_success: bool
    sim_state: np.ndarray | None = None
    sim_state_spec: dict[str, Any] | None = None
    attrs: dict[str, Any] = dataclasses.field(default_factory=dict)

    STEP_FIELDS = (
        "observations", "actions", "rewards", "terminations", "truncations", "success",
        "episode", "timestep", "policy", "log_prob", "dist_mean", "dist_log_std",
    )
    EPISODE_FIELDS = {
        "episode_offset": "offset", "episode_length": "length", "episode_policy": "policy",
        "episode_seed": "seed", "episode_return": "return", "episode_success": "success",
        "episode_terminated": "terminated", "episode_truncated": "truncated",
        "final_observation": "final_observation", "goal": "goal",
    }

    @property
    def n_steps(self) -> int:
        """Number of recorded steps T."""
        return int(len(self.rewards))

    @property
    def n_episodes(self) -> int:
        """Number of recorded episodes E."""
        return int(len(self.episode_offset))

    def episode_slice(self, i: int) -> slice:
        """Rows of episode ``i`` in the per-step arrays."""
        start = int(self.episode_offset[i])
        return slice(start, start + int(self.episode_length[i]))

    def policy_ids(self) -> list[str]:
        """Policy ids by row of the policy table."""
        return [p.id for p in self.policies]

    def policy_index(self, policy_id: str) -> int:
        """Row of ``policy_id`` in the policy table; raises with the known ids."""
        ids = self.policy_ids()
        if policy_id not in ids:
            raise PplkitError(f"no behaviour policy {policy_id!r} in these rollouts", f"known: {', '.join(ids)}")
        return ids.index(policy_id)

    def _step_names(self) -> tuple[str, ...]:
        return self.STEP_FIELDS + (("sim_state",) if self.sim_state is not None else ())

    @property
    def lazy(self) -> bool:
        """Whether per-step arrays are on-disk views (:func:`read_rollouts` with ``lazy=True``)."""
        return any(isinstance(getattr(self, name), DiskArray) for name in self._step_names())

    def close(self) -> None:
        """Close the file behind on-disk views (a later read reopens it); nothing for in-memory arrays."""
        for name in self._step_names():
            value = getattr(self, name)
            if isinstance(value, DiskArray):
                value.handle.close()

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The schema's ``steps/*``, ``episodes/*`` and ``policies/*`` arrays."""
        arrays = {f"steps/{name}": getattr(self, name) for name in self._step_names()}
        for attr, name in self.EPISODE_FIELDS.items():
            value = getattr(self, attr)
            if value is not None:
                arrays[f"episodes/{name}"] = value
        arrays.update(policies_to_arrays(self.policies))
        return arrays

    def root_attrs(self) -> dict[str, Any]:
        """The env description, spaces and success flag attributes of a rollouts file."""
        return {
            "env_description": self.env.to_json(),
            "observation_space": space_to_json(self.observation_space),
            "action_space": space_to_json(self.action_space),
            "has_success": bool(self.has_success),
            "n_steps": self.n_steps,
            "n_episodes": self.n_episodes,
            **({"sim_state": json.dumps(self.sim_state_spec, sort_keys=True)} if self.sim_state is not None else {}),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], attrs: dict[str, Any], path: Path | str = "<memory>") -> Rollouts:
        """Build from the arrays and attributes of a rollouts (or dataset) file."""
        try:
            env = EnvDescription.from_json(attrs["env_description"])
            obs_space = space_from_json(attrs["observation_space"])
            act_space = space_from_json(attrs["action_space"])
        except KeyError as exc:
            raise DatasetFileError(f"{path} lacks the {exc.args[0]!r} attribute", "the file is damaged or incomplete") from exc
        except PplkitError as exc:
            raise DatasetFileError(f"{path}: {exc.message}") from exc
        # Rollouts' keyword arguments: arrays, optional arrays (None: absent) and the sim_state spec
        fields: dict[str, Any] = {name: arrays[f"steps/{name}"] for name in cls.STEP_FIELDS}
        for attr, name in cls.EPISODE_FIELDS.items():
            fields[attr] = arrays.get(f"episodes/{name}")
        fields["sim_state"] = arrays.get("steps/sim_state")
        if fields["sim_state"] is not None:
            try:
                fields["sim_state_spec"] = json.loads(attrs["sim_state"])
            except (KeyError, TypeError, ValueError) as exc:
                raise DatasetFileError(f"{path} has steps/sim_state but no valid sim_state attribute",
                                       "the file is damaged or incomplete") from exc
        return cls(
            **fields,
            policies=policies_from_arrays(arrays),
            env=env,
            observation_space=obs_space,
            action_space=act_space,
            has_success=bool(attrs.get("has_success", False)),
            attrs=dict(attrs),
        )


def check_rollouts(r: Rollouts) -> list[str]:
    """Cross-array consistency problems (offsets, episode/timestep columns, policy refs)."""
    problems: list[str] = []
    T, E, P = r.n_steps, r.n_episodes, len(r.policies)
    offsets = np.asarray(r.episode_offset, dtype=np.int64)
    lengths = np.asarray(r.episode_length, dtype=np.int64)
    if E and (offsets[0] != 0 or np.any(offsets[1:] != offsets[:-1] + lengths[:-1]) or offsets[-1] + lengths[-1] != T):
        problems.append("episodes/offset: offsets do not tile steps/* "
                        "(expected offset[0]=0, offset[i+1]=offset[i]+length[i], sum(length)=T)")
    elif E == 0 and T != 0:
        problems.append("episodes/offset: no episodes but steps exist")
    if np.any(lengths <= 0):
        problems.append("episodes/length: every episode needs at least one step")
    columns = (r.episode, r.timestep, r.policy)
    if not problems and T and all(_readable(c) for c in columns):  # write-only sources: their writer's columns
        bad = {"episode": False, "timestep": False, "policy": False}
        episode_policy = np.asarray(r.episode_policy, dtype=np.int64)
        for lo in range(0, T, CHECK_BLOCK_ROWS):  # in blocks: on-disk columns are never read whole
            hi = min(T, lo + CHECK_BLOCK_ROWS)
            rows = np.arange(lo, hi, dtype=np.int64)
            ep = np.searchsorted(offsets, rows, side="right") - 1  # offsets tile the rows (checked above)
            bad["episode"] |= not np.array_equal(np.asarray(r.episode[lo:hi], dtype=np.int64), ep)
            bad["timestep"] |= not np.array_equal(np.asarray(r.timestep[lo:hi], dtype=np.int64), rows - offsets[ep])
            bad["policy"] |= not np.array_equal(np.asarray(r.policy[lo:hi], dtype=np.int64), episode_policy[ep])
        if bad["episode"]:
            problems.append("steps/episode: does not match episodes/offset and episodes/length")
        if bad["timestep"]:
            problems.append("steps/timestep: does not count 0, 1, … within each episode")
        if bad["policy"]:
            problems.append("steps/policy: differs from episodes/policy within an episode")
    for name, refs in (("steps/policy", r.policy), ("episodes/policy", r.episode_policy)):
        if not _readable(refs):
            continue
        bounds = _min_max(refs)
        if bounds is not None and (bounds[0] < 0 or bounds[1] >= P):
            problems.append(f"{name}: refers to policy rows outside 0..{P - 1}")
    ids = r.policy_ids()
    if len(set(ids)) != len(ids):
        problems.append("policies/id: ids are not unique")
    if r.sim_state is not None:
        spec = r.sim_state_spec if isinstance(r.sim_state_spec, dict) else {}
        try:
            width = sum(int(s) for s in spec.get("sizes", []))
        except (TypeError, ValueError):
            width = -1
        if len(r.sim_state.shape) != 2 or r.sim_state.shape[0] != T:
            problems.append(f"steps/sim_state: shape {tuple(r.sim_state.shape)}, expected ({T}, sim_dim)")
        elif width != r.sim_state.shape[1]:
            problems.append("steps/sim_state: its width differs from the component sizes in the sim_state attribute")
    return problems


def _readable(values: Any) -> bool:
    """Whether a column can be read back (an array or an on-disk view; not a write-only array source)."""
    return not is_source(values) or isinstance(values, DiskArray)


def _min_max(values: Any) -> tuple[int, int] | None:
    """(min, max) of an integer column, in blocks for an on-disk one; None if empty."""
    if not isinstance(values, DiskArray):
        values = np.asarray(values)
        return None if values.size == 0 else (int(values.min()), int(values.max()))
    bounds: tuple[int, int] | None = None
    for block in values.blocks(CHECK_BLOCK_ROWS):
        if block.size:
            low, high = int(block.min()), int(block.max())
            bounds = (low, high) if bounds is None else (min(bounds[0], low), max(bounds[1], high))
    return bounds


def write_rollouts(
    path: Path | str, rollouts: Rollouts, *, compression: str | None = None, command: str | None = None,
    extra_attrs: dict[str, Any] | None = None, frames: Frames | None = None,
) -> str:
    """Check and write a rollouts file atomically; return its content checksum.

    Per-step arrays may be on-disk views or array sources (:func:`pplkit.storage.sources.is_source`):
    they are written block by block (per-step columns given as sources are not re-read by
    the checks: their writer builds them from the episode table). ``frames``: rendered
    frames of the steps (``record --render``), stored as ``frames/*`` with the ``render``
    attribute; their ``image`` may be an array source too.
    """
    problems = check_rollouts(rollouts)
    if frames is not None:
        problems += check_frames(frames, rollouts.n_steps)
        if frames.final_image is not None and len(frames.final_image) != rollouts.n_episodes:
            problems.append(f"frames/final_image has {len(frames.final_image)} frames, "
                            f"the rollouts {rollouts.n_episodes} episodes")
    if problems:
        raise ValueError("inconsistent rollouts: " + "; ".join(problems))
    attrs = rollouts.root_attrs()
    attrs.update(extra_attrs or {})
    arrays = rollouts.to_arrays()
    if frames is not None:
        arrays.update(frames.to_arrays())
        attrs.update(frames.root_attrs())
    return write_h5(path, "rollouts", arrays, attrs, compression=compression, command=command)


def read_rollouts(path: Path | str, *, lazy: bool = False) -> Rollouts:
    """Read a rollouts (or dataset) file; raises :class:`DatasetFileError` if bad.

    ``lazy``: the per-step ``steps/*`` arrays stay on disk as :class:`~pplkit.storage.views.DiskArray`
    views (checked in blocks); call :meth:`Rollouts.close` when done (or let them go).
    """
    # frames/* (read_frames reads them) never come into memory here: they stay on disk, unread
    arrays, attrs = read_arrays(path, kinds=("rollouts", "dataset"), lazy=("steps/", "frames/") if lazy else ("frames/",))
    try:
        return _checked_tables(arrays, attrs, path)
    finally:  # the checks opened the file: close it (a view reopens it when read), never leave it open on an error
        close_views(arrays)


def _checked_tables(arrays: dict[str, Any], attrs: dict[str, Any], path: Path | str) -> Rollouts:
    """:class:`Rollouts` of a file's arrays, its tables checked; a damaged table is one :class:`DatasetFileError`."""
    try:
        rollouts = Rollouts.from_arrays(arrays, attrs, path)
        problems = check_rollouts(rollouts)
    except DatasetFileError:
        raise
    except (PplkitError, KeyError, ValueError, TypeError, IndexError) as exc:
        # damaged tables (unknown policy kind, missing column, negative lengths ...)
        raise DatasetFileError(f"{path} is damaged ({getattr(exc, 'message', exc)})", "run pplkit validate") from exc
    if problems:
        raise DatasetFileError(f"{path}: {problems[0]}", "the file is damaged; run pplkit validate")
    return rollouts


def read_checked_rollouts(path: Path | str, *, lazy: bool = False,
                          kinds: tuple[str, ...] = ("rollouts",)) -> tuple[Rollouts, str]:
    """A rollouts file read as :func:`read_rollouts` does, with its content checksum recomputed and its values checked.

    Every array is hashed (in blocks for on-disk views, ``lazy``) and compared with the stored
    ``content_sha256``: a bit flip in observations or sim_state is refused, as is a NaN or
    ±inf where the schema forbids one (:mod:`pplkit.storage.integrity`), naming the array and
    the first bad index. Returns ``(rollouts, content checksum)``; ``kinds``: the file kinds taken
    (a dataset file holds rollouts too).
    """
    from pplkit.storage.integrity import checked_content_sha256

    path = Path(path)
    # frames (record --render) are only hashed here: always on disk, read block by block
    arrays, attrs = read_arrays(path, kinds=kinds, lazy=("steps/", "frames/") if lazy else ("frames/",))
    try:
        digest = checked_content_sha256(path, arrays)
        stored = attrs.get("content_sha256")
        if stored is not None and stored != digest:
            raise DatasetFileError(
                f"rollouts file {path}: its arrays do not match its stored content checksum",
                "the file changed after writing; run pplkit validate on it",
            )
        rollouts = _checked_tables(arrays, attrs, path)
    finally:  # hashing opened the file: close it (views reopen on the next read), also on an error
        close_views(arrays)
    return rollouts, digest

