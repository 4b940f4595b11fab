"""pplkit validate: each kind of damage is found and named."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.storage.rollouts import write_rollouts
from pplkit.storage.validate import validate_file
from tests.storage_helpers import random_rollouts
from tests.test_storage import small_labels

runner = CliRunner()


@pytest.fixture()
def rollouts_file(tmp_path):
    path = tmp_path / "r.h5"
    write_rollouts(path, random_rollouts("Pendulum-v1", episodes=3, max_steps=10))
    return path


def test_clean_files_validate(tmp_path, rollouts_file):
    from pplkit.storage.labels import write_labels
    from pplkit.storage.rollouts import read_rollouts

    report = validate_file(rollouts_file)
    assert report.ok, report.problems
    assert report.kind == "rollouts" and report.arrays_checked >= 29
    write_labels(tmp_path / "l.h5", small_labels(read_rollouts(rollouts_file)))
    assert validate_file(tmp_path / "l.h5").ok
    result = runner.invoke(app, ["validate", str(rollouts_file), str(tmp_path / "l.h5")])
    assert result.exit_code == 0 and result.output.count("ok ") == 2


def chunk_byte_offset(path, name):
    with h5py.File(path, "r") as f:
        ds = f[name]
        if ds.chunks:
            return ds.id.get_chunk_info(0).byte_offset
        return ds.id.get_offset()


def test_flipped_byte_is_named(rollouts_file):
    offset = chunk_byte_offset(rollouts_file, "steps/observations")
    with open(rollouts_file, "r+b") as f:
        f.seek(offset + 5)
        byte = f.read(1)
        f.seek(offset + 5)
        f.write(bytes([byte[0] ^ 0xFF]))
    report = validate_file(rollouts_file)
    assert not report.ok
    assert any(p.startswith("array steps/observations: checksum mismatch") for p in report.problems)


def test_wrong_dtype_is_named(rollouts_file):
    with h5py.File(rollouts_file, "a") as f:
        data = f["steps/rewards"][()]
        del f["steps/rewards"]
        f["steps/rewards"] = data.astype(np.float64)
    report = validate_file(rollouts_file)
    assert "array steps/rewards: dtype float64, expected float32" in report.problems


def test_bad_offset_is_named(rollouts_file):
    from pplkit.storage.checksums import array_sha256

    with h5py.File(rollouts_file, "a") as f:
        offsets = f["episodes/offset"][()]
        offsets[1] += 1
        f["episodes/offset"][...] = offsets
        f["episodes/offset"].attrs["sha256"] = array_sha256(offsets)  # a consistent checksum: only the offset is wrong
    report = validate_file(rollouts_file)
    assert any(p.startswith("episodes/offset: offsets do not tile") for p in report.problems), report.problems


def test_truncated_file_is_named(rollouts_file):
    size = os.path.getsize(rollouts_file)
    with open(rollouts_file, "r+b") as f:
        f.truncate(size // 2)
    report = validate_file(rollouts_file)
    assert not report.ok
    assert any("truncated" in p or "damaged" in p for p in report.problems), report.problems


def test_missing_array_and_shape_mismatch_are_named(rollouts_file):
    with h5py.File(rollouts_file, "a") as f:
        del f["steps/success"]
        data = f["steps/timestep"][()]
        del f["steps/timestep"]
        f["steps/timestep"] = data[:-1]
    report = validate_file(rollouts_file)
    assert "array steps/success: missing" in report.problems
    assert any(p.startswith("steps/timestep: dimension T is") for p in report.problems), report.problems


def test_cli_validate_exit_code_and_problem_lines(rollouts_file):
    with h5py.File(rollouts_file, "a") as f:
        f["steps/actions"][0, 0] = 123.0  # data changed after writing
    result = runner.invoke(app, ["validate", str(rollouts_file)])
    assert result.exit_code == 2
    assert "array steps/actions: checksum mismatch" in result.output
    assert result.output.strip().splitlines()[-1].startswith("error: 1 of 1 file(s) failed validation")
    assert "Traceback" not in result.output


def test_score_parts_validate_and_parts_that_do_not_add_up_are_named(tmp_path, rollouts_file):
    import dataclasses

    from pplkit.storage.checksums import array_sha256, content_sha256
    from pplkit.storage.labels import write_labels
    from pplkit.storage.rollouts import read_rollouts

    lb = small_labels(read_rollouts(rollouts_file))
    s = lb.scores["advantage"]
    lb = dataclasses.replace(lb, score_parts={"advantage.first": s - 0.25, "advantage.second": np.full(len(s), 0.25)})
    path = tmp_path / "l.h5"
    write_labels(path, lb)
    report = validate_file(path)
    assert report.ok, report.problems
    with h5py.File(path, "a") as f:  # a consistent checksum, a part that no longer adds up
        data = f["score_parts/advantage.second"][()] + 1.0
        f["score_parts/advantage.second"][...] = data
        f["score_parts/advantage.second"].attrs["sha256"] = array_sha256(data)
        f.attrs["content_sha256"] = content_sha256(_all_sha(f))
    report = validate_file(path)
    assert any(p.startswith("score_parts/advantage.*: the parts do not add up to scores/advantage at 4 segment(s)")
               for p in report.problems), report.problems


def _all_sha(f):
    out = {}
    f.visititems(lambda name, obj: out.__setitem__(name, obj.attrs["sha256"]) if isinstance(obj, h5py.Dataset) else None)
    return out
