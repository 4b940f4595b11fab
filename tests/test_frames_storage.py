"""The frames arrays and the ``images`` file kind: round trip, layout, step-row mapping, checks."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from pplkit.errors import DatasetFileError, PplkitError
from pplkit.storage.images import Frames, check_frames, read_frames, read_images, write_images
from pplkit.storage.validate import validate_file

RENDER = {"size": 8, "camera": "corner", "fast": True, "backend": "osmesa", "mujoco_version": "3.0"}


def _frames(n_steps: int = 20, every: int = 2, seed: int = 0) -> Frames:
    rng = np.random.default_rng(seed)
    idx = np.arange(0, n_steps, every, dtype=np.int64)
    image = rng.integers(0, 256, (len(idx), 8, 8, 3), dtype=np.uint8)
    return Frames(image, idx, dict(RENDER), {"path": "r.h5", "content_sha256": "ab" * 32, "n_steps": n_steps})


def test_images_file_round_trips_lazily_and_in_memory(tmp_path):
    fr = _frames()
    digest = write_images(tmp_path / "i.h5", fr)
    for lazy in (True, False):
        got = read_images(tmp_path / "i.h5", lazy=lazy)
        np.testing.assert_array_equal(np.asarray(got.image), fr.image)
        np.testing.assert_array_equal(got.step_index, fr.step_index)
        assert got.render == RENDER and got.rollouts == fr.rollouts and got.size == (8, 8)
    lazy = read_images(tmp_path / "i.h5")
    rows = np.array([[3, 1], [0, 9]])
    np.testing.assert_array_equal(lazy.image[rows], fr.image[rows])  # (2, 2, 8, 8, 3) gather
    with h5py.File(tmp_path / "i.h5") as f:
        assert f["frames/image"].chunks == (1, 8, 8, 3) and f["frames/image"].compression == "gzip"
        assert f.attrs["content_sha256"] == digest and f.attrs["n_frames"] == 10
    report = validate_file(tmp_path / "i.h5")
    assert report.problems == [] and report.kind == "images"


def test_rows_of_steps_maps_step_rows_and_names_a_missing_one():
    fr = _frames(every=2)
    np.testing.assert_array_equal(fr.rows_of_steps(np.array([[0, 2], [18, 4]])), [[0, 1], [9, 2]])
    assert fr.covers(np.arange(0, 20, 2)) and not fr.covers(np.array([0, 3]))
    assert not fr.covers(np.array([20]))
    with pytest.raises(PplkitError, match="step row 3 has no rendered frame"):
        fr.rows_of_steps(np.array([2, 3]))
    with pytest.raises(PplkitError, match="step row 21"):
        fr.rows_of_steps(np.array([21]))


def test_check_frames_names_each_inconsistency():
    fr = _frames()
    fr.step_index = fr.step_index[::-1].copy()
    assert any("strictly increasing" in p for p in check_frames(fr))
    fr = _frames()
    assert any("outside 0..9" in p for p in check_frames(fr, n_steps=10))
    fr = _frames()
    fr.image = fr.image[:, :, :, :2]
    assert any("expected (F, H, W, 3)" in p for p in check_frames(fr))
    fr = _frames()
    fr.image = fr.image.astype(np.float32)
    assert any("expected uint8" in p for p in check_frames(fr))
    fr = _frames()
    del fr.render["camera"]
    assert check_frames(fr) == ["attribute render: lacks 'camera'"]
    with pytest.raises(ValueError, match="refer to its rollouts"):
        write_images("unused.h5", Frames(_frames().image, _frames().step_index, dict(RENDER)))


def test_validate_catches_a_changed_frame_and_a_file_without_frames_reads_as_none(tmp_path):
    write_images(tmp_path / "i.h5", _frames())
    with h5py.File(tmp_path / "i.h5", "r+") as f:
        f["frames/image"][0, 0, 0, 0] ^= 1
    assert any("checksum mismatch" in p for p in validate_file(tmp_path / "i.h5").problems)
    from tests.storage_helpers import random_rollouts

    r = random_rollouts("Pendulum-v1", episodes=1, max_steps=5)
    from pplkit.storage.rollouts import write_rollouts

    write_rollouts(tmp_path / "r.h5", r)
    assert read_frames(tmp_path / "r.h5") is None
    with pytest.raises(DatasetFileError):
        read_images(tmp_path / "r.h5")


def test_final_frames_round_trip_and_need_every_step(tmp_path):
    fr = _frames(n_steps=10, every=1)
    fr.rollouts["n_episodes"] = 2
    fr.final_image = np.full((2, 8, 8, 3), 7, dtype=np.uint8)
    write_images(tmp_path / "i.h5", fr)
    got = read_images(tmp_path / "i.h5")
    np.testing.assert_array_equal(np.asarray(got.final_image), fr.final_image)
    assert validate_file(tmp_path / "i.h5").problems == []
    sparse = _frames(n_steps=10, every=2)
    sparse.final_image = fr.final_image
    assert "frames/final_image: only where every step has a frame" in check_frames(sparse)
    fr.final_image = np.zeros((3, 8, 8, 3), dtype=np.uint8)
    assert "frames/final_image has 3 frames, the rollouts 2 episodes" in check_frames(fr)
