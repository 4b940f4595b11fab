"""``pplkit label``: rollouts + oracle → segments, pairs, scores, preference and policy labels.

:func:`label_rollouts` opens a rollouts file (its per-step arrays as on-disk views, read by
the rows the passes need: memory does not grow with the file's steps), samples segments (:mod:`pplkit.label.segments`),
scores them (:mod:`pplkit.label.scores`, one shared per-step critic pass), labels the pairs
(:mod:`pplkit.label.preferences`), attaches policy labels if asked, and writes a labels file
atomically with full provenance. Every user mistake is found before the critic pass and
raised as :class:`PplkitError`; nothing is written then. Same inputs and seed → the same
arrays, bit for bit (same ``content_sha256``).

Seeds: one ``seed``; each random use has its own stream ``SeedSequence([seed, stream])``:
1 segments, 2 the actions for V (per noise page), 3 / 103 the Monte-Carlo KL draws, 4 the
label draws (Bernoulli, mistakes), 6 the policy-label noise (per noise page of steps), 7 the
action noise of mc-advantage's rollouts (per state key and rollout, :mod:`pplkit.label.monte_carlo`),
8 the comparisons of ``--ranked-lists`` (per list) and the orientation of their pairs
(:mod:`pplkit.label.ranked_lists`).

Files carry the root attribute ``label_definitions`` (:data:`pplkit.storage.labels.LABEL_DEFINITIONS`):
3 for the definitions written here (policy-regret's KL with the log-std floor
``kl_log_std_min``, default −5); 2 had no floor; files without it (1) were made with a zero
truncation tail, per-(segment, step) policy-label noise and ``temperature`` meaning B-Pref's β.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from pplkit._version import __version__
from pplkit.errors import PplkitError
from pplkit.executor import Executor
from pplkit.label.critic import (
    KL_LOG_STD_RANGE,
    CriticConfig,
    PassStats,
    ProgressFn,
    check_gamma,
    check_kl_log_std_min,
    critic_pass_bytes,
)
from pplkit.label.discounting import WindowWeights
from pplkit.label.kl_bound import DEFAULT_KL_LOG_STD_MIN, bound_report, parse_kl_log_std_min
from pplkit.label.monte_carlo import MAX_HORIZON as MC_MAX_HORIZON
from pplkit.label.monte_carlo import MAX_ROLLOUTS as MC_MAX_ROLLOUTS
from pplkit.label.monte_carlo import STREAM_ROLLOUTS, MonteCarloConfig, check_env_steps, check_restorable
from pplkit.label.preferences import (
    STREAM_POLICY_LABEL_NOISE,
    PairLabels,
    TeacherConfig,
    flip_probability,
    label_pairs,
    make_policy_labels,
)
from pplkit.label.ranked_lists import STREAM_RANKED_LISTS, RankedLists, list_labels, scripted_lists, split_into_lists
from pplkit.label.scores import (
    SCORE_MODELS,
    SegmentScores,
    check_densities,
    check_oracle_spaces,
    compute_scores,
    parse_score_models,
)
from pplkit.label.segments import (
    MAX_DENSE_PAIRS,
    PAIRINGS,
    Segments,
    make_pairs,
    pair_count,
    policy_shares,
    sample_segments,
)
from pplkit.label.step_noise import NOISE_PAGE_STEPS, STREAM_KL, STREAM_VALUE_ACTIONS
from pplkit.label.truncation import DEFAULT_TAIL, check_tail
from pplkit.label.truncation import describe as describe_tail
from pplkit.options import check_options, option
from pplkit.sizes import check_memory
from pplkit.storage.atomic import claim_output
from pplkit.storage.chunking import COMPRESSION_NAMES, COMPRESSIONS, compression_or_none
from pplkit.storage.labels import POLICY_LABEL_MODES, Labels, PolicyLabels, write_labels
from pplkit.storage.paths import refuse_overlap
from pplkit.storage.rollouts import Rollouts, read_checked_rollouts

STREAM_SEGMENTS = 1
STREAM_LABELS = 4
MYOPIC_SUFFIX = "-myopic"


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


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """Every parameter of ``pplkit label`` (see ``pplkit label --help`` and docs/LABELS.md)."""

    scores: tuple[str, ...] = option(
        ("advantage",), flag="--score",
        help="Score model(s): reward, advantage, advantage-td, policy-regret, mc-advantage. Repeat or comma-separate.")
    label_score: str | None = option(None, help="Score model the labels use (default: the first --score).")
    gamma: float = option(0.99, low=0, low_open=True, high=1, hint="pass a discount such as 0.99", help="Discount γ of the scores.")
    value_samples: int = option(64, low=2, hint="V needs N ≥ 2 sampled actions (its standard error needs two); CPL uses 64",
                               help="N actions sampled from the oracle per state for V.")
    q_reduce: str = option("mean", help="Twin critics: mean or min.")
    kl_samples: int | None = option(
        None, positive=True, help="Monte-Carlo samples of KL(β ‖ π*) per state for non-sac behaviour kinds (default: --value-samples).")
    label: str = option("deterministic", help="Label model: deterministic or bradley-terry.")
    temperature: float | None = option(
        None, positive=True, help="τ of Bradley-Terry: P(a≻b) = sigmoid((S_a − S_b)/τ); larger = noisier (default 1).")
    beta: float | None = option(
        None, positive=True, help="B-Pref's rationality β instead of τ: P(a≻b) = sigmoid(β (S_a − S_b)); larger = sharper.")
    bt_flip_rate: float | None = option(
        None, low=0, low_open=True, high=0.5, high_open=True,
        help="Scale-free Bradley-Terry: τ solved so that the mean sigmoid(−|S_a − S_b|/τ) of the labelled "
             "pairs is this (0 < q < 0.5).")
    tie_threshold: float = option(0.0, low=0, help="|S_a − S_b| ≤ this → tie (0.5); B-Pref's equal threshold.")
    mistake_rate: float = option(0.0, low=0, high=1, help="B-Pref ε: flip each label with this probability.")
    skip_threshold: float | None = option(None, help="B-Pref skip: drop pairs whose two scores are both ≤ this.")
    myopic_gamma: float | None = option(None, low=0, low_open=True, high=1, help="B-Pref myopic teacher: weight step t by γ_m^(L−1−t).")
    segments: int = option(20000, low=2, hint="pass --segments 2 or more", help="Number of segments K.")
    segment_length: int = option(64, positive=True, hint="pass e.g. 64 (CPL/PPL)", help="Steps per segment L.")
    pairing: str = option("sparse", help="dense (all K(K−1)/2 pairs) or sparse (K/2 disjoint pairs).")
    policies: dict[str, float] | None = option(
        None, flag="--policy-shares", parse=policy_shares,
        help="Heterogeneous mix: the share of segments from each policy, ID=share,ID=share (sum 1).")
    seed: int = option(0, seed=True, help="Seed of every random draw.")
    policy_labels: str | None = option(None, help="Attach policy labels: true, pseudo or noisy.")
    policy_label_noise: float | None = option(None, low=0, help="σ of the Gaussian noise on log-probs (--policy-labels noisy).")
    batch_size: int = option(65536, positive=True, help="(state, action) pairs per critic forward pass.")
    compression: str | None = option(None, parse=compression_or_none, choices=COMPRESSION_NAMES,
                                     help="HDF5 compression: none (default), gzip or lzf.")
    truncation_tail: str = option(
        DEFAULT_TAIL, help="policy-regret's KL after a time limit: bootstrap (mean KL of the episode's last steps / "
                           "(1 − γ)) or zero (dropped).")
    tail_window: int | None = option(None, positive=True, help="Steps the bootstrap tail averages (default round(1/(1 − γ))).")
    kl_log_std_min: float | None = option(
        DEFAULT_KL_LOG_STD_MIN, parse=parse_kl_log_std_min, low=KL_LOG_STD_RANGE[0], high=KL_LOG_STD_RANGE[1],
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

    @property
    def score_names(self) -> tuple[str, ...]:
        """The score models, checked, in order."""
        names = parse_score_models(self.scores)
        if not names:
            raise PplkitError("no score model given", f"pass --score with one of {', '.join(SCORE_MODELS)}")
        return names

    @property
    def chosen_label_score(self) -> str:
        """The score model the labels use (default: the first)."""
        names = self.score_names
        chosen = self.label_score or names[0]
        if chosen not in SCORE_MODELS:
            raise PplkitError(f"unknown --label-score {chosen!r}", f"use one of {', '.join(SCORE_MODELS)}")
        if chosen not in names:
            raise PplkitError(f"--label-score {chosen!r} is not among the --score models {', '.join(names)}", f"add --score {chosen}")
        return chosen

    @property
    def critic_scores(self) -> tuple[str, ...]:
        """The score models that read the oracle's critic (all but ``reward``): an oracle is needed iff any."""
        return tuple(n for n in self.score_names if SCORE_MODELS[n].uses_critic)

    def critic_config(self) -> CriticConfig:
        """Settings of the critic pass."""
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

    def teacher(self) -> TeacherConfig:
        """The label model with its corruptions."""
        return TeacherConfig(
            model=self.label, temperature=self.temperature, beta=self.beta, bt_flip_rate=self.bt_flip_rate,
            tie_threshold=self.tie_threshold,
            mistake_rate=self.mistake_rate, skip_threshold=self.skip_threshold, myopic_gamma=self.myopic_gamma,
        )

    def check(self) -> None:
        """Raise :class:`PplkitError` for any parameter out of range (before reading files)."""
        label_score = self.chosen_label_score
        self.teacher().check()
        critic = self.critic_config()
        if self.critic_scores:
            critic.check()
        else:
            check_gamma(self.gamma)
        check_tail(self.truncation_tail, self.tail_window, self.gamma, used="policy-regret" in self.score_names)
        check_kl_log_std_min(self.kl_log_std_min)
        if self.seed < 0:
            raise PplkitError(f"--seed {self.seed} is negative", "pass a seed ≥ 0")
        if self.pairing not in PAIRINGS:
            raise PplkitError(f"unknown --pairing {self.pairing!r}", f"use one of {', '.join(PAIRINGS)}")
        if self.segment_length < 1:
            raise PplkitError(f"--segment-length {self.segment_length} must be at least 1", "pass e.g. 64 (CPL/PPL)")
        if self.segments < 2:
            raise PplkitError(f"--segments {self.segments} makes no pair", "pass --segments 2 or more")
        pair_count(self.segments, self.pairing)
        if self.myopic_gamma is not None and label_score in ("advantage-td", "mc-advantage"):
            raise PplkitError(
                f"--myopic-gamma needs a per-step score, but the label uses {label_score}",
                "label with reward, advantage or policy-regret",
            )
        if self.policy_labels is not None and self.policy_labels not in POLICY_LABEL_MODES:
            raise PplkitError(f"unknown --policy-labels mode {self.policy_labels!r}", f"use one of {', '.join(POLICY_LABEL_MODES)}")
        if self.policy_labels is None and self.policy_label_noise is not None:
            raise PplkitError("--policy-label-noise needs --policy-labels noisy", "add --policy-labels noisy")
        if self.compression not in COMPRESSIONS:
            raise PplkitError(f"unknown --compression {self.compression!r}", "use gzip, lzf or none")
        check_options(self)  # the declared ranges (--mc-rollouts, --mc-horizon, …)
        if self.ranked_lists is not None:
            if self.pairing == "dense":
                raise PplkitError("--ranked-lists makes its own pairs (all pairs within each list)", "drop --pairing dense")
            if self.skip_threshold is not None:
                raise PplkitError("--skip-threshold does not apply to --ranked-lists (every segment is placed in a list)",
                                  "drop --skip-threshold")
            split_into_lists(self.segments, self.ranked_lists)
        if self.critic_scores:  # a lower bound (1-dim spaces, no hidden layer): the exact one follows with the oracle
            check_critic_memory(critic)
        if "mc-advantage" in self.score_names:
            check_env_steps(2 * self.segments * self.mc_rollouts * self.mc_horizon,
                            f"mc-advantage with --segments {self.segments} × --mc-rollouts {self.mc_rollouts} × "
                            f"--mc-horizon {self.mc_horizon} (2 K H a segment)",
                            "label fewer segments, or pass a smaller --mc-rollouts or --mc-horizon")

    def to_dict(self) -> dict[str, Any]:
        """Every parameter as plain JSON."""
        data = dataclasses.asdict(self)
        data["scores"] = list(self.score_names)
        data["label_score"] = self.chosen_label_score
        data["kl_samples"] = self.critic_config().kl_samples
        return data


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream]))


def _library_versions() -> dict[str, str]:
    import h5py
    import stable_baselines3
    import torch

    return {"pplkit": __version__, "numpy": np.__version__, "torch": torch.__version__,
            "stable_baselines3": stable_baselines3.__version__, "h5py": h5py.__version__}


ORACLE_HINT = "pass --oracle ZOO_DIR_OR_ZIP, or use --score reward"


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

    return load_oracle(path, key=oracle_policy)


def check_critic_memory(critic: CriticConfig, obs_dim: int = 1, act_dim: int = 1, hidden: tuple[int, ...] = ()) -> None:
    """Refuse a critic pass whose batches would not fit in the memory available now (before any allocation)."""
    check_memory(f"the critic pass with --value-samples {critic.value_samples}, kl_samples {critic.kl_samples} and "
                 f"--batch-size {critic.batch_size}", critic_pass_bytes(critic, obs_dim, act_dim, hidden),
                 "pass a smaller --value-samples (CPL uses 64) or --batch-size")


def _hidden_sizes(model: Any) -> tuple[int, ...]:
    """Output sizes of every Linear layer of an SB3 policy (actor and critics), ``()`` if it has none."""
    policy = getattr(model, "policy", model)
    if not isinstance(policy, torch.nn.Module):
        return ()
    return tuple(m.out_features for m in policy.modules() if isinstance(m, torch.nn.Linear))


def _check_oracle(oracle: OracleLike | None, rollouts: Rollouts, config: LabelConfig) -> None:
    if not require_oracle(config, oracle):
        return
    check_critic_memory(config.critic_config(), int(np.prod(rollouts.observation_space.shape or (1,))),
                        int(np.prod(rollouts.action_space.shape or (1,))), _hidden_sizes(oracle.model))
    env = getattr(oracle, "env", None)
    env_id = getattr(env, "env_id", None)
    if env_id is not None and env_id != rollouts.env.env_id:
        raise PplkitError(
            f"oracle {oracle.id!r} was trained on {env_id}, the rollouts are from {rollouts.env.env_id}",
            "label with the oracle of the environment the rollouts were recorded on",
        )
    check_oracle_spaces(oracle.model, rollouts)


@dataclasses.dataclass
class LabelledPairs:
    """What :func:`label_segments` finds for K segments and M0 candidate pairs.

    ``results`` the score models' :class:`~pplkit.label.scores.SegmentScores`; ``scores`` /
    ``stderr`` their values and standard errors (K,) by name (plus ``<label score>-myopic``
    with ``--myopic-gamma``); ``teacher_scores (K,)`` the scores the label rule reads;
    ``labelled`` the label model's outcome over the candidates; ``a``/``b (M,)`` the kept
    pairs; ``flip (M,)`` their flip probabilities (``None`` without Monte-Carlo noise);
    ``variance (M,)`` Var(S_a − S_b) of the label score's Monte-Carlo noise (the flip
    probabilities' input; ``None`` without it); ``policy_labels`` per segment (``None`` unless
    asked); ``stats`` the critic pass; ``parts`` the score parts ``<model>.<part> (K,)``
    (policy-regret's); ``kl_bound`` what the KL's log-std floor changed
    (:func:`pplkit.label.kl_bound.bound_report`).
    """

    results: dict[str, SegmentScores]
    scores: dict[str, np.ndarray]
    stderr: dict[str, np.ndarray]
    teacher_scores: np.ndarray
    labelled: PairLabels
    a: np.ndarray
    b: np.ndarray
    flip: np.ndarray | None
    variance: np.ndarray | None
    policy_labels: PolicyLabels | None
    stats: PassStats
    myopic_weights: WindowWeights | None = None
    parts: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    kl_bound: dict[str, Any] | None = None


def label_segments(
    rollouts: Rollouts, segments: Segments, pair_a: np.ndarray, pair_b: np.ndarray, oracle: OracleLike | None,
    config: LabelConfig, *, progress: ProgressFn | None = None, executor: Executor | None = None,
    noise_keys: np.ndarray | None = None, mc_progress: ProgressFn | None = None,
) -> LabelledPairs:
    """Score ``segments`` of ``rollouts`` and label the candidate pairs ``(pair_a, pair_b) (M0,)``.

    The one code path of ``pplkit label`` (:func:`build_labels`) and of the online teacher
    (:mod:`pplkit.teacher`): policy labels, the shared critic pass, myopic weights, the label
    model with its corruptions (stream ``[seed, 4]``), flip probabilities. ``config`` must be
    checked (:meth:`LabelConfig.check`); its segment sampling options are not read here.
    ``noise_keys (T,) int64``: the step ids keying every seeded draw (default: the rows).
    ``mc_progress(env_steps_done, total)``: mc-advantage's rollouts (default: ``progress``).
    Skipping every pair is not an error here (M = 0).
    """
    names = config.score_names
    label_score = config.chosen_label_score
    teacher = config.teacher()
    critic = config.critic_config()
    uses_oracle = bool(config.critic_scores)
    policy_labels = None
    if config.policy_labels is not None:
        policy_labels = make_policy_labels(
            rollouts, segments, config.policy_labels, config.policy_label_noise,
            seed=config.seed if config.policy_labels == "noisy" else None, noise_keys=noise_keys,
        )
    if "policy-regret" in names:
        check_densities(rollouts, segments)

    results, stats = compute_scores(
        names, rollouts, segments, model=oracle.model if (oracle is not None and uses_oracle) else None,
        alpha=float(oracle.alpha) if (oracle is not None and uses_oracle) else 0.0, config=critic, progress=progress,
        executor=executor, noise_keys=noise_keys, monte_carlo=config.monte_carlo(), mc_progress=mc_progress,
    )
    chosen = results[label_score]
    scores = {n: r.values for n, r in results.items()}
    stderr = {n: r.stderr for n, r in results.items() if r.stderr is not None}

    myopic_weights = None
    teacher_scores = chosen.values
    if config.myopic_gamma is not None:
        myopic_weights = WindowWeights.myopic(config.gamma, config.myopic_gamma, segments.length)
        teacher_scores = chosen.reweighted(myopic_weights)
        scores[label_score + MYOPIC_SUFFIX] = teacher_scores

    s = chosen.values
    labelled = label_pairs(s[pair_a], s[pair_b], teacher, _rng(config.seed, STREAM_LABELS),
                           teacher_scores[pair_a], teacher_scores[pair_b])
    a, b = pair_a[labelled.keep], pair_b[labelled.keep]
    flip = None
    variance = chosen.difference_variance(a, b, myopic_weights) if len(a) else None
    if variance is not None:
        flip = flip_probability(teacher_scores[a] - teacher_scores[b], variance)
    parts = {f"{n}.{p}": v for n, r in results.items() for p, v in (r.parts or {}).items()}
    kl_bound = bound_report(config.kl_log_std_min, results, label_score, pair_a, pair_b, labelled, teacher,
                            _rng(config.seed, STREAM_LABELS), stats, myopic_weights)
    return LabelledPairs(results, scores, stderr, teacher_scores, labelled, a, b, flip, variance, policy_labels, stats,
                         myopic_weights, parts, kl_bound)


def build_labels(
    rollouts: Rollouts, oracle: OracleLike | None, config: LabelConfig, *, rollouts_path: str = "<memory>",
    progress: ProgressFn | None = None, executor: Executor | None = None, mc_progress: ProgressFn | None = None,
) -> Labels:
    """Everything of :func:`label_rollouts` except reading and writing files."""
    config.check()
    names = config.score_names
    label_score = config.chosen_label_score
    teacher = config.teacher()
    critic = config.critic_config()
    _check_oracle(oracle, rollouts, config)
    if "mc-advantage" in names:
        check_restorable(rollouts)
    uses_oracle = bool(config.critic_scores)

    segments = sample_segments(
        rollouts.episode_offset, rollouts.episode_length, rollouts.episode_policy, rollouts.policy_ids(),
        config.segments, config.segment_length, _rng(config.seed, STREAM_SEGMENTS), config.policies,
    )
    pair_a, pair_b = make_pairs(segments.n_segments, config.pairing)
    done = label_segments(rollouts, segments, pair_a, pair_b, oracle, config, progress=progress, executor=executor,
                          mc_progress=mc_progress)
    labelled, a, b, flip, s = done.labelled, done.a, done.b, done.flip, done.results[label_score].values
    scores, stderr, policy_labels, stats = done.scores, done.stderr, done.policy_labels, done.stats
    lists = None
    if config.ranked_lists is not None:  # LiRE: the lists' implied pairs replace the candidate pairs
        lists, labelled, a, b, flip = _ranked_lists(done, config, label_score)
    if len(a) == 0:
        raise PplkitError(
            f"--skip-threshold {config.skip_threshold} skips every one of the {len(pair_a)} pairs",
            "lower the skip threshold (scores are in the label score's units; see pplkit info on a run without it)",
        )

    provenance = {
        "pplkit_version": __version__,
        "libraries": _library_versions(),
        "rollouts": {
            "path": str(rollouts_path),
            "content_sha256": rollouts.attrs.get("content_sha256", ""),
            "env_id": rollouts.env.env_id,
            "n_steps": rollouts.n_steps,
            "n_episodes": rollouts.n_episodes,
        },
        "oracle": None if (oracle is None or not uses_oracle) else {
            "id": str(oracle.id), "sha256": str(oracle.sha256), "path": str(oracle.path), "alpha": float(oracle.alpha),
            # a refit oracle's record (pplkit oracle refit: parent, rollouts, steps, TD errors); absent otherwise
            **({"refit": oracle.refit} if getattr(oracle, "refit", None) else {}),
        },
        "config": config.to_dict(),
        "segments": {
            "count": segments.n_segments, "length": segments.length, "pairing": config.pairing,
            "policies": config.policies, "sampling": "uniform over all valid windows inside episodes, without replacement",
        },
        "scores": {
            "models": list(names), "label_score": label_score, "gamma": config.gamma,
            "value_samples": critic.value_samples, "q_reduce": critic.q_reduce, "kl_samples": critic.kl_samples,
            "noise_page_steps": NOISE_PAGE_STEPS, "batch_size": critic.batch_size,
            "myopic_score": (label_score + MYOPIC_SUFFIX) if config.myopic_gamma is not None else None,
            "stderr": sorted(stderr),
            "truncation_tail": {**describe_tail(config.truncation_tail, config.tail_window, config.gamma),
                                "applies_to": "policy-regret", "used": "policy-regret" in names},
            "kl_log_std_min": done.kl_bound, "score_parts": sorted(done.parts),
            "mc_advantage": getattr(done.results.get("mc-advantage"), "run", None),
        },
        "label": {**teacher.to_dict(), "candidate_pairs": int(len(pair_a)), "skipped_pairs": int(len(pair_a) - len(a)),
                  "flip_probability": flip is not None, "bradley_terry": _bradley_terry(teacher, labelled.temperature),
                  **({} if lists is None else {"ranked_lists": {
                      "lists": len(lists.groups), "segments": int(segments.n_segments),
                      "comparisons": int(lists.comparisons.sum()), "implied_pairs": int(len(a)),
                      "insertion": "binary, against the first segment of the middle group; equal joins the group",
                      "comparison_stream": [config.seed, STREAM_RANKED_LISTS, "list"],
                      "orientation_stream": [config.seed, STREAM_RANKED_LISTS, len(lists.groups)],
                      "note": "kl_log_std_min counts refer to the sparse candidate pairing, not the list pairs"}})},
        "policy_labels": None if policy_labels is None else {
            "mode": policy_labels.mode, "noise_sigma": config.policy_label_noise,
            "noise": None if policy_labels.mode != "noisy" else "one N(0, sigma^2) draw per recorded step, keyed by its row",
        },
        "seeds": {
            "seed": config.seed,
            "streams": {"segments": [config.seed, STREAM_SEGMENTS], "value_actions": [config.seed, STREAM_VALUE_ACTIONS, "page"],
                        "kl_normal": [config.seed, STREAM_KL, "page"], "kl_uniform": [config.seed, STREAM_KL + 100, "page"],
                        "labels": [config.seed, STREAM_LABELS],
                        "policy_label_noise": [config.seed, STREAM_POLICY_LABEL_NOISE, "page"],
                        "mc_rollouts": [config.seed, STREAM_ROLLOUTS, "state key", "rollout"]},
        },
    }
    labels = Labels(
        segment_episode=segments.episode, segment_start=segments.start,
        segment_length=np.full(segments.n_segments, segments.length, dtype=np.int32),
        segment_step_index=segments.step_index, segment_policy=segments.policy,
        scores=scores, pair_a=a, pair_b=b, score_a=s[a], score_b=s[b],
        probability=labelled.probability, label=labelled.label, policies=list(rollouts.policies),
        label_score=label_score, length=segments.length, provenance=provenance, scores_stderr=stderr,
        score_parts=done.parts, flip_probability=flip, policy_labels=policy_labels,
        human={} if lists is None else lists.arrays(),
    )
    labels.attrs["critic_pass"] = dataclasses.asdict(stats) if isinstance(stats, PassStats) else {}
    return labels


def _ranked_lists(done: LabelledPairs, config: LabelConfig, label_score: str) -> tuple[
        RankedLists, PairLabels, np.ndarray, np.ndarray, np.ndarray | None]:
    """``--ranked-lists Q``: the lists, their implied pairs' labels, rows a / b and flip probabilities."""
    teacher = config.teacher()
    values = done.results[label_score].values
    lists = scripted_lists(values, done.teacher_scores, int(config.ranked_lists or 0), teacher, config.seed,
                           MAX_DENSE_PAIRS)
    a, b, probability, label = list_labels(lists, values, done.teacher_scores, teacher, config.seed)
    tie = label == 0.5
    labelled = PairLabels(np.ones(len(a), dtype=bool), probability, label, tie, np.zeros(len(a), dtype=bool),
                          lists.temperature)
    flip = None
    variance = done.results[label_score].difference_variance(a, b, done.myopic_weights) if len(a) else None
    if variance is not None:
        flip = flip_probability(done.teacher_scores[a] - done.teacher_scores[b], variance)
    return lists, labelled, a, b, flip


def _bradley_terry(teacher: TeacherConfig, tau: float | None) -> dict[str, Any] | None:
    """Provenance of the Bradley-Terry rule: the setting given, its value and the τ used."""
    param = teacher.bt_parameter
    if param is None:
        return None
    return {"parameter": param[0], "value": param[1], "temperature": tau, "beta": None if tau is None else 1.0 / tau,
            "formula": "P(a > b) = sigmoid((S_a - S_b) / temperature)"}


def label_rollouts(
    rollouts_path: Path | str, oracle: OracleLike | None, out: Path | str, config: LabelConfig, *,
    progress: ProgressFn | None = None, command: str | None = None, executor: Executor | None = None,
    mc_progress: ProgressFn | None = None,
) -> Labels:
    """Label the rollouts file ``rollouts_path`` with ``oracle`` (``None`` for reward only); write ``out``.

    Returns the :class:`Labels` written; ``labels.attrs["content_sha256"]`` is the file's checksum.
    ``executor`` runs the critic pass and mc-advantage's rollouts as its units
    (:mod:`pplkit.build.ray_executor`); same file. ``progress(states_done, total)`` follows the
    critic pass, ``mc_progress(env_steps_done, total)`` mc-advantage's rollouts (default: ``progress``).
    """
    config.check()
    rollouts_path = Path(rollouts_path)
    out = Path(out)
    refuse_overlap({"--out": out}, {"the rollouts file it labels": rollouts_path, "the oracle it reads": oracle_inputs(oracle)})
    # Hold the output for the whole run: a second labeller of the same --out fails now, not
    # after its critic pass, and never races the first one's write.
    with claim_output(out):
        # Per-step arrays stay on disk: the critic pass reads the rows of covered steps in slabs.
        # Units of an executor outside this process (Ray) get the arrays themselves, as before:
        # a worker on another node cannot open this file.
        # Checksums recomputed and values checked as export does: labels of a bit-flipped or NaN step are refused.
        rollouts, _ = read_checked_rollouts(rollouts_path, lazy=executor is None or executor.in_process,
                                            kinds=("rollouts", "dataset"))
        try:
            labels = build_labels(rollouts, oracle, config, rollouts_path=str(rollouts_path.resolve()), progress=progress,
                                  executor=executor, mc_progress=mc_progress)
        finally:
            rollouts.close()
        digest = write_labels(out, labels, compression=config.compression, command=command)
    labels.attrs["content_sha256"] = digest
    labels.attrs["path"] = str(out)
    return labels
