"""``pplkit import-labels``: Preference Transformer, Uni-RLHF and CSV label sets matched to a rollouts file."""

from __future__ import annotations

import json
import math
import pickle
import zipfile

import numpy as np
import pytest
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.errors import PplkitError
from pplkit.human.answers import Segment, read_human_labels
from pplkit.human.imports import import_labels, locate, read_pt
from pplkit.label.labeller import LabelConfig, label_rollouts
from pplkit.storage.labels import read_labels
from pplkit.storage.rollouts import write_rollouts
from tests.fixtures_dataset import synthetic_rollouts

# episodes of 30, 24, 40, 18, 36, 28 steps: they start at rows 0, 30, 54, 94, 112, 148 (T = 176)
OFFSETS = np.array([0, 30, 54, 94, 112, 148])
LENGTHS = np.array([30, 24, 40, 18, 36, 28])


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory):
    folder = tmp_path_factory.mktemp("import")
    r = synthetic_rollouts()
    np.testing.assert_array_equal(r.episode_offset, OFFSETS)
    write_rollouts(folder / "r.h5", r)
    return folder / "r.h5", r


def run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def one_error(result, text):
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert text in lines[0], lines[0]


def test_locate_maps_step_rows_to_episodes():
    episode, start = locate(np.array([0, 35, 100, 175]), np.array([5, 5, 5, 1]), OFFSETS, LENGTHS, ["q"] * 4, "a")
    assert episode.tolist() == [0, 1, 3, 5] and start.tolist() == [0, 5, 6, 27]
    with pytest.raises(PplkitError, match=r"starts at step row 176, outside the data \(rows 0..175\)"):
        locate(np.array([176]), np.array([1]), OFFSETS, LENGTHS, ["query 0"], "a")
    with pytest.raises(PplkitError, match=r"query 0: segment b \(rows 27..31\) crosses the end of episode 0 \(rows 0..29\)"):
        locate(np.array([27]), np.array([5]), OFFSETS, LENGTHS, ["query 0"], "b")


def test_pt_npz_round_trip(rollouts, tmp_path):
    path, r = rollouts
    np.savez(tmp_path / "pt.npz", human_indices=np.array([0, 35, 100]), human_indices_2=np.array([60, 150, 5]),
             human_labels=np.array([0, 1, -1]))
    result = run("import-labels", "pt", tmp_path / "pt.npz", "--query-length", 5, "--rollouts", path,
                 "--out", tmp_path / "h.h5")
    assert result.exit_code == 0, result.output
    answers, meta = read_human_labels(tmp_path / "h.h5")
    assert [(x.a, x.b, x.choice) for x in answers] == [
        (Segment(0, 0, 5), Segment(2, 6, 5), "a"),  # row 60 = episode 2 (from 54), step 6
        (Segment(1, 5, 5), Segment(5, 2, 5), "b"),
        (Segment(3, 6, 5), Segment(0, 5, 5), "equal"),
    ]
    assert {x.source for x in answers} == {"import:pt"} and {x.annotator for x in answers} == {"pt"}
    assert all(math.isnan(x.wall_time) for x in answers) and answers[0].pair_key == "0:0:5|2:6:5"
    lb = read_labels(tmp_path / "h.h5")
    assert lb.label.tolist() == [1.0, 0.0, 0.5]
    # the writer's reward score of segment a of query 0: Σ γ^t r_t over rows 0..4
    row = lb.pair_a[0]
    want = float(np.sum(r.rewards[0:5].astype(np.float64) * 0.99 ** np.arange(5)))
    assert lb.scores["reward"][row] == pytest.approx(want)
    assert meta["provenance"]["import"]["reader"] == {"queries": 3, "query_length": 5}


def test_pt_folder_of_npy_and_one_hot_labels(rollouts, tmp_path):
    path, _ = rollouts
    folder = tmp_path / "pt"
    folder.mkdir()
    np.save(folder / "indices_num2.npy", np.array([0, 35]))
    np.save(folder / "indices_2_num2.npy", np.array([60, 150]))
    np.save(folder / "label_human.npy", np.array([[0.0, 1.0], [0.5, 0.5]]))
    import_labels("pt", folder, path, tmp_path / "h.h5", query_length=4, annotator="lab")
    answers, _ = read_human_labels(tmp_path / "h.h5")
    assert [x.choice for x in answers] == ["b", "equal"] and {x.annotator for x in answers} == {"lab"}


def test_pt_refusals(rollouts, tmp_path):
    path, _ = rollouts
    out = tmp_path / "h.h5"

    def pt(name, first, second, labels, *extra):
        np.savez(tmp_path / name, human_indices=np.array(first), human_indices_2=np.array(second),
                 human_labels=np.array(labels))
        return run("import-labels", "pt", tmp_path / name, "--rollouts", path, "--out", out, *extra)

    one_error(pt("a.npz", [0], [60], [2], "--query-length", 5), "label 0 is 2, an unknown label")
    one_error(pt("b.npz", [176], [60], [0], "--query-length", 5), "outside the data")
    one_error(pt("c.npz", [27], [60], [0], "--query-length", 5), "crosses the end of episode 0")
    one_error(pt("d.npz", [0, 1], [60], [0], "--query-length", 5), "2 first indices, 1 second indices and 1 labels")
    one_error(pt("e.npz", [0], [60], [0]), "pass --query-length")
    # a pickle is never opened: a folder holding only PT's pickles is refused with the way out
    folder = tmp_path / "pickles"
    folder.mkdir()
    (folder / "indices_num1").write_bytes(pickle.dumps([0]))
    one_error(run("import-labels", "pt", folder, "--query-length", 5, "--rollouts", path, "--out", out),
              "holds no .npy files")
    np.save(folder / "indices.npy", np.array([{"x": 1}], dtype=object), allow_pickle=True)
    np.save(folder / "indices_2.npy", np.array([60]))
    np.save(folder / "labels.npy", np.array([0]))
    one_error(run("import-labels", "pt", folder, "--query-length", 5, "--rollouts", path, "--out", out),
              "does not unpickle")
    assert not out.exists()


def uni_rlhf_csv(rows):
    head = "id,query_id,project_id,completion_time,marked_num,skip_num,video_url,start_indices_1,end_indices_1," \
           "start_indices_2,end_indices_2,feedback_type,label,extra,annotator_id,annotator_name"
    lines = [head]
    for i, (s1, e1, s2, e2, label, name) in enumerate(rows, 1):
        lines.append(f'{i},q{i},p1,2024-02-20 10:00:00,1,0,video/q{i}.mp4,{s1},{e1},{s2},{e2},comparative,"{label}",,1,{name}')
    return "\n".join(lines) + "\n"


def test_uni_rlhf_export_zip_and_folder(rollouts, tmp_path):
    path, _ = rollouts
    text = uni_rlhf_csv([(0, 6, 60, 66, "{'1': {'0': 0}}", "alice"),
                         (30, 36, 150, 156, "{'1': {'0': 2}, '2': {'0': 1}}", "alice"),
                         (100, 106, 5, 11, "", "")])
    meta = json.dumps({"project_name": "demo", "query_length": 6, "feedback_type": "comparative"})
    with zipfile.ZipFile(tmp_path / "export_demo.zip", "w") as z:
        z.writestr("label.csv", text)
        z.writestr("meta_data.json", meta)
    result = run("import-labels", "uni-rlhf", tmp_path / "export_demo.zip", "--rollouts", path, "--out", tmp_path / "h.h5")
    assert result.exit_code == 0, result.output
    answers, meta_out = read_human_labels(tmp_path / "h.h5")
    # option 0 = left better, 2 = right better, 1 = equal; one answer per rater of a row; the unlabelled row skipped
    assert [(x.a, x.b, x.choice, x.annotator) for x in answers] == [
        (Segment(0, 0, 6), Segment(2, 6, 6), "a", "alice"),
        (Segment(1, 0, 6), Segment(5, 2, 6), "b", "uni-rlhf:1"),
        (Segment(1, 0, 6), Segment(5, 2, 6), "equal", "uni-rlhf:2"),
    ]
    assert meta_out["provenance"]["import"]["reader"]["unlabelled"] == 1
    folder = tmp_path / "export"
    folder.mkdir()
    (folder / "label.csv").write_text(text)
    (folder / "meta_data.json").write_text(json.dumps({"query_length": 5}))
    one_error(run("import-labels", "uni-rlhf", folder, "--rollouts", path, "--out", tmp_path / "g.h5"),
              "segments of 6 steps, but meta_data.json says query_length 5")
    (folder / "label.csv").write_text(uni_rlhf_csv([(0, 6, 60, 66, "{'1': {'0': 3}}", "x")]))
    (folder / "meta_data.json").write_text("{}")
    one_error(run("import-labels", "uni-rlhf", folder, "--rollouts", path, "--out", tmp_path / "g.h5"),
              "option 3 of annotator '1' is an unknown label")
    (folder / "label.csv").write_text(uni_rlhf_csv([(0, 6, 60, 65, "{'1': {'0': 0}}", "x")]))
    one_error(run("import-labels", "uni-rlhf", folder, "--rollouts", path, "--out", tmp_path / "g.h5"),
              "the segments have lengths 6 and 5")
    assert not (tmp_path / "g.h5").exists()


def test_csv_layouts(rollouts, tmp_path):
    path, _ = rollouts
    (tmp_path / "seg.csv").write_text("episode_a,start_a,episode_b,start_b,length,label,annotator,response_seconds\n"
                                      "0,0,2,6,5,a,ann,1.5\n1,5,5,2,5,0,bob,\n3,6,0,5,5,0.5,ann,2\n4,0,4,9,5,unsure,ann,3\n")
    import_labels("csv", tmp_path / "seg.csv", path, tmp_path / "h.h5")
    answers, _ = read_human_labels(tmp_path / "h.h5")
    assert [x.choice for x in answers] == ["a", "b", "equal", "unsure"]
    assert [x.annotator for x in answers] == ["ann", "bob", "ann", "ann"]
    assert answers[0].response_seconds == 1.5 and math.isnan(answers[1].response_seconds)
    assert read_labels(tmp_path / "h.h5").n_pairs == 3  # unsure makes no pair
    (tmp_path / "steps.csv").write_text("step_a,step_b,length,label\n0,60,5,1\n35,150,5,b\n")
    import_labels("csv", tmp_path / "steps.csv", path, tmp_path / "s.h5")
    answers, _ = read_human_labels(tmp_path / "s.h5")
    assert [(x.a, x.b, x.choice) for x in answers] == [(Segment(0, 0, 5), Segment(2, 6, 5), "a"),
                                                        (Segment(1, 5, 5), Segment(5, 2, 5), "b")]


def test_csv_pairs_of_a_labels_file_copy_its_scores(rollouts, tmp_path):
    path, _ = rollouts
    label_rollouts(LabelConfig(scores=("reward",), segments=10, segment_length=4), path, None, tmp_path / "labels.h5")
    lb = read_labels(tmp_path / "labels.h5")
    (tmp_path / "pairs.csv").write_text("pair,label\n0,a\n4,b\n")
    summary = import_labels("csv", tmp_path / "pairs.csv", path, tmp_path / "h.h5", labels=tmp_path / "labels.h5")
    assert summary["scores_from"] == str(tmp_path / "labels.h5")
    human = read_labels(tmp_path / "h.h5")
    answers, _ = read_human_labels(tmp_path / "h.h5")
    for x, p in zip(answers, (0, 4)):
        assert (x.a.episode, x.a.start) == (lb.segment_episode[lb.pair_a[p]], lb.segment_start[lb.pair_a[p]])
        assert (x.b.episode, x.b.start) == (lb.segment_episode[lb.pair_b[p]], lb.segment_start[lb.pair_b[p]])
    np.testing.assert_allclose(human.score_a, lb.score_a[[0, 4]])
    one_error(run("import-labels", "csv", tmp_path / "pairs.csv", "--rollouts", path, "--out", tmp_path / "x.h5"),
              "pass --labels LABELS.h5")
    (tmp_path / "bad.csv").write_text("pair,label\n5,a\n")
    one_error(run("import-labels", "csv", tmp_path / "bad.csv", "--rollouts", path, "--labels", tmp_path / "labels.h5",
                  "--out", tmp_path / "x.h5"), "pair 5 is not a row of the labels' pairs (0..4)")


@pytest.mark.parametrize("text, message", [
    ("episode_a,start_a,episode_b,start_b,length,label\n0,0,2,6,5,left\n", "line 2: label 'left' is an unknown label"),
    ("episode_a,start_a,episode_b,start_b,length,label\n0,0,9,6,5,a\n", "segment b is in episode 9, outside the data"),
    ("episode_a,start_a,episode_b,start_b,length,label\n0,28,2,6,5,a\n", "crosses the end of episode 0 (30 steps)"),
    ("episode_a,start_a,episode_b,start_b,length,label\n0,0,2,6,5,a\n0,0,2,6,4,b\n", "segments of 2 lengths (4, 5 steps)"),
    ("step_a,step_b,length,label\n0,176,5,a\n", "segment b starts at step row 176, outside the data"),
    ("a,b,label\n0,1,a\n", "the pair columns match none of the layouts"),
    ("episode_a,start_a,episode_b,start_b,length,label\n0,0,0,0,5,a\n", "both segments are 0:0:5"),
])
def test_csv_refusals(rollouts, tmp_path, text, message):
    path, _ = rollouts
    (tmp_path / "x.csv").write_text(text)
    one_error(run("import-labels", "csv", tmp_path / "x.csv", "--rollouts", path, "--out", tmp_path / "h.h5"), message)
    assert not (tmp_path / "h.h5").exists()


def test_pt_reader_reads_a_stored_query_length(tmp_path):
    np.savez(tmp_path / "q.npz", human_indices=np.array([1]), human_indices_2=np.array([2]), human_labels=np.array([1]),
             query_length=np.array(7))
    raw = read_pt(tmp_path / "q.npz", None)
    assert raw.length.tolist() == [7] and raw.choice == ["b"]
    with pytest.raises(PplkitError, match="--query-length 5 differs from the 7 stored"):
        read_pt(tmp_path / "q.npz", 5)


def test_import_labels_help_has_an_example():
    result = run("import-labels", "--help")
    assert result.exit_code == 0 and "Example: pplkit import-labels pt" in result.output
    result = run("agree", "--help")
    assert result.exit_code == 0 and "Example: pplkit agree human.h5" in result.output
