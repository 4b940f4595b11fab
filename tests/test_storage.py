"""pplkit.storage: round trips, atomic writes, checksums, spaces, safe reading."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import gymnasium as gym
import h5py
import numpy as np
import pytest

from pplkit.errors import DatasetFileError, PplkitError
from pplkit.storage.atomic import atomic_output, output_lock, sweep_stale, temp_path_for
from pplkit.storage.checksums import array_sha256
from pplkit.storage.h5 import read_arrays, write_h5
from pplkit.storage.labels import Labels, PolicyLabels, read_labels, write_labels
from pplkit.storage.rollouts import read_rollouts, write_rollouts
from pplkit.storage.spaces import space_from_json, space_to_json
from tests.storage_helpers import random_rollouts


def assert_rollouts_equal(a, b):
    for name in a.STEP_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in a.EPISODE_FIELDS:
        va, vb = getattr(a, name), getattr(b, name)
        if va is None:
            assert vb is None
        else:
            np.testing.assert_array_equal(va, vb, err_msg=name)
    assert a.policies == b.policies or all(
        (x.id, x.kind) == (y.id, y.kind) for x, y in zip(a.policies, b.policies)
    )
    assert a.env == b.env
    assert a.observation_space == b.observation_space
    assert a.action_space == b.action_space


@pytest.mark.parametrize("name", ["Pendulum-v1", pytest.param("button-press-v3", marks=pytest.mark.slow)])
@pytest.mark.parametrize("compression", [None, "gzip"])
def test_rollouts_round_trip(tmp_path, name, compression):
    r = random_rollouts(name, episodes=3, max_steps=12)
    path = tmp_path / "r.h5"
    digest = write_rollouts(path, r, compression=compression)
    back = read_rollouts(path)
    assert_rollouts_equal(r, back)
    assert back.attrs["content_sha256"] == digest
    assert back.attrs["schema_version"] == 1 and back.attrs["kind"] == "rollouts"
    if name == "button-press-v3":
        assert back.goal.shape == (3, 3) and back.has_success
        assert back.observations.shape == (36, 39)
    else:
        assert back.goal is None


def test_same_arrays_same_content_checksum(tmp_path):
    r = random_rollouts("Pendulum-v1", episodes=2, max_steps=8)
    d1 = write_rollouts(tmp_path / "a.h5", r, compression=None)
    d2 = write_rollouts(tmp_path / "b.h5", r, compression="gzip")
    assert d1 == d2  # independent of layout and compression


def small_labels(r) -> Labels:
    K = 4
    L = 4
    A = r.actions.shape[1]
    starts = np.array([0, 2, 4, 1], dtype=np.int32)
    episode = np.array([0, 0, 1, 1], dtype=np.int32)
    step_index = r.episode_offset[episode] + starts
    scores = np.array([1.0, 2.0, 2.0, -1.0])
    a = np.array([0, 1, 2], dtype=np.int64)
    b = np.array([1, 2, 3], dtype=np.int64)
    return Labels(
        segment_episode=episode, segment_start=starts, segment_length=np.full(K, L, np.int32),
        segment_step_index=step_index.astype(np.int64), segment_policy=np.zeros(K, np.int32),
        scores={"reward": scores, "advantage": scores * 2}, scores_stderr={"advantage": np.full(K, 0.1)},
        pair_a=a, pair_b=b, score_a=scores[a], score_b=scores[b],
        probability=np.array([0.0, 0.5, 1.0]), label=np.array([0.0, 0.5, 1.0], np.float32),
        flip_probability=np.array([0.01, 0.5, 0.0]),
        policies=r.policies, label_score="reward", length=L,
        provenance={"rollouts": {"path": "r.h5", "content_sha256": "x"}, "gamma": 0.99},
        policy_labels=PolicyLabels(
            policy=np.zeros(K, np.int32), log_prob=np.zeros((K, L), np.float32),
            dist_mean=np.full((K, L, A), np.nan, np.float32), dist_log_std=np.full((K, L, A), np.nan, np.float32),
            mode="pseudo",
        ),
    )


def test_labels_round_trip(tmp_path):
    r = random_rollouts("Pendulum-v1", episodes=2, max_steps=10)
    lb = small_labels(r)
    write_labels(tmp_path / "l.h5", lb)
    back = read_labels(tmp_path / "l.h5")
    for name, value in lb.to_arrays().items():
        np.testing.assert_array_equal(back.to_arrays()[name], value, err_msg=name)
    assert back.provenance == lb.provenance and back.label_score == "reward" and back.length == 4
    assert back.policy_labels.mode == "pseudo" and back.policy_labels.seed is None


def test_labels_writer_refuses_inconsistent_pairs(tmp_path):
    r = random_rollouts("Pendulum-v1", episodes=2, max_steps=10)
    lb = small_labels(r)
    lb.pair_b = np.array([1, 2, 9], dtype=np.int64)
    with pytest.raises(ValueError, match="pairs/b: refers to segment rows outside"):
        write_labels(tmp_path / "l.h5", lb)
    assert not (tmp_path / "l.h5").exists()


@pytest.mark.parametrize(
    "space",
    [
        gym.spaces.Box(-1.0, 1.0, (4,), np.float32),
        gym.spaces.Box(np.array([-np.inf, 0.0]), np.array([np.inf, 2.5]), dtype=np.float64),
        gym.spaces.Discrete(5, start=2),
        gym.spaces.MultiDiscrete([3, 4]),
        gym.spaces.MultiBinary(3),
        gym.spaces.Dict({"a": gym.spaces.Box(0, 1, (2,)), "b": gym.spaces.Discrete(2)}),
        gym.spaces.Tuple([gym.spaces.Discrete(2), gym.spaces.Box(-2, 2, (1,))]),
    ],
)
def test_space_json_round_trip(space):
    text = space_to_json(space)
    assert "Infinity" not in text  # plain JSON only
    assert space_from_json(text) == space


def test_array_checksum_depends_on_dtype_shape_and_values():
    x = np.arange(6, dtype=np.float32)
    assert array_sha256(x) == array_sha256(x.copy())
    assert array_sha256(x) != array_sha256(x.astype(np.float64))
    assert array_sha256(x) != array_sha256(x.reshape(2, 3))
    y = x.copy()
    y[3] = np.nextafter(y[3], np.float32(10))
    assert array_sha256(x) != array_sha256(y)
    assert array_sha256(x.astype(">f4")) == array_sha256(x)  # canonical byte order


def test_atomic_output_leaves_nothing_on_error(tmp_path):
    final = tmp_path / "out.h5"
    final.write_bytes(b"previous")
    with pytest.raises(RuntimeError):
        with atomic_output(final) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("boom")
    assert final.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["out.h5"]


def test_atomic_output_reports_write_errors_as_pplkit_error(tmp_path, monkeypatch):
    final = tmp_path / "out.h5"

    def no_space(*args, **kwargs):
        raise OSError(28, "No space left on device")

    with pytest.raises(PplkitError, match="No space left on device"):
        with atomic_output(final) as tmp:
            tmp.write_bytes(b"data")
            monkeypatch.setattr(os, "replace", no_space)
    assert not final.exists() and not temp_path_for(final).exists()


def test_second_writer_gets_lock_error(tmp_path):
    final = tmp_path / "out.h5"
    with atomic_output(final) as tmp:
        tmp.write_bytes(b"one")
        with pytest.raises(PplkitError, match="another pplkit process is writing"):
            with atomic_output(final):
                pass
    assert final.read_bytes() == b"one"


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_sweep_removes_what_dead_writers_left_and_keeps_what_live_ones_hold(tmp_path):
    (tmp_path / "sub").mkdir()
    stale_lock = tmp_path / ".build.json.lock"  # a kill between rename and unlock leaves this
    stale_lock.write_bytes(b"")
    stale_temp = temp_path_for(tmp_path / "sub" / "labels.h5", pid=_dead_pid())
    stale_temp.write_bytes(b"half")
    live_temp = temp_path_for(tmp_path / "rollouts.h5")  # this process is alive
    live_temp.write_bytes(b"being written")
    journal = tmp_path / ".rollouts.h5.parts"
    journal.mkdir()
    (journal / ".chunk.lock").write_bytes(b"")  # inside a journal: --resume needs it
    with output_lock(tmp_path / "dataset.h5"):
        held = tmp_path / ".dataset.h5.lock"
        assert held.is_file()
        removed = sweep_stale(tmp_path)
        assert held.is_file()
    assert sorted(removed) == sorted([stale_lock, stale_temp])
    assert not stale_lock.exists() and not stale_temp.exists()
    assert live_temp.read_bytes() == b"being written"
    assert (journal / ".chunk.lock").is_file()
    assert sweep_stale(tmp_path / "missing") == []


def test_output_into_missing_folder_or_onto_folder(tmp_path):
    with pytest.raises(PplkitError, match="does not exist"):
        with atomic_output(tmp_path / "nope" / "x.h5"):
            pass
    with pytest.raises(PplkitError, match="is a folder"):
        with atomic_output(tmp_path):
            pass


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time, numpy as np
    import pplkit.storage.writer as writer
    real = writer.array_sha256
    def slow(a):
        time.sleep(0.2)  # keep the writer inside the write while the test kills it
        return real(a)
    writer.array_sha256 = slow
    from tests.storage_helpers import random_rollouts
    from pplkit.storage.rollouts import write_rollouts
    r = random_rollouts("Pendulum-v1", episodes=2, max_steps=5)
    print("writing", flush=True)
    write_rollouts(sys.argv[1], r)
    """
)


@pytest.mark.slow
def test_writer_killed_mid_write_leaves_no_file_under_final_name(tmp_path):
    final = tmp_path / "killed.h5"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(final)], stdout=subprocess.PIPE,
                            cwd=os.path.dirname(os.path.dirname(__file__)))
    assert proc.stdout.readline().strip() == b"writing"
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not final.exists()
    # a later writer removes the dead process's temp file and writes normally
    r = random_rollouts("Pendulum-v1", episodes=1, max_steps=5)
    write_rollouts(final, r)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["killed.h5"]


def test_reader_errors_are_documented_errors(tmp_path):
    with pytest.raises(DatasetFileError, match="does not exist"):
        read_rollouts(tmp_path / "none.h5")
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(DatasetFileError, match="not an HDF5 file"):
        read_rollouts(tmp_path / "text.h5")
    with h5py.File(tmp_path / "plain.h5", "w") as f:
        f["x"] = np.arange(3)
    with pytest.raises(DatasetFileError, match="not a pplkit file"):
        read_rollouts(tmp_path / "plain.h5")
    r = random_rollouts("Pendulum-v1", episodes=1, max_steps=5)
    write_rollouts(tmp_path / "r.h5", r)
    with pytest.raises(DatasetFileError, match="is a rollouts file; expected a labels or dataset file"):
        read_labels(tmp_path / "r.h5")


def test_reader_refuses_newer_schema_and_external_links(tmp_path):
    r = random_rollouts("Pendulum-v1", episodes=1, max_steps=5)
    write_rollouts(tmp_path / "r.h5", r)
    with h5py.File(tmp_path / "r.h5", "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(DatasetFileError, match="schema version 99"):
        read_rollouts(tmp_path / "r.h5")
    write_rollouts(tmp_path / "s.h5", r)
    with h5py.File(tmp_path / "s.h5", "a") as f:
        f["steps/sneaky"] = h5py.ExternalLink("/etc/passwd", "/")
    with pytest.raises(DatasetFileError, match="external link"):
        read_rollouts(tmp_path / "s.h5")


def test_reader_refuses_huge_declared_size(tmp_path):
    r = random_rollouts("Pendulum-v1", episodes=1, max_steps=5)
    write_rollouts(tmp_path / "r.h5", r)
    with h5py.File(tmp_path / "r.h5", "a") as f:
        del f["steps/rewards"]
        f.create_dataset("steps/rewards", shape=(10**9,), dtype=np.float32, chunks=(1024,))
    with pytest.raises(DatasetFileError, match="declares 4000000000 bytes"):
        read_arrays(tmp_path / "r.h5")


def test_write_h5_checks_schema(tmp_path):
    with pytest.raises(ValueError, match="not in schema"):
        write_h5(tmp_path / "x.h5", "rollouts", {"steps/bogus": np.zeros(3)})
    with pytest.raises(ValueError, match="lacks required arrays"):
        write_h5(tmp_path / "x.h5", "rollouts", {"steps/rewards": np.zeros(3, np.float32)})
    assert not (tmp_path / "x.h5").exists()


def test_file_attributes(tmp_path):
    r = random_rollouts("Pendulum-v1", episodes=1, max_steps=5)
    write_rollouts(tmp_path / "r.h5", r, command="pplkit record --test")
    with h5py.File(tmp_path / "r.h5", "r") as f:
        assert f.attrs["command"] == "pplkit record --test"
        assert json.loads(f.attrs["env_description"])["env_id"] == "Pendulum-v1"
        assert f["steps/rewards"].attrs["sha256"] == array_sha256(r.rewards)
        assert f["steps/observations"].chunks is None  # uncompressed: contiguous, so lazy readers can map it
    write_rollouts(tmp_path / "z.h5", r, compression="gzip")
    with h5py.File(tmp_path / "z.h5", "r") as f:
        assert f["steps/observations"].chunks[0] == 5  # compressed: chunks of min(T, 256) rows


def test_on_disk_views_are_read_from_many_threads_at_once(tmp_path):
    # the annotation server reads clips in a thread pool: the first reads of a fresh view race to open
    # its file, and a handle opened twice was dropped under a reader ("invalid identifier type")
    import threading

    r = random_rollouts("Pendulum-v1", episodes=3, max_steps=40)
    write_rollouts(tmp_path / "r.h5", r)
    expected = np.asarray(r.observations)
    errors: list[str] = []
    for _ in range(20):
        lazy = read_rollouts(tmp_path / "r.h5", lazy=True)

        def read(i: int, view=lazy.observations, start=threading.Barrier(8)) -> None:
            start.wait()
            try:
                assert np.array_equal(np.asarray(view[i * 5:i * 5 + 5]), expected[i * 5:i * 5 + 5])
            except Exception as exc:  # noqa: BLE001 - collected and reported below
                errors.append(repr(exc))

        threads = [threading.Thread(target=read, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert errors == []
