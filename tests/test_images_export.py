"""Frames through the exports: export hdf5 | cpl | minari with an images file or the rollouts' own frames."""

from __future__ import annotations

import dataclasses
import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

import pplkit.storage.views as views
from pplkit.cli.app import app
from pplkit.errors import PplkitError
from pplkit.export import export_cpl, export_hdf5
from pplkit.export.config import ExportConfig
from pplkit.storage.h5 import write_h5
from pplkit.storage.labels import write_labels
from pplkit.storage.validate import validate_file
from tests.fixtures_dataset import DatasetFiles, write_dataset_files
from tests.fixtures_images import SIZE, frame_of_step, segment_steps, synthetic_frames, write_synthetic_images
from tests.test_export import assert_one_error, run_cli

runner = CliRunner()


@pytest.fixture
def files(tmp_path):
    return write_dataset_files(tmp_path / "data")


def frames_of(rows: np.ndarray, size: int = SIZE) -> np.ndarray:
    """The synthetic frames of step rows ``rows`` (any shape)."""
    rows = np.asarray(rows)
    return np.stack([frame_of_step(int(t), size) for t in rows.ravel()]).reshape(rows.shape + (size, size, 3))


def with_own_frames(files: DatasetFiles, folder, steps=None) -> DatasetFiles:
    """The rollouts rewritten with frames/* inside (as record --render writes them) and labels pointing at them."""
    frames = synthetic_frames(files, steps, final=steps is None)
    r = files.rollouts
    path = folder / "rollouts-with-frames.h5"
    sha = write_h5(path, "rollouts", {**r.to_arrays(), **frames.to_arrays()},
                   {**r.root_attrs(), "render": json.dumps(frames.render)})
    provenance = {**files.labels.provenance, "rollouts": {"path": str(path), "content_sha256": sha}}
    labels = dataclasses.replace(files.labels, provenance=provenance)
    lpath = folder / "labels-with-frames.h5"
    write_labels(lpath, labels)
    return DatasetFiles(path, lpath, r, labels, sha)


# ---------------------------------------------------------------- hdf5


def test_hdf5_export_carries_the_frames_of_an_images_file(files, tmp_path):
    images = tmp_path / "images.h5"
    frames = write_synthetic_images(images, files)
    out = tmp_path / "dataset.h5"
    result = run_cli("export", "hdf5", files.labels_path, "--out", out, "--images", images)
    assert result.exit_code == 0, result.output
    with h5py.File(out, "r") as f:  # h5py alone
        np.testing.assert_array_equal(f["frames/image"][()], frames.image)
        np.testing.assert_array_equal(f["frames/step_index"][()], np.arange(files.rollouts.n_steps))
        np.testing.assert_array_equal(f["frames/final_image"][()], frames.final_image)
        assert f["frames/image"].chunks == (1, SIZE, SIZE, 3) and f["frames/image"].compression == "gzip"
        assert json.loads(f.attrs["render"]) == frames.render
        provenance = json.loads(f.attrs["provenance"])
        assert "rollouts" not in f.attrs  # the dataset holds the steps itself
    assert provenance["images"]["path"] == str(images)
    with h5py.File(images, "r") as f:
        assert provenance["images"]["content_sha256"] == f.attrs["content_sha256"]
    assert validate_file(out).ok, validate_file(out).problems


def test_hdf5_export_takes_the_rollouts_own_frames(files, tmp_path):
    own = with_own_frames(files, tmp_path)
    out = tmp_path / "dataset.h5"
    res = export_hdf5(ExportConfig(), own.labels_path, out)
    assert res.details["frames"] == files.rollouts.n_steps
    with h5py.File(out, "r") as f:
        np.testing.assert_array_equal(f["frames/image"][()], frames_of(np.arange(files.rollouts.n_steps)))
    # and a dataset file is itself a source that keeps its frames
    again = export_hdf5(ExportConfig(), out, tmp_path / "again.h5")
    assert again.details["frames"] == files.rollouts.n_steps
    with h5py.File(tmp_path / "again.h5", "r") as f:
        np.testing.assert_array_equal(f["frames/final_image"][()], synthetic_frames(files).final_image)


def test_hdf5_export_without_frames_has_none(files, tmp_path):
    res = export_hdf5(ExportConfig(), files.labels_path, tmp_path / "plain.h5")
    assert res.details["frames"] == 0
    with h5py.File(tmp_path / "plain.h5", "r") as f:
        assert "frames" not in f and "render" not in f.attrs


def test_hdf5_export_of_frames_of_the_segments_only(files, tmp_path):
    steps = segment_steps(files)
    assert len(steps) < files.rollouts.n_steps  # the fixture leaves steps unlabelled
    write_synthetic_images(tmp_path / "images.h5", files, steps, final=False)
    out = tmp_path / "dataset.h5"
    export_hdf5(ExportConfig(), files.labels_path, out, images=tmp_path / "images.h5")
    with h5py.File(out, "r") as f:
        np.testing.assert_array_equal(f["frames/step_index"][()], steps)
        assert "frames/final_image" not in f


def test_images_of_other_rollouts_are_refused(files, tmp_path):
    images = tmp_path / "images.h5"
    write_synthetic_images(images, files, sha256="ab" * 32)
    out = tmp_path / "dataset.h5"
    result = run_cli("export", "hdf5", files.labels_path, "--out", out, "--images", images)
    assert_one_error(result, f"images file {images} was rendered from rollouts with content checksum abababababab",
                     files.rollouts_sha256[:12], "pplkit render")
    assert not out.exists()
    with pytest.raises(PplkitError, match="was rendered from rollouts"):
        export_cpl(ExportConfig(), files.labels_path, tmp_path / "cpl.npz", images=images)
    assert not (tmp_path / "cpl.npz").exists()


def test_frames_missing_a_labelled_segment_are_refused(files, tmp_path):
    steps = segment_steps(files)
    lb = files.labels
    k = 5
    gone = int(lb.segment_step_index[k]) + 3  # one step inside segment 5
    keep = steps[steps != gone]
    write_synthetic_images(tmp_path / "images.h5", files, keep, final=False)
    covering = lb.segment_step_index <= gone
    covering &= gone < lb.segment_step_index + lb.length
    first = int(np.flatnonzero(covering)[0])  # the first segment that shows that step
    out = tmp_path / "dataset.h5"
    result = run_cli("export", "hdf5", files.labels_path, "--out", out, "--images", tmp_path / "images.h5")
    assert_one_error(result, "lack frames of labelled segment", f"segment {first} ",
                     f"{int(covering.sum())} of {lb.n_segments} segments lack frames")
    assert not out.exists()


def test_missing_images_file_is_one_error(files, tmp_path):
    result = run_cli("export", "hdf5", files.labels_path, "--out", tmp_path / "d.h5", "--images", tmp_path / "nope.h5")
    assert_one_error(result, "images file", "does not exist")


def test_frames_are_copied_block_by_block(files, tmp_path, monkeypatch):
    """The export never reads the frames whole: at most SLAB_BYTES of them per read."""
    images = tmp_path / "images.h5"
    frames = write_synthetic_images(images, files)
    frame_bytes = SIZE * SIZE * 3
    monkeypatch.setattr(views, "SLAB_BYTES", 5 * frame_bytes)
    reads: list[int] = []
    original = views.DiskArray._read

    def spy(self, key):
        out = original(self, key)
        if self.name == "frames/image":
            reads.append(int(out.shape[0]) if np.ndim(out) == 4 else 1)
        return out

    monkeypatch.setattr(views.DiskArray, "_read", spy)
    export_hdf5(ExportConfig(), files.labels_path, tmp_path / "dataset.h5", images=images)
    assert reads and max(reads) <= 5 and sum(reads) == files.rollouts.n_steps
    with h5py.File(tmp_path / "dataset.h5", "r") as f:
        np.testing.assert_array_equal(f["frames/image"][()], frames.image)


# ---------------------------------------------------------------- cpl


@pytest.mark.parametrize("layout", ["pairs", "segments"])
def test_cpl_export_with_images_matches_cpls_image_datasets(files, tmp_path, monkeypatch, layout):
    import pplkit.export.cpl as cpl

    monkeypatch.setattr(cpl, "IMAGE_BLOCK_SEGMENTS", 5)  # several blocks, the last one short
    write_synthetic_images(tmp_path / "images.h5", files, segment_steps(files), final=False)
    plain = tmp_path / "plain.npz"
    export_cpl(ExportConfig(cpl_layout=layout), files.labels_path, plain)
    out = tmp_path / "cpl_img.npz"
    result = run_cli("export", "cpl", files.labels_path, "--out", out, "--layout", layout, "--images", tmp_path / "images.h5")
    assert result.exit_code == 0, result.output
    lb = files.labels
    with np.load(out, allow_pickle=False) as data, np.load(plain, allow_pickle=False) as ref:
        segments = data["segment"]
        N = len(segments)
        assert N == (2 * lb.n_pairs if layout == "pairs" else lb.n_segments)
        # CPL's render script: obs (N, L, 3, H, W) uint8, the frames' channels first
        assert data["obs"].shape == (N, lb.length, 3, SIZE, SIZE) and data["obs"].dtype == np.uint8
        rows = lb.segment_step_index[segments][:, None] + np.arange(lb.length)
        np.testing.assert_array_equal(data["obs"], frames_of(rows).transpose(0, 1, 4, 2, 3))
        np.testing.assert_array_equal(data["state_obs"], ref["obs"])
        for key in ref.files:  # every other key as without images
            if key != "obs":
                np.testing.assert_array_equal(data[key], ref[key], err_msg=key)
        assert set(data.files) == set(ref.files) | {"state_obs"}
    config = out.with_suffix(".yaml").read_text()
    assert f"obs holds images (N, L, 3, {SIZE}, {SIZE}) uint8" in config and "DrQv2Encoder" in config


def test_cpl_export_refuses_segments_without_frames(files, tmp_path):
    lb = files.labels
    steps = segment_steps(files)
    a0 = int(lb.pair_a[0])
    inside = set((lb.segment_step_index[a0] + np.arange(lb.length)).tolist())  # segment a of pair 0 loses its frames
    write_synthetic_images(tmp_path / "images.h5", files, np.array([t for t in steps if t not in inside]), final=False)
    result = run_cli("export", "cpl", files.labels_path, "--out", tmp_path / "c.npz", "--images", tmp_path / "images.h5")
    assert_one_error(result, "lack frames of labelled segment")
    assert not (tmp_path / "c.npz").exists()


# ---------------------------------------------------------------- minari


@pytest.mark.parametrize("jpeg", [True, False])
def test_minari_export_with_images_has_dict_observations(tmp_path, monkeypatch, jpeg):
    minari = pytest.importorskip("minari")
    import gymnasium as gym

    files = write_dataset_files(tmp_path / "data")
    size = 48  # Minari treats uint8 boxes of at least 32 x 32 as images (JPEG-encoded)
    frames = synthetic_frames(files, size=size)
    from pplkit.storage.images import write_images

    write_images(tmp_path / "images.h5", frames)
    root = tmp_path / "minari"
    dataset_id = "pplkit/pendulum/images-v0"
    result = run_cli("export", "minari", files.labels_path, dataset_id, "--root", root, "--images", tmp_path / "images.h5",
                     "--jpeg" if jpeg else "--no-jpeg")
    assert result.exit_code == 0, result.output
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    ds = minari.load_dataset(dataset_id)
    space = ds.observation_space
    assert isinstance(space, gym.spaces.Dict) and set(space.spaces) == {"state", "image"}
    assert space["image"] == gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
    r = files.rollouts
    errors = []
    for ep in ds.iterate_episodes():
        sl = r.episode_slice(ep.id)
        n = sl.stop - sl.start
        obs = ep.observations
        np.testing.assert_array_equal(obs["state"][:-1], r.observations[sl])
        np.testing.assert_array_equal(obs["state"][-1], r.final_observation[ep.id])
        assert obs["image"].shape == (n + 1, size, size, 3) and obs["image"].dtype == np.uint8
        want = np.concatenate([frames.image[sl], frames.final_image[ep.id][None]])
        if not jpeg:
            np.testing.assert_array_equal(obs["image"], want)
        got, want = obs["image"].astype(np.int16), want.astype(np.int16)
        errors.append(np.abs(got - want).mean())
        # each decoded picture is its own step's, not one of 8 steps before
        assert np.abs(got - want).mean() < np.abs(got[8:] - want[:-8]).mean() / 2
        # the last observation is the final view (its marker block's blue is 200), the one before the last step's (7)
        final_blue, last_blue = (float(obs["image"][i][:4, :4, 2].mean()) for i in (-1, -2))
        assert abs(final_blue - 200) < abs(final_blue - 7) and abs(last_blue - 7) < abs(last_blue - 200)
    assert max(errors) < (10.0 if jpeg else 1e-9), errors  # JPEG's error (docs/EXPORT.md); --no-jpeg: exact


def test_minari_export_refuses_frames_of_some_steps(files, tmp_path):
    pytest.importorskip("minari")
    write_synthetic_images(tmp_path / "images.h5", files, segment_steps(files), final=False)
    result = run_cli("export", "minari", files.labels_path, "pplkit/p/img-v0", "--root", tmp_path / "m",
                     "--images", tmp_path / "images.h5")
    assert_one_error(result, "Minari's image observations need every step's frame", "pplkit render")
    assert not (tmp_path / "m" / "pplkit" / "p" / "img-v0").exists()


@pytest.mark.parametrize("code", [28, 13])  # ENOSPC, EACCES
def test_cpl_image_npz_write_error_is_one_line_and_leaves_nothing(files, tmp_path, monkeypatch, code):
    import errno
    import os

    import pplkit.export.cpl as cpl

    write_synthetic_images(tmp_path / "images.h5", files)
    monkeypatch.setattr(cpl, "IMAGE_BLOCK_SEGMENTS", 4)
    real = cpl.SegmentImages.blocks

    def failing(self):
        for i, block in enumerate(real(self)):
            if i == 2:  # the disk fills up while the image obs is written
                raise OSError(code, os.strerror(code))
            yield block

    monkeypatch.setattr(cpl.SegmentImages, "blocks", failing)
    out = tmp_path / "out" / "cpl.npz"
    out.parent.mkdir()
    result = run_cli("export", "cpl", files.labels_path, "--out", out, "--images", tmp_path / "images.h5")
    assert_one_error(result, os.strerror(code))
    assert code in (errno.ENOSPC, errno.EACCES)
    assert sorted(p.name for p in out.parent.iterdir()) == []  # no npz, no temporary file, no lock
    monkeypatch.undo()
    assert run_cli("export", "cpl", files.labels_path, "--out", out, "--images", tmp_path / "images.h5").exit_code == 0


def test_a_dataset_source_takes_the_images_of_its_rollouts(files, tmp_path):
    """Re-exporting a dataset file: the images file must be of the rollouts its labels' provenance names."""
    plain = tmp_path / "plain.h5"
    export_hdf5(ExportConfig(), files.labels_path, plain)
    frames = write_synthetic_images(tmp_path / "images.h5", files)
    export_hdf5(ExportConfig(), plain, tmp_path / "with.h5", images=tmp_path / "images.h5")
    with h5py.File(tmp_path / "with.h5", "r") as f:
        np.testing.assert_array_equal(f["frames/image"][()], frames.image)
    write_synthetic_images(tmp_path / "other.h5", files, sha256="ef" * 32)
    with pytest.raises(PplkitError, match="was rendered from rollouts with content checksum efefefefefef"):
        export_hdf5(ExportConfig(), plain, tmp_path / "bad.h5", images=tmp_path / "other.h5")


def test_info_reports_the_frames_of_images_and_dataset_files(files, tmp_path):
    images = tmp_path / "images.h5"
    write_synthetic_images(images, files)
    out = tmp_path / "dataset.h5"
    assert run_cli("export", "hdf5", files.labels_path, "--out", out, "--images", images).exit_code == 0
    n_steps = files.rollouts.n_steps
    for path in (images, out):
        result = runner.invoke(app, ["info", str(path), "--json"])
        assert result.exit_code == 0, result.output
        fr = json.loads(result.output)["frames"]
        assert (fr["frames"], fr["height"], fr["width"], fr["every_step"], fr["final_frames"]) == (n_steps, SIZE, SIZE, True, True)
        assert fr["render"]["camera"]
        text = runner.invoke(app, ["info", str(path)], env={"COLUMNS": "200"}).output
        assert f"{n_steps} frames of {SIZE}×{SIZE} (every step and each episode's final observation)" in text
