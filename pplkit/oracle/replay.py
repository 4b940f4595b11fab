"""SB3's replay buffer with demonstrations that are never evicted and fill a fixed share of each batch,
and the SAC that can also clone them.

``install_demos(model, demos, share)`` gives a SAC model this buffer. ``sample(B)`` draws
``round(share · B)`` rows uniformly from the demonstrations and the other rows uniformly from
the online data (all rows from the demos while no online step is stored yet): RLPD's
symmetric sampling at ``share = 0.5``. The demos live beside SB3's ring buffer, so a full
buffer overwrites only online data. Indices come from numpy's global RNG, as SB3's own
sampling does: a seeded run is reproducible, and a resumed one (which restores that RNG)
equals an uninterrupted one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from pplkit.errors import PplkitError
from pplkit.oracle.demos import Demos

NLL_ACTION_LIMIT = 0.99  # demo actions clamped to ±this before tanh⁻¹ (tanh⁻¹ 0.99 ≈ 2.65)

# the fields SAC reads; SB3 2.7+ adds an optional n-step ``discounts`` (None: plain γ)
_FIELDS = ("observations", "actions", "next_observations", "dones", "rewards")


class DemoReplayBuffer(ReplayBuffer):
    """SB3 ``ReplayBuffer`` plus a fixed set of demonstration transitions (see the module doc).

    With an expert (:meth:`set_expert`) every stored online step also keeps the expert's action
    at its observation, ``expert_actions`` (buffer_size, n_envs, act_dim) float32 in [−1, 1]
    units, for DAgger-style cloning (:meth:`sample_expert_labels`).
    """

    demos: dict[str, torch.Tensor] | None = None
    demo_share: float = 0.0
    expert: Callable[[np.ndarray], np.ndarray] | None = None
    expert_actions: np.ndarray | None = None

    def set_expert(self, expert: Callable[[np.ndarray], np.ndarray]) -> None:
        """Label every online step with ``expert(obs)`` (obs (obs_dim,) → action (act_dim,) in [−1, 1]).

        The rows already stored (a resumed run's) are labelled now; later ones as they are added.
        """
        self.expert = expert
        self.expert_actions = np.zeros((self.buffer_size, self.n_envs, self.action_dim), dtype=np.float32)
        for i in range(self.size()):
            for e in range(self.n_envs):
                self.expert_actions[i, e] = expert(self.observations[i, e])

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: np.ndarray, done: np.ndarray,
            infos: list[dict[str, Any]]) -> None:
        """SB3's ``add``, and the expert's label of each env's observation at the same row."""
        if self.expert is not None and self.expert_actions is not None:
            rows = np.asarray(obs).reshape(self.n_envs, -1)
            for e in range(self.n_envs):
                self.expert_actions[self.pos, e] = self.expert(rows[e])
        super().add(obs, next_obs, action, reward, done, infos)

    def sample_expert_labels(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` online (observation, expert action) rows drawn uniformly (numpy's global RNG)."""
        assert self.expert_actions is not None and self.size() > 0
        idx = np.random.randint(0, self.size(), size=n)
        env = np.random.randint(0, self.n_envs, size=n)
        return self.to_torch(self.observations[idx, env].astype(np.float32)), self.to_torch(self.expert_actions[idx, env])

    def set_demos(self, demos: Demos, share: float) -> None:
        """Keep ``demos`` for the whole run and draw ``share`` of every batch from them."""
        if not 0.0 <= share < 1.0:
            raise PplkitError(f"demo share {share} is outside [0, 1)", "pass e.g. 0.5 (half of each batch)")
        self.demos = {
            "observations": torch.as_tensor(demos.observations, device=self.device),
            "actions": torch.as_tensor(demos.actions, device=self.device),
            "next_observations": torch.as_tensor(demos.next_observations, device=self.device),
            "dones": torch.as_tensor(demos.dones, device=self.device).reshape(-1, 1),
            "rewards": torch.as_tensor(demos.rewards, device=self.device).reshape(-1, 1),
        }
        self.demo_share = float(share)

    def n_demos(self) -> int:
        """Demonstration transitions held."""
        return 0 if self.demos is None else int(self.demos["rewards"].shape[0])

    def demo_rows(self, batch_size: int) -> int:
        """How many rows of a batch of ``batch_size`` come from the demonstrations."""
        if self.n_demos() == 0:
            return 0
        if self.size() == 0:
            return batch_size
        return int(round(self.demo_share * batch_size))

    def sample_demos(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` demonstration (observation, action) rows drawn uniformly (numpy's global RNG)."""
        assert self.demos is not None
        idx = torch.as_tensor(np.random.randint(0, self.n_demos(), size=n))
        return self.demos["observations"][idx], self.demos["actions"][idx]

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples:
        """``batch_size`` rows: the online ones first, then the demonstration ones."""
        n_demo = self.demo_rows(batch_size)
        if n_demo == 0:
            return super().sample(batch_size, env)
        assert self.demos is not None
        idx = torch.as_tensor(np.random.randint(0, self.n_demos(), size=n_demo))
        demo = {k: self.demos[k][idx] for k in _FIELDS}
        if n_demo == batch_size:
            return ReplayBufferSamples(**demo)
        online = super().sample(batch_size - n_demo, env)
        return ReplayBufferSamples(**{k: torch.cat([getattr(online, k), demo[k]]) for k in _FIELDS})


def install_demos(model: Any, demos: Demos, share: float) -> DemoReplayBuffer:
    """Swap ``model``'s replay buffer for a :class:`DemoReplayBuffer` of the same capacity and settings.

    The swap (rather than SB3's ``replay_buffer_class`` argument) keeps checkpoints stock SAC
    zips: SB3 saves its constructor arguments in every zip, and the demos would go with them.
    """
    old = model.replay_buffer
    buffer = DemoReplayBuffer(old.buffer_size, old.observation_space, old.action_space, device=old.device,
                              n_envs=old.n_envs, optimize_memory_usage=old.optimize_memory_usage,
                              handle_timeout_termination=old.handle_timeout_termination)
    buffer.set_demos(demos, share)
    model.replay_buffer = buffer
    return buffer


def install_expert(model: Any, expert_policy: Any) -> DemoReplayBuffer:
    """Give ``model``'s demo buffer the scripted ``expert_policy`` (Meta-World ``get_action``) as labeller.

    Its actions are clipped to the env's box and mapped to [−1, 1] units, like the demos'.
    """
    from pplkit.oracle.demos import scripted_action, to_unit_actions

    buffer = model.replay_buffer
    if not isinstance(buffer, DemoReplayBuffer):
        raise PplkitError("expert labels need the demonstrations' replay buffer", "pass --demos scripted:N")
    space = model.action_space
    low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)

    def expert(obs: np.ndarray) -> np.ndarray:
        action = np.clip(scripted_action(expert_policy, np.asarray(obs, dtype=np.float64)), low, high)
        return to_unit_actions(action, low, high)

    buffer.set_expert(expert)
    return buffer


class DemoSAC(SAC):
    """SB3 SAC with an optional behaviour-cloning step on the demonstrations after each gradient step.

    With ``demo_bc = w > 0`` every SAC gradient step is followed by one actor step on
    w · λ · L(s, a_demo) over as many demonstration rows as the batch drew, with
    λ = E|Q(s, a_demo)| (detached): TD3+BC's normalisation, which keeps the cloning term on
    the scale of the critic's values whatever the task's reward scale (TD3+BC's 2.5 is
    w = 0.4). L is chosen by ``demo_bc_loss``:

    - ``"mse"``: ‖tanh μ(s) − a_demo‖², summed over action dimensions (TD3+BC's). It moves
      the mean only; σ stays where SAC's entropy target puts it.
    - ``"nll"``: −log π(a_demo | s) / dim(A) of the squashed Gaussian, with the demo actions
      pulled inside ±:data:`NLL_ACTION_LIMIT` first (the scripted expert's clipped actions sit
      on ±1, where tanh⁻¹ is infinite). Its optimum σ is the per-dimension residual |a − μ|,
      so where the demos are precise the *sampled* policy is precise too — the policy pplkit
      records — not only tanh μ.
    - ``"mse+nll"``: their sum: the squared error anchors the mean with a pull that does not
      fade while σ is still large (the NLL's pull on μ scales with 1/σ²), the NLL sets σ.

    With an expert on the buffer (``--expert-labels``, :func:`install_expert`) the cloning
    step also draws as many online rows, each with the expert's action at its observation
    (DAgger's relabelling): the demos show only the expert's own states, these show what it
    would do where the policy went.

    With ``w = 0`` (default) it is SB3's SAC, step for step.
    """

    demo_bc: float = 0.0
    demo_bc_loss: str = "mse"

    def _bc_loss(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Per-row cloning loss L(s, a_demo), shape (rows,)."""
        loss = obs.new_zeros(len(obs))
        if "nll" in self.demo_bc_loss:
            mean, log_std, _ = self.actor.get_action_dist_params(obs)
            # pplkit's SAC never uses gSDE: its action distribution is the squashed diagonal Gaussian
            dist = cast(SquashedDiagGaussianDistribution, self.actor.action_dist).proba_distribution(mean, log_std)
            target = act.clamp(-NLL_ACTION_LIMIT, NLL_ACTION_LIMIT)
            loss = loss - dist.log_prob(target) / act.shape[1]
        if "mse" in self.demo_bc_loss:
            loss = loss + ((self.actor(obs, deterministic=True) - act) ** 2).sum(dim=1)
        return loss

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        buffer = self.replay_buffer
        if self.demo_bc <= 0 or not isinstance(buffer, DemoReplayBuffer) or buffer.n_demos() == 0:
            return
        rows = max(1, buffer.demo_rows(batch_size))
        labelled = buffer.expert_actions is not None and buffer.size() > 0
        for _ in range(gradient_steps):
            obs, act = buffer.sample_demos(rows)
            if labelled:  # DAgger: as many online rows, with the expert's action where the policy went
                obs_on, act_on = buffer.sample_expert_labels(rows)
                obs, act = torch.cat([obs, obs_on]), torch.cat([act, act_on])
            with torch.no_grad():
                scale = torch.cat(self.critic(obs, act), dim=1).abs().mean()
            loss = self.demo_bc * scale * self._bc_loss(obs, act).mean()
            self.actor.optimizer.zero_grad()
            loss.backward()
            self.actor.optimizer.step()
        self.logger.record("train/demo_bc_loss", float(loss.item()))
