"""The old name of :mod:`pplkit.oracle.zoo_models` (a zoo's checkpoints as models), kept importable.

``from pplkit.oracle.load import load_oracle`` keeps working for code written before the
rename; new code imports :mod:`pplkit.oracle.zoo_models`.
"""

from __future__ import annotations

from pplkit.oracle.zoo_models import (
    Architecture,
    LoadedSAC,
    Oracle,
    entropy_coefficient,
    load_oracle,
    load_policy_model,
    load_sac,
    load_zoo_model,
    refuse_non_checkpoint,
    resolve_policies,
    zoo_architecture,
)

__all__ = ["Architecture", "LoadedSAC", "Oracle", "entropy_coefficient", "load_oracle", "load_policy_model", "load_sac",
           "load_zoo_model", "refuse_non_checkpoint", "resolve_policies", "zoo_architecture"]
