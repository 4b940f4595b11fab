"""``pplkit label``: rollouts + oracle → segments, pairs, scores, preference and policy labels.

The stage reads as its pipeline, one pass down (:func:`label_rollouts`):

1. **read** — open the rollouts file, checksums and values checked (its per-step arrays as
   on-disk views, read by the rows the passes need: memory does not grow with the file's steps);
2. **segments** — sample K windows inside episodes and pair them (:mod:`pplkit.label.segments`);
3. **scores** — policy labels if asked (:mod:`pplkit.label.policy_labels`), then every score
   model from one shared per-step critic pass (:mod:`pplkit.label.scores`);
4. **pairs** — the label model with its corruptions labels the pairs, with flip
   probabilities (:mod:`pplkit.label.preferences`), or LiRE's ranked lists imply them
   (:mod:`pplkit.label.ranked_lists`);
5. **labels** — the arrays and their provenance as :class:`pplkit.storage.labels.Labels`;
6. **write** — atomically (:func:`pplkit.storage.labels.write_labels`).

The config (:class:`pplkit.label.config.LabelConfig`) was checked when built; the inputs
(oracle, rollouts) are checked against it before any critic work, so every user mistake is
raised as :class:`PplkitError` and nothing is written then. Same inputs and seed → the same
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
from pathlib import Path
from typing import Any

import numpy as np

from pplkit._version import __version__
from pplkit.errors import PplkitError
from pplkit.executor import Executor
from pplkit.label.config import LabelConfig
from pplkit.label.discounting import WindowWeights
from pplkit.label.kl_bound import bound_report
from pplkit.label.monte_carlo import STREAM_ROLLOUTS, check_restorable
from pplkit.label.oracle_input import OracleLike, check_oracle, oracle_inputs
from pplkit.label.policy_labels import STREAM_POLICY_LABEL_NOISE, make_policy_labels
from pplkit.label.preferences import LabelModelConfig, PairLabels, flip_probability, label_pairs
from pplkit.label.ranked_lists import STREAM_RANKED_LISTS, RankedLists, list_labels, scripted_lists
from pplkit.label.scores import SegmentScores, compute_scores
from pplkit.label.segments import MAX_DENSE_PAIRS, Segments, make_pairs, sample_segments
from pplkit.label.step_estimates import PassStats, ProgressFn
from pplkit.label.step_noise import NOISE_PAGE_STEPS, STREAM_KL, STREAM_VALUE_ACTIONS
from pplkit.label.truncation import describe as describe_tail
from pplkit.storage.atomic import claim_output
from pplkit.storage.labels import Labels, PolicyLabels, write_labels
from pplkit.storage.paths import refuse_overlap
from pplkit.storage.rollouts import Rollouts, read_checked_rollouts

STREAM_SEGMENTS = 1
STREAM_LABELS = 4
MYOPIC_SUFFIX = "-myopic"


def label_rollouts(
    config: LabelConfig, rollouts_path: Path | str, oracle: OracleLike | None, out: Path | str, *,
    progress: ProgressFn | None = None, command: str | None = None, executor: Executor | None = None,
    mc_progress: ProgressFn | None = None,
) -> Labels:
    """Label the rollouts file ``rollouts_path`` with ``oracle`` (``None`` for reward only); write ``out``.

    Returns the :class:`Labels` written; ``labels.attrs["content_sha256"]`` is the file's checksum.
    ``executor`` runs the critic pass and mc-advantage's rollouts as its units
    (:mod:`pplkit.build.ray_executor`); same file. ``progress(states_done, total)`` follows the
    critic pass, ``mc_progress(env_steps_done, total)`` mc-advantage's rollouts (default: ``progress``).
    """
    rollouts_path = Path(rollouts_path)
    out = Path(out)
    refuse_overlap({"--out": out}, {"the rollouts file it labels": rollouts_path, "the oracle it reads": oracle_inputs(oracle)})
    # Hold the output for the whole run: a second labeller of the same --out fails now, not
    # after its critic pass, and never races the first one's write.
    with claim_output(out):
        # read. Per-step arrays stay on disk: the critic pass reads the rows of covered steps in slabs.
        # Units of an executor outside this process (Ray) get the arrays themselves, as before:
        # a worker on another node cannot open this file.
        # Checksums recomputed and values checked as export does: labels of a bit-flipped or NaN step are refused.
        rollouts, _ = read_checked_rollouts(rollouts_path, lazy=executor is None or executor.in_process,
                                            kinds=("rollouts", "dataset"))
        try:  # segments → scores → pairs → labels
            labels = build_labels(config, rollouts, oracle, rollouts_path=str(rollouts_path.resolve()), progress=progress,
                                  executor=executor, mc_progress=mc_progress)
        finally:
            rollouts.close()
        digest = write_labels(out, labels, compression=config.compression, command=command)  # write
    labels.attrs["content_sha256"] = digest
    labels.attrs["path"] = str(out)
    return labels


def build_labels(
    config: LabelConfig, rollouts: Rollouts, oracle: OracleLike | None, *, rollouts_path: str = "<memory>",
    progress: ProgressFn | None = None, executor: Executor | None = None, mc_progress: ProgressFn | None = None,
) -> Labels:
    """Everything of :func:`label_rollouts` between reading and writing: segments → scores → pairs → labels."""
    check_oracle(config, oracle, rollouts)
    if "mc-advantage" in config.score_names:
        check_restorable(rollouts)
    segments = sample_segments(
        rollouts.episode_offset, rollouts.episode_length, rollouts.episode_policy, rollouts.policy_ids(),
        config.segments, config.segment_length, _rng(config.seed, STREAM_SEGMENTS), config.policies,
    )
    pair_a, pair_b = make_pairs(segments.n_segments, config.pairing)
    done = label_segments(config, rollouts, segments, pair_a, pair_b, oracle, progress=progress, executor=executor,
                          mc_progress=mc_progress)
    if config.ranked_lists is not None:  # LiRE: the lists' implied pairs replace the candidate pairs
        done = _ranked_lists(config, done)
    if len(done.a) == 0:
        raise PplkitError(
            f"--skip-threshold {config.skip_threshold} skips every one of the {len(pair_a)} pairs",
            "lower the skip threshold (scores are in the label score's units; see pplkit info on a run without it)",
        )
    return _labels(config, rollouts, oracle, segments, done, rollouts_path)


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
    (:func:`pplkit.label.kl_bound.bound_report`); ``candidates`` M0; ``lists`` LiRE's ranked
    lists where they replaced the candidate pairs (:func:`build_labels`), else ``None``.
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
    candidates: int = 0
    lists: RankedLists | None = None


def label_segments(
    config: LabelConfig, rollouts: Rollouts, segments: Segments, pair_a: np.ndarray, pair_b: np.ndarray,
    oracle: OracleLike | None, *, progress: ProgressFn | None = None, executor: Executor | None = None,
    noise_keys: np.ndarray | None = None, mc_progress: ProgressFn | None = None,
) -> LabelledPairs:
    """Score ``segments`` of ``rollouts`` and label the candidate pairs ``(pair_a, pair_b) (M0,)``.

    The one code path of ``pplkit label`` (:func:`build_labels`) and of the online teacher
    (:mod:`pplkit.teacher`): policy labels, the shared critic pass, myopic weights, the label
    model with its corruptions (stream ``[seed, 4]``), flip probabilities. ``config``'s
    segment sampling options are not read here. ``noise_keys (T,) int64``: the step ids keying
    every seeded draw (default: the rows). ``mc_progress(env_steps_done, total)``:
    mc-advantage's rollouts (default: ``progress``). Skipping every pair is not an error here (M = 0).
    """
    names = config.score_names
    label_score = config.chosen_label_score
    teacher = config.teacher()
    uses_oracle = bool(config.critic_scores)
    policy_labels = None
    if config.policy_labels is not None:
        policy_labels = make_policy_labels(
            rollouts, segments, config.policy_labels, config.policy_label_noise,
            seed=config.seed if config.policy_labels == "noisy" else None, noise_keys=noise_keys,
        )

    results, stats = compute_scores(
        names, rollouts, segments, model=oracle.model if (oracle is not None and uses_oracle) else None,
        alpha=float(oracle.alpha) if (oracle is not None and uses_oracle) else 0.0, config=config.critic_config(),
        progress=progress, executor=executor, noise_keys=noise_keys, monte_carlo=config.monte_carlo(),
        mc_progress=mc_progress,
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
    variance, flip = _flip(chosen, teacher_scores, a, b, myopic_weights)
    parts = {f"{n}.{p}": v for n, r in results.items() for p, v in (r.parts or {}).items()}
    kl_bound = bound_report(config.kl_log_std_min, results, label_score, pair_a, pair_b, labelled, teacher,
                            _rng(config.seed, STREAM_LABELS), stats, myopic_weights)
    return LabelledPairs(results, scores, stderr, teacher_scores, labelled, a, b, flip, variance, policy_labels, stats,
                         myopic_weights, parts, kl_bound, candidates=int(len(pair_a)))


def _flip(chosen: SegmentScores, teacher_scores: np.ndarray, a: np.ndarray, b: np.ndarray,
          weights: WindowWeights | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Var(S_a − S_b) of pairs ``(a, b)`` and their flip probabilities (both ``None`` without Monte-Carlo noise)."""
    variance = chosen.difference_variance(a, b, weights) if len(a) else None
    flip = None if variance is None else flip_probability(teacher_scores[a] - teacher_scores[b], variance)
    return variance, flip


def _ranked_lists(config: LabelConfig, done: LabelledPairs) -> LabelledPairs:
    """``--ranked-lists Q``: the lists, their implied pairs' labels, rows a / b and flip probabilities."""
    teacher = config.teacher()
    chosen = done.results[config.chosen_label_score]
    lists = scripted_lists(chosen.values, done.teacher_scores, int(config.ranked_lists or 0), teacher, config.seed,
                           MAX_DENSE_PAIRS)
    a, b, probability, label = list_labels(lists, chosen.values, done.teacher_scores, teacher, config.seed)
    tie = label == 0.5
    labelled = PairLabels(np.ones(len(a), dtype=bool), probability, label, tie, np.zeros(len(a), dtype=bool),
                          lists.temperature)
    variance, flip = _flip(chosen, done.teacher_scores, a, b, done.myopic_weights)
    return dataclasses.replace(done, labelled=labelled, a=a, b=b, flip=flip, variance=variance, lists=lists)


def _labels(config: LabelConfig, rollouts: Rollouts, oracle: OracleLike | None, segments: Segments, done: LabelledPairs,
            rollouts_path: str) -> Labels:
    """The labels file's arrays and provenance."""
    label_score = config.chosen_label_score
    s = done.results[label_score].values
    labels = Labels(
        segment_episode=segments.episode, segment_start=segments.start,
        segment_length=np.full(segments.n_segments, segments.length, dtype=np.int32),
        segment_step_index=segments.step_index, segment_policy=segments.policy,
        scores=done.scores, pair_a=done.a, pair_b=done.b, score_a=s[done.a], score_b=s[done.b],
        probability=done.labelled.probability, label=done.labelled.label, policies=list(rollouts.policies),
        label_score=label_score, length=segments.length,
        provenance=_provenance(config, rollouts, oracle, segments, done, rollouts_path), scores_stderr=done.stderr,
        score_parts=done.parts, flip_probability=done.flip, policy_labels=done.policy_labels,
        human={} if done.lists is None else done.lists.arrays(),
    )
    labels.attrs["critic_pass"] = dataclasses.asdict(done.stats) if isinstance(done.stats, PassStats) else {}
    return labels


def _provenance(config: LabelConfig, rollouts: Rollouts, oracle: OracleLike | None, segments: Segments,
                done: LabelledPairs, rollouts_path: str) -> dict[str, Any]:
    """Every input and setting of the labelling: pplkit and library versions, rollouts, oracle, options, seeds."""
    names = config.score_names
    label_score = config.chosen_label_score
    teacher = config.teacher()
    critic = config.critic_config()
    uses_oracle = bool(config.critic_scores)
    lists, policy_labels = done.lists, done.policy_labels
    return {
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
            **({"refit": refit} if (refit := getattr(oracle, "refit", None)) else {}),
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
            "stderr": sorted(done.stderr),
            "truncation_tail": {**describe_tail(config.truncation_tail, config.tail_window, config.gamma),
                                "applies_to": "policy-regret", "used": "policy-regret" in names},
            "kl_log_std_min": done.kl_bound, "score_parts": sorted(done.parts),
            "mc_advantage": getattr(done.results.get("mc-advantage"), "run", None),
        },
        "label": {**teacher.to_dict(), "candidate_pairs": done.candidates, "skipped_pairs": int(done.candidates - len(done.a)),
                  "flip_probability": done.flip is not None,
                  "bradley_terry": _bradley_terry(teacher, done.labelled.temperature),
                  **({} if lists is None else {"ranked_lists": {
                      "lists": len(lists.groups), "segments": int(segments.n_segments),
                      "comparisons": int(lists.comparisons.sum()), "implied_pairs": int(len(done.a)),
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


def _bradley_terry(teacher: LabelModelConfig, tau: float | None) -> dict[str, Any] | None:
    """Provenance of the Bradley-Terry rule: the setting given, its value and the τ used."""
    param = teacher.bt_parameter
    if param is None:
        return None
    return {"parameter": param[0], "value": param[1], "temperature": tau, "beta": None if tau is None else 1.0 / tau,
            "formula": "P(a > b) = sigmoid((S_a - S_b) / temperature)"}


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream]))


def _library_versions() -> dict[str, str]:
    import h5py
    import stable_baselines3
    import torch

    return {"pplkit": __version__, "numpy": np.__version__, "torch": torch.__version__,
            "stable_baselines3": stable_baselines3.__version__, "h5py": h5py.__version__}


# LabelConfig is re-exported: ``from pplkit.label.labeller import LabelConfig`` predates pplkit.label.config.
__all__ = ["MYOPIC_SUFFIX", "STREAM_LABELS", "STREAM_SEGMENTS", "LabelConfig", "LabelledPairs", "build_labels",
           "label_rollouts", "label_segments"]
