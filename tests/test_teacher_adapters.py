"""pplkit.teacher.adapters against the interfaces as written: imitation's PreferenceGatherer, B-Pref's get_label."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pplkit.errors import PplkitError
from pplkit.label import LabelConfig, ModelOracle
from pplkit.label.preferences import sigmoid
from pplkit.record.policies import make_policy
from pplkit.teacher import Teacher
from pplkit.teacher.adapters import bpref_get_label, fragment_pairs_to_segments, imitation_gatherer
from tests.fixtures_rollouts import PENDULUM_ACT, tiny_sac

torch.set_num_threads(1)


def reward_teacher(**options):
    return Teacher(LabelConfig(scores=("reward",), gamma=1.0, **options), action_space=PENDULUM_ACT)


# --- imitation 1.0.1 (installed --no-deps by make install-test: it pins older gymnasium / SB3) ---


@pytest.fixture(scope="module")
def imitation():
    try:
        from imitation.algorithms import preference_comparisons
        from imitation.data import types
    except ImportError as exc:  # pragma: no cover - make install-test installs it
        print(f"imitation cannot be imported: {exc}")
        pytest.skip(f"imitation cannot be imported: {exc}")
    return preference_comparisons, types


def fragments(types, n=200, length=5, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        pair = []
        for _ in range(2):
            pair.append(types.TrajectoryWithRew(
                obs=rng.normal(size=(length + 1, 3)).astype(np.float32), acts=rng.uniform(-2, 2, (length, 1)).astype(np.float32),
                infos=None, terminal=False, rews=rng.normal(size=length).astype(np.float32)))
        out.append(tuple(pair))
    return out


def test_gatherer_is_an_imitation_preference_gatherer_and_matches_its_synthetic_one(imitation):
    pc, types = imitation
    pairs = fragments(types)
    mine = imitation_gatherer(reward_teacher(label="bradley-terry", temperature=2.0), probabilities=True)
    assert isinstance(mine, pc.PreferenceGatherer)
    theirs = pc.SyntheticGatherer(temperature=2.0, discount_factor=1.0, sample=False)
    np.testing.assert_allclose(mine(pairs), theirs(pairs), rtol=2e-6)
    rational = imitation_gatherer(reward_teacher())
    tied = pairs[:3] + [(pairs[3][0], pairs[3][0])]  # a fragment against itself: equal returns
    got = rational(tied)
    np.testing.assert_array_equal(got, pc.SyntheticGatherer(temperature=0, sample=False)(tied))
    assert got.dtype == np.float32 and got[3] == 0.5


def test_gatherer_sits_in_imitations_data_path(imitation):
    pc, types = imitation
    from imitation.util import logger as imit_logger

    rng = np.random.default_rng(1)
    trajectories = [types.TrajectoryWithRew(obs=rng.normal(size=(21, 3)).astype(np.float32),
                                            acts=rng.uniform(-2, 2, (20, 1)).astype(np.float32), infos=None, terminal=True,
                                            rews=rng.normal(size=20).astype(np.float32)) for _ in range(6)]
    frags = pc.RandomFragmenter(rng=rng)(trajectories, fragment_length=5, num_pairs=16)
    model = tiny_sac(seed=2, alpha=0.1)
    teacher = Teacher(LabelConfig(scores=("policy-regret",), value_samples=4, label="bradley-terry", temperature=1.0),
                      ModelOracle(model))
    gatherer = imitation_gatherer(teacher, behaviour=make_policy("sac", model))
    gatherer.logger = imit_logger.configure()  # what PreferenceComparisons does
    prefs = gatherer(frags)
    assert prefs.shape == (16,) and set(np.unique(prefs)) <= {0.0, 0.5, 1.0}
    answer = gatherer.last_answer
    segments = fragment_pairs_to_segments(frags)
    np.testing.assert_array_equal(segments.observations[:, 0], np.stack([f[0].obs[:-1] for f in frags]))
    assert np.isfinite(answer.score).all() and answer.flip_probability is not None
    dataset = pc.PreferenceDataset()
    dataset.push(frags, prefs)
    assert len(dataset) == 16


def test_gatherer_refuses_a_skipping_teacher_and_mixed_lengths(imitation):
    _, types = imitation
    with pytest.raises(PplkitError, match="answer every pair"):
        imitation_gatherer(reward_teacher(skip_threshold=0.0))
    a, b = fragments(types, 1, 5)[0], fragments(types, 1, 4)[0]
    with pytest.raises(PplkitError, match="different lengths"):
        imitation_gatherer(reward_teacher())([a, b])


# --- B-Pref's get_label contract ---


def bpref_reference(sa_1, sa_2, r_1, r_2, thres_skip, thres_equal, gamma):
    """B-Pref's rational scripted teacher as its contract states (no β, no mistakes), written out here.

    Sums of rewards; skip pairs whose larger sum is not above thres_skip (when it is > 0); equal when the
    sums differ by less than thres_equal; the rule compares sums with step k weighed gamma^(L−1−k);
    label 1 when the second is larger, −1 when equal.
    """
    s1, s2 = r_1.sum(axis=1), r_2.sum(axis=1)
    if thres_skip > 0:
        keep = (np.maximum(s1, s2) > thres_skip).reshape(-1)
        if not keep.any():
            return None, None, None, None, []
        sa_1, sa_2, r_1, r_2 = sa_1[keep], sa_2[keep], r_1[keep], r_2[keep]
        s1, s2 = r_1.sum(axis=1), r_2.sum(axis=1)
    equal = (np.abs(s1 - s2) < thres_equal).reshape(-1)
    L = r_1.shape[1]
    w = (gamma ** (L - 1 - np.arange(L)))[None, :, None]
    labels = (1 * ((w * r_1).sum(axis=1) < (w * r_2).sum(axis=1))).astype(np.int64)
    labels[equal] = -1
    return sa_1, sa_2, r_1, r_2, labels


def bpref_batch(n=3000, length=10, ds=3, da=1, seed=0):
    rng = np.random.default_rng(seed)
    sa = [rng.normal(size=(n, length, ds + da)).astype(np.float32) for _ in range(2)]
    r = [rng.normal(size=(n, length, 1)).astype(np.float32) for _ in range(2)]
    return sa[0], sa[1], r[0], r[1]


def test_bpref_get_label_equals_bprefs_rational_teacher():
    sa_1, sa_2, r_1, r_2 = bpref_batch()
    mine = bpref_get_label(reward_teacher(skip_threshold=0.5, tie_threshold=0.3, myopic_gamma=0.9), obs_dim=3)
    got = mine(sa_1, sa_2, r_1, r_2)
    ref = bpref_reference(sa_1, sa_2, r_1, r_2, thres_skip=0.5, thres_equal=0.3, gamma=0.9)
    assert 0 < len(got[4]) < len(sa_1)  # some skipped
    for g, r in zip(got, ref):
        np.testing.assert_array_equal(g, r)
    assert got[4].shape == (len(got[0]), 1) and set(np.unique(got[4])) == {-1, 0, 1}
    answer = mine.last_answer
    np.testing.assert_allclose(answer.score[:, 0], r_1[..., 0].astype(np.float64).sum(axis=1), rtol=1e-6, atol=1e-6)


def test_bpref_every_pair_skipped_returns_the_empty_answer():
    sa_1, sa_2, r_1, r_2 = bpref_batch(n=5)
    assert bpref_get_label(reward_teacher(skip_threshold=100.0), obs_dim=3)(sa_1, sa_2, r_1, r_2) == (None, None, None, None, [])


def test_bpref_beta_and_mistakes_have_bprefs_statistics():
    n = 20000
    sa_1, sa_2, r_1, r_2 = bpref_batch(n=n, length=4, seed=1)
    s1, s2 = r_1[..., 0].astype(np.float64).sum(1), r_2[..., 0].astype(np.float64).sum(1)
    labels = bpref_get_label(reward_teacher(label="bradley-terry", beta=2.0), obs_dim=3)(sa_1, sa_2, r_1, r_2)[4][:, 0]
    p_second = sigmoid(2.0 * (s2 - s1))  # B-Pref: softmax(β S₁, β S₂)[1]
    assert abs(labels.mean() - p_second.mean()) < 4 * math.sqrt(np.mean(p_second * (1 - p_second)) / n)
    hi = p_second > 0.9
    assert abs(labels[hi].mean() - p_second[hi].mean()) < 4 * math.sqrt(0.09 / hi.sum())
    wrong = bpref_get_label(reward_teacher(mistake_rate=0.25), obs_dim=3)(sa_1, sa_2, r_1, r_2)[4][:, 0] != (s2 > s1)
    assert abs(wrong.mean() - 0.25) < 4 * math.sqrt(0.25 * 0.75 / n)


def test_bpref_bad_shapes():
    sa_1, sa_2, r_1, r_2 = bpref_batch(n=4)
    with pytest.raises(PplkitError, match="not \\(B, L, 4 \\+ act_dim\\)"):
        bpref_get_label(reward_teacher(), obs_dim=4)(sa_1, sa_2, r_1, r_2)
    with pytest.raises(PplkitError, match="not \\(B, L"):
        bpref_get_label(reward_teacher(), obs_dim=3)(sa_1, sa_2[:2], r_1, r_2)
