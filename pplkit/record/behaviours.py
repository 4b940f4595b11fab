"""The behaviours a recording can record: a policy-table row beside the sampler that acts.

A :class:`Behaviour` pairs the :class:`~pplkit.storage.rollouts.PolicyRecord` written to the
file's policy table with the :class:`~pplkit.record.policies.BehaviourPolicy` that draws its
actions. The factories build one from a zoo's checkpoints (:func:`zoo_behaviours`), any SB3 SAC
model (:func:`behaviour_from_model`), uniform noise (:func:`random_behaviour`), Meta-World's
scripted expert (:func:`scripted_behaviour`) or a function of a batch of observations
(:func:`callable_behaviour`). What a recording's policy keys name is decided by
:func:`pplkit.record.config.resolve_behaviours`, which calls these.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from pplkit.data import portable_path
from pplkit.envs import EnvDescription, make_env
from pplkit.errors import PplkitError
from pplkit.oracle.zoo import Zoo
from pplkit.record.policies import (
    BehaviourPolicy,
    CallablePolicy,
    RandomPolicy,
    ScriptedPolicy,
    behaviour_policy_id,
    make_policy,
)
from pplkit.storage.rollouts import POLICY_KINDS, PolicyRecord

# The policy keys that name a behaviour without a zoo checkpoint: uniform noise, Meta-World's scripted expert.
ZOOLESS_KEYS = ("random", "scripted")


@dataclasses.dataclass(frozen=True)
class Behaviour:
    """A behaviour policy to record: its policy-table row and the sampler."""

    record: PolicyRecord
    policy: BehaviourPolicy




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
        if key in ZOOLESS_KEYS:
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


__all__ = ["ZOOLESS_KEYS", "Behaviour", "behaviour_from_model", "callable_behaviour", "random_behaviour", "scripted_behaviour",
           "zoo_behaviours"]
