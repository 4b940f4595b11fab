"""pplkit export hdf5 | minari | cpl | pt: arrays equal the source, labels keep their direction."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.errors import PplkitError
from pplkit.export import export_cpl, export_hdf5, export_pt, load_source
from pplkit.export.config import ExportConfig
from pplkit.export.source import next_observations
from pplkit.storage.checksums import file_sha256
from pplkit.storage.labels import read_labels
from pplkit.storage.rollouts import write_rollouts
from pplkit.storage.validate import validate_file
from tests.fixtures_dataset import ORACLE_ID, write_dataset_files

runner = CliRunner()


@pytest.fixture
def files(tmp_path):
    return write_dataset_files(tmp_path / "data")


def run_cli(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def assert_one_error(result, *fragments: str) -> None:
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


def segment_rows(files, segments):
    return files.labels.segment_step_index[segments][:, None] + np.arange(files.labels.length)


# ---------------------------------------------------------------- hdf5


def test_hdf5_export_holds_rollouts_and_labels_readable_with_h5py_only(files, tmp_path):
    out = tmp_path / "dataset.h5"
    result = run_cli("export", "hdf5", files.labels_path, out)
    assert result.exit_code == 0, result.output
    r, lb = files.rollouts, files.labels
    with h5py.File(out, "r") as f:  # h5py alone, no pplkit reader
        assert f.attrs["kind"] == "dataset" and f.attrs["schema_version"] == 1
        np.testing.assert_array_equal(f["steps/observations"][()], r.observations)
        np.testing.assert_array_equal(f["steps/log_prob"][()], r.log_prob)
        np.testing.assert_array_equal(f["episodes/offset"][()], r.episode_offset)
        np.testing.assert_array_equal(f["segments/step_index"][()], lb.segment_step_index)
        np.testing.assert_array_equal(f["pairs/label"][()], lb.label)
        np.testing.assert_array_equal(f["policy_labels/log_prob"][()], lb.policy_labels.log_prob)
        np.testing.assert_array_equal(f["scores/advantage"][()], lb.scores["advantage"])
        assert list(f["policies/id"].asstr()[()]) == r.policy_ids()
        assert f["policy_labels"].attrs["mode"] == "true"
        provenance = json.loads(f.attrs["provenance"])
        ref = json.loads(f.attrs["reference_scores"])
        # a pair gathered by hand from the flat steps is the pair's segment
        a0 = f["pairs/a"][0]
        rows = f["segments/step_index"][a0] + np.arange(int(f.attrs["segment_length"]))
        np.testing.assert_array_equal(f["steps/actions"][()][rows], r.actions[segment_rows(files, [a0])[0]])
    assert provenance["rollouts"]["content_sha256"] == files.rollouts_sha256
    assert provenance["labels"]["path"] == str(files.labels_path)
    # reference scores: random from the rollouts' random (policy 0) episodes; the oracle's
    # episodes there are stochastic (kind sac), not its deterministic action: no oracle reference
    random_eps = r.episode_policy == 0
    assert ref["random"]["source"] == "rollouts" and ref["random"]["episodes"] == int(random_eps.sum())
    assert ref["ref_min_score"] == pytest.approx(r.episode_return[random_eps].mean())
    assert ref["ref_max_score"] is None and ref["oracle"] is None and "no oracle was given" in ref["notes"][0]
    assert ref["num_episodes"] == int(random_eps.sum()) and ref["random"]["success_rate"] is None
    assert validate_file(out).ok, validate_file(out).problems


def test_schema_doc_example_reads_the_export(files, tmp_path, capsys):
    from tests.test_schema_doc import example_code

    out = tmp_path / "dataset.h5"
    export_hdf5(ExportConfig(), files.labels_path, out)
    exec(compile(example_code().replace('"dataset.h5"', repr(str(out))), "SCHEMA.md", "exec"), {})
    text = capsys.readouterr().out
    assert f"dataset episode 0: {files.rollouts.episode_length[0]} steps by random" in text
    assert f"dataset {files.labels.n_pairs} pairs; first label {files.labels.label[0]}" in text


def test_export_is_reproducible_and_compression_is_transparent(files, tmp_path):
    a = export_hdf5(ExportConfig(), files.labels_path, tmp_path / "a.h5")
    b = export_hdf5(ExportConfig(compression="gzip"), files.labels_path, tmp_path / "b.h5")
    assert a.details["content_sha256"] == b.details["content_sha256"]


@pytest.mark.slow
def test_reference_episodes_are_recorded_in_the_env(tmp_path):
    import gymnasium as gym
    from stable_baselines3 import SAC

    ckpt = tmp_path / "oracle.zip"
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8, 8]}, seed=0, device="cpu").save(ckpt)
    files = write_dataset_files(tmp_path / "data", provenance_extra={
        "oracle": {"id": "tiny-oracle", "sha256": file_sha256(ckpt), "path": str(ckpt)}})
    out = tmp_path / "dataset.h5"
    # the checkpoint named in the provenance is never opened: the oracle comes from --oracle
    assert_one_error(run_cli("export", "hdf5", files.labels_path, out, "--reference-episodes", "2"), "--oracle")
    result = run_cli("export", "hdf5", files.labels_path, out, "--reference-episodes", "2", "--reference-seed", "3",
                     "--oracle", ckpt)
    assert result.exit_code == 0, result.output
    with h5py.File(out, "r") as f:
        ref = json.loads(f.attrs["reference_scores"])
    # the random reference, recomputed by hand: seeded uniform actions, reset(seed=3+e)
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(3)
    returns = []
    for e in range(2):
        env.reset(seed=3 + e)
        total, done = 0.0, False
        while not done:
            _, rew, term, trunc, _ = env.step(rng.uniform(env.action_space.low.astype(np.float64),
                                                          env.action_space.high.astype(np.float64)).astype(np.float32))
            total += float(rew)
            done = term or trunc
        returns.append(total)
    assert ref["random"]["source"] == "env" and ref["random"]["episodes"] == 2
    assert ref["ref_min_score"] == pytest.approx(np.mean(returns))
    assert ref["oracle"]["source"] == "env" and ref["oracle"]["policy"] == "oracle" and ref["oracle"]["episodes"] == 2
    assert ref["oracle"]["checkpoint_sha256"] == file_sha256(ckpt) and ref["notes"] == []
    assert -2000 < ref["ref_max_score"] < 0  # 200 Pendulum steps, reward in [-16.3, 0]


def _with_oracle_kind(r, kind: str):
    """The fixture's rollouts with the oracle's episodes (policy 2) recorded as ``kind`` of the same checkpoint."""
    from pplkit.record.policies import behaviour_policy_id

    policies = list(r.policies)
    policies[2] = dataclasses.replace(policies[2], kind=kind, id=behaviour_policy_id(ORACLE_ID, kind, 0.3))
    return dataclasses.replace(r, policies=policies)


def test_oracle_reference_is_the_oracles_deterministic_entry_only(files):
    from pplkit.export.reference import reference_scores

    r, provenance = files.rollouts, files.labels.provenance
    oracle_eps = np.flatnonzero(r.episode_policy == 2)
    random_eps = np.flatnonzero(r.episode_policy == 0)
    # noisy or stochastic rollouts of the oracle's checkpoint are not its reference ...
    for kind in ("gaussian-noise", "sac"):
        ref = reference_scores(_with_oracle_kind(r, kind), provenance)
        assert ref["oracle"] is None and ref["ref_max_score"] is None, kind
    # ... its deterministic action is: same entry (id + '+det', sha256) and kind
    ref = reference_scores(_with_oracle_kind(r, "deterministic"), provenance)
    n = min(len(oracle_eps), len(random_eps))
    assert ref["oracle"]["policy"] == ORACLE_ID + "+det" and ref["oracle"]["source"] == "rollouts"
    assert ref["ref_max_score"] == pytest.approx(r.episode_return[oracle_eps[:n]].mean())
    assert ref["ref_min_score"] == pytest.approx(r.episode_return[random_eps[:n]].mean())
    assert ref["num_episodes"] == n == ref["oracle"]["episodes"] == ref["random"]["episodes"]
    assert ref["oracle"]["oracle_action"] == "deterministic tanh mu(s)"
    # another checkpoint's deterministic rollouts (other sha256) are not it either
    other = dict(provenance, oracle={"id": ORACLE_ID, "sha256": "f" * 64})
    assert reference_scores(_with_oracle_kind(r, "deterministic"), other)["oracle"] is None


def test_missing_oracle_checkpoint_is_a_note_by_default_and_an_error_when_asked(tmp_path):
    files = write_dataset_files(tmp_path / "data", policies=(0, 1, 0, 1, 0, 1),
                                provenance_extra={"oracle": {"id": "gone", "path": str(tmp_path / "none.zip")}})
    out = tmp_path / "dataset.h5"
    export_hdf5(ExportConfig(), files.labels_path, out)
    with h5py.File(out, "r") as f:
        ref = json.loads(f.attrs["reference_scores"])
    assert ref["ref_max_score"] is None and ref["oracle"] is None and "no oracle was given" in ref["notes"][0]
    assert ref["random"]["source"] == "rollouts"
    assert_one_error(run_cli("export", "hdf5", files.labels_path, out, "--reference-episodes", "1"), "oracle reference", "--oracle")
    assert_one_error(run_cli("export", "hdf5", files.labels_path, out, "--reference-episodes", "1", "--oracle", tmp_path / "none.zip"),
                     "none.zip", "does not exist")


def test_missing_rollouts_file_and_rollouts_override(files, tmp_path):
    moved = tmp_path / "elsewhere.h5"
    shutil.move(files.rollouts_path, moved)
    out = tmp_path / "dataset.h5"
    assert_one_error(run_cli("export", "hdf5", files.labels_path, out), "is missing", "--rollouts")
    assert not out.exists()
    result = run_cli("export", "hdf5", files.labels_path, out, "--rollouts", moved)
    assert result.exit_code == 0, result.output
    assert validate_file(out).ok


def test_rollouts_found_beside_labels_when_the_folder_moved(files, tmp_path):
    moved = tmp_path / "moved"
    shutil.move(files.rollouts_path.parent, moved)
    src = load_source(moved / "labels.h5")
    assert src.rollouts_path == moved / "rollouts.h5"


def test_rollouts_with_another_checksum_are_refused(files, tmp_path):
    changed = files.rollouts
    changed.rewards = changed.rewards + 1.0
    other = tmp_path / "other.h5"
    write_rollouts(other, changed)
    out = tmp_path / "dataset.h5"
    assert_one_error(run_cli("export", "hdf5", files.labels_path, out, "--rollouts", other), "checksum", str(files.labels_path))
    write_rollouts(files.rollouts_path, changed)  # same path, other content
    assert_one_error(run_cli("export", "cpl", files.labels_path, tmp_path / "c.npz"), "checksum")
    assert not out.exists() and not (tmp_path / "c.npz").exists()


def test_bad_inputs_give_one_error_line(files, tmp_path):
    out = tmp_path / "x.h5"
    assert_one_error(run_cli("export", "hdf5", files.rollouts_path, out), "rollouts file", "pplkit label")
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    assert_one_error(run_cli("export", "pt", text, tmp_path / "q.npz"), "not an HDF5 file")
    newer = tmp_path / "newer.h5"
    shutil.copy(files.labels_path, newer)
    with h5py.File(newer, "r+") as f:
        f.attrs["schema_version"] = 99
    assert_one_error(run_cli("export", "cpl", newer, tmp_path / "c.npz"), "schema version 99", "upgrade pplkit")
    assert_one_error(run_cli("export", "pt", files.labels_path, tmp_path / "q.pkl"), ".pkl", ".npz")
    assert_one_error(run_cli("export", "cpl", files.labels_path, tmp_path / "c.npz", "--layout", "tree"), "layout")
    assert not out.exists()


def test_labels_without_pairs_cannot_feed_pair_formats(tmp_path):
    import dataclasses

    from pplkit.storage.labels import write_labels

    files = write_dataset_files(tmp_path / "data")
    lb = files.labels
    empty = np.zeros(0, dtype=np.int64)
    lb = dataclasses.replace(lb, pair_a=empty, pair_b=empty, score_a=empty.astype(float), score_b=empty.astype(float),
                             probability=empty.astype(float), label=empty.astype(np.float32), flip_probability=None)
    write_labels(files.labels_path, lb)
    assert_one_error(run_cli("export", "pt", files.labels_path, tmp_path / "q.npz"), "no pairs")
    assert_one_error(run_cli("export", "cpl", files.labels_path, tmp_path / "c.npz"), "no pairs", "--layout segments")
    assert run_cli("export", "cpl", files.labels_path, tmp_path / "c.npz", "--layout", "segments").exit_code == 0


# ---------------------------------------------------------------- cpl


def cpl_label(score: np.ndarray) -> np.ndarray:
    """CPL's FeedbackBuffer rule in comparison mode: pair (i, i + N/2), y = 1 when the second wins."""
    half = len(score) // 2
    s1, s2 = score[:half], score[half:2 * half]
    return 1.0 * (s1 < s2) + 0.5 * (s1 == s2)


def feedback_buffer_pairs(data: dict, capacity: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CPL's FeedbackBuffer (research/datasets/feedback_buffer.py) in comparison mode, by hand:
    capacity c is doubled, the data trimmed to its first 2c segments, segment i paired with i + N/2.
    Returns (segment rows of the first, of the second, y)."""
    label = data["label"]
    if capacity is not None:
        label = label[:2 * capacity]
    half = len(label) // 2
    first, second = np.arange(half), np.arange(half) + half
    return data["segment"][first], data["segment"][second], cpl_label(label)


def test_cpl_config_fragment_sets_the_capacity_that_pairs_the_right_segments(tmp_path):
    import re

    files = write_dataset_files(tmp_path / "data", n_segments=12)
    out = tmp_path / "cpl.npz"
    result = run_cli("export", "cpl", files.labels_path, out)
    assert result.exit_code == 0, result.output
    config = (tmp_path / "cpl.yaml").read_text()
    said = " ".join(result.output.replace("│", " ").split())
    assert "CPL config" in said and f"(capacity {files.labels.n_pairs}, label_key label" in said
    kwargs = dict(re.findall(r"^  (\w+): (\S+)", config, re.M))
    M = files.labels.n_pairs
    assert kwargs["capacity"] == str(M) and kwargs["label_key"] == "label" and kwargs["mode"] == "comparison"
    assert kwargs["segment_length"] == "null" and kwargs["path"] == str(out.resolve())
    assert re.search(r"^dataset: FeedbackBuffer$", config, re.M)
    with np.load(out, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    lb = files.labels
    a, b, y = feedback_buffer_pairs(data, int(kwargs["capacity"]))
    np.testing.assert_array_equal(a, lb.pair_a)
    np.testing.assert_array_equal(b, lb.pair_b)
    np.testing.assert_array_equal(y, 1.0 - lb.label)
    # a shipped config's capacity (or any other than M) silently pairs other segments
    a2, b2, _ = feedback_buffer_pairs(data, M - 2)
    assert not np.array_equal(b2, lb.pair_b[:M - 2])
    # the segments layout: rank mode over all K segments and the label's raw score
    assert run_cli("export", "cpl", files.labels_path, tmp_path / "seg.npz", "--layout", "segments").exit_code == 0
    kwargs = dict(re.findall(r"^  (\w+): (\S+)", (tmp_path / "seg.yaml").read_text(), re.M))
    assert kwargs["capacity"] == str(lb.n_segments) and kwargs["mode"] == "rank" and kwargs["label_key"] == "score_advantage"


@pytest.mark.parametrize("pairing", ["sparse", "dense"])
def test_cpl_pairs_layout_reproduces_our_labels(tmp_path, pairing):
    files = write_dataset_files(tmp_path / "data", pairing=pairing, n_segments=8)
    out = tmp_path / "cpl.npz"
    result = run_cli("export", "cpl", files.labels_path, out)
    assert result.exit_code == 0, result.output
    lb, r = files.labels, files.rollouts
    with np.load(out, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    M, L = lb.n_pairs, lb.length
    assert data["obs"].shape == (2 * M, L, r.observations.shape[1]) and data["obs"].dtype == np.float32
    np.testing.assert_array_equal(data["obs"][:M], r.observations[segment_rows(files, lb.pair_a)])
    np.testing.assert_array_equal(data["action"][M:], r.actions[segment_rows(files, lb.pair_b)])
    np.testing.assert_array_equal(data["reward"][:M], r.rewards[segment_rows(files, lb.pair_a)])
    y = cpl_label(data["label"])  # 1 = second (b) preferred
    np.testing.assert_array_equal(1.0 - y, lb.label)  # including the ties and the two flipped labels
    assert np.any(lb.label == 0.5) and np.any(lb.label == 1.0) and np.any(lb.label == 0.0)
    np.testing.assert_array_equal(data["score_advantage"][:M], lb.score_a)
    np.testing.assert_array_equal(data["segment"], np.concatenate([lb.pair_a, lb.pair_b]))


def test_cpl_segments_layout_has_every_segment_once_with_raw_scores(files, tmp_path):
    out = tmp_path / "cpl.npz"
    export_cpl(ExportConfig(cpl_layout="segments", cpl_compress=True), files.labels_path, out)
    lb = files.labels
    with np.load(out, allow_pickle=False) as z:
        assert "label" not in z.files
        np.testing.assert_array_equal(z["segment"], np.arange(lb.n_segments))
        np.testing.assert_array_equal(z["score_reward"], lb.scores["reward"])
        np.testing.assert_array_equal(z["obs"], files.rollouts.observations[segment_rows(files, np.arange(lb.n_segments))])
        # CPL's rule on the raw scores agrees with our deterministic labels where none was flipped
        s = z["score_advantage"]
    y = 1.0 * (s[lb.pair_a] < s[lb.pair_b]) + 0.5 * (s[lb.pair_a] == s[lb.pair_b])
    det = np.where(lb.score_a > lb.score_b, 1.0, np.where(lb.score_a < lb.score_b, 0.0, 0.5))
    np.testing.assert_array_equal(1.0 - y, det)


# ---------------------------------------------------------------- pt


@pytest.mark.parametrize("suffix", [".npz", ".h5"])
def test_pt_export_keys_and_label_direction(files, tmp_path, suffix):
    out = tmp_path / f"queries{suffix}"
    result = run_cli("export", "pt", files.labels_path, out)
    assert result.exit_code == 0, result.output
    if suffix == ".npz":
        with np.load(out, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    else:
        with h5py.File(out, "r") as f:
            data = {k: f[k][()] for k in f}
    lb, r = files.labels, files.rollouts
    M, L = lb.n_pairs, lb.length
    rows_a, rows_b = segment_rows(files, lb.pair_a), segment_rows(files, lb.pair_b)
    np.testing.assert_array_equal(data["observations"], r.observations[rows_a])
    np.testing.assert_array_equal(data["actions_2"], r.actions[rows_b])
    np.testing.assert_array_equal(data["timestep_1"], np.tile(np.arange(1, L + 1), (M, 1)))
    np.testing.assert_array_equal(data["timestep_2"], data["timestep_1"])
    np.testing.assert_array_equal(data["step_indices"], lb.segment_step_index[lb.pair_a])
    np.testing.assert_array_equal(data["step_indices_2"], lb.segment_step_index[lb.pair_b])
    assert data["labels"].shape == (M, 2)
    np.testing.assert_array_equal(data["labels"][:, 0], lb.label)  # [1, 0] = first (a) better
    np.testing.assert_array_equal(data["labels"].sum(axis=1), np.ones(M))
    ties = lb.label == 0.5
    assert ties.any() and np.all(data["labels"][ties] == 0.5)
    # next observation of a step inside an episode is the next row's observation
    inside = rows_a[:, :-1]
    np.testing.assert_array_equal(data["next_observations"][:, :-1], r.observations[inside + 1])


def qlearning_dataset(dataset):
    """D4RL's ``qlearning_dataset`` row selection (d4rl/__init__.py, terminate_on_end=False), by hand:
    rows 0 … N−2, skipping every row whose ``timeouts`` is set."""
    keep = []
    for i in range(len(dataset["rewards"]) - 1):
        if dataset["timeouts"][i]:
            continue
        keep.append(i)
    return {k: dataset[k][keep] for k in ("observations", "actions", "rewards")}


def test_pt_start_indices_are_rows_of_d4rl_qlearning_dataset_and_pt_label_files_load(tmp_path):
    import pickle
    import pickletools

    import pplkit
    from pplkit.export.pt import int_list_pickle

    # segments ending at a time-limited episode's last step: d4rl drops that step
    files = write_dataset_files(tmp_path / "data", n_segments=40)
    dataset_h5 = tmp_path / "dataset.h5"
    export_hdf5(ExportConfig(), files.labels_path, dataset_h5)
    q = qlearning_dataset(pplkit.load(dataset_h5).transitions())
    out = tmp_path / "queries.npz"
    (tmp_path / "human_label").mkdir()
    result = run_cli("export", "pt", files.labels_path, out, "--label-dir", tmp_path / "human_label" / "my-env")
    assert result.exit_code == 0, result.output
    with np.load(out, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    lb, L = files.labels, files.labels.length
    ends = np.asarray(files.rollouts.episode_offset) + files.rollouts.episode_length
    for suffix, seg in (("", lb.pair_a), ("_2", lb.pair_b)):
        start = data[f"start_indices{suffix}"]
        has = start >= 0
        # where a PT row exists, PT's slice of d4rl's rows is the segment
        for i in np.flatnonzero(has):
            np.testing.assert_array_equal(q["observations"][start[i]:start[i] + L], data[f"observations{suffix}"][i])
            np.testing.assert_array_equal(q["actions"][start[i]:start[i] + L], data[f"actions{suffix}"][i])
        # none exists exactly where the segment ends at its episode's (time-limited) end
        seg_end = lb.segment_step_index[seg] + L
        np.testing.assert_array_equal(~has, np.isin(seg_end, ends))
    assert (~data["in_pt_rows"]).any() and data["in_pt_rows"].any()
    np.testing.assert_array_equal(data["in_pt_rows"], (data["start_indices"] >= 0) & (data["start_indices_2"] >= 0))
    # PT's own layout: three files that sorted(os.listdir) unpacks as (indices_2, indices, labels)
    folder = tmp_path / "human_label" / "my-env"
    m = int(data["in_pt_rows"].sum())
    assert sorted(p.name for p in folder.iterdir()) == [f"indices_2_num{m}", f"indices_num{m}", "label_human"]
    for p in folder.iterdir():  # plain lists of ints: no opcode that could call anything
        ops = {op.name for op, _, _ in pickletools.genops(p.read_bytes())}
        assert not ops & {"GLOBAL", "STACK_GLOBAL", "REDUCE", "BUILD", "INST", "OBJ", "NEWOBJ", "NEWOBJ_EX"}, ops

    class NoClasses(pickle.Unpickler):
        def find_class(self, module, name):  # noqa: ANN001
            raise AssertionError(f"{module}.{name}")

    def load(name):
        with open(folder / name, "rb") as handle:
            return NoClasses(handle).load()

    idx_2, idx_1, human = (load(n) for n in sorted(p.name for p in folder.iterdir()))
    assert pickle.loads(int_list_pickle([])) == [] and pickle.loads(int_list_pickle([-1, 0, 2**31 - 1])) == [-1, 0, 2**31 - 1]
    keep = data["in_pt_rows"]
    assert idx_1 == data["start_indices"][keep].tolist() and idx_2 == data["start_indices_2"][keep].tolist()
    # PT: 0 → [1, 0] first better, 1 → [0, 1], −1 → [0.5, 0.5]
    pt_labels = np.zeros((len(human), 2))
    pt_labels[np.array(human) == 0, 0] = 1.0
    pt_labels[np.array(human) == 1, 1] = 1.0
    pt_labels[np.array(human) == -1] = 0.5
    np.testing.assert_array_equal(pt_labels, data["labels"][keep])
    said = " ".join(result.output.replace("│", " ").split())
    assert f"{m} pairs (PT flags --num_query {m} --query_len {L})" in said
    # a folder with other files in it is refused before any work
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("x")
    assert_one_error(run_cli("export", "pt", files.labels_path, tmp_path / "q2.npz", "--label-dir", tmp_path / "busy"),
                     "holds other files")
    assert not (tmp_path / "q2.npz").exists()


def test_next_observation_after_an_episode_end_is_its_final_observation(files):
    r = files.rollouts
    last_rows = r.episode_offset + r.episode_length - 1
    np.testing.assert_array_equal(next_observations(r, last_rows), r.final_observation)
    np.testing.assert_array_equal(next_observations(r, r.episode_offset), r.observations[r.episode_offset + 1])


# ---------------------------------------------------------------- minari


def test_minari_missing_gives_install_hint(files, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)  # import minari now raises ImportError
    assert_one_error(run_cli("export", "minari", files.labels_path, "pplkit/test-v0", "--root", tmp_path / "m"),
                     "minari is not installed", "pplkit[minari]")


@pytest.mark.parametrize("bad", ["../escape-v0", "/abs/olute-v0", "a/../b-v0", "no-version", "sp ace-v0"])
def test_unsafe_or_malformed_minari_ids_are_refused(files, tmp_path, bad):
    result = run_cli("export", "minari", files.labels_path, bad, "--root", tmp_path / "m")
    assert_one_error(result, repr(bad))
    assert not (tmp_path / "m").exists() or not any((tmp_path / "m").rglob("*.hdf5"))


def test_minari_root_with_dotdot_is_refused(files, tmp_path):
    assert_one_error(run_cli("export", "minari", files.labels_path, "pplkit/t-v0", "--root", f"{tmp_path}/a/../b"), "unsafe Minari root")


def test_minari_export_loads_with_minari(files, tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    from stable_baselines3 import SAC

    ckpt = tmp_path / "oracle.zip"
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8, 8]}, seed=0, device="cpu").save(ckpt)
    root = tmp_path / "minari"
    dataset_id = "pplkit/pendulum/synthetic-v0"
    result = run_cli("export", "minari", files.labels_path, dataset_id, "--root", root, "--oracle", ckpt)
    assert result.exit_code == 0, result.output
    assert not any(p.name.startswith(".pplkit-minari-tmp") for p in root.iterdir())
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    ds = minari.load_dataset(dataset_id)
    r = files.rollouts
    assert ds.total_episodes == r.n_episodes and ds.total_steps == r.n_steps
    for ep in ds.iterate_episodes():
        sl = r.episode_slice(ep.id)
        np.testing.assert_array_equal(ep.observations[:-1], r.observations[sl])
        np.testing.assert_array_equal(ep.observations[-1], r.final_observation[ep.id])
        np.testing.assert_array_equal(ep.actions, r.actions[sl])
        np.testing.assert_allclose(ep.rewards, r.rewards[sl])
        assert ep.infos["log_prob"].shape == (len(ep.actions) + 1, 1) and np.isnan(ep.infos["log_prob"][0, 0])
        np.testing.assert_array_equal(ep.infos["log_prob"][1:, 0], r.log_prob[sl])
        np.testing.assert_array_equal(ep.infos["dist_mean"][1:], r.dist_mean[sl])
        pid = r.policies[r.episode_policy[ep.id]].id
        # docs/EXPORT.md: Minari 0.5 gives policy_id back as an object array of bytes
        assert ep.infos["policy_id"].dtype == object and {type(x) for x in ep.infos["policy_id"]} == {bytes}
        assert {x.decode() for x in ep.infos["policy_id"]} == {pid}
    meta = ds.storage.metadata
    random_eps = r.episode_policy == 0
    assert meta["ref_min_score"] == pytest.approx(r.episode_return[random_eps].mean())
    # one count for both references, as Minari means it: the random role's 2 episodes, and
    # the oracle's deterministic action recorded for as many
    side_ref = read_labels(root / dataset_id / "pplkit_preferences.h5").provenance["reference_scores"]
    assert meta["num_episodes_average_score"] == int(random_eps.sum()) == side_ref["num_episodes"]
    assert side_ref["oracle"]["episodes"] == side_ref["random"]["episodes"] == int(random_eps.sum())
    assert meta["ref_max_score"] == pytest.approx(side_ref["ref_max_score"]) and side_ref["oracle"]["source"] == "env"
    env = ds.recover_environment()
    assert env.observation_space.shape == r.observations.shape[1:]
    # the sidecar: a pplkit labels file whose segments refer to Minari episode ids
    side = read_labels(root / dataset_id / "pplkit_preferences.h5")
    np.testing.assert_array_equal(side.label, files.labels.label)
    np.testing.assert_array_equal(side.segment_episode, files.labels.segment_episode)
    assert side.provenance["minari"]["dataset_id"] == dataset_id
    k = int(side.pair_a[0])
    ep = next(ds.iterate_episodes([int(side.segment_episode[k])]))
    start = int(side.segment_start[k])
    np.testing.assert_array_equal(ep.observations[start:start + side.length], files.rollouts.observations[segment_rows(files, [k])[0]])
    # an existing id is not overwritten without --force
    assert_one_error(run_cli("export", "minari", files.labels_path, dataset_id, "--root", root), "already exists", "--force")
    assert run_cli("export", "minari", files.labels_path, dataset_id, "--root", root, "--force").exit_code == 0
    assert minari.load_dataset(dataset_id).total_episodes == r.n_episodes


@pytest.mark.slow
def test_minari_env_spec_for_metaworld_is_json_with_a_string_entry_point():
    import gymnasium as gym

    from pplkit.envs import describe_env
    from pplkit.export.minari import env_spec

    spec = env_spec(describe_env("button-press-v3", seed=3))
    text = spec.to_json()  # Meta-World's own lambda entry point would raise here
    assert json.loads(text)["entry_point"] == "pplkit.envs:make_metaworld_env"
    env = gym.make(gym.envs.registration.EnvSpec.from_json(text))
    assert env.observation_space.shape == (39,)
    env.close()


def test_library_errors_are_pplkit_errors(files, tmp_path):
    with pytest.raises(PplkitError):
        export_pt(ExportConfig(), files.labels_path, tmp_path / "q.txt")
    os.remove(files.rollouts_path)
    with pytest.raises(PplkitError, match="is missing"):
        load_source(files.labels_path)


def test_a_dataset_file_is_a_source_too(files, tmp_path):
    ds = tmp_path / "dataset.h5"
    export_hdf5(ExportConfig(), files.labels_path, ds)
    os.remove(files.rollouts_path)  # self-contained: the rollouts are no longer needed
    export_cpl(ExportConfig(), ds, tmp_path / "a.npz")
    export_pt(ExportConfig(), ds, tmp_path / "q.npz")
    with np.load(tmp_path / "a.npz", allow_pickle=False) as z:
        np.testing.assert_array_equal(1.0 - cpl_label(z["label"]), files.labels.label)
    again = export_hdf5(ExportConfig(), ds, tmp_path / "again.h5")  # re-export keeps the stored reference scores
    with h5py.File(ds, "r") as f, h5py.File(tmp_path / "again.h5", "r") as g:
        assert f.attrs["reference_scores"] == g.attrs["reference_scores"]
        assert f.attrs["content_sha256"] == g.attrs["content_sha256"] == again.details["content_sha256"]
        assert g.attrs["label_definitions"] == 3
    # a dataset of an older pplkit: reference scores without num_episodes (made by the old
    # definition) are recomputed, and the file reads as label definitions 1
    import pplkit

    with h5py.File(ds, "r+") as f:
        ref = json.loads(f.attrs["reference_scores"])
        f.attrs["reference_scores"] = json.dumps({k: v for k, v in ref.items() if k != "num_episodes"})
        del f.attrs["label_definitions"]
    assert pplkit.load(ds).label_definitions == 1
    export_hdf5(ExportConfig(), ds, tmp_path / "renewed.h5")
    with h5py.File(tmp_path / "renewed.h5", "r") as g:
        assert json.loads(g.attrs["reference_scores"]) == ref
        assert g.attrs["label_definitions"] == 1  # the labels were not remade: they keep their definitions
    assert pplkit.load(tmp_path / "renewed.h5").label_definitions == 1


def test_every_export_command_has_an_example_in_its_help():
    for command in ("hdf5", "minari", "cpl", "pt"):
        result = runner.invoke(app, ["export", command, "--help"], env={"COLUMNS": "120"})
        assert result.exit_code == 0 and "Example: pplkit export " + command in result.output


@pytest.mark.slow
def test_minari_export_of_a_metaworld_dataset_recovers_its_env(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    files = write_dataset_files(tmp_path / "mw", env="button-press-v3", lengths=(12, 10, 14), length=4, n_segments=6)
    root = tmp_path / "minari"
    result = run_cli("export", "minari", files.labels_path, "mw/bp-v0", "--root", root)
    assert result.exit_code == 0, result.output
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    ds = minari.load_dataset("mw/bp-v0")
    assert json.loads(ds.storage.metadata["env_spec"])["id"] == "pplkit/button-press-v3"
    env = ds.recover_environment()
    obs, _ = env.reset()
    assert obs.shape == (39,)
    env.close()


def test_pipeline_record_label_export_load(tmp_path):
    """The real chain on a tiny zoo: the labels' provenance is what the exporters rely on."""
    import pplkit
    from tests.fixtures_zoo import make_zoo

    make_zoo(tmp_path / "zoo", max_episode_steps=30)
    rollouts, labels, out = tmp_path / "rollouts.h5", tmp_path / "labels.h5", tmp_path / "dataset.h5"
    result = run_cli("record", "--zoo", tmp_path / "zoo", "--policies", "random,oracle", "--kind", "deterministic",
                     "--episodes", "2", "--max-episode-steps", "30", "--out", rollouts)
    assert result.exit_code == 0, result.output
    result = run_cli("label", rollouts, "--oracle", tmp_path / "zoo", "--score", "advantage", "--policy-labels", "pseudo",
                     "--segments", "20", "--segment-length", "8", "--value-samples", "4", "--out", labels)
    assert result.exit_code == 0, result.output
    assert run_cli("export", "hdf5", labels, out).exit_code == 0
    ds = pplkit.load(out, lazy=True)
    lb = read_labels(labels)
    batch = ds.get_batch(np.arange(len(ds)))
    np.testing.assert_array_equal(batch["label"], lb.label)
    ref = ds.reference_scores
    assert ref["random"]["source"] == "rollouts" and ref["oracle"]["source"] == "rollouts"  # found via provenance
    assert ref["oracle"]["policy"].endswith("oracle+det")


def test_hdf5_export_carries_the_score_parts(files, tmp_path):
    # score_parts/* travel like scores_stderr/*: the labels' arrays, copied as they are
    lb = files.labels
    s = lb.scores["advantage"]
    parts = {"advantage.first": s * 0.75, "advantage.second": s * 0.25}
    with_parts = tmp_path / "labels-parts.h5"
    from pplkit.storage.labels import write_labels

    write_labels(with_parts, dataclasses.replace(lb, score_parts=parts))
    out = tmp_path / "dataset.h5"
    export_hdf5(ExportConfig(), with_parts, out)
    assert validate_file(out).ok, validate_file(out).problems
    with h5py.File(out, "r") as f:
        assert sorted(k for k in f["score_parts"]) == sorted(parts)
        for name, values in parts.items():
            np.testing.assert_array_equal(f[f"score_parts/{name}"][()], values)
    assert read_labels(out).score_parts.keys() == parts.keys()
