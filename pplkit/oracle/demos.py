"""Demonstrations for oracle training: scripted-policy or recorded episodes kept in the replay buffer.

SAC from scratch needs > 150,000 steps on most Meta-World tasks here; with a few expert
episodes kept in the replay buffer for the whole run and a fixed share of every minibatch
drawn from them (RLPD's "symmetric sampling": half demos, half online data), drawer-open-v3
reached full success in ≈ 28,000 steps (docs/ORACLE.md, "Demonstrations").

Two sources:

* ``scripted[:N]`` — N episodes of Meta-World's own scripted expert for the task
  (``metaworld.policies.ENV_POLICY_MAP``). Its raw actions have gain 50 and leave [−1, 1]
  (86% of them do), so they are clipped first; a noisy episode then adds Gaussian noise
  σ ε and clips again: a = clip(clip(π_s(s), −1, 1) + σ ε, −1, 1). The episodes are split
  evenly over the noise levels (default σ ∈ {0, 0.3}: half clean, half noisy).
* ``ROLLOUTS.h5`` — every episode of a pplkit rollouts file of the same environment, so a
  Gymnasium task without a scripted expert can use demonstrations too.

Transitions are stored as SB3 stores them: actions in the policy's [−1, 1] units, ``dones``
only for true terminations (a time-limit end is not a termination, so the critic bootstraps
through it, as SB3 does for online data with ``handle_timeout_termination``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.envs import EnvDescription, action_box, make_env
from pplkit.episodes import run_episodes
from pplkit.errors import PplkitError

DEMO_SEED_OFFSET = 30_000  # demo episodes: env seeded seed + 30_000, noise rng likewise
DEFAULT_DEMO_NOISE = (0.0, 0.3)
DEFAULT_DEMO_SHARE = 0.5
DEMO_BC_LOSSES = ("mse", "nll", "mse+nll")  # DemoSAC's cloning losses (pplkit.oracle.replay)
DEFAULT_SCRIPTED_EPISODES = 20


@dataclasses.dataclass(frozen=True)
class DemoSource:
    """What ``--demos`` names: ``scripted`` with an episode count, or a rollouts file."""

    kind: str  # "scripted" or "rollouts"
    episodes: int | None = None  # scripted episodes (None for rollouts: all of the file's)
    path: str | None = None

    def describe(self) -> str:
        """The option as typed back (``scripted:20`` or the path)."""
        return f"scripted:{self.episodes}" if self.kind == "scripted" else str(self.path)


def parse_demos(text: str) -> DemoSource:
    """Parse ``scripted``, ``scripted:N`` or a path to a rollouts ``.h5`` file; raises PplkitError."""
    text = str(text).strip()
    if text == "scripted" or text.startswith("scripted:"):
        count = text.partition(":")[2] or str(DEFAULT_SCRIPTED_EPISODES)
        try:
            episodes = int(count)
        except ValueError:
            raise PplkitError(f"demos {text!r}: {count!r} is not a number of episodes", "write it like scripted:20") from None
        if episodes <= 0:
            raise PplkitError(f"demos {text!r} asks for {episodes} episodes", "write it like scripted:20")
        return DemoSource("scripted", episodes=episodes)
    if not text:
        raise PplkitError("empty --demos", "pass scripted:N or a rollouts .h5 file")
    return DemoSource("rollouts", path=text)


def scripted_policy(task: str) -> Any:
    """Meta-World's scripted expert for ``task`` (an object with ``get_action(obs)``); raises PplkitError."""
    try:
        from metaworld.policies import ENV_POLICY_MAP
    except ImportError as exc:  # pragma: no cover - metaworld is a dependency
        raise PplkitError("Meta-World's scripted policies cannot be imported", "pip install metaworld") from exc
    if task not in ENV_POLICY_MAP:
        raise PplkitError(f"no scripted policy for {task!r}", "scripted demos exist for Meta-World v3 tasks; "
                          "pass a rollouts file (--demos ROLLOUTS.h5) for other environments")
    policy_class: Any = ENV_POLICY_MAP[task]  # typed as the abstract Policy; each value is a concrete subclass
    return policy_class()


def scripted_action(policy: Any, obs: np.ndarray) -> np.ndarray:
    """The expert's action clipped to [−1, 1] (its gain-50 controller overshoots), float64 (act_dim,)."""
    import warnings

    with warnings.catch_warnings():  # "Constant(s) may be too high": known and handled by the clip
        warnings.simplefilter("ignore", UserWarning)
        raw = policy.get_action(obs)
    return np.clip(np.asarray(raw, dtype=np.float64), -1.0, 1.0)


@dataclasses.dataclass
class Demos:
    """Demonstration transitions, flat (``N`` rows), in SB3's replay-buffer units.

    Attributes:
        observations, next_observations: (N, obs_dim) float32.
        actions: (N, act_dim) float32 in the policy's [−1, 1] units.
        rewards: (N,) float32.
        dones: (N,) float32, 1 only where the episode terminated (not at time limits).
        episode_success: (E,) bool, episode_noise: (E,) float64 (NaN for recorded episodes).
        meta: what zoo.json records (source, episodes, noise, seed, success rate, steps).
    """

    observations: np.ndarray
    next_observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    episode_success: np.ndarray
    episode_noise: np.ndarray
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.rewards.shape[0])


def collect_scripted_demos(desc: EnvDescription, episodes: int, noise: tuple[float, ...] = DEFAULT_DEMO_NOISE,
                           seed: int = 0) -> Demos:
    """Run ``episodes`` episodes of the task's scripted expert, split evenly over ``noise`` levels.

    Episode k uses σ = noise[k * len(noise) // episodes]; the env is seeded ``seed``
    (its goal sequence) and the noise comes from ``numpy.random.default_rng(seed)``. Episodes
    run to the env's time limit (no stop at success: the expert's post-success steps show the
    critic that success is kept).
    """
    if not noise or any(not np.isfinite(s) or s < 0 for s in noise):
        raise PplkitError(f"demo noise {noise!r} must be σ ≥ 0 values", "write it like 0,0.3")
    expert = scripted_policy(desc.env_id)  # raises outside Meta-World: no scripted expert there
    env = make_env(desc.with_seed(seed))
    rng = np.random.default_rng(seed)
    sigmas = [float(noise[k * len(noise) // episodes]) for k in range(episodes)]
    obs_l, next_l, act_l, rew_l, done_l = [], [], [], [], []

    def act(obs: np.ndarray, episode: np.ndarray) -> np.ndarray:
        action = scripted_action(expert, obs[0])
        sigma = sigmas[int(episode[0])]
        if sigma > 0:
            action = np.clip(action + sigma * rng.standard_normal(action.shape), -1.0, 1.0)
        return action[None]

    def keep(k: int, obs: np.ndarray, action: np.ndarray, nxt: np.ndarray, reward: float, term: bool, trunc: bool,
             info: dict) -> None:
        obs_l.append(obs)
        next_l.append(nxt)
        act_l.append(action)
        rew_l.append(reward)
        done_l.append(term)

    try:
        stats = run_episodes([env], episodes, act, lambda i, k: env.reset()[0], on_step=keep)
    finally:
        env.close()
    succ, sig = stats.successes, sigmas
    box = action_box(env.action_space)
    low, high = box.low, box.high
    demos = Demos(
        observations=np.asarray(obs_l, dtype=np.float32),
        next_observations=np.asarray(next_l, dtype=np.float32),
        actions=to_unit_actions(np.asarray(act_l, dtype=np.float64), low, high),
        rewards=np.asarray(rew_l, dtype=np.float32),
        dones=np.asarray(done_l, dtype=np.float32),
        episode_success=np.asarray(succ, dtype=bool),
        episode_noise=np.asarray(sig, dtype=np.float64),
    )
    demos.meta = {"source": f"scripted:{episodes}", "policy": type(expert).__name__, "episodes": int(episodes),
                  "noise": [float(s) for s in noise], "env_seed": int(seed), "noise_seed": int(seed),
                  "steps": len(demos), "success_rate": float(demos.episode_success.mean())}
    return demos


def demos_from_rollouts(path: Path | str, desc: EnvDescription) -> Demos:
    """Every episode of a pplkit rollouts file as demonstrations; its env must be ``desc``'s."""
    from pplkit.storage.checksums import file_sha256
    from pplkit.storage.rollouts import read_rollouts

    path = Path(path)
    if not path.is_file():
        raise PplkitError(f"demos file {path} does not exist", "pass scripted:N or a rollouts .h5 file from pplkit record")
    r = read_rollouts(path)
    if r.env.env_id != desc.env_id:
        raise PplkitError(f"demos file {path} holds {r.env.env_id} episodes, training is on {desc.env_id}",
                          "record demonstrations on the training env")
    obs = np.asarray(r.observations, dtype=np.float32)
    nxt = np.empty_like(obs)
    nxt[:-1] = obs[1:]
    ends = r.episode_offset + r.episode_length - 1  # the last row of each episode: its final observation
    nxt[ends] = np.asarray(r.final_observation, dtype=np.float32)
    space = action_box(r.action_space)
    demos = Demos(
        observations=obs,
        next_observations=nxt,
        actions=to_unit_actions(np.asarray(r.actions, dtype=np.float64), space.low, space.high),
        rewards=np.asarray(r.rewards, dtype=np.float32),
        dones=np.asarray(r.terminations, dtype=np.float32),
        episode_success=np.asarray(r.episode_success, dtype=bool),
        episode_noise=np.full(r.n_episodes, np.nan),
    )
    demos.meta = {"source": str(path), "sha256": file_sha256(path), "episodes": int(r.n_episodes), "steps": len(demos),
                  "policies": r.policy_ids(), "success_rate": float(demos.episode_success.mean()) if r.has_success else None}
    return demos


def to_unit_actions(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Env-unit actions → SB3's [−1, 1] units (what ``policy.scale_action`` does), float32."""
    return (2.0 * (actions - low) / (high - low) - 1.0).astype(np.float32)
