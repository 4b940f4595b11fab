"""The oracle's per-step quantities: Q, V, V_soft and KL(β ‖ π*) at recorded steps (docs/LABELS.md).

The oracle is an SB3 SAC with twin critics Q1, Q2, actor π* and entropy coefficient α; Q(s, a)
is the mean of the twin critics (``q_reduce="mean"``) or their minimum (``"min"``).

* V(s) = (1/N) Σ_i Q(s, a_i) and V_soft(s) = (1/N) Σ_i [Q(s, a_i) − α log π*(a_i|s)] with
  a_i ~ π*(·|s) (:func:`evaluate_values`, with their Monte-Carlo variances);
* KL(β(·|s) ‖ π*(·|s)) per behaviour kind (:func:`evaluate_kl`): closed form for ``sac``
  (KL is invariant under the shared tanh, so it is the pre-tanh Gaussians' KL), a seeded
  Monte-Carlo estimate for ``gaussian-noise`` (censored Gaussian), ``scripted`` and
  ``random``; ``deterministic`` has no density and is refused. An optional floor on the
  log-std inside the KL (``kl_log_std_min``: both Gaussians of the closed form, π*'s density
  in the Monte-Carlo forms; never Q, V or the sampled actions) is applied in the same pass
  that also gives the KL without it (:func:`evaluate_kl_pair`), so the label stage can say
  what the floor changed.

Per-step quantities depend on the step, not the segment: they are computed once per distinct
step that segments need, batched through torch under ``inference_mode``. The state's half of
the critics' first layer is computed once per state and shared by its N + 1 actions
(:class:`CriticOnActions`), in buffers reused for the whole pass (:class:`Workspace`).
All of it happens in the policy's [−1, 1] action units (SB3's convention).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from pplkit.distributions import (
    censored_gaussian_log_prob,
    censored_sample,
    gaussian_kl,
    squashed_log_prob,
    squashed_log_prob_of_noise,
    squashed_sample,
    uniform_log_prob,
)
from pplkit.errors import PplkitError

# The pass's settings and its outputs live in torch-free modules (a config is built at `pplkit label --help`);
# re-exported here, where they were first defined.
from pplkit.label.critic_config import KL_LOG_STD_RANGE as KL_LOG_STD_RANGE
from pplkit.label.critic_config import Q_REDUCTIONS as Q_REDUCTIONS
from pplkit.label.critic_config import CriticConfig as CriticConfig
from pplkit.label.critic_config import check_critic_memory as check_critic_memory
from pplkit.label.critic_config import critic_pass_bytes as critic_pass_bytes
from pplkit.label.step_estimates import PassStats as PassStats
from pplkit.label.step_estimates import ProgressFn as ProgressFn
from pplkit.label.step_estimates import StepEstimates as StepEstimates
from pplkit.label.step_noise import STREAM_KL, STREAM_VALUE_ACTIONS, StepNoise


def value_batch_states(config: CriticConfig) -> int:
    """States per batch of :func:`evaluate_values`: ``batch_size`` pairs over N + 1 actions each."""
    return max(1, config.batch_size // (config.value_samples + 1))


def kl_batch_states(config: CriticConfig) -> int:
    """States per batch of :func:`evaluate_kl`: ``batch_size`` pairs over M + 1 samples each."""
    return max(1, config.batch_size // (config.kl_samples + 1))


class Workspace:
    """Flat float buffers reused from batch to batch, so big intermediates are allocated once per pass.

    Why: a critic batch of the default 65,536 (state, action) pairs has (65,536, 256) float32
    hidden layers, 64 MiB each. glibc's ``malloc`` serves blocks above its mmap threshold
    (at most 32 MiB) by ``mmap`` and returns them by ``munmap`` on free, so every batch got
    fresh pages from the kernel: one page fault (and a kernel-zeroed 4 KiB page) per 4 KiB,
    about one fault per (state, action) pair — a third of the pass's CPU time was system
    time. Writing the layers into the same buffers (``out=``) runs the same kernels on the
    same shapes, so the numbers are bit-identical; only the page faults go.

    ``get(slot, rows, cols)`` is a contiguous ``(rows, cols)`` view at the start of the slot's
    buffer (grown when too small; its old content is never read: every use overwrites it).
    """

    def __init__(self) -> None:
        self._buffers: dict[int, torch.Tensor] = {}

    def get(self, slot: int, rows: int, cols: int, dtype: torch.dtype) -> torch.Tensor:
        """A ``(rows, cols)`` tensor of ``dtype`` on the buffer of ``slot`` (content undefined)."""
        n = rows * cols
        buf = self._buffers.get(slot)
        if buf is None or buf.dtype != dtype or buf.numel() < n:
            buf = torch.empty(n, dtype=dtype)
            self._buffers[slot] = buf
        return buf[:n].view(rows, cols)

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffers."""
        return sum(b.numel() * b.element_size() for b in self._buffers.values())


def _rest_of_mlp(q_net: torch.nn.Sequential, hidden: torch.Tensor, work: Workspace | None = None,
                 slot: int = 0) -> torch.Tensor:
    """Layers 1… of an SB3 critic MLP; ReLUs in place on our own intermediate (saves a copy).

    With ``work``, every plain ``Linear`` but the last writes into a workspace buffer
    (``torch.addmm(b, x, Wᵀ, out=…)``, what ``Linear`` computes, on the same shapes), alternating
    between two slots other than ``slot``, the one ``hidden`` lives in; the last layer's small
    output is a fresh tensor, so the twin critics' outputs never share a buffer.
    """
    layers = list(q_net)[1:]
    for i, layer in enumerate(layers):
        if type(layer) is torch.nn.ReLU:
            hidden = hidden.relu_()
        elif work is not None and type(layer) is torch.nn.Linear and i < len(layers) - 1:
            slot = 2 if slot == 1 else 1
            out = work.get(slot, hidden.shape[0], layer.out_features, hidden.dtype)
            if layer.bias is not None:
                hidden = torch.addmm(layer.bias, hidden, layer.weight.T, out=out)
            else:
                hidden = torch.mm(hidden, layer.weight.T, out=out)
        else:
            hidden = layer(hidden)
            slot = -1
    return hidden


class CriticOnActions:
    """Q of M actions per state: ``(obs (B, D), actions (B, M, A)) → (B, M)``, twin critics reduced.

    Same numbers as ``model.critic(obs repeated M times, actions)`` (SB3's ``ContinuousCritic``:
    features, concat with the action, one MLP per critic), but the per-state work is done
    once per state, not M times: the features, and the state part of each critic's first
    layer W [f; a] + b = (W_f f + b) + W_a a (an exact split of the same affine map; float32
    rounding differs by ~1e-7). Critics of another structure are called as they are.

    The (B·M, H) hidden layers go into a :class:`Workspace` that lives as long as this object
    (one pass of :func:`evaluate_values`), so batch after batch reuses the same memory instead
    of asking the kernel for fresh pages (see :class:`Workspace`); with autograd on (a caller
    outside ``inference_mode``/``no_grad``) it allocates as a plain forward does.
    """

    def __init__(self, model: Any, q_reduce: str) -> None:
        self.critic = model.critic
        self.q_reduce = q_reduce
        self.work = Workspace()
        c = self.critic
        self.split = (hasattr(c, "q_networks") and hasattr(c, "extract_features") and hasattr(c, "features_extractor")
                      and type(c).forward.__qualname__ == "ContinuousCritic.forward")

    def _reduce(self, qs: torch.Tensor) -> torch.Tensor:
        return qs.mean(dim=1) if self.q_reduce == "mean" else qs.min(dim=1).values

    def __call__(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        B, M, A = actions.shape
        flat_a = actions.reshape(B * M, A)
        if not self.split:
            o = obs[:, None, :].expand(B, M, obs.shape[1]).reshape(B * M, obs.shape[1])
            return self._reduce(torch.cat(self.critic(o, flat_a), dim=1)).reshape(B, M)
        work = None if torch.is_grad_enabled() else self.work  # out= does not take part in autograd
        features = self.critic.extract_features(obs, self.critic.features_extractor)  # (B, F)
        F = features.shape[1]
        outs = []
        for q_net in self.critic.q_networks:
            first = q_net[0] if isinstance(q_net, torch.nn.Sequential) and len(q_net) > 0 else None
            if isinstance(first, torch.nn.Linear) and first.in_features == F + A:
                w = first.weight
                per_state = features @ w[:, :F].T  # (B, H): once per state
                if first.bias is not None:
                    per_state = per_state + first.bias
                w_a = w[:, F:].T
                if work is None:
                    hidden = flat_a @ w_a
                else:
                    hidden = torch.mm(flat_a, w_a, out=work.get(0, B * M, w.shape[0], flat_a.dtype))
                hidden = hidden.view(B, M, -1).add_(per_state[:, None, :]).view(B * M, -1)
                outs.append(_rest_of_mlp(q_net, hidden, work, 0))
            else:
                f = features[:, None, :].expand(B, M, F).reshape(B * M, F)
                outs.append(q_net(torch.cat([f, flat_a], dim=1)))
        return self._reduce(torch.cat(outs, dim=1)).reshape(B, M)


def evaluate_values(
    model: Any, alpha: float, obs: np.ndarray, unit_actions: np.ndarray, steps: np.ndarray, config: CriticConfig,
    progress: ProgressFn | None = None, noise: StepNoise | None = None, noise_keys: np.ndarray | None = None,
) -> tuple[np.ndarray, ...]:
    """Q(s,a_t), V, Var V̂, V_soft, Var V̂_soft at ``steps (n,)``: five (n,) float64 arrays.

    ``obs (T, obs_dim)`` float32, ``unit_actions (T, act_dim)`` recorded actions in [−1, 1]
    units. Per state one actor forward gives μ*, log σ*; N actions a_i = tanh(μ* + σ* ε_i) with
    ε from :class:`StepNoise`; log π*(a_i|s) = Σ log N(μ*+σ*ε_i; μ*, σ*) − Σ log(1 − a_i² + 1e-6)
    (SB3's ``log_prob_from_params``); then the critics on the N+1 actions (the recorded one
    first) through :class:`CriticOnActions`. ``noise_keys (T,)``: the ids that key each row's
    draws (:class:`StepNoise`; default the row).
    """
    steps = np.asarray(steps, dtype=np.int64)
    n = len(steps)
    N = config.value_samples
    act_dim = unit_actions.shape[1]
    noise = noise or StepNoise(config.seed, STREAM_VALUE_ACTIONS, N, act_dim, keys=noise_keys)
    out = np.zeros((5, n), dtype=np.float64)
    per_batch = value_batch_states(config)
    critic = CriticOnActions(model, config.q_reduce)
    with torch.inference_mode():
        for lo in range(0, n, per_batch):
            idx = steps[lo:lo + per_batch]
            B = len(idx)
            o = torch.from_numpy(np.ascontiguousarray(obs[idx], dtype=np.float32))
            taken = torch.from_numpy(np.ascontiguousarray(unit_actions[idx], dtype=np.float32))
            mean, log_std, _ = model.actor.get_action_dist_params(o)
            eps = noise.draw(idx)  # (B, N, A)
            a = squashed_sample(mean[:, None, :], log_std[:, None, :], eps)  # (B, N, A)
            log_pi = squashed_log_prob_of_noise(eps, log_std[:, None, :], a)  # (B, N)
            acts = torch.cat([taken[:, None, :], a], dim=1)  # (B, N+1, A), the recorded action first
            q = critic(o, acts).double()  # (B, N+1)
            q_samples = q[:, 1:]
            soft = q_samples - float(alpha) * log_pi.double()
            out[0, lo:lo + B] = q[:, 0].numpy()
            out[1, lo:lo + B] = q_samples.mean(dim=1).numpy()
            out[2, lo:lo + B] = q_samples.var(dim=1).numpy() / N
            out[3, lo:lo + B] = soft.mean(dim=1).numpy()
            out[4, lo:lo + B] = soft.var(dim=1).numpy() / N
            if progress is not None:
                progress(lo + B, n)
    return tuple(out)


def _oracle_log_prob_flat(mean: torch.Tensor, log_std: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """SB3's log π*(a|s) for a (B, M, A) of actions at (B, A) params → (B, M) float64."""
    B, M, A = a.shape
    lp = squashed_log_prob(
        mean[:, None, :].expand(B, M, A).reshape(B * M, A), log_std[:, None, :].expand(B, M, A).reshape(B * M, A),
        a.reshape(B * M, A),
    )
    return lp.reshape(B, M).double()


def evaluate_kl(
    model: Any, rollouts: Any, steps: np.ndarray, config: CriticConfig, noise: StepNoise | None = None,
    noise_keys: np.ndarray | None = None,
) -> np.ndarray:
    """KL(β(·|s_t) ‖ π*(·|s_t)) at ``steps (n,)``, (n,) float64 — closed form or Monte-Carlo by kind.

    ``sac``: :func:`gaussian_kl` of the stored pre-tanh params vs the oracle's. ``gaussian-noise``
    (and ``scripted``, the same censored Gaussian around the expert) and ``random``: the seeded
    estimates of the module doc. ``deterministic``: PplkitError. ``noise_keys (T,)``: the ids
    that key each row's Monte-Carlo draws (default the row). With ``config.kl_log_std_min`` the
    log-stds inside the KL are floored there (:func:`evaluate_kl_pair`).
    """
    return evaluate_kl_pair(model, rollouts, steps, config, noise, noise_keys)[0]


def _floor(log_std: Any, bound: float | None) -> Any:
    """``log_std`` with values below ``bound`` raised to it (float32 bound; the same object without one)."""
    if bound is None:
        return log_std
    if isinstance(log_std, torch.Tensor):
        return log_std.clamp(min=float(np.float32(bound)))
    return np.maximum(log_std, np.float32(bound))


def evaluate_kl_pair(
    model: Any, rollouts: Any, steps: np.ndarray, config: CriticConfig, noise: StepNoise | None = None,
    noise_keys: np.ndarray | None = None,
) -> np.ndarray:
    """(3, n) float64 at ``steps``: the KL with the log-std floor, the KL without it, and 1 where the
    floor changed a log-std of the step (0 elsewhere); one pass, the same draws for both KLs.

    The floor ``b = config.kl_log_std_min`` acts inside the KL only: ``sac`` — the closed form of
    N(μ_β, max(σ_β, e^b)²) against N(μ*, max(σ*, e^b)²); Monte-Carlo kinds — π*'s log-density
    with max(log σ*, b) (β's σ_n and the samples a_j are as they are). Without a floor, or at a
    step no log-std reaches, both rows hold the same floats (the unfloored ones, bit for bit).
    """
    steps = np.asarray(steps, dtype=np.int64)
    bound = config.kl_log_std_min
    kinds = np.array([p.kind for p in rollouts.policies], dtype=object)
    act_dim = rollouts.actions.shape[1]
    M = config.kl_samples
    normal = noise or StepNoise(config.seed, STREAM_KL, M, act_dim, "normal", keys=noise_keys)
    uniform = StepNoise(config.seed, STREAM_KL + 100, M, act_dim, "uniform", keys=noise_keys)
    out = np.zeros((3, len(steps)), dtype=np.float64)
    per_batch = kl_batch_states(config)
    step_policy = np.asarray(rollouts.policy, dtype=np.int64)
    with torch.inference_mode():
        for lo in range(0, len(steps), per_batch):
            idx = steps[lo:lo + per_batch]
            o = torch.from_numpy(np.ascontiguousarray(rollouts.observations[idx], dtype=np.float32))
            mean, log_std, _ = model.actor.get_action_dist_params(o)
            pol = step_policy[idx]
            for row in np.unique(pol):
                sel = np.nonzero(pol == row)[0]
                kind = kinds[row]
                rows = idx[sel]
                m, ls = mean[sel], log_std[sel]
                ls_f = _floor(ls, bound)
                clamped = np.zeros(len(sel), dtype=bool) if bound is None else (ls.numpy() < np.float32(bound)).any(axis=1)
                if kind == "sac":
                    beta_mean, beta_ls = rollouts.dist_mean[rows], rollouts.dist_log_std[rows]
                    if bound is not None:
                        clamped |= (np.asarray(beta_ls) < np.float32(bound)).any(axis=1)
                    free = gaussian_kl(beta_mean, beta_ls, m.numpy(), ls.numpy())
                    floored = free if not clamped.any() else gaussian_kl(beta_mean, _floor(beta_ls, bound), m.numpy(), ls_f.numpy())
                elif kind in ("gaussian-noise", "scripted"):  # censored Gaussians around the stored centre
                    centre = torch.from_numpy(np.ascontiguousarray(rollouts.dist_mean[rows], dtype=np.float32))
                    p = rollouts.policies[row]
                    sigma = p.noise_sigma if np.isfinite(p.noise_sigma) else float(np.exp(np.mean(rollouts.dist_log_std[rows])))
                    a = censored_sample(centre[:, None, :], sigma, normal.draw(rows))  # (n, M, A)
                    n_rows = len(rows)
                    log_beta = censored_gaussian_log_prob(
                        centre[:, None, :].expand(n_rows, M, act_dim).reshape(-1, act_dim).numpy(), sigma,
                        a.reshape(-1, act_dim).numpy(),
                    ).reshape(n_rows, M)
                    free = (log_beta - _oracle_log_prob_flat(m, ls, a).numpy()).mean(axis=1)
                    floored = free if not clamped.any() else (log_beta - _oracle_log_prob_flat(m, ls_f, a).numpy()).mean(axis=1)
                elif kind == "random":
                    a = 2.0 * uniform.draw(rows) - 1.0
                    log_uniform = uniform_log_prob(act_dim)  # a constant density, one float
                    free = (log_uniform - _oracle_log_prob_flat(m, ls, a).numpy()).mean(axis=1)
                    floored = free if not clamped.any() else (log_uniform - _oracle_log_prob_flat(m, ls_f, a).numpy()).mean(axis=1)
                else:
                    raise PplkitError(
                        f"policy-regret needs KL(β ‖ π*), but policy {rollouts.policies[row].id!r} is {kind} (no density)",
                        "label its segments with --score advantage, or leave it out with --policy-shares",
                    )
                # a step the floor did not touch keeps the unfloored float (the batch's other steps may differ)
                out[0, lo + sel] = np.where(clamped, floored, free)
                out[1, lo + sel] = free
                out[2, lo + sel] = clamped
    return out
