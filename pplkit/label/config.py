"""The options of a labelling (``pplkit label``, a recipe's ``[label]``, the online teacher), declared once.

:class:`LabelConfig` carries its option schema (:mod:`pplkit.options`): ``pplkit label``'s
options are generated from it and a recipe's ``[label]`` section is read by it, so both
refuse a value the same way. It is a :class:`pplkit.options.CheckedConfig`: built means
checked, once — each field's declared type and range, then the rules that tie fields
together (:meth:`LabelConfig.check_rules`). The label stage's own settings objects are
derived from it and checked when built too: :class:`pplkit.label.critic_config.CriticConfig` (the
critic pass), :class:`pplkit.label.preferences.LabelModelConfig` (the label model and its
corruptions) and :class:`pplkit.label.monte_carlo.MonteCarloConfig` (mc-advantage's rollouts).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

from pplkit.errors import PplkitError
from pplkit.label.critic_config import KL_LOG_STD_RANGE, Q_REDUCTIONS, CriticConfig, check_critic_memory
from pplkit.label.kl_bound import DEFAULT_KL_LOG_STD_MIN, parse_kl_log_std_min
from pplkit.label.monte_carlo import MAX_HORIZON as MC_MAX_HORIZON
from pplkit.label.monte_carlo import MAX_ROLLOUTS as MC_MAX_ROLLOUTS
from pplkit.label.monte_carlo import MonteCarloConfig, check_env_steps
from pplkit.label.preferences import LABEL_MODELS, LabelModelConfig
from pplkit.label.ranked_lists import split_into_lists
from pplkit.label.scores import SCORE_MODELS, parse_score_models
from pplkit.label.segments import PAIRINGS, policy_shares
from pplkit.label.truncation import DEFAULT_TAIL, TAIL_METHODS, check_tail
from pplkit.options import CheckedConfig, option
from pplkit.storage.chunking import COMPRESSION_NAMES, COMPRESSIONS, compression_or_none
from pplkit.storage.labels import POLICY_LABEL_MODES


@dataclasses.dataclass(frozen=True)
class LabelConfig(CheckedConfig):
    """Every parameter of ``pplkit label`` (see ``pplkit label --help`` and docs/LABELS.md).

    Checked when built: a bad value raises :class:`PplkitError` here, before any file is read,
    and code that receives a ``LabelConfig`` does not check it again.
    """

    scores: tuple[str, ...] = option(
        ("advantage",), flag="--score",
        help="Score model(s): reward, advantage, advantage-td, policy-regret, mc-advantage. Repeat or comma-separate.")
    label_score: str | None = option(None, help="Score model the labels use (default: the first --score).")
    gamma: float = option(0.99, low=0, low_open=True, high=1, hint="pass a discount such as 0.99", help="Discount γ of the scores.")
    value_samples: int = option(64, low=2, hint="V needs N ≥ 2 sampled actions (its standard error needs two); CPL uses 64",
                               help="N actions sampled from the oracle per state for V.")
    q_reduce: str = option("mean", choices=Q_REDUCTIONS, help="Twin critics: mean or min.")
    kl_samples: int | None = option(
        None, positive=True, help="Monte-Carlo samples of KL(β ‖ π*) per state for non-sac behaviour kinds (default: --value-samples).")
    label: str = option("deterministic", choices=LABEL_MODELS, help="Label model: deterministic or bradley-terry.")
    temperature: float | None = option(
        None, positive=True, hint="pass τ > 0 in score units, e.g. 1.0 (P = sigmoid(ΔS/τ))",
        help="τ of Bradley-Terry: P(a≻b) = sigmoid((S_a − S_b)/τ); larger = noisier (default 1).")
    beta: float | None = option(
        None, positive=True, hint="pass β > 0, e.g. 1.0 (P = sigmoid(β ΔS))",
        help="B-Pref's rationality β instead of τ: P(a≻b) = sigmoid(β (S_a − S_b)); larger = sharper.")
    bt_flip_rate: float | None = option(
        None, low=0, low_open=True, high=0.5, high_open=True,
        hint="pass the mean probability that a label goes against its scores, e.g. 0.1",
        help="Scale-free Bradley-Terry: τ solved so that the mean sigmoid(−|S_a − S_b|/τ) of the labelled "
             "pairs is this (0 < q < 0.5).")
    tie_threshold: float = option(0.0, low=0, hint="pass 0 for exact ties only",
                                  help="|S_a − S_b| ≤ this → tie (0.5); B-Pref's equal threshold.")
    mistake_rate: float = option(0.0, low=0, high=1, hint="pass a probability such as 0.1",
                                 help="B-Pref ε: flip each label with this probability.")
    skip_threshold: float | None = option(None, hint="pass a score value, or leave it out",
                                          help="B-Pref skip: drop pairs whose two scores are both ≤ this.")
    myopic_gamma: float | None = option(None, low=0, low_open=True, high=1, hint="pass e.g. 0.9, or leave it out",
                                        help="B-Pref myopic teacher: weight step t by γ_m^(L−1−t).")
    segments: int = option(20000, low=2, hint="pass --segments 2 or more", help="Number of segments K.")
    segment_length: int = option(64, positive=True, hint="pass e.g. 64 (CPL/PPL)", help="Steps per segment L.")
    pairing: str = option("sparse", choices=PAIRINGS, help="dense (all K(K−1)/2 pairs) or sparse (K/2 disjoint pairs).")
    policies: dict[str, float] | None = option(
        None, flag="--policy-shares", parse=policy_shares,
        help="Heterogeneous mix: the share of segments from each policy, ID=share,ID=share (sum 1).")
    seed: int = option(0, seed=True, help="Seed of every random draw.")
    policy_labels: str | None = option(None, choices=POLICY_LABEL_MODES, help="Attach policy labels: true, pseudo or noisy.")
    policy_label_noise: float | None = option(None, low=0, help="σ of the Gaussian noise on log-probs (--policy-labels noisy).")
    batch_size: int = option(65536, positive=True, hint="pass e.g. 65536 (state, action) pairs",
                             help="(state, action) pairs per critic forward pass.")
    compression: str | None = option(None, parse=compression_or_none, choices=COMPRESSION_NAMES,
                                     help="HDF5 compression: none (default), gzip or lzf.")
    truncation_tail: str = option(
        DEFAULT_TAIL, choices=TAIL_METHODS,
        help="policy-regret's KL after a time limit: bootstrap (mean KL of the episode's last steps / "
             "(1 − γ)) or zero (dropped).")
    tail_window: int | None = option(None, positive=True, hint="pass a number of steps, e.g. 100, or leave it out",
                                     help="Steps the bootstrap tail averages (default round(1/(1 − γ))).")
    kl_log_std_min: float | None = option(
        DEFAULT_KL_LOG_STD_MIN, parse=parse_kl_log_std_min, low=KL_LOG_STD_RANGE[0], high=KL_LOG_STD_RANGE[1],
        hint="pass a log-std such as -5 (CPL's actor bound), or none for no floor",
        help="policy-regret: floor on the log-std of π* and β inside the KL only (not Q, V or sampling); "
             "none for no floor (CPL's actor bound is -5, SB3's -20).")

    ranked_lists: int | None = option(
        None, low=1, hint="pass e.g. --ranked-lists 10",
        help="LiRE: instead of pairs, Q ranked lists of the segments, each built by binary insertion with the label "
             "model as the comparison; pairs/ holds every pair they imply (docs/SCHEMA.md, \"Ranked lists\").")
    mc_rollouts: int = option(
        8, low=2, high=MC_MAX_ROLLOUTS, hint="pass e.g. --mc-rollouts 8 (two or more: the standard error needs two)",
        help="mc-advantage: oracle rollouts K from each restored state (K ≥ 2; the error falls as 1/√K).")
    mc_horizon: int = option(
        400, low=1, high=MC_MAX_HORIZON, hint="pass e.g. --mc-horizon 400",
        help="mc-advantage: steps H each rollout runs, time limit ignored; then γ^H × the critic's V.")

    def check_rules(self) -> None:
        """The rules that tie options together (the ranges are declared on the fields).

        The score models are known and the label score among them; the label model's and the
        critic pass's settings build (:class:`LabelModelConfig`, :class:`CriticConfig`); the
        truncation tail fits γ where policy-regret is scored; ``--myopic-gamma`` needs a
        per-step label score; ``--policy-label-noise`` goes with ``--policy-labels noisy``, which
        needs a σ > 0; ``--ranked-lists`` goes with the sparse pairing and no skip; the critic pass's
        batches fit in memory (a lower bound without the oracle: the exact one follows when it
        is loaded) and mc-advantage's env steps stay below their cap.
        """
        names = self.score_names
        label_score = self.chosen_label_score
        self.teacher()
        critic = self.critic_config() if self.critic_scores else None
        check_tail(self.truncation_tail, self.tail_window, self.gamma, used="policy-regret" in names)
        if self.myopic_gamma is not None and label_score in ("advantage-td", "mc-advantage"):
            raise PplkitError(
                f"--myopic-gamma needs a per-step score, but the label uses {label_score}",
                "label with reward, advantage or policy-regret",
            )
        if self.compression not in COMPRESSIONS:  # "none" is the command line's word for None
            raise PplkitError(f"unknown --compression {self.compression!r}", "use gzip, lzf or none")
        if self.policy_labels is None and self.policy_label_noise is not None:
            raise PplkitError("--policy-label-noise needs --policy-labels noisy", "add --policy-labels noisy")
        if self.policy_labels not in (None, "noisy") and self.policy_label_noise is not None:
            raise PplkitError(f"--policy-label-noise only applies to --policy-labels noisy (mode is {self.policy_labels})",
                              "drop --policy-label-noise, or use --policy-labels noisy")
        if self.policy_labels == "noisy" and not self.policy_label_noise:  # before any file is read, not at the labels
            raise PplkitError(f"--policy-labels noisy needs --policy-label-noise σ > 0 (got {self.policy_label_noise})",
                              "pass e.g. --policy-label-noise 0.1 (PPL uses 0.1 and 0.3)")
        if self.ranked_lists is not None:
            if self.pairing == "dense":
                raise PplkitError("--ranked-lists makes its own pairs (all pairs within each list)", "drop --pairing dense")
            if self.skip_threshold is not None:
                raise PplkitError("--skip-threshold does not apply to --ranked-lists (every segment is placed in a list)",
                                  "drop --skip-threshold")
            split_into_lists(self.segments, self.ranked_lists)
        if critic is not None:
            check_critic_memory(critic)
        if "mc-advantage" in names:
            check_env_steps(2 * self.segments * self.mc_rollouts * self.mc_horizon,
                            f"mc-advantage with --segments {self.segments} × --mc-rollouts {self.mc_rollouts} × "
                            f"--mc-horizon {self.mc_horizon} (2 K H a segment)",
                            "label fewer segments, or pass a smaller --mc-rollouts or --mc-horizon")

    @functools.cached_property
    def score_names(self) -> tuple[str, ...]:
        """The score models, in order, without repeats."""
        names = parse_score_models(self.scores)
        if not names:
            raise PplkitError("no score model given", f"pass --score with one of {', '.join(SCORE_MODELS)}")
        return names

    @functools.cached_property
    def chosen_label_score(self) -> str:
        """The score model the labels use (default: the first)."""
        names = self.score_names
        chosen = self.label_score or names[0]
        if chosen not in SCORE_MODELS:
            raise PplkitError(f"unknown --label-score {chosen!r}", f"use one of {', '.join(SCORE_MODELS)}")
        if chosen not in names:
            raise PplkitError(f"--label-score {chosen!r} is not among the --score models {', '.join(names)}", f"add --score {chosen}")
        return chosen

    @functools.cached_property
    def critic_scores(self) -> tuple[str, ...]:
        """The score models that read the oracle's critic (all but ``reward``): an oracle is needed iff any."""
        return tuple(n for n in self.score_names if SCORE_MODELS[n].uses_critic)

    def critic_config(self) -> CriticConfig:
        """Settings of the critic pass (built, and so checked, once per config)."""
        return self._critic

    @functools.cached_property
    def _critic(self) -> CriticConfig:
        return CriticConfig(
            gamma=self.gamma, value_samples=self.value_samples, q_reduce=self.q_reduce,
            kl_samples=self.kl_samples if self.kl_samples is not None else self.value_samples,
            batch_size=self.batch_size, seed=self.seed, truncation_tail=self.truncation_tail, tail_window=self.tail_window,
            kl_log_std_min=self.kl_log_std_min,
        )

    def monte_carlo(self) -> MonteCarloConfig:
        """Settings of mc-advantage's rollouts: K, H, the label seed (stream 7), N = ``value_samples`` for the bootstrap."""
        return MonteCarloConfig(rollouts=self.mc_rollouts, horizon=self.mc_horizon, seed=self.seed,
                                bootstrap_samples=self.value_samples)

    def teacher(self) -> LabelModelConfig:
        """The label model with its corruptions (built, and so checked, once per config)."""
        return self._label_model

    @functools.cached_property
    def _label_model(self) -> LabelModelConfig:
        return LabelModelConfig(
            model=self.label, temperature=self.temperature, beta=self.beta, bt_flip_rate=self.bt_flip_rate,
            tie_threshold=self.tie_threshold,
            mistake_rate=self.mistake_rate, skip_threshold=self.skip_threshold, myopic_gamma=self.myopic_gamma,
        )

    def to_dict(self) -> dict[str, Any]:
        """Every parameter as plain JSON."""
        data = dataclasses.asdict(self)
        data["scores"] = list(self.score_names)
        data["label_score"] = self.chosen_label_score
        data["kl_samples"] = self.critic_config().kl_samples
        return data


__all__ = ["LabelConfig"]
