"""The options of a label audit (``pplkit audit``), declared once (:mod:`pplkit.options`).

:class:`AuditConfig` carries its option schema: ``pplkit audit``'s options are generated from
it, so a value is refused the same way from the command line and from Python.
"""

from __future__ import annotations

import dataclasses

from pplkit.errors import PplkitError
from pplkit.options import CheckedConfig, option

# What one audit may ask for: beyond these the cost is hours to days on a workstation, which
# is a typo far more often than a plan (an audit of 10,000 pairs × 64 rollouts × 1,000 steps
# is 2.6e9 env steps).
MAX_PAIRS = 100_000
MAX_ROLLOUTS = 10_000
MAX_HORIZON = 100_000
MAX_ENV_STEPS = 10**10


@dataclasses.dataclass(frozen=True)
class AuditConfig(CheckedConfig):
    """Every option of ``pplkit audit`` but its inputs and output (docs/LABELS.md, "How right are the labels").

    Attributes:
        pairs: labelled pairs sampled (seeded, uniformly, ties excluded) for the audit.
        rollouts: K oracle rollouts per restored state; the ground truth's Monte-Carlo error
            falls as 1/√K.
        horizon: H steps each rollout runs past the state, whatever the episode's time limit
            (the critic was trained as if episodes never truncate); the rest of the return is
            γ^H times the critic's value at the last state.
        seed: seed of the pair sample and of the rollouts' action noise.
        envs: environments stepped in lockstep per unit (one batched actor call a step).
        bootstrap_samples: N actions for the critic's value at the horizon.
        processes: local worker processes (1: in this process); ``--ray`` replaces them.
        resume: continue an interrupted audit of the same arguments in the same folder.
    """

    pairs: int = option(200, low=1, high=MAX_PAIRS, hint="pass e.g. --pairs 200",
                        help="Labelled pairs to audit (a seeded uniform sample, ties left out).")
    rollouts: int = option(8, low=2, high=MAX_ROLLOUTS, hint="pass e.g. --rollouts 8 (two or more: the error needs two)",
                           help="Oracle rollouts per restored state (K ≥ 2; its error falls as 1/√K).")
    horizon: int = option(400, low=1, high=MAX_HORIZON, hint="pass e.g. --horizon 400",
                          help="Steps each rollout runs past its state, time limit ignored; then γ^H × the critic's V.")
    seed: int = option(0, seed=True, help="Seed of the pair sample and of the rollouts' action noise.")
    envs: int = option(8, low=1, high=256, help="Environments stepped in lockstep (one batched actor call a step).")
    bootstrap_samples: int = option(16, low=2, high=4096, help="Actions N for the critic's value at the horizon.")
    processes: int = option(1, low=1, high=512, help="Local worker processes running the rollouts (1: this process).")
    resume: bool = option(False, help="Continue an interrupted audit of the same arguments in the same --out folder.")

    def check_rules(self) -> None:
        """Refuse an audit whose env steps no machine finishes."""
        steps = 4 * self.pairs * self.rollouts * self.horizon  # at most four states per pair
        if steps > MAX_ENV_STEPS:
            raise PplkitError(
                f"--pairs {self.pairs} × --rollouts {self.rollouts} × --horizon {self.horizon} asks for up to "
                f"{steps:.3g} env steps (at most {MAX_ENV_STEPS:.0e})",
                "audit fewer pairs or rollouts: 200 pairs × 8 rollouts × 400 steps is about an hour on one core")
