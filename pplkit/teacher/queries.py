"""Query pairs as arrays, and their layout as in-memory rollouts (what the label stage reads).

A query is M pairs of segments of L steps; axis 1 is the side: 0 = segment a, 1 = segment b.
:meth:`SegmentPairs.as_rollouts` lays the 2M segments out as 2M episodes of L steps, in the
order a_0, b_0, a_1, b_1, … (segment row k = 2i + side), so the label stage's own code
(:func:`pplkit.label.labeller.label_segments`) scores and labels them unchanged: a segment is
a whole episode, its steps rows ``k·L … k·L + L − 1``.

What a segment alone cannot tell, and how it is settled (docs/TEACHER.md): ``policy-regret``
needs the KL of the behaviour policy on the segment's future; the future inside the segment
is summed, and after its last step the truncation tail applies (``bootstrap`` by default),
unless ``terminated`` says the segment ends its episode by a termination (no future).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np

from pplkit.envs import EnvDescription
from pplkit.errors import PplkitError
from pplkit.label.segments import Segments
from pplkit.record.policies import BehaviourPolicy
from pplkit.storage.rollouts import PolicyRecord, Rollouts

ONLINE_ENV = EnvDescription(env_id="<online>", source="gymnasium", entry_point="")


def _side_by_side(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.stack([np.asarray(a), np.asarray(b)], axis=1)


@dataclasses.dataclass(frozen=True)
class SegmentPairs:
    """M pairs of L-step segments; every array has shape (M, 2, L, …), side 0 = a, side 1 = b.

    Attributes:
        observations: (M, 2, L, obs_dim) the states s_t of each step.
        actions: (M, 2, L, act_dim) the actions taken, in the env's units.
        rewards: (M, 2, L) the env rewards (``reward``, ``advantage-td``; zeros if ``None``).
        dist_mean: (M, 2, L, act_dim) the behaviour distribution's parameters as pplkit records
            them (``sac``: pre-tanh mean; ``gaussian-noise``: the centre in [−1, 1] units);
            needed by ``policy-regret`` and policy labels. ``None``: NaN.
        dist_log_std: (M, 2, L, act_dim) log σ of the same (``None``: NaN).
        log_prob: (M, 2, L) log-density of each action under its behaviour policy (nats), for
            ``--policy-labels true|noisy`` (``None``: NaN).
        policy: (M, 2) int row of ``policies`` each segment came from (``None``: row 0).
        policies: the behaviour policy table (:class:`PolicyRecord`); ``None``: one policy
            ``behaviour`` of kind ``sac`` when ``dist_mean`` is given, else ``deterministic``.
        terminated: (M, 2) bool, the segment's last step ended its episode by a termination
            (no KL tail after it); ``None``: no segment did.
        step_keys: (M, 2, L) int ≥ 0, ids keying the seeded Monte-Carlo draws of each step
            (the same id gets the same draws, as a recorded row does offline); ``None``: the
            step's row in :meth:`as_rollouts`.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray | None = None
    dist_mean: np.ndarray | None = None
    dist_log_std: np.ndarray | None = None
    log_prob: np.ndarray | None = None
    policy: np.ndarray | None = None
    policies: tuple[PolicyRecord, ...] | list[PolicyRecord] | None = None
    terminated: np.ndarray | None = None
    step_keys: np.ndarray | None = None

    @classmethod
    def from_sides(cls, a: dict[str, Any], b: dict[str, Any], **shared: Any) -> SegmentPairs:
        """Pairs from the two sides' arrays: ``a``/``b`` map field names to (M, L, …) arrays."""
        if set(a) != set(b):
            raise PplkitError(f"the two sides give different fields: {sorted(set(a) ^ set(b))}", "give each field for a and b")
        # SegmentPairs' own (M, 2, L, ...) array fields, named at run time: their keyword values are Any
        arrays: dict[str, Any] = {k: _side_by_side(a[k], b[k]) for k in a}
        return cls(**arrays, **shared)

    @property
    def n_pairs(self) -> int:
        """M."""
        return int(np.shape(self.observations)[0])

    @property
    def length(self) -> int:
        """L, steps per segment."""
        return int(np.shape(self.observations)[2])

    def take(self, rows: np.ndarray) -> SegmentPairs:
        """The pairs at ``rows`` (e.g. the choice of :mod:`pplkit.teacher.selection`)."""
        rows = np.asarray(rows, dtype=np.int64)
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return SegmentPairs(**{k: (v if v is None or k == "policies" else np.asarray(v)[rows]) for k, v in fields.items()})

    def policy_table(self) -> list[PolicyRecord]:
        """The behaviour policy table (the default one when ``policies`` is ``None``)."""
        if self.policies is not None:
            return list(self.policies)
        return [PolicyRecord(id="behaviour", kind="sac" if self.dist_mean is not None else "deterministic")]

    def check(self) -> None:
        """Raise :class:`PplkitError` unless every array has the shape of the docstring."""
        obs = np.asarray(self.observations)
        if obs.ndim != 4 or obs.shape[1] != 2:
            raise PplkitError(f"observations have shape {obs.shape}, not (M, 2, L, obs_dim)", "stack the pairs as (M, 2, L, obs_dim)")
        M, _, L, _ = obs.shape
        if M < 1 or L < 1:
            raise PplkitError(f"a query of {M} pair(s) of {L} step(s) asks nothing", "pass at least one pair of one step")
        act = np.asarray(self.actions)
        if act.ndim != 4 or act.shape[:3] != (M, 2, L):
            raise PplkitError(f"actions have shape {act.shape}, not ({M}, 2, {L}, act_dim)", "give one action per observation")
        A = act.shape[3]
        shapes = {"rewards": (M, 2, L), "dist_mean": (M, 2, L, A), "dist_log_std": (M, 2, L, A), "log_prob": (M, 2, L),
                  "policy": (M, 2), "terminated": (M, 2), "step_keys": (M, 2, L)}
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value is not None and np.shape(value) != shape:
                raise PplkitError(f"{name} has shape {np.shape(value)}, not {shape}", f"give {name} per pair, side and step")
        table = self.policy_table()
        if self.policy is not None:
            rows = np.asarray(self.policy)
            if rows.size and (rows.min() < 0 or rows.max() >= len(table)):
                raise PplkitError(f"policy rows {rows.min()}…{rows.max()} outside the {len(table)} policies given",
                                  "index the policies table from 0")
        if self.step_keys is not None and np.asarray(self.step_keys).min() < 0:
            raise PplkitError("step_keys must be ≥ 0", "pass ids such as replay-buffer indices")
        for name in ("observations", "actions", "rewards"):
            value = getattr(self, name)
            if value is not None and not np.isfinite(np.asarray(value, dtype=np.float64)).all():
                raise PplkitError(f"{name} contain NaN or infinity", f"pass finite {name}")

    def with_behaviour(self, policy: BehaviourPolicy, policy_id: str = "behaviour") -> SegmentPairs:
        """These pairs with ``dist_mean``, ``dist_log_std`` and ``log_prob`` read from ``policy``.

        ``policy`` is a pplkit behaviour policy (:func:`pplkit.record.policies.make_policy`, e.g.
        ``make_policy("sac", agent)`` for an SB3 SAC being trained): its distribution at every
        observation (one batched forward), and its log-density of the actions taken. Every
        segment is then tagged with that one policy.
        """
        self.check()
        obs = np.asarray(self.observations, dtype=np.float32)
        M, _, L, D = obs.shape
        flat = obs.reshape(M * 2 * L, D)
        out = policy.sample(flat, noise=np.zeros((len(flat), policy.act_dim), np.float32))
        actions = np.asarray(self.actions, dtype=np.float32).reshape(M * 2 * L, -1)
        log_prob = policy.score(actions, out.dist_mean, out.dist_log_std)
        sigma = float(getattr(policy, "sigma", float("nan")))
        record = PolicyRecord(id=policy_id, kind=policy.kind, noise_sigma=sigma)
        A = actions.shape[1]
        return dataclasses.replace(
            self, dist_mean=np.asarray(out.dist_mean, np.float32).reshape(M, 2, L, A),
            dist_log_std=np.asarray(out.dist_log_std, np.float32).reshape(M, 2, L, A),
            log_prob=np.asarray(log_prob, np.float32).reshape(M, 2, L), policy=np.zeros((M, 2), np.int32), policies=(record,),
        )

    def as_rollouts(self, observation_space: gym.Space | None = None, action_space: gym.Space | None = None,
                    env: EnvDescription | None = None) -> QueryLayout:
        """The query as the label stage reads it (:class:`QueryLayout`).

        Each segment is one episode of L steps, truncated after them unless ``terminated``, with
        one window; the segments are laid out in the order of their first step key (pair order,
        a before b, without keys), so a query keyed by recorded rows walks its steps in the
        order, and the batches, of the label stage's pass over those rows. Spaces default to an
        unbounded box of the observations' width and a [−1, 1] box of the actions'.
        """
        self.check()
        M, L = self.n_pairs, self.length
        K, T = 2 * M, 2 * M * L
        keys = None if self.step_keys is None else np.asarray(self.step_keys, dtype=np.int64).reshape(K, L)
        order = np.arange(K) if keys is None else np.argsort(keys[:, 0], kind="stable")  # layout row → query segment
        segment_row = np.empty(K, dtype=np.int64)
        segment_row[order] = np.arange(K)

        def steps(value: Any, tail: tuple[int, ...], fill: float = np.nan) -> np.ndarray:
            if value is None:
                return np.full((T, *tail), fill, dtype=np.float32)
            return np.ascontiguousarray(np.asarray(value, dtype=np.float32).reshape(K, L, *tail)[order].reshape(T, *tail))

        D = int(np.shape(self.observations)[3])
        A = int(np.shape(self.actions)[3])
        obs = steps(self.observations, (D,))
        act = steps(self.actions, (A,))
        rewards = steps(self.rewards, (), 0.0)
        episode_policy = np.zeros(K, np.int32) if self.policy is None else np.asarray(self.policy, np.int32).reshape(K)[order]
        terminated = np.zeros(K, bool) if self.terminated is None else np.asarray(self.terminated, bool).reshape(K)[order]
        offsets = np.arange(K, dtype=np.int64) * L
        ends = offsets + L - 1
        terminations = np.zeros(T, bool)
        truncations = np.zeros(T, bool)
        terminations[ends[terminated]] = True
        truncations[ends[~terminated]] = True
        if observation_space is None:
            observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(D,), dtype=np.float32)
        if action_space is None:
            action_space = gym.spaces.Box(-1.0, 1.0, shape=(A,), dtype=np.float32)
        rollouts = Rollouts(
            observations=obs, actions=act, rewards=rewards, terminations=terminations, truncations=truncations,
            success=np.zeros(T, bool), episode=np.repeat(np.arange(K, dtype=np.int32), L),
            timestep=np.tile(np.arange(L, dtype=np.int32), K), policy=np.repeat(episode_policy, L),
            log_prob=steps(self.log_prob, ()), dist_mean=steps(self.dist_mean, (A,)), dist_log_std=steps(self.dist_log_std, (A,)),
            episode_offset=offsets, episode_length=np.full(K, L, np.int32), episode_policy=episode_policy,
            episode_seed=np.zeros(K, np.int64), episode_return=rewards.astype(np.float64).reshape(K, L).sum(axis=1),
            episode_success=np.zeros(K, bool), episode_terminated=terminated, episode_truncated=~terminated,
            final_observation=np.zeros((K, D), np.float32), goal=None, policies=self.policy_table(),
            env=env or ONLINE_ENV, observation_space=observation_space, action_space=action_space, has_success=False,
        )
        segments = Segments(episode=np.arange(K, dtype=np.int32), start=np.zeros(K, np.int32), step_index=offsets.copy(),
                            policy=episode_policy.copy(), length=L)
        pair_a, pair_b = segment_row[0::2].copy(), segment_row[1::2].copy()
        noise_keys = None if keys is None else np.ascontiguousarray(keys[order].reshape(T))
        return QueryLayout(rollouts, segments, pair_a, pair_b, noise_keys, segment_row)


@dataclasses.dataclass(frozen=True)
class QueryLayout:
    """A query as in-memory rollouts: what :func:`pplkit.label.labeller.label_segments` takes.

    ``rollouts`` 2M episodes of L steps; ``segments`` one whole-episode window each;
    ``pair_a``/``pair_b (M,)`` the segment rows of each pair; ``noise_keys (2ML,)`` the step
    keys per row (``None`` without ``step_keys``); ``segment_row (2M,)`` the segment row of
    query segment 2i + side (so per-segment results ``x`` read as ``x[segment_row].reshape(M, 2)``).
    """

    rollouts: Rollouts
    segments: Segments
    pair_a: np.ndarray
    pair_b: np.ndarray
    noise_keys: np.ndarray | None
    segment_row: np.ndarray

    def per_pair(self, values: np.ndarray) -> np.ndarray:
        """Per-segment ``values (2M, …)`` as (M, 2, …) in query order."""
        v = np.asarray(values)[self.segment_row]
        return v.reshape(len(self.pair_a), 2, *v.shape[1:])
