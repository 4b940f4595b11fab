"""Action distributions of the behaviour kinds: sampling, log-density and KL, in one place.

Every function works in the policy's [−1, 1] action units (SB3's convention); the Jacobian
of the map to env units is the caller's (:class:`pplkit.actions.ActionScaler`).
The kinds of docs/RECORDING.md and what each has:

* **squashed Gaussian** (``sac``): a = tanh(x), x ~ N(μ, σ²) per dimension. Sample
  :func:`squashed_sample`; log-density :func:`squashed_log_prob` (SB3's
  ``SquashedDiagGaussianDistribution.log_prob``, the same float32 operations, so a label
  equals what SB3 computes) or, for a sample whose noise ε is known,
  :func:`squashed_log_prob_of_noise` (SB3's ``log_prob_from_params``).
* **censored Gaussian** (``gaussian-noise``, ``scripted``): a = clip(c + σ ε, −1, 1). Sample
  :func:`censored_sample`; log-likelihood :func:`censored_gaussian_log_prob`, a mixed
  density/mass (Φ mass at a clipped bound).
* **uniform** (``random``): a ~ U[−1, 1]^d; :func:`uniform_log_prob` = −d log 2.
* **deterministic**: a point mass; it has no density, and whatever needs one (the KL of
  ``policy-regret``) refuses it.

KL between two squashed Gaussians with the same squashing is the KL of their pre-tanh
Gaussians (KL is invariant under a common bijection): :func:`gaussian_kl`, which is
``torch.distributions.kl_divergence`` of two diagonal normals. KL of the other kinds to a
squashed Gaussian has no closed form; :mod:`pplkit.label.scores` estimates it by sampling
with the functions above.

Functions that sample take the noise as an argument (ε, already drawn from the caller's
seeded stream) so that the random streams stay where the determinism rules put them, and
they accept numpy arrays or torch tensors alike, computing with the same library's
operations as the input — results are bit-for-bit those of the code they replaced.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import torch

# SB3's constant (stable_baselines3.common.distributions): epsilon of the tanh correction.
SB3_SQUASH_EPSILON = 1e-6
LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


def squashed_sample(mean: ArrayT, log_std: ArrayT, noise: ArrayT) -> ArrayT:
    """a = tanh(μ + exp(log σ) · ε), same shape as the (broadcast) inputs; numpy or torch in, same out."""
    if isinstance(mean, torch.Tensor):
        return torch.tanh(mean + log_std.exp() * noise)
    return np.tanh(mean + np.exp(log_std) * noise)


def squashed_log_prob(mean: torch.Tensor, log_std: torch.Tensor, unit_actions: torch.Tensor) -> torch.Tensor:
    """SB3's tanh-corrected Gaussian log-density of given actions in [−1, 1]: (B, A) in, (B,) out.

    The same float32 operations as ``SquashedDiagGaussianDistribution.log_prob(actions)``:
    u = atanh(clamp(a, ±(1 − eps))), Σ log N(u; μ, σ) − Σ log(1 − a² + 1e-6). SB3 clamps a near
    ±1, so a saturated action scores about −53 per dimension instead of −inf.
    """
    eps = torch.finfo(unit_actions.dtype).eps
    clamped = unit_actions.clamp(min=-1.0 + eps, max=1.0 - eps)
    u = 0.5 * (clamped.log1p() - (-clamped).log1p())
    std = log_std.exp()
    gauss = -((u - mean) ** 2) / (2 * std**2) - std.log() - LOG_SQRT_2PI
    correction = torch.log(1 - unit_actions**2 + SB3_SQUASH_EPSILON)
    return gauss.sum(dim=1) - correction.sum(dim=1)


def squashed_log_prob_of_noise(noise: torch.Tensor, log_std: torch.Tensor, unit_actions: torch.Tensor) -> torch.Tensor:
    """log π(a) of a sample a = tanh(μ + σ ε) whose noise ε is known, summed over the last axis.

    log N(μ + σε; μ, σ) = −ε²/2 − log σ − log √(2π) needs no atanh, so it is exact where a is
    saturated in float32: Σ_d [−ε_d²/2 − log σ_d − log √(2π)] − Σ_d log(1 − a_d² + 1e-6), as
    SB3's ``log_prob_from_params``. ``noise`` and ``unit_actions`` share a shape; ``log_std``
    broadcasts against them.
    """
    return ((-0.5 * noise**2 - log_std - LOG_SQRT_2PI).sum(dim=-1)
            - torch.log(1 - unit_actions**2 + SB3_SQUASH_EPSILON).sum(dim=-1))


def censored_sample(centre: ArrayT, sigma: float, noise: ArrayT) -> ArrayT:
    """a = clip(c + σ ε, −1, 1); numpy or torch in, same out (σ cast to the input's float32 first)."""
    if isinstance(centre, torch.Tensor):
        return torch.clamp(centre + float(np.float32(sigma)) * noise, -1.0, 1.0)
    return np.clip(centre + np.float32(sigma) * noise, -1.0, 1.0)


def censored_gaussian_log_prob(centre: np.ndarray, sigma: float, unit_actions: np.ndarray) -> np.ndarray:
    """Log-prob (B,) float64 of a = clip(centre + σ ε, −1, 1) under that censored Gaussian, [−1, 1] units.

    Per dimension: inside (−1, 1) the Gaussian log-density; at −1 the mass log Φ((−1 − c)/σ);
    at +1 the mass log Φ((c − 1)/σ). A mixed density/mass, as a likelihood of the logged action.
    """
    c = torch.as_tensor(np.asarray(centre, dtype=np.float64))
    a = torch.as_tensor(np.asarray(unit_actions, dtype=np.float64))
    z = (a - c) / sigma
    inside = -0.5 * z**2 - math.log(sigma) - LOG_SQRT_2PI
    at_low = torch.special.log_ndtr((-1.0 - c) / sigma)
    at_high = torch.special.log_ndtr((c - 1.0) / sigma)
    per_dim = torch.where(a <= -1.0, at_low, torch.where(a >= 1.0, at_high, inside))
    return per_dim.sum(dim=1).numpy()


def uniform_log_prob(act_dim: int) -> float:
    """log-density of U[−1, 1]^d: −d log 2."""
    return -act_dim * math.log(2.0)


def gaussian_kl(mean_p: np.ndarray, log_std_p: np.ndarray, mean_q: np.ndarray, log_std_q: np.ndarray) -> np.ndarray:
    """KL(N(μ_p, σ_p²) ‖ N(μ_q, σ_q²)) of diagonal Gaussians, summed over the last axis, float64.

    Σ_d [log σ_q − log σ_p + (σ_p² + (μ_p − μ_q)²) / (2 σ_q²) − 1/2], which is what
    ``torch.distributions.kl_divergence`` of the two normals gives (to 1e−15 relative; the
    tests check it). Written out in numpy so that stored scores keep their exact floats.
    Equal to the KL of the two tanh-squashed distributions (KL is invariant under a common
    bijection).
    """
    mp, lp, mq, lq = (np.asarray(v, dtype=np.float64) for v in (mean_p, log_std_p, mean_q, log_std_q))
    var_ratio = np.exp(2 * (lp - lq))
    return np.sum(lq - lp + 0.5 * (var_ratio + (mp - mq) ** 2 * np.exp(-2 * lq)) - 0.5, axis=-1)
