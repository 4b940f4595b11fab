"""Environment factory: Gymnasium ids and Meta-World v3 tasks, and a description that rebuilds them.

An :class:`EnvDescription` is the serializable recipe of an environment (JSON in every file
pplkit writes). ``make_env(description)`` rebuilds the same environment anywhere pplkit is
installed. Meta-World registers its environments with a lambda entry point, which breaks
``EnvSpec.to_json`` (and Minari's DataCollector); we therefore always store the string entry
point :func:`make_metaworld_env` instead.

Meta-World quirks handled here (measured on metaworld 3.1.1):

* ``reset(seed=...)`` is ignored; the seed goes to the constructor, and each ``reset`` draws
  the next goal of the seeded sequence. :func:`episode_goal` reads the goal after a reset.
* Observations leave their declared Box, so Gymnasium's env checker is never applied.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
from functools import lru_cache
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from pplkit.errors import PplkitError
from pplkit.options import check_options, option

if TYPE_CHECKING:  # gymnasium (0.3 s) is imported where an env is looked up or made, not by `pplkit --help`
    import gymnasium as gym

METAWORLD_ENTRY_POINT = "pplkit.envs:make_metaworld_env"


@dataclasses.dataclass(frozen=True)
class EnvDescription:
    """Everything needed to rebuild an environment.

    Attributes:
        env_id: a Gymnasium id (``Pendulum-v1``) or a Meta-World v3 task (``button-press-v3``).
        source: ``"gymnasium"`` or ``"metaworld"``.
        entry_point: ``"module:function"`` string that builds it (never a lambda).
        kwargs: keyword arguments for the entry point / ``gymnasium.make``.
        seed: seed given at construction (Meta-World) or at the first ``reset`` (Gymnasium).
        max_episode_steps: time limit in steps, ``None`` for the environment's own.
    """

    env_id: str
    source: str
    entry_point: str
    kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    seed: int | None = option(None, seed=True, cli=False, help="Seed of the environment.")
    max_episode_steps: int | None = option(None, positive=True, cli=False, help="Time limit in steps.")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (what the files store)."""
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        """Canonical JSON (sorted keys), stable across runs."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "") -> EnvDescription:
        """Inverse of :meth:`to_dict`; raises :class:`PplkitError` on a malformed description (``where``: its source)."""
        try:
            for key in ("seed", "max_episode_steps"):  # integers, not 2.5, "5" or true
                value = data.get(key)
                if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
                    raise TypeError(f"{key} {value!r} is not an integer")
            desc = cls(
                env_id=str(data["env_id"]),
                source=str(data["source"]),
                entry_point=str(data["entry_point"]),
                kwargs=dict(data.get("kwargs") or {}),
                seed=data.get("seed"),
                max_episode_steps=data.get("max_episode_steps"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise PplkitError(
                f"malformed env description{f' in {where}' if where else ''} {data!r:.300} ({exc})",
                "expected keys env_id, source, entry_point, kwargs, seed, max_episode_steps",
            ) from exc
        check_options(desc, where or "env description", keys=True)  # seed in numpy's range, a positive time limit
        return desc

    @classmethod
    def from_json(cls, text: str) -> EnvDescription:
        """Parse the JSON written by :meth:`to_json`."""
        try:
            data = json.loads(text)
        except (TypeError, ValueError) as exc:
            raise PplkitError(f"env description is not JSON: {text[:80]!r}") from exc
        if not isinstance(data, dict):
            raise PplkitError(f"env description is not a JSON object: {text[:80]!r}")
        return cls.from_dict(data)

    def with_seed(self, seed: int | None) -> EnvDescription:
        """The same environment with another seed."""
        return dataclasses.replace(self, seed=seed)


@lru_cache(maxsize=1)
def metaworld_tasks() -> tuple[str, ...]:
    """Names of the Meta-World v3 tasks (``assembly-v3`` … ``window-open-v3``)."""
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    except ImportError:  # pragma: no cover - metaworld is a hard dependency
        return ()
    return tuple(sorted(ALL_V3_ENVIRONMENTS))


def is_metaworld_task(name: str) -> bool:
    """True for a Meta-World v3 task name such as ``button-press-v3``."""
    return name in metaworld_tasks()


def _gymnasium_ids() -> list[str]:
    import gymnasium as gym

    return sorted(gym.envs.registry.keys())


def describe_env(
    name: str,
    *,
    seed: int | None = None,
    max_episode_steps: int | None = None,
    kwargs: dict[str, Any] | None = None,
) -> EnvDescription:
    """Resolve ``name`` to an :class:`EnvDescription`; unknown names raise with close matches."""
    name = name.strip()
    if name.startswith("Meta-World/") and is_metaworld_task(name.split("/", 1)[1]):
        name = name.split("/", 1)[1]
    if max_episode_steps is not None and max_episode_steps <= 0:
        raise PplkitError(
            f"max_episode_steps must be positive, got {max_episode_steps}", "pass a number ≥ 1"
        )
    if is_metaworld_task(name):
        return EnvDescription(
            env_id=name,
            source="metaworld",
            entry_point=METAWORLD_ENTRY_POINT,
            kwargs=dict(kwargs or {}),
            seed=seed,
            max_episode_steps=max_episode_steps,
        )
    import gymnasium as gym

    if name in gym.envs.registry:
        spec = gym.envs.registry[name]
        if not isinstance(spec.entry_point, str):
            raise PplkitError(
                f"environment {name!r} is registered with a non-string entry point",
                "register it with a 'module:Class' entry point so files can rebuild it",
            )
        return EnvDescription(
            env_id=name,
            source="gymnasium",
            entry_point=spec.entry_point,
            kwargs=dict(kwargs or {}),
            seed=seed,
            max_episode_steps=max_episode_steps,
        )
    candidates = list(metaworld_tasks()) + [
        i for i in _gymnasium_ids() if not i.startswith("Meta-World/")
    ]
    close = difflib.get_close_matches(name, candidates, n=3, cutoff=0.6)
    hint = (
        f"did you mean {', '.join(close)}?"
        if close
        else "use a Gymnasium id such as Pendulum-v1 or a Meta-World v3 task such as button-press-v3"
    )
    raise PplkitError(f"unknown environment or task {name!r}", hint)


def make_metaworld_env(
    task: str, seed: int | None = None, max_episode_steps: int | None = None, **kwargs: Any
) -> gym.Env:
    """Build one Meta-World v3 task (what ``gymnasium.make("Meta-World/MT1", ...)`` builds).

    Calls ``metaworld.make_mt_envs`` directly so the entry point is a string. The seed fixes
    the goal sequence; episodes truncate at 500 steps unless ``max_episode_steps`` says else.
    """
    import metaworld  # heavy import (mujoco): only when a Meta-World env is asked for

    if not is_metaworld_task(task):
        describe_env(task)  # raises with close matches
    try:
        env = metaworld.make_mt_envs(task, seed=seed, max_episode_steps=max_episode_steps, **kwargs)
    except TypeError as exc:
        raise PplkitError(f"bad keyword argument for Meta-World task {task!r}: {exc}") from exc
    # one task name gives one env (a list of names would give a vector env)
    return cast("gym.Env", env)  # a string: gymnasium is imported under TYPE_CHECKING only


def make_env(
    description: EnvDescription | str,
    *,
    seed: int | None = None,
    max_episode_steps: int | None = None,
    **kwargs: Any,
) -> gym.Env:
    """Build an environment from a description or a name (Gymnasium id / Meta-World task).

    For Gymnasium envs the seed is applied by the first ``reset`` (pplkit's recorders pass
    ``seed`` to ``reset`` themselves); the action space is seeded here for both sources.
    """
    if isinstance(description, str):
        description = describe_env(
            description, seed=seed, max_episode_steps=max_episode_steps, kwargs=kwargs
        )
    desc = description
    if desc.source == "metaworld":
        if desc.entry_point != METAWORLD_ENTRY_POINT:
            raise PplkitError(
                f"Meta-World description has entry point {desc.entry_point!r}",
                f"expected {METAWORLD_ENTRY_POINT!r}",
            )
        env = make_metaworld_env(
            desc.env_id, seed=desc.seed, max_episode_steps=desc.max_episode_steps, **desc.kwargs
        )
    elif desc.source == "gymnasium":
        import gymnasium as gym

        # A description usually comes from a file someone else wrote: never import the entry
        # point it names (that would run any code the file asks for). Only environments
        # registered in this Python process are built, and only by their registered entry point.
        if desc.env_id not in gym.envs.registry:
            raise PplkitError(
                f"environment {desc.env_id!r} (entry point {desc.entry_point!r}) is not registered with Gymnasium here",
                "install and import the package that registers it, then retry",
            )
        registered = gym.envs.registry[desc.env_id].entry_point
        if isinstance(registered, str) and registered != desc.entry_point:
            raise PplkitError(
                f"environment {desc.env_id!r} is registered with entry point {registered!r}, the description says {desc.entry_point!r}",
                "rebuild it with the package that made the data, or fix the description",
            )
        try:
            env = gym.make(
                desc.env_id,
                max_episode_steps=desc.max_episode_steps,
                disable_env_checker=True,
                **desc.kwargs,
            )
        except TypeError as exc:
            raise PplkitError(f"bad keyword argument for {desc.env_id!r}: {exc}") from exc
        except gym.error.Error as exc:
            raise PplkitError(f"cannot make {desc.env_id!r}: {exc}") from exc
    else:
        raise PplkitError(
            f"unknown env source {desc.source!r}", "expected 'gymnasium' or 'metaworld'"
        )
    if desc.seed is not None:
        env.action_space.seed(desc.seed)
    check_spaces(env, desc.env_id)
    return env


def action_box(space: gym.Space) -> gym.spaces.Box:
    """``space`` as the flat ``Box`` pplkit's actions live in; refused if it is not one."""
    import gymnasium as gym

    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise PplkitError(f"action space {space} is not a flat Box", "pplkit records continuous Box action spaces")
    return space


def observation_box(space: gym.Space) -> gym.spaces.Box:
    """``space`` as the flat ``Box`` schema v1 stores observations in; refused if it is not one."""
    import gymnasium as gym

    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise PplkitError(f"observation space {space} is not a flat Box",
                          "schema v1 stores flat Box observations; wrap the env with FlattenObservation")
    return space


def check_spaces(env: gym.Env, name: str) -> None:
    """pplkit handles flat ``Box`` observations and ``Box`` actions (schema v1)."""
    import gymnasium as gym

    if not isinstance(env.action_space, gym.spaces.Box):
        raise PplkitError(
            f"{name!r} has action space {env.action_space}", "pplkit needs a continuous Box action space"
        )
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        raise PplkitError(
            f"{name!r} has observation space {env.observation_space}",
            "schema v1 stores flat Box observations; wrap the env with FlattenObservation",
        )


def episode_goal(env: gym.Env) -> np.ndarray | None:
    """The goal of the current episode (Meta-World ``_target_pos``, shape (3,)), else ``None``.

    Call after ``reset``: Meta-World draws a new goal at every reset.
    """
    goal = getattr(env.unwrapped, "_target_pos", None)
    if goal is None:
        return None
    return np.asarray(goal, dtype=np.float64).copy()


def step_success(info: dict[str, Any]) -> bool:
    """Per-step success flag: Meta-World's ``info["success"]``, ``False`` where absent."""
    value = info.get("success", False)
    try:
        return bool(float(value) > 0.0)
    except (TypeError, ValueError):
        return bool(value)


def has_success_signal(description: EnvDescription) -> bool:
    """True where the environment reports ``info["success"]`` (Meta-World)."""
    return description.source == "metaworld"
