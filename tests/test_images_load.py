"""pplkit.load with frames: image_a/image_b batches, lazily and in RAM, fields, torch, and a contact sheet."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

import pplkit
from pplkit.cli.app import app
from pplkit.errors import PplkitError
from pplkit.export import export_hdf5
from pplkit.export.config import ExportConfig
from pplkit.label.contact_sheet import compose, frame_box, pair_frames, sheet_size, write_contact_sheet, zoom_of
from pplkit.loader import BATCH_KEYS, FIELDS
from pplkit.storage.h5 import read_arrays, write_h5
from tests.fixtures_dataset import write_dataset_files
from tests.fixtures_images import SIZE, frame_of_step, segment_steps, write_synthetic_images

runner = CliRunner()


def run_cli(*args: object):
    return runner.invoke(app, [str(a) for a in args])


def frames_of(rows: np.ndarray) -> np.ndarray:
    rows = np.asarray(rows)
    return np.stack([frame_of_step(int(t)) for t in rows.ravel()]).reshape(rows.shape + (SIZE, SIZE, 3))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A dataset with frames of every step, one with the segments' frames only, and one without frames."""
    folder = tmp_path_factory.mktemp("images_load")
    files = write_dataset_files(folder / "data", lengths=(300, 280, 90, 260), length=16, n_segments=30)
    write_synthetic_images(folder / "every.h5", files)
    write_synthetic_images(folder / "segments.h5", files, segment_steps(files), final=False)
    export_hdf5(ExportConfig(), files.labels_path, folder / "dataset.h5", images=folder / "every.h5")
    export_hdf5(ExportConfig(), files.labels_path, folder / "dataset-segments.h5", images=folder / "segments.h5")
    export_hdf5(ExportConfig(), files.labels_path, folder / "plain.h5")
    return files, folder


def rows_of(files, segments):
    lb = files.labels
    return lb.segment_step_index[segments][:, None] + np.arange(lb.length)


@pytest.mark.parametrize("name", ["dataset.h5", "dataset-segments.h5"])
def test_image_batches_are_the_segments_frames_lazily_and_in_ram(built, name):
    files, folder = built
    lb = files.labels
    pairs = np.array([4, 0, 4, lb.n_pairs - 1, 2])  # repeats, any order
    ram = pplkit.load(folder / name)
    lazy = pplkit.load(folder / name, lazy=True)
    assert ram.has_images and ram.image_shape == (SIZE, SIZE, 3) and ram.render["camera"] == "corner"
    got_ram, got_lazy = ram.get_batch(pairs), lazy.get_batch(pairs)
    for side, seg in (("a", lb.pair_a[pairs]), ("b", lb.pair_b[pairs])):
        want = frames_of(rows_of(files, seg))
        for got in (got_ram, got_lazy):
            image = got[f"image_{side}"]
            assert image.shape == (len(pairs), lb.length, SIZE, SIZE, 3) and image.dtype == np.uint8
            np.testing.assert_array_equal(image, want)
    # sample / iterate: lazy and in RAM agree batch for batch, images and everything else
    for a, b in [(ram.sample(8, 3), lazy.sample(8, 3)), *zip(ram.iterate(7, seed=1), lazy.iterate(7, seed=1))]:
        assert set(a) == set(b)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert set(BATCH_KEYS) | {k[:-1] + "b" for k in BATCH_KEYS if k.endswith("_a")} == set(ram[1])
    # steps in RAM, frames on disk (and the other way round): the same batches
    for mixed in (pplkit.load(folder / name, lazy_images=True), pplkit.load(folder / name, lazy=True, lazy_images=False)):
        assert ("frames/image" in mixed._arrays) == (not mixed.lazy_images)
        got = mixed.get_batch(pairs)
        for key in got_ram:
            np.testing.assert_array_equal(got[key], got_ram[key], err_msg=key)
        mixed.close()
    ram.close()
    lazy.close()


def test_fields_skip_images_unless_asked_and_can_ask_only_for_them(built, monkeypatch):
    files, folder = built
    lazy = pplkit.load(folder / "dataset.h5", lazy=True)
    reads = []
    original = lazy._windows

    def spy(name, starts, width):
        reads.append(name)
        return original(name, starts, width)

    monkeypatch.setattr(lazy, "_windows", spy)
    per_pair = {"segment_a", "segment_b", "policy_a", "policy_b", "score_a", "score_b", "pair", "label", "probability",
                "flip_probability"}
    batch = lazy.sample(4, 0, fields=("obs", "act"))
    assert set(batch) == {"obs_a", "obs_b", "act_a", "act_b"} | per_pair and "frames/image" not in reads
    reads.clear()
    only = lazy.sample(4, 0, fields="image")
    assert set(only) == {"image_a", "image_b"} | per_pair and reads == ["frames/image"]
    np.testing.assert_array_equal(only["image_a"], frames_of(rows_of(files, only["segment_a"])))
    assert "image" in FIELDS
    plain = pplkit.load(folder / "plain.h5")
    assert not plain.has_images and plain.image_shape is None and "image_a" not in plain.sample(2, 0)
    with pytest.raises(PplkitError, match="has no rendered frames"):
        plain.sample(2, 0, fields=("obs", "image"))


def test_torch_batches_hold_uint8_image_tensors(built):
    torch = pytest.importorskip("torch")
    files, folder = built
    lb = files.labels
    ds = pplkit.load(folder / "dataset.h5", lazy=True)
    item = ds.torch()[3]
    assert item["image_a"].shape == (lb.length, SIZE, SIZE, 3)
    np.testing.assert_array_equal(item["image_b"], frames_of(rows_of(files, [lb.pair_b[3]]))[0])
    for workers in (0, 1):  # in this process, and one forked worker (shared-memory ring)
        batches = list(ds.torch_loader(4, shuffle=False, num_workers=workers, fields=("image", "act")))
        first = batches[0]
        assert first["image_a"].dtype == torch.uint8 and tuple(first["image_a"].shape) == (4, lb.length, SIZE, SIZE, 3)
        assert set(first) >= {"image_a", "image_b", "act_a", "act_b"} and "obs_a" not in first
        np.testing.assert_array_equal(first["image_a"].numpy(), frames_of(rows_of(files, lb.pair_a[:4])))
        assert sum(len(b["pair"]) for b in batches) == lb.n_pairs


def test_lazy_decoded_frame_cache_stays_bounded(built):
    _, folder = built
    lazy = pplkit.load(folder / "dataset.h5", lazy=True, cache_bytes=9 * 20 * SIZE * SIZE * 3)  # 20 frames per array
    for seed in range(6):
        lazy.sample(8, seed, fields="image")
    reader = lazy._on_disk("frames/image").window_reader
    assert not reader.mapped and reader._cache_chunks == 20 and 0 < len(reader._cache) <= 20
    assert lazy.sample(8, 0, fields="image")["image_a"].shape[0] == 8


def test_a_segment_without_frames_is_a_clear_error(built, tmp_path):
    """A file whose frames leave a segment out (export refuses that; another writer might not)."""
    files, folder = built
    lb = files.labels
    arrays, attrs = read_arrays(folder / "dataset.h5", kinds=("dataset",))
    k = int(lb.pair_b[2])
    gone = rows_of(files, [k])[0]
    keep = ~np.isin(np.arange(files.rollouts.n_steps), gone)
    arrays["frames/image"] = arrays["frames/image"][keep]
    arrays["frames/step_index"] = arrays["frames/step_index"][keep]
    del arrays["frames/final_image"]
    attrs = {key: v for key, v in attrs.items() if key not in ("schema_version", "kind", "pplkit_version", "created_utc",
                                                               "command", "content_sha256")}
    write_h5(tmp_path / "holes.h5", "dataset", arrays, attrs)
    from pplkit.storage.validate import validate_file

    problems = validate_file(tmp_path / "holes.h5").problems
    assert any("segments have steps without frames (first: segment" in p for p in problems), problems
    assert validate_file(folder / "dataset-segments.h5").ok
    for lazy in (False, True):
        ds = pplkit.load(tmp_path / "holes.h5", lazy=lazy)
        covered = [m for m in range(lb.n_pairs)
                   if not np.isin(rows_of(files, [lb.pair_a[m], lb.pair_b[m]]), gone).any()]
        assert ds.get_batch(np.array(covered[:3]))["image_a"].shape == (3, lb.length, SIZE, SIZE, 3)
        with pytest.raises(PplkitError, match=r"segment \d+ \(pair 2\) has steps without rendered frames"):
            ds.get_batch(np.array([covered[0], 2]))
        assert "obs_a" in ds.get_batch(np.array([2]), fields=("obs",))  # without images the pair is fine


# ---------------------------------------------------------------- contact sheet


def test_contact_sheet_shows_the_pairs_frames_at_the_documented_size(built, tmp_path):
    from PIL import Image

    files, folder = built
    lb = files.labels
    pf = pair_frames(folder / "dataset.h5", 3, every=4)
    offsets = np.arange(0, lb.length, 4)
    np.testing.assert_array_equal(pf.offsets, offsets)
    segments = [lb.pair_a[3], lb.pair_b[3]]
    np.testing.assert_array_equal(pf.segments, segments)
    np.testing.assert_array_equal(pf.frames, frames_of(lb.segment_step_index[segments][:, None] + offsets))
    assert f"P(a≻b) = {lb.probability[3]:.3f}" in pf.title and f"label {lb.label[3]:g}" in pf.title
    ids = [p.id for p in lb.policies]
    assert ids[lb.segment_policy[segments[0]]] in pf.captions[0] and f"score {lb.score_b[3]:.4g}" in pf.captions[1]
    out = write_contact_sheet(pf, tmp_path / "pair.png")
    png = np.asarray(Image.open(out).convert("RGB"))
    width, height = sheet_size(len(offsets), (SIZE, SIZE, 3))
    assert png.shape == (height, width, 3)
    z = zoom_of((SIZE, SIZE))
    assert z == 128 // SIZE
    canvas = compose(pf)
    for row in range(2):
        for col in range(len(offsets)):
            top, left, h, w = frame_box(row, col, (SIZE, SIZE))
            want = np.repeat(np.repeat(pf.frames[row, col], z, axis=0), z, axis=1)
            np.testing.assert_array_equal(canvas[top:top + h, left:left + w], want)
            # the PNG shows those pixels: compare the middle of each frame pixel (away from resampling edges)
            inner = png[top + z // 2:top + h:z, left + z // 2:left + w:z]
            assert np.abs(inner.astype(int) - pf.frames[row, col].astype(int)).max() <= 2, (row, col)


def test_plot_pair_cli_writes_the_sheet_and_errors_are_one_line(built, tmp_path):
    files, folder = built
    out = tmp_path / "plots"
    result = run_cli("plot", folder / "dataset.h5", "--pair", 1, "--pair", 2, "--every", 8, "--out", out)
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["pair-1.png", "pair-2.png"]
    # a labels file with the images file of its rollouts works too
    result = run_cli("plot", files.labels_path, "--pair", 0, "--images", folder / "segments.h5", "--out", out)
    assert result.exit_code == 0, result.output
    assert (out / "pair-0.png").is_file()
    for args, fragment in [
        ((folder / "plain.h5", "--pair", 0), "has no rendered frames"),
        ((files.labels_path, "--pair", 0), "has no rendered frames"),
        ((folder / "dataset.h5", "--pair", files.labels.n_pairs), "out of range"),
        ((folder / "dataset.h5", "--pair", 0, "--every", 0), "--every must be positive, got 0"),
        ((folder / "dataset.h5", "--every", 4), "only go with --pair"),
    ]:
        result = run_cli("plot", *args, "--out", tmp_path / "bad")
        assert result.exit_code == 2, result.output
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], result.output
    assert not (tmp_path / "bad").exists()


def test_contact_sheet_refuses_images_of_other_rollouts(built, tmp_path):
    files, folder = built
    write_synthetic_images(tmp_path / "other.h5", files, sha256="cd" * 32)
    with pytest.raises(PplkitError, match="shows rollouts with content checksum cdcdcdcdcdcd"):
        pair_frames(files.labels_path, 0, images=tmp_path / "other.h5")
    with h5py.File(folder / "dataset.h5", "r") as f:
        assert "frames/image" in f


# ---------------------------------------------------------------- raw chunk reads of frames


def test_frames_are_read_as_raw_chunks_and_equal_hdf5s_reads(tmp_path):
    from pplkit.errors import DatasetFileError
    from pplkit.storage.lazy_arrays import WindowReader

    rng = np.random.default_rng(0)
    smooth = np.stack([frame_of_step(t) for t in range(40)])
    noise = rng.integers(0, 256, size=(40, SIZE, SIZE, 3), dtype=np.uint8)  # deflate cannot shrink it
    path = tmp_path / "f.h5"
    with h5py.File(path, "w") as f:
        for name, data in (("smooth", smooth), ("noise", noise)):
            f.create_dataset(name, data=data, chunks=(1, SIZE, SIZE, 3), compression="gzip", shuffle=True)
        f.create_dataset("two_rows", data=smooth, chunks=(2, SIZE, SIZE, 3), compression="gzip")
        f.create_dataset("lzf", data=smooth, chunks=(1, SIZE, SIZE, 3), compression="lzf")
        offset = f["smooth"].id.get_chunk_info(7).byte_offset
    starts = np.array([0, 35, 3, 3, 20, 7])
    with h5py.File(path, "r") as f:
        for name, data in (("smooth", smooth), ("noise", noise)):
            array = WindowReader(f[name], path, cache_bytes=6 * SIZE * SIZE * 3)
            assert array.raw_chunks and not array.mapped
            for width in (5, 1, 5):  # the second pass finds some rows in the cache
                want = data[starts[:, None] + np.arange(width)] if width > 1 else data[starts]
                np.testing.assert_array_equal(array.windows(starts, width), want)
            assert len(array._cache) <= 6
        assert not WindowReader(f["two_rows"], path).raw_chunks and not WindowReader(f["lzf"], path).raw_chunks
    with open(path, "r+b") as handle:  # damage chunk 7 of "smooth"
        handle.seek(offset)
        handle.write(b"\xff" * 32)
    with h5py.File(path, "r") as f:
        array = WindowReader(f["smooth"], path)
        np.testing.assert_array_equal(array.windows(np.array([0]), 5), smooth[None, 0:5])
        with pytest.raises(DatasetFileError, match="chunk of row 7"):
            array.windows(np.array([5]), 4)


def test_a_lazy_dataset_reads_its_frames_as_raw_chunks(built):
    _, folder = built
    lazy = pplkit.load(folder / "dataset.h5", lazy=True)
    lazy.sample(2, 0, fields="image")
    assert lazy._on_disk("frames/image").raw_chunks


def test_episodes_carry_their_images_where_every_step_has_a_frame(built):
    files, folder = built
    r = files.rollouts
    for lazy in (False, True):
        episodes = list(pplkit.load(folder / "dataset.h5", lazy=lazy).episodes())
        assert len(episodes) == r.n_episodes
        for ep in episodes:
            sl = r.episode_slice(ep["id"])
            assert ep["images"].shape == (sl.stop - sl.start + 1, SIZE, SIZE, 3) == ep["observations"].shape[:1] + (SIZE, SIZE, 3)
            np.testing.assert_array_equal(ep["images"][:-1], frames_of(np.arange(sl.start, sl.stop)))
            np.testing.assert_array_equal(ep["images"][-1], frame_of_step(sl.stop - 1, final=True))
    # frames of the segments only: no per-episode images
    assert "images" not in next(pplkit.load(folder / "dataset-segments.h5").episodes())
