"""Simulator state per recorded step, so that any step can be restored (and re-rendered) exactly.

A MuJoCo env's step is determined by its physics state plus what the env keeps beside it.
What pplkit stores per step (``steps/sim_state``, float64 ``(T, S)``) is MuJoCo's own state
vector (``mujoco.mj_getState``) for the components in :data:`STATE_COMPONENTS`: simulation
time, ``qpos``, ``qvel``, actuator activations, the constraint solver's warm start (without
it a restored step can differ in the last bits), and the mocap bodies' positions and
quaternions (Meta-World moves the gripper through a mocap body). What is *not* in the
physics state is rebuilt:

* the per-episode task (Meta-World's goal and object placements, some of which live in the
  model, e.g. ``body_pos``) by replaying the episode's reset: ``env.unwrapped.seed(seed)``
  then ``reset()`` for Meta-World, ``reset(seed=seed)`` for Gymnasium (``episodes/seed``);
* Meta-World's frame stack: the observation at step t holds the previous frame's 18 numbers,
  which the env keeps as ``_prev_obs`` = the current-frame part of the recorded observation;
* the step counters (Meta-World's ``curr_path_length``, Gymnasium's ``TimeLimit``), from
  ``steps/timestep``.

:func:`restore_step` does all of it; afterwards the env's next ``step(action)`` returns what
the recorded step returned, bit for bit (tests/test_sim_state.py). Envs that are not MuJoCo
(classic control) have no simulator state: :func:`sim_state_spec` returns ``None``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np

# mjtState components stored, in MuJoCo's own order inside the state vector.
STATE_COMPONENTS: tuple[str, ...] = ("TIME", "QPOS", "QVEL", "ACT", "WARMSTART", "MOCAP_POS", "MOCAP_QUAT")
# Meta-World's observation: 18 numbers of the current frame, 18 of the previous one, the goal.
_METAWORLD_FRAME = 18


@dataclass(frozen=True)
class SimStateSpec:
    """What a row of ``steps/sim_state`` holds.

    Attributes:
        components: the mjtState component names, in order (:data:`STATE_COMPONENTS`).
        sizes: float64 entries of each component in this model (``nq`` for QPOS, …).
        mujoco_version: the MuJoCo that wrote them (a state vector is tied to its model).
    """

    components: tuple[str, ...]
    sizes: tuple[int, ...]
    mujoco_version: str

    @property
    def size(self) -> int:
        """Length S of one state row."""
        return int(sum(self.sizes))

    @property
    def bitmask(self) -> int:
        """The mjtState bitmask of :attr:`components`."""
        import mujoco

        mask = 0
        for name in self.components:
            mask |= int(getattr(mujoco.mjtState, f"mjSTATE_{name}"))
        return mask

    def to_attrs(self) -> dict[str, Any]:
        """Attributes stored on ``steps/sim_state`` (docs/SCHEMA.md)."""
        return {"components": list(self.components), "sizes": list(self.sizes), "mujoco_version": self.mujoco_version}

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> SimStateSpec:
        return cls(tuple(str(c) for c in attrs["components"]), tuple(int(s) for s in attrs["sizes"]),
                   str(attrs["mujoco_version"]))


def _mujoco_parts(env: gym.Env) -> tuple[Any, Any] | None:
    base = env.unwrapped
    model, data = getattr(base, "model", None), getattr(base, "data", None)
    try:
        import mujoco
    except ImportError:
        return None
    if isinstance(model, mujoco.MjModel) and isinstance(data, mujoco.MjData):
        return model, data
    return None


def _mujoco_model_data(env: gym.Env) -> tuple[Any, Any]:
    """``env``'s MuJoCo ``(model, data)``; ValueError if it is not a MuJoCo env."""
    parts = _mujoco_parts(env)
    if parts is None:
        raise ValueError("this env has no MuJoCo simulator state")
    return parts


def sim_state_spec(env: gym.Env) -> SimStateSpec | None:
    """The state layout of ``env``'s MuJoCo model, or ``None`` if it is not a MuJoCo env."""
    parts = _mujoco_parts(env)
    if parts is None:
        return None
    import mujoco

    model, _ = parts
    sizes = tuple(int(mujoco.mj_stateSize(model, int(getattr(mujoco.mjtState, f"mjSTATE_{c}")))) for c in STATE_COMPONENTS)
    return SimStateSpec(STATE_COMPONENTS, sizes, mujoco.__version__)


def capture(env: gym.Env, spec: SimStateSpec, out: np.ndarray) -> None:
    """Write ``env``'s current state into ``out`` (float64, shape ``(spec.size,)``)."""
    import mujoco

    model, data = _mujoco_model_data(env)
    mujoco.mj_getState(model, data, out, spec.bitmask)


def is_metaworld(env: gym.Env) -> bool:
    """Whether ``env`` is a Meta-World task (it keeps a frame stack and a path counter)."""
    return hasattr(env.unwrapped, "curr_path_length") and hasattr(env.unwrapped, "_prev_obs")


def replay_reset(env: gym.Env, seed: int, metaworld: bool | None = None) -> np.ndarray:
    """Reset ``env`` for the episode of reset seed ``seed``; return its first observation.

    The recorder resets every episode with this, so a replay reproduces it. ``metaworld``:
    whether ``env`` is a Meta-World task (``None``: tell from the env, :func:`is_metaworld`).
    """
    if is_metaworld(env) if metaworld is None else metaworld:
        # Meta-World ignores reset(seed=...): its RNG, re-seeded, picks the task and placements.
        cast(Any, env.unwrapped).seed(int(seed))  # Meta-World's seed(): not on gymnasium's Env
        obs, _ = env.reset()
    else:
        obs, _ = env.reset(seed=int(seed))
    return np.asarray(obs)


def _set_time_limit(env: gym.Env, t: int) -> None:
    e: Any = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.wrappers.TimeLimit):
            # gymnasium types _elapsed_steps by its __init__ value (None); it counts the episode's steps
            cast(Any, e)._elapsed_steps = int(t)
        e = e.env


def restore_step(env: gym.Env, spec: SimStateSpec, state: np.ndarray, observation: np.ndarray, timestep: int,
                 reset_seed: int | None = None) -> None:
    """Put ``env`` in the state of a recorded step, so its next ``step(a)`` repeats the recorded one.

    Args:
        env: an env built from the recording's env description (``make_env``).
        spec: the layout of ``state`` (:meth:`SimStateSpec.from_attrs` of ``steps/sim_state``).
        state: ``steps/sim_state[i]`` (S,) float64.
        observation: ``steps/observations[i]`` (obs_dim,): Meta-World's frame stack is rebuilt from it.
        timestep: ``steps/timestep[i]``, the step's index in its episode.
        reset_seed: ``episodes/seed`` of the step's episode; ``None`` = the env is already
            reset for that episode (e.g. restoring several steps of one episode).
    """
    import mujoco

    current = sim_state_spec(env)
    if current is None:
        raise ValueError("this env has no MuJoCo simulator state")
    if current.sizes != spec.sizes:
        raise ValueError(f"the recorded state has component sizes {spec.sizes}, this env's model {current.sizes}")
    if reset_seed is not None:
        replay_reset(env, reset_seed)
    model, data = _mujoco_model_data(env)
    # a writable copy: MuJoCo's binding refuses read-only arrays (Ray hands units read-only views)
    state = np.array(state, dtype=np.float64, copy=True)
    mujoco.mj_setState(model, data, state, spec.bitmask)
    # Positions of bodies and sites (what observations and renders read) follow from qpos;
    # mj_forward computes them but also rewrites the solver's warm start, so set the state again.
    mujoco.mj_forward(model, data)
    mujoco.mj_setState(model, data, state, spec.bitmask)
    base = cast(Any, env.unwrapped)  # Meta-World's _prev_obs and curr_path_length are not on gymnasium's Env
    if is_metaworld(env):
        base._prev_obs = np.asarray(observation[:_METAWORLD_FRAME], dtype=np.float64).copy()
        base.curr_path_length = int(timestep)
    _set_time_limit(env, timestep)
