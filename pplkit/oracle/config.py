"""The configs of ``pplkit oracle``: :class:`TrainConfig` (train) with how the command line and a TOML file make one; :class:`EvalConfig`.

:class:`TrainConfig` declares every option with its range (:func:`pplkit.options.option`)
and checks, when built, first the ranges and then its cross-field rules
(:meth:`TrainConfig.check_rules`). :func:`load_config_file` reads a TOML config (keys as
the options, optionally under ``[oracle]``); :func:`train_options` lays the command line's
options over it. The config's JSON form (:meth:`TrainConfig.to_dict`) is what ``run.json``
and ``zoo.json`` store, and :meth:`TrainConfig.from_dict` reads it back on ``--resume``.

Nothing here imports torch, Stable-Baselines3 or gymnasium: ``pplkit oracle … --help`` lists
these options without loading them (the runs that need them import them where they start).
``EvalConfig`` is re-exported by :mod:`pplkit.oracle.evaluate`; ``pplkit oracle refit``'s
:class:`pplkit.oracle.refit.RefitConfig` sits in a module that is torch-free too.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from pplkit.envs import EnvDescription, describe_env, has_success_signal
from pplkit.errors import PplkitError
from pplkit.options import CheckedConfig, option, options_from_mapping
from pplkit.oracle.demos import DEFAULT_DEMO_NOISE, DEFAULT_DEMO_SHARE, DEMO_BC_LOSSES, parse_demos, scripted_policy
from pplkit.oracle.milestones import parse_milestones
from pplkit.sizes import check_memory

DEFAULT_HELDOUT_EPISODES = 400  # ±0.025 (one s.e.) at a 50% rate: a ±0.05 target is then a 2-s.e. test
DEFAULT_SUCCESS_MILESTONES = (0.2, 0.5, 1.0)
SB3_DEFAULT_BUFFER = 1_000_000


@dataclasses.dataclass(frozen=True)
class TrainConfig(CheckedConfig):
    """Options of ``pplkit oracle train`` (the TOML config file uses the same keys), checked once, when built.

    Building one checks every option's declared range, then the rules that tie them
    together (:meth:`check_rules`): a config that exists is one :func:`pplkit.oracle.train.train_oracle`
    can run, so nothing downstream checks it again.

    Attributes:
        env: Meta-World v3 task (``button-press-v3``) or Gymnasium id (``Pendulum-v1``).
        steps: total environment steps to train.
        seed: seeds SB3 (torch, numpy, random), the training env, and the evaluation envs.
        net: hidden layer sizes of actor and critics (SB3 SAC default 256,256).
        lr: Adam learning rate (SB3 default 3e-4).
        batch_size: SAC minibatch (SB3 default 256).
        buffer_size: replay capacity; ``None`` = min(SB3's 1e6, steps), which never evicts
            and so trains exactly like 1e6 while keeping resume checkpoints small.
        learning_starts: random-action steps before learning (SB3 default 100).
        milestones: thresholds to keep checkpoints at (success rates in (0, 1] or returns);
            ``None`` = 0.2,0.5,1.0 on envs with success, none otherwise.
        eval_every: steps between evaluations.
        eval_episodes: episodes per screening evaluation.
        confirm_episodes: episodes to confirm a milestone candidate and to measure the oracle
            (0 = trust the screening value).
        max_episode_steps: time limit (``None`` = the env's own; Meta-World 500).
        checkpoint_every: steps between resume checkpoints.
        save_buffer: save the replay buffer with resume checkpoints (exact resume).
        deterministic_eval: evaluate tanh μ(s) instead of the stochastic policy.
        threads: torch CPU threads while training. 1 by default: at these network sizes more
            threads gain little, and on a busy machine OpenMP barrier waits made 2 threads
            run over 10× slower than 1 (measured here).
        demos: ``scripted[:N]`` (Meta-World's scripted expert, N episodes) or a rollouts
            ``.h5`` file: demonstrations kept in the replay buffer for the whole run
            (:mod:`pplkit.oracle.demos`); ``None`` = none.
        demo_noise: σ of the Gaussian action noise of scripted demos; episodes are split
            evenly over the values (default 0 and 0.3: half clean, half noisy).
        demo_share: fraction of every minibatch drawn from the demos (0.5: RLPD's symmetric
            sampling).
        demo_bc: weight of a behaviour-cloning actor step on the demos after each SAC step
            (:class:`pplkit.oracle.replay.DemoSAC`; 0 = plain SAC).
        demo_bc_loss: ``"mse"`` (squared error of tanh μ, TD3+BC's) or ``"nll"`` (negative
            log-likelihood of the demo actions under the squashed Gaussian, which also
            shrinks σ where the demos are precise: the sampled policy is what is recorded).
        expert_labels: label every online transition with the scripted expert's action at its
            observation (computed once, when the step is stored) and let the cloning step draw
            as many rows from the online data as from the demos: DAgger's relabelling (Ross et
            al., 2011). The demos show the expert's states only; these labels show what it
            would do where the policy itself went, e.g. after a failed grasp.
        oracle_bar: confirmed success rate the oracle must reach (envs with success).
        milestone_tolerance: a milestone is on target when its rate is within this of the
            target (envs with success): its confirmed rate when it is chosen, its held-out
            rate when it is checked.
        heldout_episodes: episodes of the held-out check of every chosen checkpoint (0 = no
            check; ``None`` = 400 on envs with a success signal, none otherwise); where a
            check misses, the next candidate by confirmed rate is checked on a fresh block,
            up to 3 (:func:`pplkit.oracle.milestones.verify_on_heldout`).
        dense_every: steps between extra checkpoints saved without evaluation, screened
            only where the learning curve jumps over a target; ``None`` = eval_every // 2 on
            envs with success, 0 = none.
        dense_until: the last step at which a dense checkpoint is saved (``None`` = the whole
            run). Sub-bar milestones are crossed early; past them dense checkpoints only fill
            the disk (3.5 MB each: every 10 steps over 50,000 steps is 17 GB).
        early_stop: stop once a checkpoint's confirmed success reaches ``oracle_bar`` plus two
            standard errors (:func:`pplkit.oracle.milestones.stop_level`; envs with success; the
            steps budget is then an upper bound).
        min_steps: train at least this many steps before an early stop: the oracle's critic
            labels the data, and a few thousand steps fit an actor long before its critic.
        fused_adam: torch's fused Adam kernel instead of its per-tensor loop (the same update
            to float rounding; the optimizer steps were 18 % of a training step here and
            run ≈ 3× faster fused). Off by default so recorded commands retrain bit for bit.
        target_entropy: SAC's entropy target (``None`` = SB3's −dim(A)). Lower it where the
            recorded (stochastic) policy must be precise: on bin-picking-v3 a checkpoint
            succeeded 0.95 with tanh μ(s) but 0.65 sampled at the default target.
    """

    env: str = option(help="Meta-World v3 task or Gymnasium id.", cli=False, aliases=("task",))
    steps: int = option(help="Environment steps to train (on --resume: a new, larger total).", positive=True,
                        hint="pass a number ≥ 1, e.g. --steps 100000")
    seed: int = option(0, help="Seed of SB3, the training env and the eval envs [0].", seed=True)
    net: tuple[int, ...] = option((256, 256), help="Hidden layer sizes of actor and critics [256,256].", positive=True,
                                  hint="write the layer sizes like 256,256")
    lr: float = option(3e-4, help="Learning rate [3e-4, SB3 default].", positive=True, hint="SB3's default is 3e-4")
    batch_size: int = option(256, help="Minibatch size [256].", positive=True)
    buffer_size: int | None = option(None, help="Replay capacity (default min(1e6, steps), which never evicts).",
                                     positive=True)
    learning_starts: int = option(100, help="Random-action steps before learning [100].", low=0)
    milestones: tuple[float, ...] | None = option(
        None, help="Thresholds to keep checkpoints at: success rates in (0,1] [0.2,0.5,1.0], or returns for envs "
                   "without success.")
    eval_every: int = option(5_000, help="Steps between evaluations [5000].", positive=True)
    eval_episodes: int = option(20, help="Episodes per evaluation [20].", positive=True)
    confirm_episodes: int = option(
        100, help="Episodes to confirm a milestone candidate and measure the oracle [100].", low=0)
    max_episode_steps: int | None = option(
        None, help="Episode time limit (default the env's own; Meta-World 500).", positive=True)
    checkpoint_every: int = option(10_000, help="Steps between resume checkpoints [10000].", positive=True)
    save_buffer: bool = option(True, help="Save the replay buffer with resume checkpoints (default: save).")
    deterministic_eval: bool = option(
        False, help="Evaluate tanh(mu) instead of the sampled policy (default: stochastic, as recorded).",
        off_flag="--stochastic-eval")
    threads: int = option(1, help="Torch CPU threads for training (default 1, robust on a busy machine).", positive=True)
    demos: str | None = option(
        None, help="Demonstrations kept in the replay buffer: scripted[:N] (Meta-World's scripted expert, N episodes "
                   "[20]) or a rollouts .h5 file.")
    demo_noise: tuple[float, ...] = option(
        DEFAULT_DEMO_NOISE, help="Action-noise σ of scripted demos; episodes split evenly over them [0,0.3].", low=0,
        hint="write the σ values like 0,0.3")
    demo_share: float = option(DEFAULT_DEMO_SHARE, help="Fraction of every minibatch drawn from the demos [0.5].", low=0,
                               high=1, high_open=True, hint="0.5 draws half of each batch from the demos")
    demo_bc: float = option(0.0, help="Weight of a behaviour-cloning actor step on the demos after each SAC step "
                                      "[0: plain SAC].", low=0, hint="0 is plain SAC")
    demo_bc_loss: str = option(
        "mse", help="Cloning loss: mse (tanh mu, TD3+BC), nll (log-likelihood: also shrinks sigma where demos are "
                    "precise) or mse+nll [mse].", choices=DEMO_BC_LOSSES,
        hint="mse clones tanh μ; nll the whole squashed Gaussian")
    expert_labels: bool = option(
        False, help="Label every online step with the scripted expert's action too and clone it there (DAgger-style; "
                    "needs --demos scripted:N and --demo-bc).")
    oracle_bar: float = option(0.95, help="Confirmed success the oracle must reach [0.95].", low=0, low_open=True, high=1,
                               hint="the default is 0.95")
    milestone_tolerance: float = option(0.05, help="A milestone is on target within ± this [0.05].", low=0, high=1,
                                        high_open=True, hint="the default is 0.05")
    heldout_episodes: int | None = option(
        None, help="Episodes of the held-out check of each chosen checkpoint [400 on envs with success; 0 = none].",
        low=0, hint="the default is 400 where the env has a success signal; 0 skips the check")
    dense_every: int | None = option(
        None, help="Steps between extra checkpoints, screened only where success jumps over a target [eval-every/2; "
                   "0 = none].", low=0, hint="0 turns dense checkpoints off")
    dense_until: int | None = option(
        None, help="The last step at which a dense checkpoint is saved [the whole run].", low=1,
        hint="give a step, or leave it out for the whole run")
    early_stop: bool = option(True, help="Stop once a checkpoint confirms two standard errors over the oracle bar "
                                         "(default: stop).")
    min_steps: int = option(0, help="Steps to train before an early stop, so the oracle's critic matures [0].", low=0,
                            hint="0 allows an early stop at any step")
    fused_adam: bool = option(
        False, help="torch's fused Adam kernel (≈ 3× faster optimizer steps; default: SB3's per-tensor loop).",
        off_flag="--loop-adam")
    target_entropy: float | None = option(
        None, help="SAC's entropy target (default SB3's −dim(A)); lower it for tasks that need precise sampled actions.")

    def to_dict(self) -> dict[str, Any]:
        """JSON form (tuples as lists)."""
        d = dataclasses.asdict(self)
        d["net"] = list(self.net)
        d["milestones"] = None if self.milestones is None else list(self.milestones)
        d["demo_noise"] = list(self.demo_noise)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "config") -> TrainConfig:
        """Build from a dict with option names as keys (``-`` or ``_``); ``task`` means ``env``."""
        return cls(**normalize_options(data, where))

    def check_rules(self) -> None:
        """The cross-field rules: the env exists; demonstrations, cloning and expert labels fit together
        (a scripted expert exists for the env, a demos file exists); the milestones suit the env's metric;
        the replay buffer and the networks fit in memory. Raises :class:`PplkitError`."""
        desc = self.description()
        if self.demo_bc > 0 and self.demos is None:
            raise PplkitError("demo-bc needs demonstrations", "pass --demos scripted:N (or a rollouts file)")
        source = parse_demos(self.demos) if self.demos is not None else None
        if self.expert_labels and (self.demo_bc <= 0 or source is None or source.kind != "scripted"):
            raise PplkitError("expert-labels needs a scripted expert and a cloning weight",
                              "pass --demos scripted:N --demo-bc 0.4 with --expert-labels")
        if source is not None:
            if source.kind == "scripted":
                scripted_policy(desc.env_id)  # raises where the env has no scripted expert
            elif not Path(source.path or "").is_file():
                raise PplkitError(f"demos file {source.path} does not exist", "pass scripted:N or a rollouts .h5 file from pplkit record")
        _check_buffer_fits(self, desc)
        self.milestone_targets()

    def milestone_targets(self) -> tuple[float, ...]:
        """The thresholds checkpoints are kept at: :attr:`milestones` checked for the env's metric, or its defaults
        (0.2, 0.5, 1.0 on envs with a success signal, none otherwise)."""
        success = has_success_signal(self.description())
        if self.milestones is None:
            return DEFAULT_SUCCESS_MILESTONES if success else ()
        return parse_milestones(self.milestones, success_metric=success)

    def description(self) -> EnvDescription:
        """The env description of the training env (seeded with ``seed``)."""
        return describe_env(self.env, seed=self.seed, max_episode_steps=self.max_episode_steps)

    def effective_dense_every(self, success_metric: bool) -> int:
        """Steps between unevaluated checkpoints (0 = none)."""
        if self.dense_every is not None:
            return self.dense_every
        return self.eval_every // 2 if success_metric else 0

    def effective_heldout_episodes(self, success_metric: bool) -> int:
        """Held-out episodes per chosen checkpoint (:attr:`heldout_episodes`, resolved)."""
        if self.heldout_episodes is not None:
            return self.heldout_episodes
        return DEFAULT_HELDOUT_EPISODES if success_metric else 0

    def effective_buffer_size(self) -> int:
        """Replay capacity actually used."""
        return self.buffer_size if self.buffer_size is not None else min(SB3_DEFAULT_BUFFER, self.steps)


def normalize_options(data: dict[str, Any], where: str = "config", *, flags: bool = False) -> dict[str, Any]:
    """Checked ``TrainConfig`` keyword arguments of an options mapping (:func:`pplkit.options.options_from_mapping`)."""
    return options_from_mapping(TrainConfig, data, where, help_hint="see pplkit oracle train --help", flags=flags)


def load_config_file(path: Path) -> dict[str, Any]:
    """Read a TOML config (keys mirror the options; optionally under ``[oracle]``)."""
    path = Path(path)
    if not path.is_file():
        raise PplkitError(f"config file {path} does not exist", "pass a TOML file, e.g. --config oracle.toml")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise PplkitError(f"config file {path} is not valid TOML ({exc})", "fix the syntax") from exc
    if set(data) == {"oracle"} and isinstance(data["oracle"], dict):
        data = data["oracle"]
    return normalize_options(data, where=str(path))


def train_options(given: dict[str, Any], config_file: Path | None = None, *, resume: bool = False,
                  where: str = "the command line") -> tuple[TrainConfig | None, int | None]:
    """The config of a training from the command line's ``given`` options over a TOML ``config_file``.

    Options given on the command line win over the file's. A resumed run keeps its stored
    options: only ``steps`` (a new, larger total) may be given, and the config is ``None``.
    Returns the config and the step budget; raises :class:`PplkitError` (nothing written).
    """
    options: dict[str, Any] = load_config_file(config_file) if config_file is not None else {}
    options.update(normalize_options(given, where=where, flags=True))
    if resume:
        extra = sorted(k for k in options if k != "steps")
        if extra:
            raise PplkitError(f"--resume uses the run's stored options; got {', '.join('--' + k.replace('_', '-') for k in extra)}",
                              "pass only --out, --resume and optionally a larger --steps")
        return None, options.get("steps")
    if "env" not in options:
        raise PplkitError("no environment given", "pass --task META_WORLD_TASK or --env GYM_ID")
    if "steps" not in options:
        raise PplkitError("no step budget given", "pass --steps N, e.g. --steps 100000")
    return TrainConfig(**options), int(options["steps"])


def _check_buffer_fits(config: TrainConfig, desc: EnvDescription) -> None:
    """Refuse a replay buffer that cannot fit in memory (SB3 allocates it whole, then fills it)."""
    from pplkit.oracle.checkpoint import Architecture, env_spaces

    capacity = config.effective_buffer_size()
    if capacity <= 100_000 and max(config.net) <= 4096:  # at most a few hundred MB: not worth building an env
        return
    obs_space, act_space = env_spaces(desc)
    obs_dim, act_dim = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
    row = 4 * (2 * obs_dim + act_dim + 3)  # observations, next observations, actions, reward, done, timeout
    check_memory(f"a replay buffer of {capacity:,} transitions", float(capacity) * row,
                 "pass a smaller --buffer-size (the default min(1e6, steps) never evicts)")
    # The networks: weights, gradients and Adam's two moments, float32 (the critic targets have no optimizer).
    params = Architecture(pi=config.net, qf=config.net).parameter_count(obs_dim, act_dim)
    check_memory(f"a SAC of --net {','.join(map(str, config.net))} ({params:,} weights)", 16.0 * params,
                 "pass smaller layer sizes, e.g. --net 256,256")


# returns (float64), lengths (int64) and successes (bool) of each episode (pplkit.episodes.run_episodes)
EVAL_BYTES_PER_EPISODE = 17


@dataclasses.dataclass(frozen=True)
class EvalConfig(CheckedConfig):
    """The numbers of ``pplkit oracle eval``, with their ranges (the command line's option schema), checked when built."""

    episodes: int = option(20, positive=True, hint="pass a number ≥ 1", help="Episodes per policy.")
    seed: int = option(0, seed=True, help="Seed of the evaluation envs and action noise.")
    max_episode_steps: int | None = option(None, positive=True, hint="pass a number of steps ≥ 1",
                                           help="Episode time limit (default: the zoo's).")

    def check_rules(self) -> None:
        """Refuse a count of episodes whose results would not fit in memory (the ranges are checked before)."""
        check_memory(f"--episodes {self.episodes}", self.episodes * EVAL_BYTES_PER_EPISODE, "pass fewer --episodes, e.g. 20")
