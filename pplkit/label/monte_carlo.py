"""Monte-Carlo values of the oracle policy at recorded simulator states: ``mc-advantage`` and ``pplkit audit``.

For a state s stored in ``steps/sim_state``, the env is put back in s
(:func:`pplkit.record.sim_state.restore_step`) and the oracle's own policy π* (its stochastic
SAC actor, a = tanh(μ*(s) + σ*(s) ε)) is followed K times for H steps. Each rollout k gives

    G_k      = Σ_{t<H} γ^t r_t                                  (the task's reward)
    G_soft,k = Σ_{t<H} γ^t (r_t − α log π*(a_t|s_t))             (SAC's entropy-regularised return)

and the values are their means plus the critic's value at the last state, discounted:

    V̂(s) = (1/K) Σ_k [G_k + γ^H V_critic(s_H,k)],   likewise V̂_soft with V_soft,critic,

with Var V̂ = s²/K (s² the sample variance, ddof 1, of the K bootstrapped returns).
The critic enters only through γ^H (0.018 at γ = 0.99, H = 400), so its error in V̂ is
at most γ^H times its error at s_H. The episode's time limit is ignored: the rollouts run H
steps whatever the recorded step's timestep, as SB3 trains the critic (a time-limit
truncation is bootstrapped, never treated as the end of the MDP). A termination inside a
rollout ends it with no bootstrap (the MDP has no future).

A segment σ = (s_0 … s_{L−1}) reads two states (:func:`segment_states`): s_0 (its first
step's row) and s_L (the row after its last step, or, for a segment ending at its episode's
end, the state after the episode's last step, keyed ``n_steps + episode``: restored from the
last step and stepped with its recorded action; zero after a termination). The dynamics are
deterministic given the state, so its true discounted advantage sum telescopes to
G(σ) = Σ_{k<L} γ^k r_k + γ^L V(s_L) − V(s_0): the ``mc-advantage`` score of
:mod:`pplkit.label.scores` and the ground truth of :mod:`pplkit.audit`. Each distinct state is
rolled out once however many segments read it (:func:`state_values`).

Everything but the critic's bootstrap runs without torch: the actor is evaluated in numpy
(:class:`ActorWeights`, the weights of :class:`pplkit.record.numpy_actor.NumpyActor`), and the
critic's values at the last states are computed by the driver in one batched pass per unit
(:func:`critic_bootstrap`). A unit of work (:class:`ValueJob`, :func:`value_jobs`) is the
states of one episode: each env of the unit is reset for that episode once (Meta-World keeps
the task's placements outside the physics state), then every rollout restores its state and
steps. The rollouts' noise is drawn per (state key, rollout) from
``SeedSequence([seed, STREAM_ROLLOUTS, key, k])``, so results do not depend on how states
are cut into units, on the number of envs, or on the executor; the same seed, K, H and
bootstrap N give ``pplkit label --score mc-advantage`` and ``pplkit audit`` the same values.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from pplkit.errors import PplkitError
from pplkit.executor import Executor, Unit
from pplkit.storage.views import gather

if TYPE_CHECKING:  # annotations; _unlimited imports it to run: LabelConfig needs this module's settings without gymnasium
    import gymnasium as gym

STREAM_ROLLOUTS = 7  # the rollouts' action noise, SeedSequence([seed, 7, state key, rollout])
STREAM_PAIRS = 8  # pplkit audit's pair sample
# What one labelling may ask of the Monte-Carlo values: 10^9 env steps are days on a
# workstation (about 2,000 Meta-World steps a second on one core), a typo more often than a plan.
MAX_ENV_STEPS = 10**9
MAX_ROLLOUTS = 10_000
MAX_HORIZON = 100_000
DEFAULT_ENVS = 8  # envs stepped in lockstep per unit (the numbers do not depend on it)
ProgressFn = Callable[[int, int], None]
_LOG_2PI = math.log(2.0 * math.pi)
_UNLIMITED = 2**62


@dataclasses.dataclass(frozen=True)
class ActorWeights:
    """An SB3 SAC actor as plain float32 arrays (picklable; no torch needed to run it).

    ``hidden``: per layer of ``latent_pi`` (weight (in, out), bias (out,), activation name
    ``"relu"``, ``"tanh"`` or ``""``); ``mean`` and ``log_std``: the two heads' (weight, bias);
    ``log_std_bounds``: SB3's clamp of the log-std head.
    """

    hidden: tuple[tuple[np.ndarray, np.ndarray, str], ...]
    mean: tuple[np.ndarray, np.ndarray]
    log_std: tuple[np.ndarray, np.ndarray]
    log_std_bounds: tuple[float, float]

    @classmethod
    def from_model(cls, model: Any) -> ActorWeights | None:
        """The actor of an SB3 SAC ``model`` (``None`` where its structure is not a plain MLP)."""
        from pplkit.record.numpy_actor import NumpyActor, _relu, _tanh

        actor = NumpyActor.from_sb3(model.actor)
        if actor is None:
            return None
        names: dict[Callable[[np.ndarray], np.ndarray] | None, str] = {_relu: "relu", _tanh: "tanh", None: ""}
        hidden = tuple((w, b, names[a]) for w, b, a in actor.hidden)
        return cls(hidden, actor.heads[0], actor.heads[1], actor.log_std_bounds)

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pre-tanh mean, log-std), each (B, act_dim) float32, of float32 ``obs (B, obs_dim)``.

        Row by row (vector × matrix): BLAS rounds a row of a matrix product differently with
        the batch around it (measured: 1e-4 differences after two 256-wide layers between
        batches of 3 and 8), and a rollout's action must not depend on which other rollouts
        share its batch, or the chaotic dynamics turn the last bit into a different return.
        """
        out_mean, out_log_std = [], []
        for row in np.asarray(obs, dtype=np.float32):
            x = row
            for w, b, act in self.hidden:
                x = x @ w + b
                if act == "relu":
                    np.maximum(x, np.float32(0.0), out=x)
                elif act == "tanh":
                    np.tanh(x, out=x)
            out_mean.append(x @ self.mean[0] + self.mean[1])
            out_log_std.append(np.clip(x @ self.log_std[0] + self.log_std[1], *self.log_std_bounds))
        return np.stack(out_mean), np.stack(out_log_std)

    def sha256(self) -> str:
        """A checksum of the weights: two audits share ground truth only for the same actor."""
        h = hashlib.sha256()
        for w, b, act in self.hidden:
            h.update(np.ascontiguousarray(w).tobytes() + np.ascontiguousarray(b).tobytes() + act.encode())
        for w, b in (self.mean, self.log_std):
            h.update(np.ascontiguousarray(w).tobytes() + np.ascontiguousarray(b).tobytes())
        h.update(repr(self.log_std_bounds).encode())
        return h.hexdigest()


@dataclasses.dataclass(frozen=True)
class ValueJob:
    """The states of one episode to estimate values at (``R`` states), and how.

    Attributes:
        unit: index of the unit (journal key).
        env_json: the rollouts' env description (``EnvDescription.to_json``).
        sim_state: the rollouts' ``sim_state`` attribute (layout of a state row).
        episode_seed: ``episodes/seed`` of the episode (its reset is replayed once per env).
        keys (R,) int64: the states' noise keys (a step row, or ``n_steps + episode`` for the
            state after an episode's last step).
        states (R, S) float64, observations (R, obs_dim) float32, timesteps (R,) int64: what
            :func:`~pplkit.record.sim_state.restore_step` needs.
        advance (R,) bool: after restoring, step ``actions[i]`` first (the state after the
            episode's last step, which the flat arrays do not store); ``expected (R, obs_dim)``
            is the recorded observation it must reach (``episodes/final_observation``).
        actions (R, act_dim) float32: env-unit actions of the advanced rows.
        rollouts, horizon, gamma, alpha, seed, envs: K, H, γ, α, the noise seed, envs in lockstep.
        actor: π*.
        action_low, action_high (act_dim,): the env's action Box (unit actions are mapped to it).
    """

    unit: int
    env_json: str
    sim_state: dict[str, Any]
    episode_seed: int
    keys: np.ndarray
    states: np.ndarray
    observations: np.ndarray
    timesteps: np.ndarray
    advance: np.ndarray
    actions: np.ndarray
    expected: np.ndarray
    rollouts: int
    horizon: int
    gamma: float
    alpha: float
    seed: int
    envs: int
    actor: ActorWeights
    action_low: np.ndarray
    action_high: np.ndarray

    @property
    def env_steps(self) -> int:
        """Env steps the job takes (at most; terminations end rollouts early)."""
        return int(len(self.keys) * self.rollouts * self.horizon + int(np.sum(self.advance)) * self.rollouts)


# Envs built in this process, by description: a worker reuses them from unit to unit.
_ENV_CACHE: dict[str, list[gym.Env]] = {}


def _unlimited(env: gym.Env) -> gym.Env:
    """``env`` with its time limits lifted (TimeLimit and Meta-World's path length)."""
    import gymnasium as gym

    e: Any = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.wrappers.TimeLimit):
            e._max_episode_steps = _UNLIMITED
        e = e.env
    if hasattr(e, "max_path_length") and hasattr(e, "curr_path_length"):
        e.max_path_length = _UNLIMITED
    return env


def _envs(env_json: str, n: int) -> list[gym.Env]:
    from pplkit.envs import EnvDescription, make_env

    have = _ENV_CACHE.setdefault(env_json, [])
    while len(have) < n:
        have.append(_unlimited(make_env(EnvDescription.from_json(env_json))))
    return have[:n]


def rollout_noise(seed: int, key: int, k: int, horizon: int, act_dim: int) -> np.ndarray:
    """Standard normal draws (H, act_dim) float32 of rollout ``k`` from the state keyed ``key``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), STREAM_ROLLOUTS, int(key), int(k)]))
    return rng.standard_normal((horizon, act_dim), dtype=np.float32)


def run_value_job(job: ValueJob) -> dict[str, np.ndarray]:
    """Follow π* K times for H steps from each state of ``job``.

    Returns ``keys (R,)``; ``hard``, ``soft`` (R, K) float64: the H-step discounted sums G and
    G_soft; ``discount`` (R, K) float64: γ^H, or 0 where the rollout terminated;
    ``final_obs`` (R, K, obs_dim) float32: the observation after the last step (what the
    critic bootstraps from); ``restore_error`` (R,) float64: for advanced rows the largest
    |difference| between the observation reached and the recorded one (0 = bit-exact), NaN
    elsewhere; ``env_steps`` () int64.
    """
    from pplkit.record.sim_state import SimStateSpec, replay_reset, restore_step

    spec = SimStateSpec.from_attrs(job.sim_state)
    R, K, H = len(job.keys), int(job.rollouts), int(job.horizon)
    act_dim = int(job.actions.shape[1])
    obs_dim = int(job.observations.shape[1])
    tasks = [(r, k) for r in range(R) for k in range(K)]
    n_envs = max(1, min(int(job.envs), len(tasks)))
    envs = _envs(job.env_json, n_envs)
    for env in envs:
        replay_reset(env, job.episode_seed)
    low = np.asarray(job.action_low, np.float32)
    high = np.asarray(job.action_high, np.float32)
    unit_box = bool(np.all(low == -1.0) and np.all(high == 1.0))
    gamma, alpha = float(job.gamma), float(job.alpha)
    hard = np.zeros((R, K))
    soft = np.zeros((R, K))
    discount = np.zeros((R, K))
    final_obs = np.zeros((R, K, obs_dim), np.float32)
    restore_error = np.full(R, np.nan)
    env_steps = 0
    for lo in range(0, len(tasks), n_envs):
        wave = tasks[lo:lo + n_envs]
        B = len(wave)
        obs = np.zeros((B, obs_dim), np.float32)
        for i, (r, _k) in enumerate(wave):
            env = envs[i]
            restore_step(env, spec, job.states[r], job.observations[r], int(job.timesteps[r]))
            if job.advance[r]:
                nxt, *_ = env.step(job.actions[r])
                env_steps += 1
                err = float(np.max(np.abs(np.asarray(nxt, np.float32) - job.expected[r]))) if obs_dim else 0.0
                restore_error[r] = err if np.isnan(restore_error[r]) else max(err, restore_error[r])
                obs[i] = nxt
            else:
                obs[i] = job.observations[r]
        noise = np.stack([rollout_noise(job.seed, int(job.keys[r]), k, H, act_dim) for r, k in wave])  # (B, H, A)
        alive = np.ones(B, bool)
        g = np.zeros(B)
        g_soft = np.zeros(B)
        weight = 1.0
        for t in range(H):
            mean, log_std = job.actor(obs)
            eps = noise[:, t, :]
            u = mean + np.exp(log_std) * eps
            a = np.tanh(u)
            log_pi = (np.sum(-0.5 * eps.astype(np.float64) ** 2 - log_std - 0.5 * _LOG_2PI, axis=1)
                      - np.sum(np.log(1.0 - a.astype(np.float64) ** 2 + 1e-6), axis=1))
            env_a = a if unit_box else low + 0.5 * (a + 1.0) * (high - low)
            for i in np.flatnonzero(alive).tolist():
                nxt, reward, terminated, _truncated, _info = envs[i].step(env_a[i])
                env_steps += 1
                g[i] += weight * float(reward)
                g_soft[i] += weight * (float(reward) - alpha * float(log_pi[i]))
                obs[i] = nxt
                if terminated:
                    alive[i] = False
            weight *= gamma
            if not alive.any():
                break
        for i, (r, k) in enumerate(wave):
            hard[r, k], soft[r, k] = g[i], g_soft[i]
            discount[r, k] = gamma ** H if alive[i] else 0.0
            final_obs[r, k] = obs[i]
    return {"keys": np.asarray(job.keys, np.int64), "hard": hard, "soft": soft, "discount": discount,
            "final_obs": final_obs, "restore_error": restore_error, "env_steps": np.asarray(env_steps, dtype=np.int64)}


UNIT_EXPECTED: dict[str, tuple[tuple[int, ...] | None, str]] = {
    "keys": ((-1,), "int64"), "hard": (None, "float64"), "soft": (None, "float64"), "discount": (None, "float64"),
    "final_obs": (None, "float32"), "restore_error": ((-1,), "float64"), "env_steps": ((), "int64"),
}




class ValueSettings(Protocol):
    """How the values are estimated (:class:`MonteCarloConfig`; :class:`pplkit.audit.config.AuditConfig` has them too)."""

    @property
    def rollouts(self) -> int: ...  # K rollouts per state (≥ 2)

    @property
    def horizon(self) -> int: ...  # H steps per rollout

    @property
    def seed(self) -> int: ...  # the rollouts' noise seed (and the bootstrap's action draws)

    @property
    def envs(self) -> int: ...  # envs in lockstep per unit

    @property
    def bootstrap_samples(self) -> int: ...  # N actions for the critic's V at the horizon


@dataclasses.dataclass(frozen=True)
class MonteCarloConfig:
    """The label stage's :class:`ValueSettings` (``--mc-rollouts``, ``--mc-horizon``, the label seed, ``--value-samples``)."""

    rollouts: int = 8
    horizon: int = 400
    seed: int = 0
    envs: int = DEFAULT_ENVS
    bootstrap_samples: int = 64


class CriticHolder(Protocol):
    """What the bootstrap reads of an oracle: its SB3 SAC ``model`` and entropy coefficient ``alpha``."""

    @property
    def model(self) -> Any: ...

    @property
    def alpha(self) -> float: ...


@dataclasses.dataclass(frozen=True)
class Critic:
    """A :class:`CriticHolder` from a bare model and α (the score pass has no oracle object)."""

    model: Any
    alpha: float


@dataclasses.dataclass(frozen=True)
class States:
    """The distinct states a set of segments reads, and which two each segment reads.

    ``keys (n,)`` int64, sorted: each state's noise key, a step row, or ``n_steps + episode``
    for the state after an episode's last step; ``episode (n,)``; ``zero (n,)`` bool: the state
    after a termination (value exactly 0, no rollouts); ``first``/``last (K,)``: index into
    ``keys`` of each segment's s_0 and s_L.
    """

    keys: np.ndarray
    episode: np.ndarray
    zero: np.ndarray
    first: np.ndarray
    last: np.ndarray


def segment_states(r: Any, starts: np.ndarray, L: int) -> States:
    """s_0 and s_L of segments of ``L`` steps starting at step rows ``starts (K,)`` of rollouts ``r``.

    s_L after an episode's last step is keyed apart (``n_steps + episode``): it has no row.
    """
    T = r.n_steps
    starts = np.asarray(starts, np.int64)
    episode = np.asarray(gather(r.episode, starts), np.int64)
    timestep = np.asarray(gather(r.timestep, starts), np.int64)
    length = np.asarray(r.episode_length, np.int64)[episode]
    inside = timestep + L < length
    end_key = np.where(inside, starts + L, T + episode)
    keys, inverse = np.unique(np.concatenate([starts, end_key]), return_inverse=True)
    ep_of_key = np.where(keys < T, np.asarray(gather(r.episode, np.minimum(keys, T - 1)), np.int64), keys - T)
    terminated = np.asarray(r.episode_terminated, bool)
    zero = (keys >= T) & terminated[np.clip(ep_of_key, 0, r.n_episodes - 1)]
    return States(keys=keys, episode=ep_of_key, zero=zero, first=inverse[:len(starts)], last=inverse[len(starts):])


def value_jobs(r: Any, states: States, oracle_actor: ActorWeights, alpha: float, gamma: float,
               settings: ValueSettings, skip: set[int] | None = None) -> list[ValueJob]:
    """One :class:`ValueJob` per episode holding states to roll out from (keys in ``skip`` are known already)."""
    T = r.n_steps
    space = r.action_space
    low = np.broadcast_to(np.asarray(space.low, np.float32), space.shape).copy()
    high = np.broadcast_to(np.asarray(space.high, np.float32), space.shape).copy()
    offset = np.asarray(r.episode_offset, np.int64)
    length = np.asarray(r.episode_length, np.int64)
    jobs = []
    todo = np.flatnonzero(~states.zero & ~np.isin(states.keys, np.array(sorted(skip or ()), np.int64)))
    for unit, e in enumerate(np.unique(states.episode[todo])):
        idx = todo[states.episode[todo] == e]
        keys = states.keys[idx]
        advance = keys >= T
        rows = np.where(advance, offset[e] + length[e] - 1, keys)  # after the end: restore the last step, then step it
        expected = np.zeros((len(rows), r.observations.shape[1]), np.float32)
        if advance.any():
            expected[advance] = np.asarray(r.final_observation)[e]
        jobs.append(ValueJob(
            unit=unit, env_json=r.env.to_json(), sim_state=dict(r.sim_state_spec), episode_seed=int(r.episode_seed[e]),
            keys=keys, states=np.asarray(gather(r.sim_state, rows), np.float64),
            observations=np.asarray(gather(r.observations, rows), np.float32),
            timesteps=np.asarray(gather(r.timestep, rows), np.int64), advance=advance,
            actions=np.asarray(gather(r.actions, rows), np.float32), expected=expected, rollouts=settings.rollouts,
            horizon=settings.horizon, gamma=gamma, alpha=alpha, seed=settings.seed, envs=settings.envs,
            actor=oracle_actor, action_low=low, action_high=high))
    return jobs


def critic_bootstrap(oracle: CriticHolder, final_obs: np.ndarray, discount: np.ndarray, gamma: float,
                     settings: ValueSettings) -> tuple[np.ndarray, np.ndarray]:
    """The critic's V and V_soft at the rollouts' last states ``final_obs (R, K, obs_dim)``: two (R, K) arrays.

    0 where a rollout terminated (``discount`` 0). N = ``settings.bootstrap_samples`` actions,
    the mean of the twin critics, the value-action stream of ``settings.seed`` keyed by the
    position in the unit (R·K rows).
    """
    from pplkit.label.critic import CriticConfig, evaluate_values

    R, K, D = final_obs.shape
    flat = final_obs.reshape(R * K, D)
    need = np.flatnonzero(discount.reshape(-1) > 0)
    v = np.zeros(R * K)
    v_soft = np.zeros(R * K)
    if need.size:
        act_dim = int(oracle.model.action_space.shape[0])
        cfg = CriticConfig(gamma=gamma, value_samples=settings.bootstrap_samples, seed=settings.seed)
        _q, vv, _vv, vs, _vs = evaluate_values(oracle.model, oracle.alpha, flat, np.zeros((len(flat), act_dim), np.float32),
                                               need, cfg, noise_keys=np.arange(len(flat), dtype=np.int64))
        v[need], v_soft[need] = vv, vs
    return v.reshape(R, K), v_soft.reshape(R, K)


@dataclasses.dataclass(frozen=True)
class StateValues:
    """V̂, Var V̂, V̂_soft, Var V̂_soft per state (n,) float64, and the restore check over the advanced rows.

    ``restore_error``: the largest |observation reached − recorded final observation| over
    the states after an episode's end (``None`` if there were none); ``restore_checked``: how many.
    """

    v_hard: np.ndarray
    var_hard: np.ndarray
    v_soft: np.ndarray
    var_soft: np.ndarray
    restore_error: float | None
    restore_checked: int


def state_values(oracle: CriticHolder, states: States, jobs: list[ValueJob], results: dict[int, dict[str, np.ndarray]],
                 known: dict[int, tuple[float, float, float, float]], gamma: float, settings: ValueSettings) -> StateValues:
    """Each state's Monte-Carlo values: rollouts' sums plus γ^H × the critic at their last states.

    ``results``: :func:`run_value_job`'s arrays by unit; ``known``: state key → (V, Var V̂,
    V_soft, Var V̂_soft) taken from elsewhere (an earlier audit); zero states stay 0.
    """
    K = settings.rollouts
    n = len(states.keys)
    v_hard, var_hard, v_soft, var_soft = (np.zeros(n) for _ in range(4))
    for i, key in enumerate(states.keys):
        if int(key) in known:
            v_hard[i], var_hard[i], v_soft[i], var_soft[i] = known[int(key)]
    errors = []
    for job in jobs:
        res = results[job.unit]
        boot_hard, boot_soft = critic_bootstrap(oracle, res["final_obs"], res["discount"], gamma, settings)
        hard = res["hard"] + res["discount"] * boot_hard  # (R, K)
        soft = res["soft"] + res["discount"] * boot_soft
        where = np.searchsorted(states.keys, job.keys)
        v_hard[where], var_hard[where] = hard.mean(axis=1), hard.var(axis=1, ddof=1) / K
        v_soft[where], var_soft[where] = soft.mean(axis=1), soft.var(axis=1, ddof=1) / K
        errors.append(res["restore_error"][np.isfinite(res["restore_error"])])
    err = np.concatenate(errors) if errors else np.zeros(0)
    return StateValues(v_hard, var_hard, v_soft, var_soft, float(err.max()) if err.size else None, int(err.size))


# --- the label stage: values at the states segments read, in this process or on an executor -----------------------

NO_SIM_STATE_HINT = ("record them again with pplkit record (it stores steps/sim_state by default; --no-sim-state drops "
                     "them); only MuJoCo envs (Meta-World included) have them")


def check_restorable(r: Any, what: str = "mc-advantage") -> None:
    """Refuse rollouts ``r`` without simulator states (``steps/sim_state``): no step of them can be restored."""
    if getattr(r, "sim_state", None) is None or not getattr(r, "sim_state_spec", None):
        raise PplkitError(f"{what} restores each segment's simulator states, but the rollouts store none "
                          "(no steps/sim_state)", NO_SIM_STATE_HINT)


def check_env_steps(steps: int, what: str, hint: str) -> None:
    """Refuse ``steps`` env steps above :data:`MAX_ENV_STEPS`, saying how many ``what`` asks for."""
    if steps > MAX_ENV_STEPS:
        raise PplkitError(f"{what} asks for up to {steps:,} env steps (at most {MAX_ENV_STEPS:.0e})", hint)


@dataclasses.dataclass(frozen=True)
class ValuePlan:
    """The units that give the states of some segments their values, checked and not yet run.

    ``env_steps`` the most env steps they take (terminations end rollouts early).
    """

    states: States
    jobs: list[ValueJob]
    settings: MonteCarloConfig
    gamma: float

    @property
    def env_steps(self) -> int:
        return int(sum(j.env_steps for j in self.jobs))


def plan_values(r: Any, model: Any, alpha: float, starts: np.ndarray, L: int, gamma: float,
                settings: MonteCarloConfig, what: str = "mc-advantage") -> ValuePlan:
    """Check that ``r`` can be restored and ``model``'s actor run in numpy; build the units (one per episode).

    Raises :class:`PplkitError` for rollouts without simulator states, an actor that is not a
    plain MLP, K < 2, and more than :data:`MAX_ENV_STEPS` env steps.
    """
    check_restorable(r, what)
    if not (2 <= settings.rollouts <= MAX_ROLLOUTS):
        raise PplkitError(f"--mc-rollouts {settings.rollouts} must be in [2, {MAX_ROLLOUTS:,}]",
                          "pass e.g. --mc-rollouts 8 (two or more: the standard error needs two)")
    if not (1 <= settings.horizon <= MAX_HORIZON):
        raise PplkitError(f"--mc-horizon {settings.horizon} must be in [1, {MAX_HORIZON:,}]", "pass e.g. --mc-horizon 400")
    actor = ActorWeights.from_model(model)
    if actor is None:
        raise PplkitError(f"{what} runs the oracle's actor in numpy, and this one is not a plain MLP",
                          "use an SB3 SAC oracle with the default feature extractor")
    states = segment_states(r, starts, L)
    jobs = value_jobs(r, states, actor, float(alpha), gamma, settings)
    plan = ValuePlan(states, jobs, settings, float(gamma))
    check_env_steps(plan.env_steps, f"{what} with --mc-rollouts {settings.rollouts} × --mc-horizon {settings.horizon} "
                    f"from {len(states.keys):,} states", "label fewer segments, or pass a smaller --mc-rollouts or "
                    "--mc-horizon (2 K H env steps a segment at most)")
    return plan


@dataclasses.dataclass(frozen=True)
class MonteCarloValues:
    """What :func:`run_values` found: the states, their values, and what it cost.

    ``env_steps``: env steps taken (≤ ``env_steps_bound``, the plan's); ``seconds``: wall time
    of the rollouts and the bootstrap; ``settings``: K, H, seed, envs, N.
    """

    states: States
    values: StateValues
    env_steps: int
    env_steps_bound: int
    seconds: float
    settings: MonteCarloConfig
    units: int


def run_values(plan: ValuePlan, oracle: CriticHolder, *, executor: Executor | None = None,
               progress: ProgressFn | None = None) -> MonteCarloValues:
    """Run ``plan``'s units on ``executor`` (default: one after another in this process), then bootstrap.

    ``progress(env_steps_done, env_steps_total)`` after each unit (the plan's upper bounds).
    The numbers are the same whichever executor ran the units.
    """
    t0 = time.perf_counter()
    total = plan.env_steps
    results: dict[int, dict[str, np.ndarray]] = {}
    done = [0]
    if progress is not None:
        progress(0, total)

    def keep(i: int, arrays: dict[str, np.ndarray]) -> None:
        job = plan.jobs[i]
        results[job.unit] = arrays
        done[0] += job.env_steps
        if progress is not None:
            progress(done[0], total)

    if executor is None:
        for i, job in enumerate(plan.jobs):
            keep(i, run_value_job(job))
    else:
        units = [Unit(f"Monte-Carlo values of episode {int(plan.states.episode[np.searchsorted(plan.states.keys, j.keys[0])])} "
                      f"({len(j.keys)} states)", run_value_job, (j,)) for j in plan.jobs]
        executor.run(units, on_result=keep)
    values = state_values(oracle, plan.states, plan.jobs, results, {}, plan.gamma, plan.settings)
    env_steps = int(sum(int(res["env_steps"]) for res in results.values()))
    return MonteCarloValues(plan.states, values, env_steps, total, time.perf_counter() - t0, plan.settings,
                            len(plan.jobs))


__all__ = ["MAX_ENV_STEPS", "STREAM_PAIRS", "STREAM_ROLLOUTS", "UNIT_EXPECTED", "ActorWeights", "Critic",
           "MonteCarloConfig", "MonteCarloValues", "StateValues", "States", "ValueJob", "ValuePlan", "ValueSettings",
           "check_env_steps", "check_restorable", "critic_bootstrap", "plan_values", "rollout_noise", "run_value_job", "run_values",
           "segment_states", "state_values", "value_jobs"]
