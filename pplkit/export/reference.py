"""Reference scores: return and success rate of a random policy and of the oracle.

Consumers normalise a policy's return the way D4RL and Minari users do,
``(R - ref_min_score) / (ref_max_score - ref_min_score)``. One definition, whichever route
computes it:

* ``ref_min_score`` = the mean undiscounted episode return of the uniform random policy;
* ``ref_max_score`` = the mean undiscounted episode return of the oracle's *deterministic*
  action tanh μ*(s) (SB3's ``predict(deterministic=True)``: how offline-learned policies are
  evaluated, so the normalised score compares like with like);
* both over the same number of episodes n (``num_episodes``), the count Minari's
  ``num_episodes_average_score`` means.

Routes. By default a role comes from the rollouts where they hold it — ``random`` from the
episodes of policies of kind ``random``; the oracle from episodes of the policy of kind
``deterministic`` whose checkpoint is the labels' oracle (id ``<oracle id>+det`` and, where
known, the same sha256): the oracle's exact entry *and* kind, so noisy (``+gauss…``) or
stochastic (``sac``) rollouts of the oracle checkpoint are not it. A role the rollouts lack is
recorded in the env. n is the smaller of the roles' episode counts in the rollouts, at most
:data:`DEFAULT_EPISODES` where a role must be recorded (:data:`DEFAULT_EPISODES` where both
must); a role from the rollouts averages its first n episodes (file order). With an explicit
count both roles are recorded afresh with n episodes. Oracle episodes need its checkpoint,
which comes only from the zoo (or zip) the caller passes (``pplkit export … --oracle ZOO``): a
checkpoint path in the labels' provenance or in the policy table is information, never opened.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.envs import EnvDescription, make_env
from pplkit.episodes import run_episodes
from pplkit.errors import PplkitError
from pplkit.sizes import check_memory
from pplkit.storage.rollouts import Rollouts

DEFAULT_EPISODES = 10
# What the oracle reference runs: its deterministic action (the key ``oracle_action`` of the figures).
ORACLE_ACTION = "deterministic tanh mu(s)"
# Guard against envs without a time limit: no reference episode runs longer than this.
MAX_EPISODE_STEPS = 10_000
REFERENCE_BYTES_PER_EPISODE = 17  # float64 return + int64 length + bool success (pplkit.episodes.run_episodes)


def oracle_identity(provenance: dict[str, Any]) -> dict[str, str]:
    """The oracle named by the labels' provenance: ``{"id", "sha256", "path"}`` (``""`` where unknown).

    Accepts ``provenance["oracle"]`` as a dict (keys ``id``, ``sha256`` or
    ``checkpoint_sha256``, ``path`` or ``checkpoint_path``) or as a plain id string.
    """
    entry = provenance.get("oracle")
    if isinstance(entry, str):
        return {"id": entry, "sha256": "", "path": ""}
    if not isinstance(entry, dict):
        return {"id": "", "sha256": "", "path": ""}
    return {
        "id": str(entry.get("id") or ""),
        "sha256": str(entry.get("sha256") or entry.get("checkpoint_sha256") or ""),
        "path": str(entry.get("path") or entry.get("checkpoint_path") or entry.get("checkpoint") or ""),
    }


def _oracle_rows(r: Rollouts, oracle: dict[str, str]) -> list[int]:
    """Policy rows that are the oracle's deterministic action: kind ``deterministic``, id
    ``<oracle id>+det`` and checkpoint sha256 equal to the oracle's (each where known); with no
    identity known, a ``deterministic`` policy whose id names the oracle."""
    from pplkit.record.policies import behaviour_policy_id

    rows = []
    for i, p in enumerate(r.policies):
        if p.kind != "deterministic":
            continue
        if not oracle["id"] and not oracle["sha256"]:
            if "oracle" in p.id:
                rows.append(i)
            continue
        if oracle["id"] and p.id != behaviour_policy_id(oracle["id"], "deterministic"):
            continue
        if oracle["sha256"] and p.checkpoint_sha256 != oracle["sha256"]:
            continue
        rows.append(i)
    return rows


def _summary(returns: np.ndarray, success: np.ndarray | None, **extra: Any) -> dict[str, Any]:
    returns = np.asarray(returns, dtype=np.float64)
    return {
        "episodes": int(returns.size),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "success_rate": None if success is None else float(np.mean(success)),
        **extra,
    }


def _episodes_of(r: Rollouts, policy_rows: list[int]) -> np.ndarray:
    """Episode indices (file order) of the policies ``policy_rows``."""
    return np.flatnonzero(np.isin(np.asarray(r.episode_policy), policy_rows))


def from_rollouts(r: Rollouts, policy_rows: list[int], label: str, n: int | None = None) -> dict[str, Any] | None:
    """Figures of the first ``n`` (all if ``None``) recorded episodes of ``policy_rows``; ``None`` if none."""
    episodes = _episodes_of(r, policy_rows)
    if episodes.size == 0:
        return None
    episodes = episodes[:n]
    success = np.asarray(r.episode_success)[episodes] if r.has_success else None
    ids = [r.policies[i].id for i in policy_rows]
    return _summary(np.asarray(r.episode_return)[episodes], success, policy=label if len(ids) != 1 else ids[0], source="rollouts",
                    episode_ids=[int(e) for e in episodes])


def reference_episodes(desc: EnvDescription, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int,
                       has_success: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Returns ``(E,)`` and successes ``(E,)`` of ``episodes`` episodes of ``act`` in one fresh env."""
    env = make_env(desc.with_seed(seed))
    # Gymnasium envs are seeded per reset; Meta-World by construction (reset ignores it).
    seeded = desc.source == "gymnasium"
    try:
        stats = run_episodes([env], episodes, lambda obs, _: np.stack([act(o) for o in obs]),
                             lambda _, k: env.reset(seed=seed + k if seeded else None)[0], max_steps=MAX_EPISODE_STEPS)
    finally:
        env.close()
    return stats.returns, (stats.successes if has_success else None)


def _random_actor(action_space: Any, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """Uniform actions in the Box, from a generator of its own (reproducible, no global RNG)."""
    low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(low, high).astype(action_space.dtype)


def _oracle_actor(model: Any) -> Callable[[np.ndarray], np.ndarray]:
    return lambda obs: model.predict(obs, deterministic=True)[0]


def _load_oracle(r: Rollouts, source: Any, key: str) -> Any:
    """The oracle the caller passed: a zoo folder / zoo.json / zip (loaded here) or a loaded oracle."""
    if not isinstance(source, (str, Path)):
        return source
    from pplkit.label.scores import check_oracle_spaces
    from pplkit.oracle.zoo_models import load_oracle  # heavy import (SB3): only when the oracle must be run

    oracle = load_oracle(source, key=key, env=r.env)  # never unpickles; a bare zip gets the rollouts' spaces
    check_oracle_spaces(oracle.model, r)
    return oracle


def reference_scores(r: Rollouts, provenance: dict[str, Any], *, episodes: int | None = None, seed: int = 0,
                     oracle: Any = None, oracle_policy: str = "oracle",
                     notify: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The ``reference_scores`` attribute: random and oracle figures, and ``ref_min/max_score``.

    ``episodes=None`` takes each role from the rollouts where present, else records
    :data:`DEFAULT_EPISODES` episodes; ``episodes=N`` records N episodes of both roles.
    Oracle episodes need ``oracle``: a zoo folder, its zoo.json or a checkpoint zip (entry
    ``oracle_policy``), or an already loaded :class:`pplkit.oracle.zoo_models.Oracle`; it is only
    loaded if they are recorded. A role that cannot be had by default (no ``oracle``) is
    ``None`` with a note; asked for explicitly, it raises :class:`PplkitError` (before any episode
    is recorded). ``notify`` is told, in a line, before each set of episodes is recorded (the
    export's longest part).
    """
    if episodes is not None and episodes < 1:
        raise PplkitError(f"--reference-episodes must be at least 1, got {episodes}", "pass a positive count, or leave it out")
    if episodes is not None:  # returns, lengths (8 bytes each) and successes (1) per episode, before allocating them
        check_memory(f"--reference-episodes {episodes}", episodes * REFERENCE_BYTES_PER_EPISODE,
                     "pass a smaller --reference-episodes, e.g. 10")
    identity = oracle_identity(provenance)
    notes: list[str] = []
    random_ref = oracle_ref = None
    if episodes is None:
        random_rows = [i for i, p in enumerate(r.policies) if p.kind == "random"]
        oracle_rows = _oracle_rows(r, identity)
        counts = {role: len(_episodes_of(r, rows)) for role, rows in (("random", random_rows), ("oracle", oracle_rows)) if rows}
        counts = {role: c for role, c in counts.items() if c}
        # Roles still to record: random always can be; the oracle only with a checkpoint given.
        to_record = [role for role in ("random", "oracle") if role not in counts and (role == "random" or oracle is not None)]
        n = min(list(counts.values()) + ([DEFAULT_EPISODES] if to_record or not counts else []))
        random_ref = from_rollouts(r, random_rows, "random", n) if "random" in counts else None
        oracle_ref = from_rollouts(r, oracle_rows, "oracle", n) if "oracle" in counts else None
        if oracle_ref is not None:
            oracle_ref["oracle_action"] = ORACLE_ACTION
    else:
        n = episodes
    why = "the rollouts have none" if episodes is None else "--reference-episodes"
    no_oracle = "no oracle was given (pplkit opens only the --oracle ZOO you pass, never a path named in a file)"
    if oracle_ref is None and oracle is None and episodes is not None:
        raise PplkitError(f"cannot record oracle reference episodes: {no_oracle}",
                          "pass --oracle ZOO_DIR_OR_ZIP (the labels' oracle), or leave out --reference-episodes")
    # opened before any episode is recorded, so that a bad --oracle fails at once (the random actor has a
    # generator of its own and the oracle's action is deterministic: the order changes no number)
    loaded = _load_oracle(r, oracle, oracle_policy) if oracle_ref is None and oracle is not None else None
    if random_ref is None:
        if notify is not None:
            notify(f"recording {n} reference episodes of uniform random actions ({why})")
        returns, success = reference_episodes(r.env, _random_actor(r.action_space, seed), n, seed, r.has_success)
        random_ref = _summary(returns, success, policy="uniform-random", source="env", seed=seed)
    if oracle_ref is None:
        if loaded is None:
            notes.append(f"oracle reference not recorded: {no_oracle}")
        else:
            if identity["sha256"] and loaded.sha256 and loaded.sha256 != identity["sha256"]:
                notes.append(f"the oracle given ({loaded.id}, sha256 {loaded.sha256[:16]}…) is not the labels' oracle "
                             f"({identity['id'] or '?'}, sha256 {identity['sha256'][:16]}…)")
            if notify is not None:
                notify(f"recording {n} reference episodes of the oracle {loaded.id} (its deterministic action; {why})")
            returns, success = reference_episodes(r.env, _oracle_actor(loaded.model), n, seed, r.has_success)
            oracle_ref = _summary(returns, success, policy=loaded.id, source="env", seed=seed, deterministic=True,
                                  checkpoint_sha256=loaded.sha256, oracle_action=ORACLE_ACTION)
    return {
        "ref_min_score": random_ref["return_mean"],
        "ref_max_score": None if oracle_ref is None else oracle_ref["return_mean"],
        "score": "mean undiscounted episode return",
        "num_episodes": int(n),
        "definition": ("ref_min_score: uniform random actions; ref_max_score: the oracle's deterministic action "
                       "tanh mu(s); each the mean undiscounted return of num_episodes episodes"),
        "random": random_ref,
        "oracle": oracle_ref,
        "notes": notes,
    }


def is_current(ref: dict[str, Any] | None) -> bool:
    """Whether stored reference scores follow this module's definition (older exports lack ``num_episodes``
    and may have taken the oracle from stochastic or noisy rollouts)."""
    if not isinstance(ref, dict) or not isinstance(ref.get("num_episodes"), int):
        return False
    oracle = ref.get("oracle")
    return oracle is None or (isinstance(oracle, dict) and oracle.get("oracle_action") == ORACLE_ACTION)


def source_reference_scores(src: Any, *, episodes: int | None = None, seed: int = 0, oracle: Any = None,
                            oracle_policy: str = "oracle", notify: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Reference scores of an export source: the ones it already carries (an exported dataset) if they
    follow the current definition (:func:`is_current`), unless ``episodes`` asks for a new measurement;
    else :func:`reference_scores` of its rollouts."""
    if episodes is None and src.reference_scores is not None and is_current(src.reference_scores):
        return src.reference_scores
    return reference_scores(src.rollouts, src.labels.provenance, episodes=episodes, seed=seed, oracle=oracle, notify=notify,
                            oracle_policy=oracle_policy)
