"""SB3 SAC's critic update with the actor and α frozen, and the TD error it minimises.

:func:`fit_critic` is the critic half of ``stable_baselines3.SAC.train``, line for line, on
the oracle's own networks (a :class:`~pplkit.oracle.checkpoint.LoadedSAC`'s ``SACPolicy``),
for ``steps`` gradient steps:

    a' = tanh(μ*(s') + σ*(s') ε), ε ~ N(0, I), with log π*(a'|s') by SB3's formula
    y  = r + γ (1 − d) (min_i Q̄_i(s', a') − α log π*(a'|s'))        (no gradient)
    L  = ½ Σ_i mean_B (Q_i(s, a) − y)²                                 (SB3's critic loss)

one Adam step on the critics' parameters, then SB3's ``polyak_update`` of the target critics
Q̄ ← τ Q + (1 − τ) Q̄ every ``target_update_interval`` steps. What SB3's ``train`` does besides —
the actor loss and step, the entropy-coefficient loss and step — is left out, so π* and α
stay exactly as they were (bit for bit) and with them every log π* and KL term of the labels.

The sample and its log-density are SB3's ``actor.action_log_prob`` as arithmetic
(:func:`pplkit.distributions.squashed_sample` and :func:`~pplkit.distributions.squashed_log_prob_of_noise`,
the labeller's): the same numbers to float rounding, without building SB3's distribution objects at
every step, which cost about a tenth of a step here.

Each minibatch has ``batch_size`` rows: ``round(online_share · B)`` drawn uniformly from the
online pool (fresh oracle episodes), the rest uniformly from the rollouts pool, both with
replacement, indices from ``numpy.random.default_rng(seed)``; ε from torch's global RNG
inside ``torch.random.fork_rng`` seeded with ``seed`` (the caller's RNG state is left alone).
Same pools, settings and seed → the same weights.

:func:`td_error` is the mean squared Bellman error under a model's own target,
(1/K) Σ_i mean_N (Q_i(s, a) − y)², with a' drawn from a generator of its own so that two
models (before and after a refit) are measured on the same draws.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from pplkit.distributions import squashed_log_prob_of_noise, squashed_sample
from pplkit.oracle.transitions import Transitions, unpack

INDEX_BLOCK = 1024  # gradient steps whose minibatch indices are drawn at once
TD_BATCH = 8192  # transitions per forward pass of td_error

ProgressFn = Callable[[int, int], None]


@dataclasses.dataclass(frozen=True)
class CriticFit:
    """The SAC settings of a critic refit (the zoo's, see :mod:`pplkit.oracle.refit`).

    Attributes:
        steps: gradient steps.
        batch_size: rows per minibatch B.
        online_share: fraction of each minibatch from the online pool, in [0, 1).
        lr: Adam learning rate of the critics.
        gamma: discount γ.
        tau: Polyak coefficient τ of the target critics.
        target_update_interval: gradient steps between target updates (SB3's, 1).
        seed: seed of the minibatch indices and of a' (see the module doc).
        optimizer_kwargs: extra Adam arguments (``{"fused": True}`` for a zoo trained with fused Adam).
    """

    steps: int
    batch_size: int
    online_share: float
    lr: float
    gamma: float
    tau: float
    target_update_interval: int = 1
    seed: int = 0
    optimizer_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)

    def online_rows(self) -> int:
        """Rows of each minibatch drawn from the online pool."""
        return int(round(self.online_share * self.batch_size))


def entropy_coefficient_tensor(model: Any) -> torch.Tensor:
    """α as SB3's ``train`` uses it: exp(log_ent_coef.detach()) for a learned α, else the fixed tensor."""
    if getattr(model, "log_ent_coef", None) is not None:
        return torch.exp(model.log_ent_coef.detach())
    return model.ent_coef_tensor


def fit_critic(model: Any, rollouts: Transitions, online: Transitions | None, fit: CriticFit,
               progress: ProgressFn | None = None) -> list[float]:
    """Train ``model``'s critics in place for ``fit.steps`` steps (module doc); returns the critic loss per step.

    ``online`` may be ``None`` only with ``online_share = 0``. The actor, the log-entropy
    coefficient and every other tensor but the critics' and target critics' are untouched.
    """
    from stable_baselines3.common.utils import polyak_update

    policy = model.policy
    actor, critic, critic_target = policy.actor, policy.critic, policy.critic_target
    obs_dim = rollouts.observations.shape[1]
    act_dim = rollouts.actions.shape[1]
    n_online = fit.online_rows()
    if n_online and (online is None or len(online) == 0):
        raise ValueError("an online share needs online transitions")
    n_rollouts = fit.batch_size - n_online
    pool = torch.cat([rollouts.packed()] + ([online.packed()] if online is not None and n_online else []))  # rollouts first
    size_r = len(rollouts)
    size_o = len(online) if online is not None and n_online else 0
    alpha = entropy_coefficient_tensor(model)
    optimizer = policy.optimizer_class(critic.parameters(), lr=fit.lr, **fit.optimizer_kwargs)
    rng = np.random.default_rng(fit.seed)
    losses: list[float] = []
    was_training = policy.training
    policy.set_training_mode(True)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(fit.seed)
            for lo in range(0, fit.steps, INDEX_BLOCK):
                block = min(INDEX_BLOCK, fit.steps - lo)
                index = rng.integers(0, size_r, size=(block, n_rollouts))
                if n_online:
                    index = np.concatenate([index, size_r + rng.integers(0, size_o, size=(block, n_online))], axis=1)
                index_t = torch.from_numpy(index)
                for j in range(block):
                    obs, actions, next_obs, rewards, dones = unpack(pool.index_select(0, index_t[j]), obs_dim, act_dim)
                    with torch.no_grad():
                        mean, log_std, _ = actor.get_action_dist_params(next_obs)
                        eps = torch.randn_like(mean)
                        next_actions = squashed_sample(mean, log_std, eps)
                        next_log_prob = squashed_log_prob_of_noise(eps, log_std, next_actions)
                        next_q = torch.cat(critic_target(next_obs, next_actions), dim=1)
                        next_q, _ = torch.min(next_q, dim=1, keepdim=True)
                        next_q = next_q - alpha * next_log_prob.reshape(-1, 1)
                        target_q = rewards + (1 - dones) * fit.gamma * next_q
                    current_q = critic(obs, actions)
                    # SB3's 0.5 · Σ over the critics, started at the first term so the sum is a Tensor
                    critic_losses = [F.mse_loss(q, target_q) for q in current_q]
                    loss = 0.5 * sum(critic_losses[1:], critic_losses[0])
                    losses.append(loss.item())
                    optimizer.zero_grad()
                    loss.backward()
                    optimizer.step()
                    if (lo + j) % fit.target_update_interval == 0:
                        polyak_update(critic.parameters(), critic_target.parameters(), fit.tau)
                if progress is not None:
                    progress(lo + block, fit.steps)
    finally:
        policy.set_training_mode(was_training)
    return losses


@torch.inference_mode()
def td_error(model: Any, transitions: Transitions, gamma: float, seed: int) -> dict[str, Any]:
    """Mean squared Bellman error of ``model`` on ``transitions`` under its own target (module doc).

    Returns ``{"mean": (1/K) Σ_i MSE_i, "per_critic": [MSE_1, …, MSE_K], "transitions": N}``;
    a' = tanh(μ*(s') + σ*(s') ε) with ε from ``torch.Generator().manual_seed(seed)``, so
    models of the same architecture are measured on the same draws. Sums in float64.
    """
    policy = model.policy
    alpha = float(entropy_coefficient_tensor(model))
    gen = torch.Generator().manual_seed(int(seed))
    obs_dim, act_dim = transitions.observations.shape[1], transitions.actions.shape[1]
    packed = transitions.packed()
    sums: torch.Tensor | None = None
    for lo in range(0, len(transitions), TD_BATCH):
        obs, actions, next_obs, rewards, dones = unpack(packed[lo:lo + TD_BATCH], obs_dim, act_dim)
        mean, log_std, _ = policy.actor.get_action_dist_params(next_obs)
        eps = torch.randn(mean.shape, generator=gen, dtype=mean.dtype)
        next_actions = squashed_sample(mean, log_std, eps)
        next_log_prob = squashed_log_prob_of_noise(eps, log_std, next_actions).reshape(-1, 1)
        next_q = torch.cat(policy.critic_target(next_obs, next_actions), dim=1).min(dim=1, keepdim=True).values
        target_q = rewards + (1 - dones) * gamma * (next_q - alpha * next_log_prob)
        current = torch.cat(policy.critic(obs, actions), dim=1)  # (B, K)
        part = ((current - target_q).double() ** 2).sum(dim=0)
        sums = part if sums is None else sums + part
    n = len(transitions)
    per = [] if sums is None else (sums / max(1, n)).tolist()
    return {"mean": float(np.mean(per)) if per else float("nan"), "per_critic": per, "transitions": n}


__all__ = ["CriticFit", "entropy_coefficient_tensor", "fit_critic", "td_error"]
