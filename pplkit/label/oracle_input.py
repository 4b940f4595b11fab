"""The oracle a labelling reads: what it must offer, how it is loaded, and whether it fits the rollouts.

:class:`OracleLike` is what the label stage needs of an oracle (:class:`pplkit.oracle.zoo_models.Oracle`
has it); :class:`ModelOracle` wraps an in-memory SB3 SAC (tests, benchmarks, notebooks:
``pplkit.label.ModelOracle(model)``). :func:`load_label_oracle` loads the oracle of
``pplkit label --oracle PATH`` only where a score model reads the critic
(:func:`require_oracle`), and :func:`check_oracle` refuses one that does not fit the rollouts
(another environment, a critic pass beyond the memory) before any work is done.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from pplkit.errors import PplkitError
from pplkit.label.config import LabelConfig
from pplkit.label.critic_config import check_critic_memory

ORACLE_HINT = "pass --oracle ZOO_DIR_OR_ZIP, or use --score reward"


class OracleLike(Protocol):
    """What labelling needs of an oracle (:class:`pplkit.oracle.zoo_models.Oracle` has it)."""

    id: str
    sha256: str
    path: Any
    model: Any
    alpha: float


@dataclasses.dataclass
class ModelOracle:
    """An oracle built from an in-memory SB3 SAC (tests, benchmarks); α read from the model."""

    model: Any
    id: str = "in-memory"
    sha256: str = ""
    path: Any = ""
    alpha: float = float("nan")
    env: Any = None

    def __post_init__(self) -> None:
        if not math.isfinite(self.alpha):
            from pplkit.oracle.zoo_models import entropy_coefficient

            self.alpha = entropy_coefficient(self.model)


def require_oracle(config: LabelConfig, oracle: Any, hint: str = ORACLE_HINT) -> bool:
    """Whether ``config``'s scores read the critic; raises :class:`PplkitError` if they do and ``oracle`` is ``None``."""
    needing = config.critic_scores
    if needing and oracle is None:
        raise PplkitError(f"score model(s) {', '.join(needing)} need an oracle", hint)
    return bool(needing)


def oracle_inputs(oracle: OracleLike | None) -> list[Path]:
    """The paths an oracle was read from (:class:`pplkit.oracle.zoo_models.Oracle` ``inputs``, else its ``path``)."""
    if oracle is None:
        return []
    paths = list(getattr(oracle, "inputs", ()) or ())
    if not paths and getattr(oracle, "path", None) is not None:
        paths = [oracle.path]
    return [Path(p) for p in paths]


def load_label_oracle(config: LabelConfig, path: str | Path | None, oracle_policy: str = "oracle",
                      hint: str = ORACLE_HINT) -> Any:
    """The oracle ``pplkit label --oracle PATH --oracle-policy KEY`` loads (no unpickling), or ``None``
    when no score model of ``config`` reads the critic; refuses a missing ``path`` where one does."""
    if not require_oracle(config, path, hint):
        return None
    from pplkit.oracle.zoo_models import load_oracle

    assert path is not None  # require_oracle raised above where the scores read the critic and no path is given
    return load_oracle(path, key=oracle_policy)


def check_oracle(config: LabelConfig, oracle: OracleLike | None, rollouts: Any) -> None:
    """Refuse an oracle that the labelling needs and lacks, one of another environment, or a critic pass
    whose batches would not fit in memory with this oracle's layer sizes. (Its observation and action
    spaces are checked where the scores read it: :func:`pplkit.label.scores.compute_scores`.)"""
    if not require_oracle(config, oracle):
        return
    assert oracle is not None
    check_critic_memory(config.critic_config(), int(np.prod(rollouts.observation_space.shape or (1,))),
                        int(np.prod(rollouts.action_space.shape or (1,))), _hidden_sizes(oracle.model))
    env = getattr(oracle, "env", None)
    env_id = getattr(env, "env_id", None)
    if env_id is not None and env_id != rollouts.env.env_id:
        raise PplkitError(
            f"oracle {oracle.id!r} was trained on {env_id}, the rollouts are from {rollouts.env.env_id}",
            "label with the oracle of the environment the rollouts were recorded on",
        )


def _hidden_sizes(model: Any) -> tuple[int, ...]:
    """Output sizes of every Linear layer of an SB3 policy (actor and critics), ``()`` if it has none."""
    policy = getattr(model, "policy", model)
    if not isinstance(policy, torch.nn.Module):
        return ()
    return tuple(m.out_features for m in policy.modules() if isinstance(m, torch.nn.Linear))


__all__ = ["ORACLE_HINT", "ModelOracle", "OracleLike", "check_oracle", "load_label_oracle", "oracle_inputs", "require_oracle"]
