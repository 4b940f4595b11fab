"""Ranked lists (LiRE): implied pairs, binary insertion, ``pplkit label --ranked-lists`` and the loader."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

import pplkit
from pplkit.errors import PplkitError
from pplkit.export.config import ExportConfig
from pplkit.label.labeller import LabelConfig, label_rollouts
from pplkit.label.preferences import LabelModelConfig
from pplkit.label.ranked_lists import (
    build_list,
    expected_comparisons,
    implied_pairs,
    insert,
    list_pairs,
    scripted_lists,
    split_into_lists,
)
from pplkit.storage.labels import read_labels
from pplkit.storage.rollouts import write_rollouts
from tests.fixtures_dataset import synthetic_rollouts


def by_value(values):
    """A comparison of items by ``values`` (larger better, equal → 0.5), counting its calls."""
    calls = []

    def compare(x, y):
        calls.append((x, y))
        return 1.0 if values[x] > values[y] else (0.0 if values[x] < values[y] else 0.5)

    return compare, calls


def test_implied_pairs_of_a_strict_ranking():
    assert implied_pairs([7, 3, 5]) == [(7, 3), (7, 5), (3, 5)]
    assert implied_pairs([1]) == []
    assert len(implied_pairs(range(6))) == 15  # n(n−1)/2


def test_binary_insertion_counts_its_comparisons():
    values = {0: 5.0, 1: 1.0, 2: 3.0, 3: 4.0, 4: 2.0}
    compare, calls = by_value(values)
    groups = [[0], [2], [1]]  # 5 > 3 > 1
    # 4.0 into three groups: compare with the middle (3.0) → better; then with 5.0 → worse: 2 comparisons
    assert insert(groups, 3, compare) == 2
    assert groups == [[0], [3], [2], [1]]
    assert calls == [(3, 2), (3, 0)]
    # 2.0: middle of 4 groups is index 2 (3.0) → worse; then index 3 (1.0) → better: 2 comparisons
    assert insert(groups, 4, compare) == 2
    assert groups == [[0], [3], [2], [4], [1]]
    # an equal item joins the group it meets
    values[5] = 3.0
    assert insert(groups, 5, compare) == 1 and groups[2] == [2, 5]


def test_a_built_list_is_sorted_and_within_the_comparison_bound():
    rng = np.random.default_rng(0)
    values = rng.permutation(40).astype(float)
    compare, calls = by_value(values)
    groups, made = build_list(range(40), compare)
    order = [g[0] for g in groups]
    assert all(len(g) == 1 for g in groups)
    assert order == list(np.argsort(-values))
    assert made == len(calls) <= expected_comparisons(40)
    assert expected_comparisons(4) == 1 + 2 + 2  # ⌈log2 2⌉ + ⌈log2 3⌉ + ⌈log2 4⌉
    assert made < 40 * 39 / 2  # far fewer queries than all pairs


def test_scripted_lists_tie_groups_and_their_pairs():
    scores = np.array([3.0, 1.0, 3.0, 2.0, 0.0, 2.0])
    lists = scripted_lists(scores, scores, 1, LabelModelConfig(), seed=0, max_pairs=100)
    assert lists.groups == [[[0, 2], [3, 5], [1], [4]]]
    arrays = lists.arrays()
    np.testing.assert_array_equal(arrays["ranked_lists/segment"], [0, 2, 3, 5, 1, 4])
    np.testing.assert_array_equal(arrays["ranked_lists/rank"], [0, 0, 1, 1, 2, 3])
    np.testing.assert_array_equal(arrays["ranked_lists/offset"], [0])
    np.testing.assert_array_equal(arrays["ranked_lists/length"], [6])
    a, b, label = list_pairs(lists, seed=0)
    assert len(a) == 15
    # every label agrees with the scores: ties exactly where the scores are equal
    np.testing.assert_array_equal(label, np.where(scores[a] == scores[b], 0.5, (scores[a] > scores[b]).astype(float)))
    assert {frozenset(p) for p in zip(a.tolist(), b.tolist())} == {frozenset((i, j)) for i in range(6) for j in range(i)}


def test_split_and_refusals():
    parts = split_into_lists(7, 3)
    assert [p.tolist() for p in parts] == [[0, 1, 2], [3, 4], [5, 6]]
    with pytest.raises(PplkitError, match="needs two segments a list"):
        split_into_lists(5, 3)
    with pytest.raises(PplkitError, match="limit 10"):
        scripted_lists(np.arange(10.0), np.arange(10.0), 1, LabelModelConfig(), 0, max_pairs=10)
    with pytest.raises(PplkitError, match="--skip-threshold does not apply"):
        scripted_lists(np.arange(10.0), np.arange(10.0), 1, LabelModelConfig(skip_threshold=0.0), 0, max_pairs=100)


def test_bradley_terry_lists_are_seeded_and_noisy():
    scores = np.linspace(0, 1, 30)
    bt = LabelModelConfig(model="bradley-terry", temperature=0.5)
    one = scripted_lists(scores, scores, 2, bt, seed=3, max_pairs=1000)
    two = scripted_lists(scores, scores, 2, bt, seed=3, max_pairs=1000)
    assert one.groups == two.groups and one.temperature == 0.5
    other = scripted_lists(scores, scores, 2, bt, seed=4, max_pairs=1000)
    assert other.groups != one.groups
    # noisy: at least one list is out of score order
    assert any([g[0] for g in groups] != sorted([g[0] for g in groups], key=lambda s: -scores[s]) for groups in one.groups)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ranked")
    r = synthetic_rollouts()
    write_rollouts(folder / "r.h5", r)
    config = LabelConfig(scores=("reward",), segments=20, segment_length=4, ranked_lists=3, seed=1)
    label_rollouts(config, folder / "r.h5", None, folder / "lists.h5")
    return folder, r


def test_label_ranked_lists_writes_the_lists_and_their_pairs(labelled):
    folder, _ = labelled
    lb = read_labels(folder / "lists.h5")
    seg = lb.human["ranked_lists/segment"]
    length = lb.human["ranked_lists/length"]
    assert sorted(seg.tolist()) == list(range(20)) and length.tolist() == [7, 7, 6]
    assert lb.n_pairs == 21 + 21 + 15
    s = lb.scores["reward"]
    # deterministic lists: each list is in score order and every implied label agrees with the scores
    for q, off in enumerate(lb.human["ranked_lists/offset"]):
        rows = seg[off:off + length[q]]
        assert np.all(np.diff(s[rows]) <= 0)
    np.testing.assert_array_equal(lb.label, (s[lb.pair_a] > s[lb.pair_b]).astype(np.float32))
    np.testing.assert_array_equal(lb.probability, lb.label)
    assert 0.2 < lb.label.mean() < 0.8  # orientation is a coin per pair
    info = lb.provenance["label"]["ranked_lists"]
    assert info["lists"] == 3 and info["implied_pairs"] == 57
    assert info["comparisons"] == int(lb.human["ranked_lists/comparisons"].sum()) < 57


def test_the_loader_serves_list_derived_pairs(labelled):
    from pplkit.export import export_hdf5

    folder, r = labelled
    lb = read_labels(folder / "lists.h5")
    out = folder / "dataset.h5"
    export_hdf5(ExportConfig(), folder / "lists.h5", out)  # references from the rollouts' random and oracle episodes
    with h5py.File(out, "r") as f:
        np.testing.assert_array_equal(f["ranked_lists/segment"][()], lb.human["ranked_lists/segment"])
    ds = pplkit.load(out)
    assert len(ds) == lb.n_pairs
    batch = ds.get_batch(np.arange(len(ds)))
    np.testing.assert_array_equal(batch["label"], lb.label)
    rows_a = lb.segment_step_index[lb.pair_a][:, None] + np.arange(4)
    np.testing.assert_array_equal(batch["rew_a"], r.rewards[rows_a])
    np.testing.assert_array_equal(batch["segment_b"], lb.pair_b)


def test_cli_ranked_lists_refusals(tmp_path, labelled):
    from typer.testing import CliRunner

    from pplkit.cli.app import app

    folder, _ = labelled
    result = CliRunner().invoke(app, ["label", str(folder / "r.h5"), "--score", "reward", "--segments", "20",
                                      "--segment-length", "4", "--ranked-lists", "3", "--pairing", "dense",
                                      "--out", str(tmp_path / "x.h5")])
    assert result.exit_code == 2 and "error: --ranked-lists makes its own pairs" in result.output
    result = CliRunner().invoke(app, ["label", str(folder / "r.h5"), "--score", "reward", "--segments", "20",
                                      "--ranked-lists", "0", "--out", str(tmp_path / "x.h5")])
    assert result.exit_code == 2 and "--ranked-lists" in result.output
    assert not (tmp_path / "x.h5").exists()
