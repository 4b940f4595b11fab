"""pplkit.teacher: the online teacher gives the numbers of ``pplkit label``, and its noise knobs' statistics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.errors import PplkitError
from pplkit.label import LabelConfig, ModelOracle, build_labels
from pplkit.label.preferences import sigmoid
from pplkit.record.policies import make_policy
from pplkit.storage.labels import read_labels
from pplkit.storage.rollouts import write_rollouts
from pplkit.teacher import SegmentPairs, Teacher, load_teacher
from tests.fixtures_rollouts import PENDULUM_ACT, default_policies, synthetic_rollouts, tiny_sac

torch.set_num_threads(1)
runner = CliRunner()
L = 8


@pytest.fixture(scope="module")
def model():
    return tiny_sac(seed=1, alpha=0.1)


def pairs_of(rollouts, segment_step_index, segment_policy, segment_episode, pair_a, pair_b, length):
    """The labelled segment pairs of an offline run as the teacher's arrays (keyed by their rows)."""
    rows = segment_step_index[:, None] + np.arange(length)[None, :]  # (K, L)
    both = np.stack([pair_a, pair_b], axis=1)  # (M, 2) segment rows
    r = rows[both]  # (M, 2, L)
    return SegmentPairs(
        observations=rollouts.observations[r], actions=rollouts.actions[r], rewards=rollouts.rewards[r],
        dist_mean=rollouts.dist_mean[r], dist_log_std=rollouts.dist_log_std[r], log_prob=rollouts.log_prob[r],
        policy=segment_policy[both], policies=rollouts.policies,
        terminated=rollouts.episode_terminated[segment_episode[both]] & (segment_step_index[both] + length == (
            rollouts.episode_offset + rollouts.episode_length)[segment_episode[both]]),
        step_keys=r,
    )


CLI_ARGS = ["--score", "advantage,reward,advantage-td,policy-regret", "--label-score", "policy-regret",
            "--segments", "12", "--segment-length", str(L), "--pairing", "sparse", "--value-samples", "8",
            "--label", "bradley-terry", "--temperature", "0.5", "--mistake-rate", "0.2", "--tie-threshold", "0.01",
            "--policy-labels", "noisy", "--policy-label-noise", "0.1", "--seed", "3"]
CLI_CONFIG = LabelConfig(scores=("advantage", "reward", "advantage-td", "policy-regret"), label_score="policy-regret",
                         segments=12, segment_length=L, pairing="sparse", value_samples=8, label="bradley-terry",
                         temperature=0.5, mistake_rate=0.2, tie_threshold=0.01, policy_labels="noisy",
                         policy_label_noise=0.1, seed=3)


def test_teacher_answers_exactly_what_pplkit_label_wrote(model, tmp_path):
    # Episodes of L steps (sac, gaussian-noise and random behaviour; the last one terminates), every one a
    # segment: `pplkit label` with the zip as --oracle, then the teacher loaded from the same zip, on the same
    # pairs keyed by their recorded rows. Every array is identical, bit for bit.
    policies = default_policies()[:3]
    rollouts = synthetic_rollouts(lengths=(L,) * 12, episode_policy=(0, 1, 2) * 4, policies=policies, seed=5)
    write_rollouts(tmp_path / "r.h5", rollouts)
    model.save(tmp_path / "oracle.zip")
    result = runner.invoke(app, ["label", str(tmp_path / "r.h5"), "--oracle", str(tmp_path / "oracle.zip"), *CLI_ARGS,
                                 "--out", str(tmp_path / "labels.h5")])
    assert result.exit_code == 0, result.output
    lb = read_labels(tmp_path / "labels.h5")
    assert lb.n_pairs == 6 and lb.provenance["config"] == CLI_CONFIG.to_dict()

    teacher = load_teacher(CLI_CONFIG, tmp_path / "oracle.zip")
    pairs = pairs_of(rollouts, lb.segment_step_index, lb.segment_policy, lb.segment_episode, lb.pair_a, lb.pair_b, L)
    assert pairs.terminated.sum() == 1  # the terminated episode is among them: no KL tail after it
    got = teacher.label(pairs, seed=3)
    assert got.keep.all()
    np.testing.assert_array_equal(got.label, lb.label)
    np.testing.assert_array_equal(got.probability, lb.probability)
    np.testing.assert_array_equal(got.score[:, 0], lb.score_a)
    np.testing.assert_array_equal(got.score[:, 1], lb.score_b)
    assert set(got.scores) == set(lb.scores) and set(got.stderr) == set(lb.scores_stderr)
    for name in lb.scores:
        np.testing.assert_array_equal(got.scores[name], lb.scores[name][np.stack([lb.pair_a, lb.pair_b], 1)])
    for name in lb.scores_stderr:
        np.testing.assert_array_equal(got.stderr[name], lb.scores_stderr[name][np.stack([lb.pair_a, lb.pair_b], 1)])
    np.testing.assert_array_equal(got.flip_probability, lb.flip_probability)
    assert got.temperature == 0.5 and (got.difference_stderr > 0).all()
    assert ((got.flip_probability >= 0) & (got.flip_probability <= 0.5)).all()
    rows = np.stack([lb.pair_a, lb.pair_b], 1).reshape(-1)  # teacher segment row 2i + side
    np.testing.assert_array_equal(got.policy_labels.log_prob, lb.policy_labels.log_prob[rows])
    np.testing.assert_array_equal(got.policy_labels.dist_mean, lb.policy_labels.dist_mean[rows])


def test_teacher_matches_build_labels_inside_longer_episodes(model):
    # Windows anywhere in longer episodes, dense pairs, skip and myopic weighting: the same labels, and the
    # same scores up to rounding: offline the discounted sums are differences of episode-long sums and each
    # step is evaluated once, here once per pair it is in (other float32 batches of the critic).
    rollouts = synthetic_rollouts(lengths=(30, 24, 20), episode_policy=(0, 1, 0), policies=default_policies()[:2], seed=6)
    config = LabelConfig(scores=("advantage", "reward"), segments=10, segment_length=L, pairing="dense", value_samples=8,
                         myopic_gamma=0.9, mistake_rate=0.1, tie_threshold=0.02, seed=4)
    unskipped = build_labels(config, rollouts, ModelOracle(model))
    config = dataclasses.replace(config, skip_threshold=float(np.median(unskipped.scores["advantage"])))
    lb = build_labels(config, rollouts, ModelOracle(model))
    cand = np.triu_indices(10, k=1)
    pairs = pairs_of(rollouts, lb.segment_step_index, lb.segment_policy, lb.segment_episode, cand[0], cand[1], L)
    got = Teacher(config, ModelOracle(model)).label(dataclasses.replace(pairs, terminated=None), seed=4)
    assert 0 < got.keep.sum() < len(cand[0])  # the skip threshold bites
    np.testing.assert_array_equal(got.keep.nonzero()[0], np.nonzero(np.isin(
        cand[0] * 10 + cand[1], lb.pair_a * 10 + lb.pair_b))[0])
    np.testing.assert_array_equal(got.label[got.keep], lb.label)
    np.testing.assert_allclose(got.score[got.keep, 0], lb.score_a, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(got.scores["advantage-myopic"][got.keep, 1], lb.scores["advantage-myopic"][lb.pair_b],
                               rtol=1e-6, atol=1e-7)
    assert np.isnan(got.label[~got.keep]).all() and np.isnan(got.flip_probability[~got.keep]).all()


def test_a_segment_that_ends_its_episode_agrees_only_where_the_tail_reads_the_same_steps(model):
    # docs/TEACHER.md, "What a segment alone cannot tell": offline the bootstrap tail averages the
    # episode's last min(W, T) steps, the teacher the segment's last min(W, L). Truncated 20-step
    # episodes, segments of L = 8 ending them: W = 4 ≤ L reads the same steps (equal to rounding),
    # W = 16 > L reads 8 steps before the segment offline (different), and the zero tail reads none.
    from pplkit.label.scores import compute_scores
    from pplkit.label.segments import Segments

    rollouts = synthetic_rollouts(lengths=(20, 20, 20, 5), episode_policy=(0, 1, 0, 0), policies=default_policies()[:2],
                                  seed=8)
    episodes = np.array([0, 1, 2], np.int32)
    assert not rollouts.episode_terminated[episodes].any()
    start = (rollouts.episode_length[episodes] - L).astype(np.int32)
    step_index = rollouts.episode_offset[episodes] + start
    policy = rollouts.episode_policy[episodes].astype(np.int32)
    segments = Segments(np.concatenate([episodes, episodes[:1]]), np.concatenate([start, start[:1]]),
                        np.concatenate([step_index, step_index[:1]]).astype(np.int64), np.concatenate([policy, policy[:1]]), L)
    pairs = pairs_of(rollouts, segments.step_index, segments.policy, segments.episode, np.array([0, 2]), np.array([1, 3]), L)
    oracle = ModelOracle(model)
    base = LabelConfig(scores=("policy-regret",), value_samples=4, seed=2)
    differ = {}
    for name, config in (("W=4", dataclasses.replace(base, tail_window=4)), ("W=16", dataclasses.replace(base, tail_window=16)),
                         ("zero", dataclasses.replace(base, truncation_tail="zero"))):
        offline, _ = compute_scores(["policy-regret"], rollouts, segments, model=model, alpha=oracle.alpha,
                                    config=config.critic_config())
        online = Teacher(config, oracle).label(pairs, seed=2).scores["policy-regret"].reshape(-1)
        want = offline["policy-regret"].values[[0, 1, 2, 3]]
        differ[name] = np.abs(online - want) / np.abs(want)
    assert differ["W=4"].max() < 1e-6 and differ["zero"].max() < 1e-6
    assert (differ["W=16"] > 1e-3).all(), differ["W=16"]


# --- the noise knobs, through the teacher (reward scores, no oracle: values by hand) ---


def reward_pairs(score_a, score_b, length=3):
    """Pairs whose reward scores (γ = 1) are ``score_a``/``score_b``: the reward sits on the first step."""
    m = len(score_a)
    rewards = np.zeros((m, 2, length), np.float32)
    rewards[:, 0, 0], rewards[:, 1, 0] = score_a, score_b
    return SegmentPairs(observations=np.zeros((m, 2, length, 3), np.float32), actions=np.zeros((m, 2, length, 1), np.float32),
                        rewards=rewards)


def reward_teacher(**options):
    return Teacher(LabelConfig(scores=("reward",), gamma=1.0, **options), action_space=PENDULUM_ACT)


def four_sigma(p, n):
    return 4 * math.sqrt(p * (1 - p) / n)


def test_mistake_rate_flips_that_share_of_rational_labels():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=20000).astype(np.float32), rng.normal(size=20000).astype(np.float32)
    got = reward_teacher(mistake_rate=0.2).label(reward_pairs(a, b), seed=1)
    rational = (a > b).astype(np.float32)
    against = got.label != rational
    assert abs(against.mean() - 0.2) < four_sigma(0.2, 20000)
    np.testing.assert_array_equal(against, got.mistake)
    np.testing.assert_allclose(got.probability, np.where(a > b, 0.8, 0.2))
    assert got.flip_probability is None and got.difference_stderr is None  # reward has no Monte-Carlo noise


def test_skip_drops_pairs_whose_best_score_is_at_most_the_threshold():
    a = np.array([0.5, 2.0, -1.0, 1.0, 3.0], np.float32)
    b = np.array([0.2, -4.0, 0.9, 1.0, 1.5], np.float32)
    got = reward_teacher(skip_threshold=1.0).label(reward_pairs(a, b), seed=0)
    np.testing.assert_array_equal(got.keep, [False, True, False, False, True])  # max(S_a, S_b) > 1 is kept
    np.testing.assert_array_equal(got.label, [np.nan, 1.0, np.nan, np.nan, 1.0])
    np.testing.assert_array_equal(got.score, np.stack([a, b], 1).astype(np.float64))  # scores of skipped pairs too
    none = reward_teacher(skip_threshold=10.0).label(reward_pairs(a, b), seed=0)  # online, skipping all is an answer
    assert not none.keep.any() and np.isnan(none.label).all()


def test_ties_are_half_and_never_mistaken():
    a = np.array([0.0, 0.1, 0.25, 1.0, -0.3] * 400, np.float32)
    b = np.array([0.0, 0.0, 0.0, 0.0, 0.0] * 400, np.float32)
    got = reward_teacher(tie_threshold=0.2, mistake_rate=0.5).label(reward_pairs(a, b), seed=2)
    tie = np.abs(a.astype(np.float64) - b) <= 0.2
    np.testing.assert_array_equal(got.tie, tie)
    assert (got.label[tie] == 0.5).all() and (got.probability[tie] == 0.5).all() and not got.mistake[tie].any()
    assert set(np.unique(got.label[~tie])) == {0.0, 1.0}


def test_bradley_terry_temperature_beta_and_flip_rate():
    delta = np.repeat(np.array([-2.0, 0.5, 3.0], np.float32), 8000)
    zeros = np.zeros_like(delta)
    pairs = reward_pairs(delta, zeros)
    by_tau = reward_teacher(label="bradley-terry", temperature=2.0).label(pairs, seed=5)
    np.testing.assert_allclose(by_tau.probability, sigmoid(delta / 2.0), rtol=1e-15)
    for d in (-2.0, 0.5, 3.0):
        p = float(sigmoid(np.array(d / 2.0)))
        assert abs(by_tau.label[delta == d].mean() - p) < four_sigma(p, 8000)
    by_beta = reward_teacher(label="bradley-terry", beta=0.5).label(pairs, seed=5)
    np.testing.assert_allclose(by_beta.probability, by_tau.probability, rtol=1e-15)
    np.testing.assert_array_equal(by_beta.label, by_tau.label)  # the same draws decide
    by_rate = reward_teacher(label="bradley-terry", bt_flip_rate=0.15).label(pairs, seed=5)
    assert np.mean(sigmoid(-np.abs(delta.astype(np.float64)) / by_rate.temperature)) == pytest.approx(0.15, abs=1e-9)
    against = by_rate.label != (delta > 0)
    assert abs(against.mean() - 0.15) < four_sigma(0.15, len(delta))


def test_myopic_weights_by_hand():
    r = np.array([[[1.0, 2.0, 3.0, 4.5], [5.0, 3.0, 2.0, 1.0]], [[1.0, 2.0, 3.0, 4.0], [4.0, 3.0, 2.0, 1.0]]], np.float32)
    pairs = SegmentPairs(observations=np.zeros((2, 2, 4, 3), np.float32), actions=np.zeros((2, 2, 4, 1), np.float32), rewards=r)
    got = reward_teacher(myopic_gamma=0.5).label(pairs, seed=0)
    w = 0.5 ** np.array([3, 2, 1, 0])  # B-Pref's myopic teacher: the last step weighs 1
    np.testing.assert_allclose(got.scores["reward-myopic"], r @ w)
    np.testing.assert_array_equal(got.score, [[10.5, 11.0], [10.0, 10.0]])
    assert got.label[0] == 1.0 and not got.tie[0]  # the plain sums prefer b; the myopic teacher a (late rewards)
    assert got.label[1] == 0.5 and got.tie[1]  # equal sums tie at threshold 0 (|ΔS| ≤ 0: pplkit's rule, not B-Pref's <)


def test_query_seeds_are_a_sequence():
    rng = np.random.default_rng(3)
    pairs = reward_pairs(rng.normal(size=500).astype(np.float32), rng.normal(size=500).astype(np.float32))
    one, two = reward_teacher(label="bradley-terry", seed=9), reward_teacher(label="bradley-terry", seed=9)
    first, second = one.label(pairs), one.label(pairs)
    assert first.seed != second.seed and not np.array_equal(first.label, second.label)  # fresh draws per query
    np.testing.assert_array_equal(two.label(pairs).label, first.label)  # the same sequence from the same config
    np.testing.assert_array_equal(one.label(pairs, seed=first.seed).label, first.label)
    assert one.queries == 2  # an explicit seed does not advance the sequence


def test_bad_queries_and_options_raise_clear_errors(model):
    good = reward_pairs(np.zeros(2, np.float32), np.ones(2, np.float32))
    with pytest.raises(PplkitError, match="actions have shape"):
        reward_teacher().label(dataclasses.replace(good, actions=np.zeros((2, 2, 3, 1, 1))))
    with pytest.raises(PplkitError, match="observations have shape"):
        reward_teacher().label(dataclasses.replace(good, observations=np.zeros((2, 3, 3))))
    with pytest.raises(PplkitError, match="rewards contain NaN"):
        reward_teacher().label(dataclasses.replace(good, rewards=np.full((2, 2, 3), np.nan)))
    with pytest.raises(PplkitError, match="need an oracle"):
        Teacher(LabelConfig(scores=("policy-regret",)))
    with pytest.raises(PplkitError, match="mistake-rate"):
        reward_teacher(mistake_rate=1.5)
    with pytest.raises(PplkitError, match="deterministic"):  # no behaviour density: policy-regret refuses
        Teacher(LabelConfig(scores=("policy-regret",), value_samples=4), ModelOracle(model)).label(good)
    with pytest.raises(PplkitError, match="oracle expects observations"):
        Teacher(LabelConfig(value_samples=4), ModelOracle(model)).label(
            dataclasses.replace(good, observations=np.zeros((2, 2, 3, 5), np.float32)))


def test_behaviour_read_from_a_pplkit_policy(model):
    rng = np.random.default_rng(4)
    obs = rng.normal(size=(3, 2, 5, 3)).astype(np.float32)
    act = rng.uniform(-2, 2, size=(3, 2, 5, 1)).astype(np.float32)
    pairs = SegmentPairs(observations=obs, actions=act, rewards=np.zeros((3, 2, 5), np.float32))
    policy = make_policy("sac", model)
    read = pairs.with_behaviour(policy)
    with torch.inference_mode():
        mean, log_std, _ = model.actor.get_action_dist_params(torch.from_numpy(obs.reshape(-1, 3)))
    np.testing.assert_allclose(read.dist_mean.reshape(-1, 1), mean.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(read.dist_log_std.reshape(-1, 1), log_std.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(read.log_prob.reshape(-1), policy.log_prob(obs.reshape(-1, 3), act.reshape(-1, 1)), rtol=1e-6)
    assert [(p.id, p.kind) for p in read.policy_table()] == [("behaviour", "sac")]
    got = Teacher(LabelConfig(scores=("policy-regret",), value_samples=4, policy_labels="true"), ModelOracle(model)).label(read)
    assert got.keep.all() and np.isfinite(got.score).all() and np.isfinite(got.flip_probability).all()
    np.testing.assert_array_equal(got.policy_labels.log_prob, read.log_prob.reshape(6, 5))


def test_step_noise_keys_draw_as_their_keys():
    from pplkit.label.step_noise import StepNoise

    keys = np.array([130, 3, 64, 3, 7])
    keyed = StepNoise(9, 2, 5, 3, keys=keys).draw(np.array([4, 0, 1, 2, 3]))
    assert torch.equal(keyed, StepNoise(9, 2, 5, 3).draw(keys[[4, 0, 1, 2, 3]]))
    assert torch.equal(keyed[2], keyed[4])  # rows 1 and 3 share key 3: the same draws
    with pytest.raises(ValueError, match="executor"):
        from pplkit.label.critic import CriticConfig
        from pplkit.label.critic_pass import estimate_steps

        estimate_steps(None, 0.0, synthetic_rollouts(), None, None, CriticConfig(), executor=object(), noise_keys=keys)


def test_keyed_queries_repeat_a_steps_draws(model):
    # The same steps asked twice, in another order and another pairing, under one seed: the same scores.
    rng = np.random.default_rng(7)
    obs = rng.normal(size=(2, 2, 4, 3)).astype(np.float32)
    act = rng.uniform(-2, 2, size=(2, 2, 4, 1)).astype(np.float32)
    keys = np.arange(16).reshape(2, 2, 4) + 1000
    pairs = SegmentPairs(observations=obs, actions=act, step_keys=keys)
    teacher = Teacher(LabelConfig(value_samples=4), ModelOracle(model))
    first = teacher.label(pairs, seed=11)
    swapped = teacher.label(SegmentPairs(observations=obs[::-1, ::-1], actions=act[::-1, ::-1], step_keys=keys[::-1, ::-1]), seed=11)
    np.testing.assert_allclose(swapped.score, first.score[::-1, ::-1], rtol=1e-6, atol=1e-7)
    unkeyed = teacher.label(dataclasses.replace(pairs, step_keys=None), seed=11)
    assert not np.allclose(unkeyed.score, first.score)  # other keys, other sampled actions for V
