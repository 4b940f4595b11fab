"""Streaming: files written from block sources, read through on-disk views, in bounded memory.

Every streamed path must give the same arrays and checksums as the in-memory one it replaces:
write_h5 from block sources, the recorder streaming its journal, label and export reading
per-step arrays from disk by the rows they need; and labelling a 4× larger file must not take
4× the memory.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import pplkit.storage.sources as sources
import pplkit.storage.views as views
import pplkit.storage.writer as writer
from pplkit.errors import DatasetFileError
from pplkit.export.config import ExportConfig
from pplkit.export.hdf5 import export_hdf5
from pplkit.label import LabelConfig, ModelOracle, build_labels, label_rollouts
from pplkit.storage.checksums import ArrayHasher, array_sha256, content_sha256
from pplkit.storage.h5 import ArraySource, RowBlocks, read_arrays, write_h5
from pplkit.storage.labels import write_labels
from pplkit.storage.rollouts import check_rollouts, read_rollouts, write_rollouts
from pplkit.storage.views import DiskArray, FileHandle
from tests.fixtures_dataset import write_dataset_files
from tests.fixtures_rollouts import default_policies, synthetic_rollouts, tiny_sac

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def _blocks(array: np.ndarray, sizes: list[int]):
    lo = 0
    for n in sizes:
        yield array[lo:lo + n]
        lo += n
    assert lo == len(array)


def _file_arrays(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        out = {}
        f.visititems(lambda n, o: out.__setitem__(n, (o[()], o.attrs["sha256"], o.chunks)) if isinstance(o, h5py.Dataset) else None)
        return out


# ---------------------------------------------------------------- checksums and write_h5


@pytest.mark.parametrize("dtype", ["float32", "float64", "int32", "int64", "bool", ">f4"])
def test_array_hasher_over_blocks_equals_the_whole_array_checksum(dtype):
    a = (np.random.default_rng(0).normal(size=(1000, 3)) * 10).astype(dtype)
    hasher = ArrayHasher(a.shape, a.dtype)
    for block in _blocks(a, [0, 1, 313, 256, 430]):
        hasher.update(block)
    assert hasher.hexdigest() == array_sha256(a)


def test_array_hasher_refuses_wrong_rows_and_shapes():
    hasher = ArrayHasher((10, 2), np.float32)
    with pytest.raises(ValueError, match="does not fit"):
        hasher.update(np.zeros((3, 4), np.float32))
    hasher.update(np.zeros((4, 2), np.float32))
    with pytest.raises(ValueError, match="4 rows hashed, the array has 10"):
        hasher.hexdigest()


def test_write_h5_from_block_sources_equals_whole_arrays(tmp_path, monkeypatch):
    r = synthetic_rollouts(lengths=(300, 257, 90), episode_policy=(0, 0, 0), seed=5)
    arrays = r.to_arrays()
    whole = write_h5(tmp_path / "whole.h5", "rollouts", arrays, r.root_attrs(), command="c")
    monkeypatch.setattr(sources, "WRITE_BLOCK_BYTES", 4096)  # many writes, not aligned to the 256-row chunks
    T = r.n_steps
    sizes = [1, 200, 0, 55, 300, T - 556]
    steps = {k: v for k, v in arrays.items() if k.startswith("steps/")}
    source = RowBlocks({k: (v.shape, v.dtype) for k, v in steps.items() if k != "steps/rewards"},
                       lambda: ({k: b for k, b in zip(steps, parts) if k != "steps/rewards"}
                                for parts in zip(*(_blocks(v, sizes) for v in steps.values()))))
    streamed = {**arrays, **{k: source.column(k) for k in steps if k != "steps/rewards"},
                "steps/rewards": ArraySource((T,), np.float64, lambda: _blocks(arrays["steps/rewards"].astype(np.float64), sizes))}
    digest = write_h5(tmp_path / "streamed.h5", "rollouts", streamed, r.root_attrs(), command="c")
    assert digest == whole
    a, b = _file_arrays(tmp_path / "whole.h5"), _file_arrays(tmp_path / "streamed.h5")
    assert list(a) == list(b)
    for name in a:
        np.testing.assert_array_equal(a[name][0], b[name][0])
        assert a[name][0].dtype == b[name][0].dtype and a[name][1:] == b[name][1:], name  # checksum, chunks
    with h5py.File(tmp_path / "streamed.h5", "r") as f, h5py.File(tmp_path / "whole.h5", "r") as g:
        assert list(f.attrs) == list(g.attrs) and f.attrs["content_sha256"] == whole
    # and an on-disk view is a source: a file copied block by block keeps every checksum
    back = read_rollouts(tmp_path / "whole.h5", lazy=True)
    assert write_rollouts(tmp_path / "copy.h5", back, compression="gzip") == whole
    back.close()


def test_a_source_with_the_wrong_number_of_rows_writes_nothing(tmp_path):
    r = synthetic_rollouts(lengths=(20, 10))
    arrays = r.to_arrays()
    short = ArraySource((30,), np.float32, lambda: iter([np.zeros(29, np.float32)]))
    with pytest.raises(ValueError, match="gave 29 rows, it declares 30"):
        write_h5(tmp_path / "x.h5", "rollouts", {**arrays, "steps/rewards": short}, r.root_attrs())
    long = ArraySource((30,), np.float32, lambda: iter([np.zeros(31, np.float32)]))
    with pytest.raises(ValueError, match="more than the 30 rows"):
        write_h5(tmp_path / "x.h5", "rollouts", {**arrays, "steps/rewards": long}, r.root_attrs())
    bad = ArraySource((30,), np.float64, lambda: iter([np.zeros(30)]))
    with pytest.raises(ValueError, match="dtype"):
        write_h5(tmp_path / "x.h5", "rollouts", {**arrays, "steps/terminations": bad}, r.root_attrs())
    assert list(tmp_path.iterdir()) == []


def test_streamed_files_are_built_in_memory_only_when_small(tmp_path, monkeypatch):
    """Streamed writes go through the full-disk-safe direct path above STREAMED_IN_MEMORY_MAX_BYTES."""
    used = []
    real = writer.h5_writer

    def spy(tmp, final, size_hint, **kwargs):
        used.append((kwargs.get("streamed"), size_hint))
        return real(tmp, final, size_hint, **kwargs)

    monkeypatch.setattr(writer, "h5_writer", spy)
    r = synthetic_rollouts(lengths=(50, 40))
    write_rollouts(tmp_path / "a.h5", r)
    back = read_rollouts(tmp_path / "a.h5", lazy=True)
    monkeypatch.setattr(writer, "STREAMED_IN_MEMORY_MAX_BYTES", 0)
    images = []
    monkeypatch.setattr(writer.h5py.File, "__init__", _recording_init(writer.h5py.File.__init__, images))
    write_rollouts(tmp_path / "b.h5", back)
    back.close()
    assert used[0][0] is False and used[1][0] is True
    assert "core" not in images  # the direct path: no in-memory image
    assert read_arrays(tmp_path / "b.h5")[1]["content_sha256"] == read_arrays(tmp_path / "a.h5")[1]["content_sha256"]


def _recording_init(init, seen):
    def wrapped(self, name, *args, **kwargs):
        seen.append(kwargs.get("driver"))
        return init(self, name, *args, **kwargs)
    return wrapped


# ---------------------------------------------------------------- on-disk views


def test_disk_array_reads_exactly_what_numpy_indexing_gives(tmp_path, monkeypatch):
    monkeypatch.setattr(views, "SLAB_ROWS", 64)
    monkeypatch.setattr(views, "GAP_ROWS", 8)
    a = np.random.default_rng(1).normal(size=(3000, 5)).astype(np.float32)
    with h5py.File(tmp_path / "v.h5", "w") as f:
        f.attrs["schema_version"], f.attrs["kind"] = 1, "rollouts"
        f.create_dataset("steps/observations", data=a, chunks=(256, 5))
    v = DiskArray(FileHandle(tmp_path / "v.h5"), "steps/observations", a.shape, a.dtype)
    rng = np.random.default_rng(2)
    for idx in (rng.integers(0, 3000, (40, 16)), np.sort(rng.integers(0, 3000, 500)), np.array([2999, -1, 0, 0]),
                np.zeros(0, np.int64), rng.random(3000) < 0.2):
        np.testing.assert_array_equal(v[idx], a[idx])
    np.testing.assert_array_equal(v[7], a[7])
    np.testing.assert_array_equal(v[10:700], a[10:700])
    np.testing.assert_array_equal(v[::-3], a[::-3])
    np.testing.assert_array_equal(v[4:9, 2], a[4:9, 2])
    np.testing.assert_array_equal(np.asarray(v), a)
    np.testing.assert_array_equal(v > 0, a > 0)
    np.testing.assert_array_equal(np.concatenate(list(v.blocks(999))), a)
    with pytest.raises(IndexError):
        v[np.array([3000])]
    import pickle

    np.testing.assert_array_equal(pickle.loads(pickle.dumps(v))[5:8], a[5:8])  # reopens by path


def test_lazy_read_equals_the_in_memory_read_and_checks_in_blocks(tmp_path, monkeypatch):
    import pplkit.storage.rollouts as rollouts_mod

    r = synthetic_rollouts(lengths=(40, 33, 51, 20), episode_policy=(0, 1, 0, 1), policies=default_policies()[:2], seed=3)
    write_rollouts(tmp_path / "r.h5", r)
    monkeypatch.setattr(rollouts_mod, "CHECK_BLOCK_ROWS", 16)
    lazy, eager = read_rollouts(tmp_path / "r.h5", lazy=True), read_rollouts(tmp_path / "r.h5")
    assert lazy.lazy and not eager.lazy and isinstance(lazy.observations, DiskArray)
    for name, value in eager.to_arrays().items():
        np.testing.assert_array_equal(np.asarray(lazy.to_arrays()[name]), value)
    assert check_rollouts(lazy) == []
    lazy.close()
    # a damaged per-step column is found block by block, without reading it whole
    with h5py.File(tmp_path / "r.h5", "r+") as f:
        f["steps/timestep"][100] = 7
    with pytest.raises(DatasetFileError, match="steps/timestep: does not count"):
        read_rollouts(tmp_path / "r.h5", lazy=True)


# ---------------------------------------------------------------- label and export read from disk


@pytest.fixture(scope="module")
def model():
    return tiny_sac(seed=1, alpha=0.1)


def test_label_from_disk_equals_labelling_in_memory(tmp_path, model, monkeypatch):
    monkeypatch.setattr(views, "SLAB_ROWS", 32)  # many slabs per critic batch
    monkeypatch.setattr(views, "GAP_ROWS", 4)
    policies = default_policies()[:3]
    r = synthetic_rollouts(lengths=(60, 45, 70, 52, 38), episode_policy=(0, 1, 2, 0, 1), policies=policies, seed=7)
    write_rollouts(tmp_path / "r.h5", r)
    oracle = ModelOracle(model, id="tiny", sha256="ab" * 32, path="/zoo/o.zip")
    config = LabelConfig(scores=("advantage", "policy-regret", "reward"), label_score="advantage", segments=30,
                         segment_length=8, value_samples=8, policy_labels="true", seed=4, batch_size=512)
    written = label_rollouts(config, tmp_path / "r.h5", oracle, tmp_path / "l.h5")
    in_memory = build_labels(config, read_rollouts(tmp_path / "r.h5"), oracle, rollouts_path=str((tmp_path / "r.h5").resolve()))
    digest = write_labels(tmp_path / "l2.h5", in_memory)
    assert written.attrs["content_sha256"] == digest


def test_export_copies_steps_from_disk_with_the_in_memory_checksum(tmp_path, monkeypatch):
    files = write_dataset_files(tmp_path / "data", lengths=(300, 280, 310, 290, 260, 305))
    monkeypatch.setattr(writer, "STREAMED_IN_MEMORY_MAX_BYTES", 0)  # the direct write path
    monkeypatch.setattr(sources, "WRITE_BLOCK_BYTES", 2048)
    monkeypatch.setattr(views, "SLAB_ROWS", 100)
    result = export_hdf5(ExportConfig(), files.labels_path, tmp_path / "d.h5")
    arrays, attrs = read_arrays(tmp_path / "d.h5")
    expected = {**files.labels.to_arrays(), **files.rollouts.to_arrays()}
    for name, value in expected.items():
        np.testing.assert_array_equal(arrays[name], value)
    assert result.details["content_sha256"] == attrs["content_sha256"] == content_sha256(
        {name: array_sha256(a) for name, a in expected.items()})
    assert json.loads(attrs["provenance"])["rollouts"]["content_sha256"] == files.rollouts_sha256
    # a dataset file is a source too: re-exporting it streams its steps out again
    again = export_hdf5(ExportConfig(), tmp_path / "d.h5", tmp_path / "d2.h5")
    assert again.details["content_sha256"] == attrs["content_sha256"]


def test_export_refuses_rollouts_whose_streamed_checksum_differs(tmp_path):
    files = write_dataset_files(tmp_path / "data")
    with h5py.File(files.rollouts_path, "r+") as f:
        f["steps/observations"][3, 0] += 1.0
    with pytest.raises(DatasetFileError, match="do not match its stored content checksum"):
        export_hdf5(ExportConfig(), files.labels_path, tmp_path / "d.h5")
    assert not (tmp_path / "d.h5").exists()


# ---------------------------------------------------------------- memory does not grow with the file

MEMORY_CODE = textwrap.dedent("""
    import sys, tracemalloc
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    from pplkit.label.labeller import LabelConfig, label_rollouts
    config = LabelConfig(scores=("reward",), segments=200, segment_length=16, seed=0)
    # A first labelling imports what pplkit imports lazily (gymnasium, SB3, rich: the CLI's --help
    # must not load them); their module objects are not the labelling's memory, so it runs untraced.
    label_rollouts(config, Path(sys.argv[1]), None, Path(sys.argv[2] + ".warm.h5"))
    tracemalloc.start()
    label_rollouts(config, Path(sys.argv[1]), None, Path(sys.argv[2]))
    print(tracemalloc.get_traced_memory()[1])
""")


def _peak_bytes(rollouts: Path, out: Path) -> int:
    proc = subprocess.run([sys.executable, "-c", MEMORY_CODE, str(rollouts), str(out)], capture_output=True, text=True,
                          cwd=ROOT, env={"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    return int(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # records and labels files of hundreds of episodes
def test_labelling_a_4x_larger_file_does_not_take_4x_the_memory(tmp_path):
    """Peak traced memory of `pplkit label` grows far less than the file (the old path read it all)."""
    wide = __import__("gymnasium").spaces.Box(-1, 1, (64,), np.float32)  # rows of 300 bytes: steps dominate
    sizes = {}
    for n in (40, 160):
        r = synthetic_rollouts(lengths=(500,) * n, obs_space=wide, seed=n)
        write_rollouts(tmp_path / f"r{n}.h5", r)
        sizes[n] = sum(np.asarray(v).nbytes for k, v in r.to_arrays().items() if k.startswith("steps/"))
    small, large = _peak_bytes(tmp_path / "r40.h5", tmp_path / "l40.h5"), _peak_bytes(tmp_path / "r160.h5", tmp_path / "l160.h5")
    growth = large - small
    # reading the file whole grows by the steps' bytes (60 MB here); what is left is a few per-step
    # scalars of the reward score (rewards as float64, their discounted sums): under a fifth of it
    assert growth < 0.2 * (sizes[160] - sizes[40]), (small, large, sizes)
    assert large < 0.3 * sizes[160], (large, sizes[160])


# ---------------------------------------------------------------- the recorder streams its journal


def _record(n: int, out: Path | None, steps: int = 100):
    from pplkit.envs import make_env
    from pplkit.record import RecordConfig, random_behaviour, record_rollouts

    space = make_env("Pendulum-v1").action_space
    config = RecordConfig(policies=("random",), episodes=n, max_episode_steps=steps, num_envs=4, seed=3)
    return record_rollouts(config, "Pendulum-v1", random_behaviour(space), out=out)


def test_recording_to_a_file_streams_the_journal_and_equals_recording_in_memory(tmp_path, monkeypatch):
    monkeypatch.setattr(sources, "WRITE_BLOCK_BYTES", 1000)  # several episodes' chunks per write, not aligned
    on_disk = _record(9, tmp_path / "r.h5")
    in_memory = _record(9, None)
    assert on_disk.rollouts.lazy and not in_memory.rollouts.lazy
    expected = {name: array_sha256(a) for name, a in in_memory.rollouts.to_arrays().items()}
    assert on_disk.content_sha256 == content_sha256(expected)
    assert {name: array_sha256(np.asarray(a)) for name, a in on_disk.rollouts.to_arrays().items()} == expected
    assert [(s.episodes, s.steps, s.successes) for s in on_disk.stats] == [(s.episodes, s.steps, s.successes) for s in in_memory.stats]
    np.testing.assert_allclose([s.mean_log_prob for s in on_disk.stats], [s.mean_log_prob for s in in_memory.stats], rtol=1e-12)


@pytest.mark.slow  # records and labels files of hundreds of episodes
def test_recording_4x_the_episodes_to_a_file_does_not_take_4x_the_memory(tmp_path, monkeypatch):
    import tracemalloc

    import pplkit.storage.rollouts as rollouts_mod

    # the constant bounds (8 MiB writes, 16 MiB file images, 256k-row checks) exceed these
    # small recordings: make them smaller, so what is left is what grows with the episodes
    monkeypatch.setattr(sources, "WRITE_BLOCK_BYTES", 16 << 10, raising=False)
    monkeypatch.setattr(writer, "STREAMED_IN_MEMORY_MAX_BYTES", 0, raising=False)
    monkeypatch.setattr(writer, "IN_MEMORY_MAX_BYTES", 0)
    monkeypatch.setattr(rollouts_mod, "CHECK_BLOCK_ROWS", 1024, raising=False)
    _record(2, tmp_path / "warm.h5", 400)  # imports and first-use allocations out of the way
    peaks = {}
    for n in (10, 40):
        tracemalloc.start()
        _record(n, tmp_path / f"r{n}.h5", 400)
        peaks[n] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    step_bytes = {n: sum(np.asarray(v).nbytes for k, v in read_rollouts(tmp_path / f"r{n}.h5").to_arrays().items()
                         if k.startswith("steps/")) for n in peaks}
    # assembling the arrays (and the file image) grows by several times the steps' bytes; the
    # journal streamed into the file grows only by the episode table
    assert peaks[40] - peaks[10] < 0.25 * (step_bytes[40] - step_bytes[10]), (peaks, step_bytes)


def test_a_damaged_file_read_through_views_raises_dataset_file_errors_and_is_left_closed(tmp_path):
    r = synthetic_rollouts(lengths=(300, 280))
    write_rollouts(tmp_path / "r.h5", r, compression="gzip")
    with h5py.File(tmp_path / "r.h5", "r") as f:
        info = f["steps/observations"].id.get_chunk_info(1)
    with open(tmp_path / "r.h5", "r+b") as handle:  # garble the second chunk's deflate stream
        handle.seek(info.byte_offset + 2)
        handle.write(b"\xff" * 16)
    lazy = read_rollouts(tmp_path / "r.h5", lazy=True)  # the checks read only the integer columns
    np.testing.assert_array_equal(lazy.observations[:256], r.observations[:256])
    with pytest.raises(DatasetFileError, match="is damaged .*steps/observations"):
        lazy.observations[np.array([3, 300])]
    lazy.close()
    # a failed lazy read closes the file it opened: it can be opened for writing at once
    with h5py.File(tmp_path / "r.h5", "a") as f:
        f["steps/episode"][5] = 1
    with pytest.raises(DatasetFileError, match="steps/episode"):
        read_rollouts(tmp_path / "r.h5", lazy=True)
    with h5py.File(tmp_path / "r.h5", "a"):
        pass
