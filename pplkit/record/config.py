"""The options of a recording (``pplkit record``, a recipe's ``[record]``), declared and checked once.

:class:`RecordConfig` carries its option schema (:mod:`pplkit.options`): the command's
options are generated from it and a recipe's section is checked by it. It is a
:class:`~pplkit.options.CheckedConfig`: built means valid (ranges, then the cross-field rules
of :meth:`RecordConfig.check_rules`), so :func:`pplkit.record.recorder.record_rollouts`, which
takes it whole, checks none of it again. :func:`resolve_behaviours` turns its policy keys
into behaviours, from a zoo or, without one, for an environment (``random`` and
``scripted`` need no zoo): the one place that rule lives, for the command and the build alike.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from pplkit.envs import EnvDescription, describe_env, make_env
from pplkit.errors import PplkitError
from pplkit.options import CheckedConfig, option
from pplkit.storage.chunking import COMPRESSION_NAMES, COMPRESSIONS, compression_or_none
from pplkit.storage.rollouts import POLICY_KINDS

DEFAULT_NOISE = 0.3  # σ of CPL's rollout noise (gaussian-noise) and of the scripted expert's


@dataclasses.dataclass(frozen=True)
class RecordConfig(CheckedConfig):
    """Every option of ``pplkit record`` (docs/RECORDING.md) but its inputs (zoo, environment) and output.

    Attributes:
        policies: zoo ids or aliases (``oracle``, ``0.5``, ``sr0.50``), ``random`` (uniform
            actions) or ``scripted`` (Meta-World's scripted expert with ``noise``).
        kind: behaviour kind of the zoo policies (``sac``, ``gaussian-noise``, ``deterministic``;
            ``scripted`` = only the scripted expert).
        noise: σ of ``gaussian-noise`` and of the scripted expert (``None`` = 0.3, CPL's).
        episodes, steps: per policy, exactly one of them (``steps``: the fewest whole
            episodes with at least that many steps).
        seed: seed of every random stream (env seeds, policy noise).
        max_episode_steps: time limit (``None`` = the env's own).
        num_envs: envs stepped together, one batched policy forward per step.
        compression: HDF5 compression of the file (``None``, ``gzip``, ``lzf``).
        sim_state: store each step's simulator state (MuJoCo envs).

    Raises :class:`PplkitError` when built with an option out of range or options that do
    not go together (:meth:`check_rules`).
    """

    policies: tuple[str, ...] = option(
        flag="--policy", extra_flags=("--policies",),
        help="Zoo policy id or alias (oracle, 0.5, sr0.50); repeat it or give a comma list; 'random' = uniform "
             "actions; 'scripted' = Meta-World's scripted expert with --noise. Required.",
        hint="pass zoo ids or aliases, e.g. --policy 0.2,0.5 or --policy random")
    kind: str = option("sac", choices=POLICY_KINDS,
                       help="Behaviour kind for zoo policies: sac | gaussian-noise | deterministic; scripted = only "
                            "the scripted expert.")
    noise: float | None = option(None, positive=True, hint="pass e.g. --noise 0.3",
                                 help=f"σ of --kind gaussian-noise and of the scripted expert (default {DEFAULT_NOISE}, CPL's).")
    episodes: int | None = option(None, positive=True, help="Episodes per policy.", hint="pass --episodes N with N ≥ 1")
    steps: int | None = option(None, positive=True, hint="pass --steps N with N ≥ 1",
                               help="Instead of --episodes: at least this many steps per policy, in whole episodes.")
    seed: int = option(0, seed=True, help="Seed of every random stream (envs, policy noise).")
    max_episode_steps: int | None = option(None, positive=True, help="Time limit per episode (default: the env's).")
    num_envs: int = option(8, positive=True, help="Envs stepped together in this process, one batched forward per step.",
                           hint="pass --num-envs 8 (envs stepped together)")
    compression: str | None = option(None, parse=compression_or_none, choices=COMPRESSION_NAMES,
                                     help="HDF5 compression: none (default), gzip or lzf.")
    sim_state: bool = option(True, help="Store each step's simulator state (MuJoCo envs), so steps can be restored and "
                                        "rendered.")

    @property
    def sigma(self) -> float:
        """σ of the noisy kinds: ``noise`` or CPL's 0.3."""
        return DEFAULT_NOISE if self.noise is None else float(self.noise)

    def check_rules(self) -> None:
        """Refuse options that do not go together: no policy, both or neither of episodes and steps,
        a noise no behaviour uses; and a compression only the command-line parser would map."""
        if not self.policies:
            raise PplkitError("no policy given", "pass zoo ids or aliases, e.g. --policy 0.2,0.5 or --policy random")
        if (self.episodes is None) == (self.steps is None):
            raise PplkitError("give exactly one of episodes or steps", "e.g. --episodes 100 (per policy) or --steps 50000")
        if self.noise is not None and self.kind not in ("gaussian-noise", "scripted") and "scripted" not in self.policies:
            raise PplkitError(f"--noise applies to --kind gaussian-noise and the scripted expert, not {self.kind}",
                              "drop --noise or pass --kind gaussian-noise")
        if self.compression not in COMPRESSIONS:  # the Python API may pass "none", which only the parser maps
            raise PplkitError(f"unknown compression {self.compression!r}", "use gzip, lzf or none")

    def to_dict(self) -> dict[str, Any]:
        """Every option as plain JSON (the build's cache key of the stage)."""
        data = dataclasses.asdict(self)
        data["policies"] = list(self.policies)
        return data


def resolve_behaviours(config: RecordConfig, zoo: Path | str | Any | None = None, env: str | None = None,
                       ) -> tuple[EnvDescription, list[Any], list[str]]:
    """The env, the behaviours and the warnings of a recording of ``config.policies``.

    With ``zoo`` (a folder or a loaded :class:`pplkit.oracle.zoo.Zoo`) the policies are its
    entries (``env``, if given, must be the zoo's); without, only ``random`` and ``scripted``
    can be recorded, on ``env``. Warnings name zoo policies whose success missed its target.
    """
    from pplkit.oracle.zoo import Zoo, load_zoo, off_target
    from pplkit.record.behaviours import ZOOLESS_KEYS, random_behaviour, scripted_behaviour, zoo_behaviours

    keys = list(config.policies)
    if zoo is None:
        others = [k for k in keys if k not in ZOOLESS_KEYS]
        if others:
            raise PplkitError(f"policy {others[0]!r} needs a zoo", "pass --zoo DIR, or record --policy random --env TASK")
        if env is None:
            raise PplkitError(f"--policy {','.join(keys)} without --zoo needs an environment",
                              "pass --env TASK, e.g. --env button-press-v3")
        desc = describe_env(env)
        space = make_env(desc).action_space
        behaviours = [random_behaviour(space) if k == "random" else scripted_behaviour(desc, config.sigma, space) for k in keys]
        return desc, behaviours, []
    if not isinstance(zoo, Zoo):
        if not Path(zoo).exists():
            raise PplkitError(f"zoo folder {zoo} does not exist", "pass the --out folder of pplkit oracle train")
        zoo = load_zoo(zoo)
    if env is not None and describe_env(env).env_id != zoo.env.env_id:
        raise PplkitError(f"--env {env} differs from the zoo's environment {zoo.env.env_id}",
                          "drop --env; zoo policies record on their own env")
    return zoo.env, zoo_behaviours(zoo, keys, kind=config.kind, sigma=config.sigma), off_target(zoo, keys)


__all__ = ["DEFAULT_NOISE", "RecordConfig", "resolve_behaviours"]
