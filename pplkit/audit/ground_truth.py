"""Monte-Carlo values of the oracle policy at recorded simulator states: the audit's ground truth.

For a state s stored in ``steps/sim_state``, the env is put back in s
(:func:`pplkit.record.sim_state.restore_step`) and the oracle's own policy π* (its stochastic
SAC actor, a = tanh(μ*(s) + σ*(s) ε)) is followed K times for H steps. Each rollout k gives

    G_k      = Σ_{t<H} γ^t r_t                                  (the task's reward)
    G_soft,k = Σ_{t<H} γ^t (r_t − α log π*(a_t|s_t))             (SAC's entropy-regularised return)

and the values are their means plus the critic's value at the last state, discounted:

    V̂(s) = (1/K) Σ_k [G_k + γ^H V_critic(s_H,k)],   likewise V̂_soft with V_soft,critic.

The critic enters only through γ^H (0.018 at γ = 0.99, H = 400), so its error in the truth is
at most γ^H times its error at s_H. The episode's time limit is ignored: the rollouts run H
steps whatever the recorded step's timestep, as SB3 trains the critic (a time-limit
truncation is bootstrapped, never treated as the end of the MDP). A termination inside a
rollout ends it with no bootstrap (the MDP has no future).

Everything here runs without torch: the actor is evaluated in numpy (:class:`ActorWeights`,
the weights of :class:`pplkit.record.numpy_actor.NumpyActor`), and the critic's values at
the last states are computed by the driver in one batched pass. A unit of work
(:class:`ValueJob`) is the states of one episode: each env of the unit is reset for that
episode once (Meta-World keeps the task's placements outside the physics state), then every
rollout restores its state and steps. The rollouts' noise is drawn per (state key, rollout)
from ``SeedSequence([seed, STREAM_ROLLOUTS, key, k])``, so results do not depend on how
states are cut into units, on the number of envs, or on the executor.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import Any

import gymnasium as gym
import numpy as np

STREAM_ROLLOUTS = 7
STREAM_PAIRS = 8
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
        names = {_relu: "relu", _tanh: "tanh", None: ""}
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
            for i in np.flatnonzero(alive):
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
            "final_obs": final_obs, "restore_error": restore_error, "env_steps": np.int64(env_steps)}


UNIT_EXPECTED: dict[str, tuple[tuple[int, ...] | None, str]] = {
    "keys": ((-1,), "int64"), "hard": (None, "float64"), "soft": (None, "float64"), "discount": (None, "float64"),
    "final_obs": (None, "float32"), "restore_error": ((-1,), "float64"), "env_steps": ((), "int64"),
}


__all__ = ["STREAM_PAIRS", "STREAM_ROLLOUTS", "UNIT_EXPECTED", "ActorWeights", "ValueJob", "rollout_noise",
           "run_value_job"]
