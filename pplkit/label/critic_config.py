"""Settings of the critic pass (:class:`CriticConfig`) and the memory one batch of it holds, without torch.

The pass itself (:mod:`pplkit.label.critic`, :mod:`pplkit.label.critic_pass`) runs on torch;
its settings live here so that :class:`pplkit.label.config.LabelConfig`, built when
``pplkit label --help`` lists its options, imports no torch. Everything here is re-exported
by :mod:`pplkit.label.critic`.
"""

from __future__ import annotations

import dataclasses

from pplkit.label.step_noise import NOISE_PAGE_STEPS
from pplkit.label.truncation import DEFAULT_TAIL, TAIL_METHODS, check_tail
from pplkit.options import CheckedConfig, option
from pplkit.sizes import check_memory

Q_REDUCTIONS = ("mean", "min")


# SB3's actor clamps its log-std to [LOG_STD_MIN, LOG_STD_MAX] = [−20, 2]: a floor at or below
# −20 changes no SB3 policy, one above 2 would replace every log-std.
KL_LOG_STD_RANGE = (-20.0, 2.0)


@dataclasses.dataclass(frozen=True)
class CriticConfig(CheckedConfig):
    """Settings of the per-step critic pass, checked when built (:class:`pplkit.options.CheckedConfig`).

    Attributes:
        gamma: discount γ in (0, 1].
        value_samples: N actions drawn from π*(·|s) per state for V and V_soft (≥ 2).
        q_reduce: ``mean`` or ``min`` over the twin critics.
        kl_samples: M Monte-Carlo samples for the KL of non-``sac`` behaviour kinds (≥ 1).
        batch_size: (state, action) pairs per critic forward pass.
        seed: seed of the action draws (streams :data:`~pplkit.label.step_noise.STREAM_VALUE_ACTIONS`,
            :data:`~pplkit.label.step_noise.STREAM_KL`).
        truncation_tail: ``bootstrap`` or ``zero``, the KL after a truncated episode's end
            (:mod:`pplkit.label.truncation`; policy-regret only).
        tail_window: W of ``bootstrap`` in steps; ``None`` = round(1/(1 − γ)).
        kl_log_std_min: floor on the log-std of π* and β inside KL(β ‖ π*) only (``None``: no
            floor; docs/LABELS.md, "Bounding the log-std in the KL").

    ``bootstrap`` at γ = 1 is refused where policy-regret is scored (its tail would be
    infinite): by :class:`pplkit.label.config.LabelConfig`, which knows the score models.
    """

    gamma: float = option(0.99, low=0, low_open=True, high=1, hint="pass a discount such as 0.99", help="Discount γ.")
    value_samples: int = option(64, low=2, hint="V needs N ≥ 2 sampled actions (its standard error needs two); CPL uses 64",
                                help="N actions per state for V.")
    q_reduce: str = option("mean", choices=Q_REDUCTIONS, help="Twin critics: mean or min.")
    kl_samples: int = option(64, positive=True, hint="pass a positive number of samples", help="M samples of the KL.")
    batch_size: int = option(65536, positive=True, hint="pass e.g. 65536 (state, action) pairs",
                             help="(state, action) pairs per forward pass.")
    seed: int = option(0, seed=True, help="Seed of the action draws.")
    truncation_tail: str = option(DEFAULT_TAIL, choices=TAIL_METHODS, help="policy-regret's KL after a time limit.")
    tail_window: int | None = option(None, positive=True, hint="pass a number of steps, e.g. 100, or leave it out",
                                     help="Steps the bootstrap tail averages.")
    kl_log_std_min: float | None = option(None, low=KL_LOG_STD_RANGE[0], high=KL_LOG_STD_RANGE[1],
                                          hint="pass a log-std such as -5 (CPL's actor bound), or none for no floor",
                                          help="Floor on the log-std inside the KL.")

    def check_rules(self) -> None:
        """A tail window only with the ``bootstrap`` tail."""
        check_tail(self.truncation_tail, self.tail_window, self.gamma, used=False)


def check_critic_memory(critic: CriticConfig, obs_dim: int = 1, act_dim: int = 1, hidden: tuple[int, ...] = ()) -> None:
    """Refuse a critic pass whose batches would not fit in the memory available now (before any allocation).

    The defaults (1-dim spaces, no hidden layer) give a lower bound that needs no oracle
    (:func:`critic_pass_bytes`); with the oracle's sizes it is the pass's own estimate.
    """
    check_memory(f"the critic pass with --value-samples {critic.value_samples}, kl_samples {critic.kl_samples} and "
                 f"--batch-size {critic.batch_size}", critic_pass_bytes(critic, obs_dim, act_dim, hidden),
                 "pass a smaller --value-samples (CPL uses 64) or --batch-size")


def critic_pass_bytes(config: CriticConfig, obs_dim: int = 1, act_dim: int = 1, hidden: tuple[int, ...] = ()) -> int:
    """About the most memory one batch of the critic pass holds, in bytes (checked before the pass).

    The noise of a batch: :class:`~pplkit.label.step_noise.StepNoise` keeps up to 4 pages of
    ``NOISE_PAGE_STEPS × S × act_dim`` float32 draws (S = the larger of N and M) and gathers
    the batch's rows from them; the critics' activations: ``max(batch_size, S + 1)`` (state,
    action) rows (a batch holds at least one state's S + 1 actions), each with its input and
    about four buffers as wide as the widest of the ``hidden`` layers
    (:class:`~pplkit.label.critic.Workspace` reuses them), float32. With the defaults (1, 1, ()) it is a
    lower bound that needs no oracle: ``--value-samples 1e9`` is refused before one is loaded.
    """
    samples = max(int(config.value_samples), int(config.kl_samples))
    per_batch = max(1, int(config.batch_size) // (samples + 1))
    noise = (4 * NOISE_PAGE_STEPS + 2 * per_batch) * samples * int(act_dim) * 4
    rows = max(int(config.batch_size), samples + 1)
    widest = max((int(h) for h in hidden), default=0)
    activations = rows * (int(obs_dim) + int(act_dim) + 4 * widest + 4) * 4
    return noise + activations


__all__ = ["KL_LOG_STD_RANGE", "Q_REDUCTIONS", "CriticConfig", "check_critic_memory", "critic_pass_bytes"]
