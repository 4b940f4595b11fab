"""pplkit.label.preferences and policy_labels: label models, B-Pref corruptions, flip probability, policy labels."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pplkit.errors import PplkitError
from pplkit.label.policy_labels import make_policy_labels, policy_label_noise
from pplkit.label.preferences import LabelModelConfig, flip_probability, label_pairs, sigmoid
from pplkit.label.segments import Segments, sample_segments
from tests.fixtures_rollouts import default_policies, synthetic_rollouts

A = np.array([1.0, 2.0, 3.0, 3.0, -1.0])
B = np.array([0.0, 3.0, 3.0, 2.95, -0.5])


def rng(seed=0):
    return np.random.default_rng(seed)


def test_deterministic_labels_and_ties():
    out = label_pairs(A, B, LabelModelConfig(), rng())
    assert out.label.tolist() == [1.0, 0.0, 0.5, 1.0, 0.0]
    assert out.probability.tolist() == [1.0, 0.0, 0.5, 1.0, 0.0]
    assert out.label.dtype == np.float32 and out.keep.all()
    out = label_pairs(A, B, LabelModelConfig(tie_threshold=0.1), rng())
    assert out.label.tolist() == [1.0, 0.0, 0.5, 0.5, 0.0]
    assert out.tie.tolist() == [False, False, True, True, False]
    # |Δ| = 0.5 exactly at the threshold is a tie (≤).
    assert label_pairs(A, B, LabelModelConfig(tie_threshold=0.5), rng()).label.tolist() == [1.0, 0.0, 0.5, 0.5, 0.5]


def test_bradley_terry_probability_and_seeded_sample():
    # B-Pref's β = 2 (what `temperature=2.0` meant before label definitions 2): P = σ(2 ΔS).
    teacher = LabelModelConfig(model="bradley-terry", beta=2.0)
    out = label_pairs(A, B, teacher, rng(5))
    assert out.temperature == 0.5
    delta = A - B
    p = 1 / (1 + np.exp(-2.0 * delta))
    p[2] = 0.5  # exact tie
    np.testing.assert_allclose(out.probability, p, rtol=1e-12)
    u = rng(5).random(5)  # the first draws are the Bernoulli uniforms
    expected = (u < 1 / (1 + np.exp(-2.0 * delta))).astype(float)
    expected[2] = 0.5
    assert out.label.tolist() == expected.tolist()
    again = label_pairs(A, B, teacher, rng(5))
    assert np.array_equal(out.label, again.label)
    # Many pairs with P = sigmoid(1) ≈ 0.731: the sample follows P.
    many = label_pairs(np.ones(20000), np.zeros(20000), LabelModelConfig(model="bradley-terry"), rng(1))
    assert abs(many.label.mean() - sigmoid(1.0)) < 0.015


def test_temperature_divides_and_beta_multiplies():
    # τ is a temperature: P = σ(ΔS/τ), larger τ = noisier; β is its inverse, P = σ(β ΔS).
    delta = A - B
    hot = label_pairs(A, B, LabelModelConfig(model="bradley-terry", temperature=4.0), rng(5))
    np.testing.assert_allclose(hot.probability[[0, 1, 3, 4]], 1 / (1 + np.exp(-delta[[0, 1, 3, 4]] / 4.0)), rtol=1e-12)
    sharp = label_pairs(A, B, LabelModelConfig(model="bradley-terry", beta=4.0), rng(5))
    np.testing.assert_allclose(sharp.probability[[0, 1, 3, 4]], 1 / (1 + np.exp(-4.0 * delta[[0, 1, 3, 4]])), rtol=1e-12)
    assert hot.temperature == 4.0 and sharp.temperature == 0.25
    assert abs(hot.probability[0] - 0.5) < abs(sharp.probability[0] - 0.5)  # a higher temperature is noisier
    assert LabelModelConfig(model="bradley-terry").fixed_temperature() == 1.0
    assert LabelModelConfig(model="bradley-terry", beta=2.0).bt_parameter == ("beta", 2.0)


def test_flip_rate_solves_the_temperature_on_any_score_scale():
    gen = np.random.default_rng(3)
    a, b = gen.normal(size=5000), gen.normal(size=5000)
    for scale in (1e-3, 1.0, 1e4):  # the same labels whatever the units of the scores
        out = label_pairs(scale * a, scale * b, LabelModelConfig(model="bradley-terry", bt_flip_rate=0.1), rng(2))
        flip = np.minimum(out.probability, 1 - out.probability)
        assert flip.mean() == pytest.approx(0.1, abs=1e-9)
        assert out.temperature == pytest.approx(scale * label_pairs(a, b, LabelModelConfig(model="bradley-terry", bt_flip_rate=0.1),
                                                                     rng(2)).temperature, rel=1e-9)
        # the labels disagree with the sign of ΔS about as often as asked
        against = (out.label == 1.0) != (a > b)
        assert abs(against.mean() - 0.1) < 0.015
    # ties (|ΔS| ≤ δ) are labelled 0.5 and left out of the mean
    tied = label_pairs(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 0.0]),
                       LabelModelConfig(model="bradley-terry", bt_flip_rate=0.3), rng())
    assert tied.probability[:2].tolist() == [0.5, 0.5] and min(tied.probability[2], 1 - tied.probability[2]) == pytest.approx(0.3)
    with pytest.raises(PplkitError, match="needs labelled pairs"):
        label_pairs(np.array([1.0, 2.0]), np.array([1.0, 2.0]), LabelModelConfig(model="bradley-terry", bt_flip_rate=0.3), rng())


def test_mistakes_flip_labels_and_mix_the_probability():
    out = label_pairs(A, B, LabelModelConfig(mistake_rate=1.0), rng())
    assert out.label.tolist() == [0.0, 1.0, 0.5, 0.0, 1.0]  # the tie is never flipped
    assert out.probability.tolist() == [0.0, 1.0, 0.5, 0.0, 1.0]
    eps = 0.3
    out = label_pairs(A, B, LabelModelConfig(mistake_rate=eps), rng(2))
    gen = rng(2)
    gen.random(5)
    flipped = gen.random(5) < eps
    clean = np.array([1.0, 0.0, 0.5, 1.0, 0.0])
    expected = np.where(flipped & (clean != 0.5), 1 - clean, clean)
    assert out.label.tolist() == expected.tolist()
    np.testing.assert_allclose(out.probability, np.where(clean == 0.5, 0.5, (1 - eps) * clean + eps * (1 - clean)))
    assert out.flipped.tolist() == (flipped & (clean != 0.5)).tolist()


def test_skip_threshold_drops_pairs_with_both_scores_low():
    a = np.array([-1.0, 2.0, -3.0, 0.0])
    b = np.array([-2.0, -5.0, 1.0, -0.1])
    out = label_pairs(a, b, LabelModelConfig(skip_threshold=0.0), rng())
    # B-Pref keeps max(S_a, S_b) > δ_skip: the last pair (max = 0) is skipped too.
    assert out.keep.tolist() == [False, True, True, False]
    assert out.label.tolist() == [1.0, 0.0]
    # Draws are per candidate pair: skipping does not shift the other pairs' randomness.
    bt = LabelModelConfig(model="bradley-terry")
    full = label_pairs(a, b, bt, rng(3))
    skipped = label_pairs(a, b, LabelModelConfig(model="bradley-terry", skip_threshold=0.0), rng(3))
    assert skipped.label.tolist() == full.label[[1, 2]].tolist()


def test_myopic_scores_drive_the_rule_but_ties_use_the_plain_scores():
    # Plain scores favour a; the myopic ones favour b: B-Pref's rule uses the myopic ones.
    out = label_pairs(np.array([2.0, 1.0]), np.array([1.0, 1.0]), LabelModelConfig(), rng(),
                      teacher_a=np.array([0.5, 3.0]), teacher_b=np.array([0.9, 1.0]))
    assert out.label.tolist() == [0.0, 0.5]


def test_label_model_config_is_checked_when_built():
    for bad, fragment in [(dict(model="plackett"), "model must be one of deterministic, bradley-terry, got 'plackett'"),
                          (dict(model="bradley-terry", temperature=0.0), "temperature must be positive, got 0"),
                          (dict(model="bradley-terry", beta=-1.0), "beta must be positive, got -1"),
                          (dict(model="bradley-terry", bt_flip_rate=0.5), r"bt-flip-rate must be in \(0, 0.5\), got 0.5"),
                          (dict(model="bradley-terry", temperature=1.0, beta=1.0), "--temperature and --beta both"),
                          (dict(temperature=2.0), "only applies to --label bradley-terry"),
                          (dict(mistake_rate=1.5), r"mistake-rate must be in \[0, 1\], got 1.5"),
                          (dict(tie_threshold=-1), "tie-threshold must be ≥ 0, got -1"),
                          (dict(skip_threshold=float("inf")), "skip-threshold must be a finite number, got inf"),
                          (dict(myopic_gamma=0.0), r"myopic-gamma must be in \(0, 1\], got 0")]:
        with pytest.raises(PplkitError, match=fragment):
            LabelModelConfig(**bad)
    ok = LabelModelConfig(model="bradley-terry", beta=2.0)
    with pytest.raises(PplkitError, match="tie-threshold must be ≥ 0"):  # dataclasses.replace builds, so checks, anew
        dataclasses.replace(ok, tie_threshold=-0.5)


def test_flip_probability_normal_approximation():
    p = flip_probability(np.array([1.0, -2.0, 0.0, 3.0, 0.0]), np.array([1.0, 1.0, 4.0, 0.0, 0.0]))
    phi = lambda z: 0.5 * math.erfc(-z / math.sqrt(2))  # noqa: E731
    np.testing.assert_allclose(p, [phi(-1.0), phi(-2.0), 0.5, 0.0, 0.0], rtol=1e-12)


# ---------------------------------------------------------------- policy labels


def _rollouts_and_segments(policies=None, episode_policy=(0, 0, 0)):
    r = synthetic_rollouts(lengths=(10, 8, 6), episode_policy=episode_policy, policies=policies, seed=3)
    seg = sample_segments(r.episode_offset, r.episode_length, r.episode_policy, r.policy_ids(), 6, 4, rng(0))
    return r, seg


def test_true_policy_labels_are_the_recorded_ones():
    r, seg = _rollouts_and_segments()
    pl = make_policy_labels(r, seg, "true")
    assert pl.mode == "true" and pl.log_prob.shape == (6, 4) and pl.dist_mean.shape == (6, 4, 1)
    for k in range(6):
        rows = slice(int(seg.step_index[k]), int(seg.step_index[k]) + 4)
        assert np.array_equal(pl.log_prob[k], r.log_prob[rows])
        assert np.array_equal(pl.dist_mean[k], r.dist_mean[rows])
        assert np.array_equal(pl.dist_log_std[k], r.dist_log_std[rows])
    assert np.array_equal(pl.policy, seg.policy)


def test_pseudo_policy_labels():
    r, seg = _rollouts_and_segments()
    pl = make_policy_labels(r, seg, "pseudo")
    assert pl.mode == "pseudo" and np.all(pl.log_prob == 0) and np.all(np.isnan(pl.dist_mean))
    # Pseudo labels need no recorded log-probs: fine for deterministic data.
    r2, seg2 = _rollouts_and_segments(policies=[default_policies()[3]])
    assert make_policy_labels(r2, seg2, "pseudo").log_prob.shape == (6, 4)


def test_noisy_policy_labels_are_seeded():
    r, seg = _rollouts_and_segments()
    true = make_policy_labels(r, seg, "true")
    a = make_policy_labels(r, seg, "noisy", 0.3, seed=7)
    b = make_policy_labels(r, seg, "noisy", 0.3, seed=7)
    c = make_policy_labels(r, seg, "noisy", 0.3, seed=8)
    assert np.array_equal(a.log_prob, b.log_prob) and not np.array_equal(a.log_prob, c.log_prob)
    expected = (true.log_prob.astype(np.float64) + 0.3 * policy_label_noise(7, seg.step_rows())).astype(np.float32)
    assert np.array_equal(a.log_prob, expected)
    assert a.noise_sigma == 0.3 and a.seed == 7 and np.array_equal(a.dist_mean, true.dist_mean)
    assert np.isnan(true.noise_sigma)  # no noise: the schema's missing float


def test_noisy_policy_labels_are_drawn_once_per_recorded_step():
    # Overlapping segments share steps: a policy label is a property of the step, so the
    # shared steps carry the same noisy log-prob in every segment.
    r = synthetic_rollouts(lengths=(40,), episode_policy=(0,), policies=[default_policies()[0]], seed=1)
    start = np.array([0, 3, 5, 10], dtype=np.int32)
    seg = Segments(episode=np.zeros(4, np.int32), start=start, step_index=start.astype(np.int64),
                   policy=np.zeros(4, np.int32), length=8)
    pl = make_policy_labels(r, seg, "noisy", 0.5, seed=3)
    by_step: dict[int, set] = {}
    for k, row in enumerate(seg.step_rows()):
        for j, t in enumerate(row):
            by_step.setdefault(int(t), set()).add(float(pl.log_prob[k, j]))
    shared = [t for t in by_step if sum(t in set(row) for row in seg.step_rows().tolist()) > 1]
    assert shared and all(len(by_step[t]) == 1 for t in by_step)
    # The draw depends on the step only: the same step gets it whatever the other segments are.
    alone = make_policy_labels(r, Segments(episode=np.zeros(1, np.int32), start=start[3:], step_index=start[3:].astype(np.int64),
                                           policy=np.zeros(1, np.int32), length=8), "noisy", 0.5, seed=3)
    np.testing.assert_array_equal(alone.log_prob[0], pl.log_prob[3])
    noise = (pl.log_prob.astype(np.float64) - r.log_prob[seg.step_rows()]) / 0.5
    assert abs(noise.std() - 1.0) < 0.5 and np.all(np.abs(noise) < 6)


def test_policy_label_errors():
    r, seg = _rollouts_and_segments(policies=default_policies()[:4:3], episode_policy=(0, 1, 1))
    with pytest.raises(PplkitError, match="needs recorded log-probs.*'sac-a\\+det' \\(deterministic\\)"):
        make_policy_labels(r, seg, "true")
    r, seg = _rollouts_and_segments()
    with pytest.raises(PplkitError, match="needs --policy-label-noise"):
        make_policy_labels(r, seg, "noisy", None, seed=0)
    with pytest.raises(PplkitError, match="only applies to --policy-labels noisy"):
        make_policy_labels(r, seg, "true", 0.1)
    with pytest.raises(PplkitError, match="unknown --policy-labels mode"):
        make_policy_labels(r, seg, "fake")
