"""Behaviour policies: how an action is drawn for a batch of observations, and its exact log-prob.

Every behaviour kind of docs/RECORDING.md ("Behaviour kinds and what is stored") is one small
class with one job, SB3-style:
:meth:`BehaviourPolicy.act` takes a batch of observations ``obs (B, obs_dim)`` and either a
``torch.Generator`` of the caller's own or pre-drawn ``noise`` (what the recorder passes, so
that each episode has a random stream of its own), and returns a :class:`PolicyOutput`.
The recorder calls :meth:`~BehaviourPolicy.sample` per step and
:meth:`~BehaviourPolicy.score` once per episode on the stored arrays (same numbers,
fewer calls).

Units. ``actions`` are what is sent to ``env.step`` (env units, inside the action Box).
``log_prob`` is the log-density (nats) of that action *as sent*, so for a Box other than
[-1, 1] it includes the Jacobian of the affine map from the policy's [-1, 1] square:
``log p_env(a) = log p_unit(a_unit) - sum log((high - low) / 2)``. For Meta-World (Box
[-1, 1]) that term is 0 and the value equals SB3's own ``log_prob`` of the stored action (not
always of ``scale_action(action)``, which rounds actions next to ±1: docs/RECORDING.md). ``dist_mean`` and
``dist_log_std`` are the parameters of the Gaussian in the policy's [-1, 1] units: pre-tanh
for ``sac``, the centre tanh μ(s) and log σ_n for ``gaussian-noise``.

Kinds:

* ``sac`` — a = tanh(μ(s) + σ(s) ε), ε ~ N(0, I); log-prob = SB3's tanh-corrected density of
  the stored action (``SquashedDiagGaussianDistribution.log_prob``, same float32 math).
* ``gaussian-noise`` — CPL's rollout policy a = clip(tanh μ(s) + σ_n ε, −1, 1); log-prob of that
  censored Gaussian: per dimension the Gaussian log-density strictly inside (−1, 1) and the
  log Φ probability mass at a clipped bound.
* ``random`` — uniform in the Box; log-prob = −log volume; distribution parameters NaN.
* ``scripted`` — Meta-World's scripted expert with Gaussian action noise,
  a = clip(clip(π_s(s), −1, 1) + σ_n ε, −1, 1); the same censored-Gaussian log-prob as
  ``gaussian-noise``, around the clipped expert action.
* ``deterministic`` — tanh μ(s); no density (log-prob NaN, flagged by its kind).
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch

from pplkit.actions import ActionScaler
from pplkit.distributions import censored_gaussian_log_prob, censored_sample, squashed_log_prob, squashed_sample
from pplkit.envs import action_box
from pplkit.errors import PplkitError
from pplkit.record.numpy_actor import NumpyActor


class PolicyOutput(NamedTuple):
    """One batch of actions and their policy labels (numpy, B rows).

    Attributes:
        actions: (B, act_dim) float32, env units — what goes to ``env.step``.
        log_prob: (B,) float32, nats — log-density of ``actions``; NaN for ``deterministic``
            (``None`` from :meth:`BehaviourPolicy.sample` where :meth:`~BehaviourPolicy.score` computes it).
        dist_mean: (B, act_dim) float32 — Gaussian mean in [-1, 1] units (see module doc); NaN where none.
        dist_log_std: (B, act_dim) float32 — its log standard deviation; NaN where none.
    """

    actions: np.ndarray
    log_prob: np.ndarray | None
    dist_mean: np.ndarray
    dist_log_std: np.ndarray


class BehaviourPolicy(abc.ABC):
    """A behaviour-policy kind: batch of observations in, :class:`PolicyOutput` out.

    Two steps, so that a recorder pays for the log-prob once per episode instead of once per
    env step: :meth:`sample` draws actions and returns the distribution parameters (its
    ``log_prob`` is ``None`` where :meth:`score` computes it), and :meth:`score` turns stored
    (actions, parameters) into log-probs, a pure function of those arrays. :meth:`act` does
    both. ``noise_kind`` (``"normal"``, ``"uniform"`` or ``None``) says which noise
    :meth:`draw_noise` makes, so a recorder can draw it from per-episode generators.
    """

    kind: str = ""
    noise_kind: str | None = None

    def __init__(self, action_space: gym.Space) -> None:
        self.action_space = action_box(action_space)
        self.scaler = ActionScaler(self.action_space)
        self.act_dim = int(self.action_space.shape[0])

    def draw_noise(self, n: int, generator: torch.Generator) -> np.ndarray | None:
        """``n`` rows of this policy's noise, (n, act_dim) float32, or ``None`` if it uses none."""
        if self.noise_kind == "normal":
            return torch.randn((n, self.act_dim), generator=generator, dtype=torch.float32).numpy()
        if self.noise_kind == "uniform":
            return torch.rand((n, self.act_dim), generator=generator, dtype=torch.float32).numpy()
        return None

    def sample(self, obs: np.ndarray, generator: torch.Generator | None = None, noise: np.ndarray | None = None) -> PolicyOutput:
        """Actions and distribution parameters for ``obs (B, obs_dim)``; ``log_prob`` may be ``None``.

        Noise comes from ``noise`` (B, act_dim) if given, else is drawn from ``generator``.
        """
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2:
            raise ValueError(f"obs must be a batch (B, obs_dim), got shape {obs.shape}")
        if self.noise_kind is not None and noise is None:
            if generator is None:
                raise ValueError(f"a {self.kind} policy needs a torch.Generator (or pre-drawn noise)")
            noise = self.draw_noise(len(obs), generator)
        return self._sample(obs, noise)

    def act(self, obs: np.ndarray, generator: torch.Generator | None = None, noise: np.ndarray | None = None) -> PolicyOutput:
        """:meth:`sample` with the log-probs filled in: the full policy labels of one batch."""
        out = self.sample(obs, generator, noise)
        if out.log_prob is not None:
            return out
        return out._replace(log_prob=self.score(out.actions, out.dist_mean, out.dist_log_std))

    @abc.abstractmethod
    def _sample(self, obs: np.ndarray, noise: np.ndarray | None) -> PolicyOutput:
        """Kind-specific sampling from float32 ``obs`` and the drawn ``noise``."""

    def _drawn(self, noise: np.ndarray | None) -> np.ndarray:
        """``noise`` itself: :meth:`sample` draws it for every kind with a ``noise_kind``."""
        if noise is None:
            raise ValueError(f"a {self.kind} policy samples with noise (B, act_dim)")
        return noise

    @abc.abstractmethod
    def score(self, actions: np.ndarray, dist_mean: np.ndarray, dist_log_std: np.ndarray) -> np.ndarray:
        """Log-density (n,) float32 of env-unit ``actions (n, act_dim)`` given the stored parameters."""

    def log_prob(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Log-density (B,) float32 of given env-unit ``actions (B, act_dim)`` at ``obs``."""
        params = self._sample(np.asarray(obs, dtype=np.float32), np.zeros((len(obs), self.act_dim), np.float32))
        return self.score(np.asarray(actions, dtype=np.float32), params.dist_mean, params.dist_log_std)


def _nan(shape: tuple[int, ...]) -> np.ndarray:
    return np.full(shape, np.nan, dtype=np.float32)


class _ActorPolicy(BehaviourPolicy):
    """Shared part of the kinds built on an SB3 SAC actor: one batched forward for μ(s), log σ(s)."""

    def __init__(self, model: Any) -> None:
        actor = getattr(model, "actor", None)
        if actor is None or not hasattr(actor, "get_action_dist_params"):
            raise PplkitError(f"{type(model).__name__} is not an SB3 SAC model", "pass a stable_baselines3.SAC model")
        if getattr(actor, "use_sde", False):
            raise PplkitError("the SAC model uses gSDE exploration", "record with a model trained with use_sde=False")
        super().__init__(model.action_space)
        self.model = model
        self.actor = actor
        self.obs_dim = int(np.prod(model.observation_space.shape))
        # The recording loop's forward: numpy copies of the same weights, or None → SB3's own.
        self.numpy_actor = NumpyActor.from_sb3(actor)

    def dist_params(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pre-tanh mean and clamped log-std (B, act_dim) float32 for float32 ``obs (B, obs_dim)``.

        SB3's ``actor.get_action_dist_params`` (one forward for the whole batch), evaluated by
        :class:`pplkit.record.numpy_actor.NumpyActor` where it covers the actor (equal to float32
        rounding, and faster inside the recording loop), else by SB3 itself.
        """
        if obs.shape[1] != self.obs_dim:
            raise PplkitError(
                f"observations have {obs.shape[1]} dimensions, the SAC model expects {self.obs_dim}",
                "record on the environment the model was trained on",
            )
        if self.numpy_actor is not None:
            return self.numpy_actor(obs)
        with torch.inference_mode():
            mean, log_std, _ = self.actor.get_action_dist_params(torch.from_numpy(obs))
        return mean.numpy(), log_std.numpy()


class SACPolicy(_ActorPolicy):
    """``sac``: a sample of the checkpoint's squashed Gaussian, with SB3's log-density of it."""

    kind = "sac"
    noise_kind = "normal"

    def _sample(self, obs: np.ndarray, noise: np.ndarray | None) -> PolicyOutput:
        mean, log_std = self.dist_params(obs)
        unit = squashed_sample(mean, log_std, self._drawn(noise)).astype(np.float32)
        return PolicyOutput(self.scaler.unscale(unit), None, mean, log_std)

    def score(self, actions: np.ndarray, dist_mean: np.ndarray, dist_log_std: np.ndarray) -> np.ndarray:
        """SB3's squashed-Gaussian log-density of the stored ``actions`` (env units, Jacobian included).

        The action is scored as stored (float32, env units), not via the pre-tanh sample,
        so the label equals what anyone recomputes from the file.
        """
        unit = torch.from_numpy(np.ascontiguousarray(self.scaler.scale(actions)))
        with torch.inference_mode():
            lp = squashed_log_prob(torch.from_numpy(np.ascontiguousarray(dist_mean, dtype=np.float32)),
                                       torch.from_numpy(np.ascontiguousarray(dist_log_std, dtype=np.float32)), unit)
        return (lp.numpy() - np.float32(self.scaler.log_jacobian)).astype(np.float32)


class _CensoredGaussianPolicy(BehaviourPolicy):
    """a = clip(c(s) + σ_n ε, −1, 1) around a centre c(s) in [−1, 1]; its exact censored-Gaussian log-prob.

    Subclasses say what the centre is (:meth:`centre`); ``dist_mean`` stores c(s) and
    ``dist_log_std`` log σ_n, so a reader re-scores any action without the policy.
    """

    noise_kind = "normal"

    def _set_sigma(self, sigma: float) -> None:
        if not (np.isfinite(sigma) and sigma > 0):
            raise PplkitError(f"noise sigma must be positive, got {sigma}", "pass e.g. --noise 0.3 (CPL's value)")
        self.sigma = float(sigma)
        self.log_sigma = np.float32(math.log(self.sigma))

    @abc.abstractmethod
    def centre(self, obs: np.ndarray) -> np.ndarray:
        """c(s) (B, act_dim) float32 in [−1, 1] units."""

    def _sample(self, obs: np.ndarray, noise: np.ndarray | None) -> PolicyOutput:
        c = self.centre(obs)
        unit = censored_sample(c, self.sigma, self._drawn(noise)).astype(np.float32)
        actions = self.scaler.unscale(unit)
        # Clipped dimensions sit exactly on the bound in env units too, so a reader can tell
        # mass points from interior values by equality.
        actions = np.where(unit <= -1.0, self.scaler.low, np.where(unit >= 1.0, self.scaler.high, actions)).astype(np.float32)
        return PolicyOutput(actions, None, c, np.full_like(c, self.log_sigma))

    def score(self, actions: np.ndarray, dist_mean: np.ndarray, dist_log_std: np.ndarray) -> np.ndarray:
        """Censored-Gaussian log-prob of env-unit ``actions`` around centres ``dist_mean`` (σ_n is the policy's)."""
        actions = np.asarray(actions, dtype=np.float32)
        low, high = self.scaler.low, self.scaler.high
        unit = self.scaler.scale(actions).astype(np.float64)
        unit = np.where(actions <= low, -1.0, np.where(actions >= high, 1.0, unit))
        lp = censored_gaussian_log_prob(dist_mean, self.sigma, unit)
        if not self.scaler.unit:  # only interior dimensions carry the Jacobian; a mass point has none
            log_half = np.log((high.astype(np.float64) - low.astype(np.float64)) / 2.0)
            lp = lp - np.sum(np.where((unit > -1.0) & (unit < 1.0), log_half, 0.0), axis=1)
        return lp.astype(np.float32)

    def log_prob(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Log-prob of env-unit ``actions`` at ``obs``: the centre is recomputed."""
        obs = np.asarray(obs, dtype=np.float32)
        c = self.centre(obs)
        return self.score(actions, c, np.full_like(c, self.log_sigma))


class GaussianNoisePolicy(_ActorPolicy, _CensoredGaussianPolicy):
    """``gaussian-noise`` (CPL): a = clip(tanh μ(s) + σ_n ε, −1, 1); censored-Gaussian log-prob."""

    kind = "gaussian-noise"

    def __init__(self, model: Any, sigma: float = 0.3) -> None:
        self._set_sigma(sigma)
        super().__init__(model)

    def centre(self, obs: np.ndarray) -> np.ndarray:
        mean, _ = self.dist_params(obs)
        return np.tanh(mean).astype(np.float32)


class ScriptedPolicy(_CensoredGaussianPolicy):
    """``scripted``: a = clip(clip(π_s(s), −1, 1) + σ_n ε, −1, 1) around Meta-World's scripted expert π_s.

    The expert's gain-50 controller overshoots [−1, 1], so its action is clipped before the
    noise; the log-prob is the same censored Gaussian as ``gaussian-noise``'s, around that centre.
    """

    kind = "scripted"

    def __init__(self, task: str, action_space: gym.Space, sigma: float = 0.3) -> None:
        from pplkit.oracle.demos import scripted_policy

        self._set_sigma(sigma)
        super().__init__(action_space)
        self.task = task
        self.expert = scripted_policy(task)

    def centre(self, obs: np.ndarray) -> np.ndarray:
        from pplkit.oracle.demos import scripted_action

        obs = np.asarray(obs, dtype=np.float64)  # the expert reads positions off the observation
        unit = np.stack([scripted_action(self.expert, o) for o in obs])
        return self.scaler.scale(unit.astype(np.float32))


class DeterministicPolicy(_ActorPolicy):
    """``deterministic``: tanh μ(s); no density, so log-prob and distribution parameters are NaN."""

    kind = "deterministic"
    noise_kind = None

    def _sample(self, obs: np.ndarray, noise: np.ndarray | None) -> PolicyOutput:
        mean, _ = self.dist_params(obs)
        actions = self.scaler.unscale(np.tanh(mean))
        return PolicyOutput(actions, None, _nan(actions.shape), _nan(actions.shape))

    def score(self, actions: np.ndarray, dist_mean: np.ndarray, dist_log_std: np.ndarray) -> np.ndarray:
        """NaN: a point mass has no density."""
        return _nan((len(actions),))


class RandomPolicy(BehaviourPolicy):
    """``random``: uniform in the action Box; log-prob = −log volume of the Box."""

    kind = "random"
    noise_kind = "uniform"

    def __init__(self, action_space: gym.Space) -> None:
        super().__init__(action_space)
        if not self.scaler.bounded:
            raise PplkitError(f"action space {action_space} is unbounded", "a random policy needs finite Box bounds")
        low = self.scaler.low.astype(np.float64)
        high = self.scaler.high.astype(np.float64)
        self.neg_log_volume = np.float32(-np.sum(np.log(high - low)))

    def _sample(self, obs: np.ndarray, noise: np.ndarray | None) -> PolicyOutput:
        low, high = self.scaler.low, self.scaler.high
        actions = np.minimum(low + self._drawn(noise) * (high - low), high).astype(np.float32)
        return PolicyOutput(actions, None, _nan(actions.shape), _nan(actions.shape))

    def score(self, actions: np.ndarray, dist_mean: np.ndarray, dist_log_std: np.ndarray) -> np.ndarray:
        """−log volume inside the Box, −inf outside."""
        actions = np.asarray(actions, dtype=np.float32)
        inside = np.all((actions >= self.scaler.low) & (actions <= self.scaler.high), axis=1)
        return np.where(inside, self.neg_log_volume, -np.inf).astype(np.float32)

    def log_prob(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """−log volume inside the Box, −inf outside (independent of ``obs``)."""
        actions = np.asarray(actions, dtype=np.float32)
        return self.score(actions, _nan(actions.shape), _nan(actions.shape))


class CallablePolicy(BehaviourPolicy):
    """Any function ``fn(obs (B, obs_dim) float32) -> actions (B, act_dim)`` or a :class:`PolicyOutput`.

    ``kind`` labels it in the policy table (``deterministic`` by default). A function that
    returns bare actions gets NaN log-probs; a stochastic one should return a full
    :class:`PolicyOutput` and own its randomness (it is not given a generator).
    """

    noise_kind = None

    def __init__(self, fn: Callable[[np.ndarray], Any], action_space: gym.Space, kind: str = "deterministic") -> None:
        super().__init__(action_space)
        self.fn = fn
        self.kind = kind

    def _sample(self, obs: np.ndarray, noise: np.ndarray | None) -> PolicyOutput:
        out = self.fn(obs)
        if isinstance(out, PolicyOutput):
            return PolicyOutput(*(np.asarray(x, dtype=np.float32) for x in out))
        actions = np.asarray(out, dtype=np.float32).reshape(len(obs), self.act_dim)
        return PolicyOutput(actions, _nan((len(obs),)), _nan(actions.shape), _nan(actions.shape))

    def score(self, actions: np.ndarray, dist_mean: np.ndarray, dist_log_std: np.ndarray) -> np.ndarray:
        """NaN: a callable has no known density."""
        return _nan((len(actions),))

    def log_prob(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """NaN: a callable has no known density."""
        return _nan((len(actions),))


POLICY_CLASSES: dict[str, type[BehaviourPolicy]] = {
    "sac": SACPolicy,
    "gaussian-noise": GaussianNoisePolicy,
    "deterministic": DeterministicPolicy,
    "random": RandomPolicy,
    "scripted": ScriptedPolicy,
}


def format_sigma(sigma: float) -> str:
    """σ as it appears in policy ids: two decimals (``0.30``), more only where needed."""
    text = f"{sigma:.2f}"
    return text if float(text) == sigma else f"{sigma:.6g}"


def behaviour_policy_id(base_id: str, kind: str, sigma: float | None = None) -> str:
    """Stable id of a behaviour policy built from checkpoint ``base_id``.

    ``sac`` keeps the checkpoint id; ``gaussian-noise`` → ``<id>+gauss0.30``;
    ``deterministic`` → ``<id>+det``; ``random`` → ``random``; ``scripted`` (``base_id`` the
    task) → ``scripted-<task>+gauss0.30``.
    """
    if kind == "scripted":
        if sigma is None:
            raise ValueError("scripted ids need sigma")
        return f"scripted-{base_id}+gauss{format_sigma(sigma)}"
    if kind == "sac":
        return base_id
    if kind == "gaussian-noise":
        if sigma is None:
            raise ValueError("gaussian-noise ids need sigma")
        return f"{base_id}+gauss{format_sigma(sigma)}"
    if kind == "deterministic":
        return f"{base_id}+det"
    if kind == "random":
        return "random"
    raise PplkitError(f"unknown policy kind {kind!r}", f"use one of {', '.join(POLICY_CLASSES)}")


def make_policy(kind: str, model: Any = None, *, action_space: gym.Space | None = None, sigma: float = 0.3) -> BehaviourPolicy:
    """Build a policy of ``kind`` from an SB3 SAC ``model`` (or an ``action_space`` for ``random``)."""
    if kind == "random":
        space = action_space if action_space is not None else getattr(model, "action_space", None)
        if space is None:
            raise ValueError("a random policy needs an action space")
        return RandomPolicy(space)
    if kind == "sac":
        return SACPolicy(model)
    if kind == "gaussian-noise":
        return GaussianNoisePolicy(model, sigma)
    if kind == "deterministic":
        return DeterministicPolicy(model)
    raise PplkitError(f"unknown policy kind {kind!r}", f"use one of {', '.join(POLICY_CLASSES)}")
