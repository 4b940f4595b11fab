"""Evaluate a SAC policy the way it will be recorded: success rate (or mean return) over episodes.

The policy is the checkpoint's stochastic squashed Gaussian by default, a = tanh(μ(s) + σ(s)ε),
because that is what ``pplkit record`` samples for a ``sac`` behaviour policy; pass
``deterministic=True`` for tanh μ(s). Noise ε comes from a ``torch.Generator`` of the
evaluator's own: evaluation never draws from torch's global RNG, so the training run of a
seed does not depend on when (or how often) it is evaluated (docs/ORACLE.md, "Evaluation: the
policy as it will be recorded").

Episodes run in lockstep over a small pool of environments with one batched actor forward
per step. An :class:`EvalPool` replays the same episodes (same initial states and goals) at
every evaluation, so successive checkpoints are compared on equal footing. On envs with a
success signal (Meta-World) an episode counts as a success if any step reports
``info["success"]``, and stops at its first success.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch

from pplkit.distributions import squashed_sample
from pplkit.envs import EnvDescription, has_success_signal, make_env
from pplkit.episodes import run_episodes

# The command's settings live with the oracle's other configs (torch-free, read at `pplkit oracle eval --help`).
from pplkit.oracle.config import EVAL_BYTES_PER_EPISODE as EVAL_BYTES_PER_EPISODE
from pplkit.oracle.config import EvalConfig as EvalConfig

MAX_POOL_ENVS = 10  # Meta-World envs cost ~0.6 s each to build; 10 in lockstep amortise the forward


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Outcome of one evaluation.

    Attributes:
        metric: ``success_rate`` (envs with a success signal) or ``mean_return``.
        value: the metric's value.
        success_rate: fraction of episodes with a success, ``None`` without a success signal.
        mean_return, std_return: undiscounted return per episode (to the first success
            where episodes stop there).
        mean_length: steps per episode.
        episodes: number of episodes.
        deterministic: whether actions were tanh μ(s) instead of samples.
        seconds: wall time of the evaluation.
        returns (E,) float64, successes (E,) bool, lengths (E,) int64: per episode.
    """

    metric: str
    value: float
    success_rate: float | None
    mean_return: float
    std_return: float
    mean_length: float
    episodes: int
    deterministic: bool
    seconds: float
    returns: np.ndarray = dataclasses.field(repr=False)
    successes: np.ndarray = dataclasses.field(repr=False)
    lengths: np.ndarray = dataclasses.field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON summary (without the per-episode arrays)."""
        return {
            "metric": self.metric,
            "value": self.value,
            "success_rate": self.success_rate,
            "mean_return": self.mean_return,
            "std_return": self.std_return,
            "mean_length": self.mean_length,
            "episodes": self.episodes,
            "deterministic": self.deterministic,
            "seconds": round(self.seconds, 3),
        }


def metric_name(description: EnvDescription) -> str:
    """``success_rate`` where the env reports success, else ``mean_return``."""
    return "success_rate" if has_success_signal(description) else "mean_return"


class EvalPool:
    """A fixed set of evaluation episodes: ``n_envs`` environments seeded ``seed, seed+1, …``.

    Every :meth:`evaluate` call replays the same episode sequence: Gymnasium envs are reset
    with their seed again, Meta-World envs (whose ``reset(seed=)`` is ignored) get the RNG
    state they had when built restored through their checkpoint wrapper.
    """

    def __init__(self, description: EnvDescription, seed: int, n_envs: int = MAX_POOL_ENVS) -> None:
        self.description = description
        self.seed = int(seed)
        self.n_envs = max(1, int(n_envs))
        self.success_signal = has_success_signal(description)
        self._envs: list[gym.Env] = []
        self._snapshots: list[Any] = []

    def _build(self, count: int) -> None:
        while len(self._envs) < count:
            i = len(self._envs)
            env = make_env(self.description.with_seed(self.seed + i))
            snapshot = env.get_checkpoint() if hasattr(env, "get_checkpoint") else None
            self._envs.append(env)
            self._snapshots.append(snapshot)

    def _restart(self, env: gym.Env, i: int) -> np.ndarray:
        if self._snapshots[i] is not None:
            cast(Any, env).load_checkpoint([self._snapshots[i]])  # a Meta-World env method, not Env's
            obs, _ = env.reset()
        else:
            obs, _ = env.reset(seed=self.seed + i)
        return obs

    def close(self) -> None:
        """Close the environments."""
        for env in self._envs:
            env.close()
        self._envs.clear()
        self._snapshots.clear()

    def evaluate(
        self,
        model: Any,
        episodes: int,
        *,
        deterministic: bool = False,
        stop_at_success: bool = True,
        noise_seed: int | None = None,
    ) -> EvalResult:
        """Run ``episodes`` episodes of ``model`` (an SB3 SAC) and summarise them.

        Episode k runs on env ``k % n_envs``; the noise generator is seeded with
        ``noise_seed`` (default: the pool seed), so the same model gives the same result.
        """
        start = time.perf_counter()
        episodes = int(episodes)
        n = min(self.n_envs, episodes)
        self._build(n)
        envs = self._envs[:n]
        gen = torch.Generator().manual_seed(self.seed if noise_seed is None else int(noise_seed))

        def reset(i: int, k: int) -> np.ndarray:  # the pool's episode i first, then plain resets
            return self._restart(envs[i], i) if k < n else envs[i].reset()[0]

        policy = model.policy
        was_training = policy.training
        policy.set_training_mode(False)
        try:
            stats = run_episodes(envs, episodes, lambda obs, _: _act(policy, obs, deterministic, gen), reset,
                                 stop_at_success=stop_at_success and self.success_signal)
        finally:
            policy.set_training_mode(was_training)
        ret, succ, lens = stats.returns, stats.successes, stats.lengths
        success_rate = float(succ.mean()) if self.success_signal else None
        mean_return = float(ret.mean())
        return EvalResult(
            metric="success_rate" if self.success_signal else "mean_return",
            value=success_rate if success_rate is not None else mean_return,
            success_rate=success_rate,
            mean_return=mean_return,
            std_return=float(ret.std()),
            mean_length=float(lens.mean()),
            episodes=episodes,
            deterministic=deterministic,
            seconds=time.perf_counter() - start,
            returns=ret,
            successes=succ,
            lengths=lens,
        )


@torch.no_grad()
def _act(policy: Any, obs: np.ndarray, deterministic: bool, gen: torch.Generator) -> np.ndarray:
    """Actions (B, act_dim) in the env's units for observations (B, obs_dim)."""
    obs_t = torch.as_tensor(obs, dtype=torch.float32)
    mean, log_std, _ = policy.actor.get_action_dist_params(obs_t)
    if deterministic:
        squashed = torch.tanh(mean)
    else:
        eps = torch.randn(mean.shape, generator=gen, dtype=mean.dtype)
        squashed = squashed_sample(mean, log_std, eps)
    return policy.unscale_action(squashed.numpy().astype(np.float64))


def evaluate_model(
    model: Any,
    description: EnvDescription,
    episodes: int,
    *,
    seed: int = 0,
    deterministic: bool = False,
    stop_at_success: bool = True,
) -> EvalResult:
    """One-off evaluation of ``model`` on fresh envs seeded from ``seed`` (see :class:`EvalPool`)."""
    pool = EvalPool(description, seed=seed, n_envs=min(MAX_POOL_ENVS, max(1, episodes)))
    try:
        return pool.evaluate(model, episodes, deterministic=deterministic, stop_at_success=stop_at_success)
    finally:
        pool.close()
