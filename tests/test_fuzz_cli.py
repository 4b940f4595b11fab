"""Fuzzed files through the loader, the exporters' input reader, ``pplkit info`` and ``pplkit validate``.

Hypothesis damages a real dataset, labels or rollouts file — flipped bytes, truncation, wrong
dtypes and shapes, deleted groups, bogus offsets and segment references, huge declared sizes,
garbage attributes — and every consumer must either work or fail with the documented error:
``DatasetFileError`` from ``pplkit.load`` (and every batch, transition and episode view of
what it accepted) and from ``pplkit.export.load_source`` (a ``PplkitError`` where a damaged
labels file names other rollouts than it has), exit code 2 with one ``error:`` line and no
traceback from the CLI. A watchdog aborts a case that hangs; the process's peak memory may
not grow by more than :data:`MAX_RSS_GROWTH_MB`. The case counts go to
docs/RELIABILITY.md (see :mod:`tests.reliability_figures`).
"""

from __future__ import annotations

import collections
import faulthandler
import resource
import shutil

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import pplkit
from pplkit.cli.app import app
from pplkit.errors import DatasetFileError, PplkitError
from pplkit.export import export_hdf5, load_source
from pplkit.export.config import ExportConfig
from pplkit.storage.validate import validate_file
from tests.fixtures_dataset import write_dataset_files
from tests.reliability_figures import record_cases

pytestmark = pytest.mark.slow  # hypothesis over damaged files through every loader view

BYTE_CASES = 120
STRUCTURE_CASES = 130
CASE_TIMEOUT_S = 60  # a case that takes this long is a hang: the watchdog dumps stacks and aborts
MAX_RSS_GROWTH_MB = 400
FILES = ("dataset.h5", "labels.h5", "rollouts.h5")
CASES: collections.Counter[str] = collections.Counter()
runner = CliRunner()


@pytest.fixture(scope="module", autouse=True)
def _figures(pristine, tmp_path_factory):
    # One clean pass first, so one-time costs (imports, caches, the first env) are not
    # counted as memory growth caused by the fuzzed files.
    for name in FILES:
        consume(pristine / name, tmp_path_factory.mktemp("warm-up"))
    peak_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    yield
    record_cases(__name__, CASES)
    growth_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak_before) / 1024  # ru_maxrss is KiB on Linux
    assert growth_mb < MAX_RSS_GROWTH_MB, f"peak memory grew by {growth_mb:.0f} MB while reading fuzzed files"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz-cli")
    made = write_dataset_files(folder, lengths=(24, 16, 30, 20), length=6, n_segments=10)
    export_hdf5(ExportConfig(), made.labels_path, folder / "dataset.h5")
    return folder


def consume(path, fuzz_dir) -> None:
    """Every consumer of ``path``; each may work or fail only the documented way."""
    faulthandler.dump_traceback_later(CASE_TIMEOUT_S, exit=True)
    try:
        for lazy in (False, True):
            try:
                with pplkit.load(path, lazy=lazy) as ds:
                    n = len(ds)
                    if n:
                        batch = ds.get_batch(np.arange(n))
                        assert batch["obs_a"].shape[:2] == (n, ds.segment_length)
                    ds.transitions()
                    for _ in ds.episodes():
                        pass
            except DatasetFileError:
                pass
        try:
            load_source(path)
        except DatasetFileError:
            pass
        except PplkitError as exc:  # labels whose provenance now names other rollouts
            assert "rollouts" in exc.message, exc.message
        commands = [["info", str(path)], ["info", str(path), "--json"], ["validate", str(path)]]
        exported = fuzz_dir / "re-exported.h5"
        if path.name.endswith("dataset.h5"):  # a dataset file is a complete export source (no env steps)
            commands.append(["export", "hdf5", str(path), str(exported)])
        for argv in commands:
            result = runner.invoke(app, argv)
            assert result.exit_code in (0, 2), (argv, result.output)
            if result.exit_code == 2:
                errors = [line for line in result.output.splitlines() if line.startswith("error:")]
                assert len(errors) == 1, (argv, result.output)
            assert "Traceback" not in result.output and "internal error" not in result.output, (argv, result.output)
            if argv[0] == "export":  # a complete, valid file — or none at all
                assert validate_file(exported).ok if result.exit_code == 0 else not exported.exists(), result.output
                exported.unlink(missing_ok=True)
    finally:
        faulthandler.cancel_dump_traceback_later()


FUZZ_BYTES = settings(max_examples=BYTE_CASES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
FUZZ_STRUCTURE = settings(max_examples=STRUCTURE_CASES, deadline=None,
                          suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ_BYTES
@given(data=st.data())
def test_byte_damage_through_loader_exporters_and_cli(pristine, tmp_path, data):
    CASES["byte_damage"] += 1
    source = pristine / data.draw(st.sampled_from(FILES))
    raw = bytearray(source.read_bytes())
    if data.draw(st.booleans()):
        for _ in range(data.draw(st.integers(1, 12))):
            raw[data.draw(st.integers(0, len(raw) - 1))] ^= data.draw(st.integers(1, 255))
    else:
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    path = tmp_path / f"fuzzed-{source.name}"
    path.write_bytes(bytes(raw))
    consume(path, tmp_path)


STEP = ["steps/observations", "steps/actions", "steps/rewards", "steps/episode", "steps/timestep", "steps/policy"]
LABEL = ["segments/episode", "segments/start", "segments/step_index", "segments/policy", "pairs/a", "pairs/b",
         "pairs/label", "pairs/probability", "scores/advantage", "policy_labels/log_prob", "policy_labels/dist_mean"]
EPISODE = ["episodes/offset", "episodes/length", "episodes/policy"]
ARRAYS = STEP + LABEL + EPISODE
BIG = [-(2**62), -(2**31), -1, 2**31 - 1, 2**40, 2**62]


damage = st.one_of(
    st.tuples(st.just("delete"), st.sampled_from(ARRAYS + ["steps", "segments", "pairs", "episodes", "policies", "scores"])),
    st.tuples(st.just("dtype"), st.sampled_from(ARRAYS), st.sampled_from(["int8", "float16", "float64", "uint64", "bool", "S4"])),
    st.tuples(st.just("shape"), st.sampled_from(ARRAYS), st.integers(-5, 5)),
    st.tuples(st.just("values"), st.sampled_from(STEP[3:] + LABEL[:6] + EPISODE), st.lists(st.sampled_from(BIG), min_size=1, max_size=4)),
    st.tuples(st.just("nan"), st.sampled_from(["pairs/label", "pairs/probability", "scores/advantage", "steps/observations"])),
    st.tuples(st.just("huge"), st.sampled_from(ARRAYS)),
    st.tuples(st.just("scalar"), st.sampled_from(ARRAYS)),
    st.tuples(st.just("attr"), st.sampled_from(["schema_version", "kind", "env_description", "observation_space",
                                                 "action_space", "provenance", "reference_scores", "label_score",
                                                 "segment_length", "content_sha256"]),
              st.sampled_from(["", "{", "null", "[]", "99", "-1", "rollouts", "labels", '{"env_id": 3}', "1e309"])),
)


def apply_damage(f: h5py.File, change: tuple) -> None:
    """One structural change to an open file (a no-op where the target is absent)."""
    kind, name = change[0], change[1]
    if kind == "attr":
        f.attrs[name] = change[2]
        return
    if name not in f:
        return
    if kind == "delete":
        del f[name]
        return
    if not isinstance(f[name], h5py.Dataset) or f[name].size > 1 << 20:  # a group, or made huge by an earlier change
        return
    data = f[name][()]
    if np.ndim(data) == 0 and kind != "dtype":  # made a scalar by an earlier change
        return
    if kind == "dtype":
        del f[name]
        f[name] = np.zeros(data.shape, dtype=change[2]) if data.dtype == object else data.astype(change[2])
    elif kind == "shape":
        del f[name]
        n = max(0, len(data) + change[2])
        f[name] = np.resize(data, (n, *data.shape[1:])) if data.dtype != object else np.array([b"x"] * n, dtype=h5py.string_dtype())
    elif kind == "values":
        values = np.resize(np.array(change[2], dtype=np.int64), min(len(change[2]), len(data)))
        if data.dtype.kind in "iu":
            f[name][: len(values)] = values.astype(data.dtype, casting="unsafe")
    elif kind == "nan":
        if data.dtype.kind == "f":
            data[..., :1] = np.nan
            f[name][...] = data
    elif kind == "huge":
        del f[name]
        dtype = data.dtype if data.dtype != object else np.dtype("f4")
        f.create_dataset(name, shape=(2**40, *data.shape[1:]), dtype=dtype, chunks=(4096, *data.shape[1:]))
    elif kind == "scalar":
        del f[name]
        f[name] = np.float64(1.0)


@FUZZ_STRUCTURE
@given(which=st.sampled_from(FILES), changes=st.lists(damage, min_size=1, max_size=3))
def test_structural_damage_through_loader_exporters_and_cli(pristine, tmp_path, which, changes):
    CASES["structural_damage"] += 1
    path = tmp_path / f"damaged-{which}"
    shutil.copy(pristine / which, path)
    with h5py.File(path, "a") as f, np.errstate(all="ignore"):
        for change in changes:
            apply_damage(f, change)
    consume(path, tmp_path)


@pytest.mark.parametrize("attr", ["provenance", "reference_scores"])
@pytest.mark.parametrize("value", ["null", "[]", "3", '"text"'])
def test_json_attributes_that_are_not_objects(pristine, tmp_path, attr, value):
    """Found by this fuzzing: provenance ``null`` made load_source fail with AttributeError."""
    for which in ("labels.h5", "dataset.h5") if attr == "provenance" else ("dataset.h5",):
        path = tmp_path / f"damaged-{which}"
        shutil.copy(pristine / which, path)
        with h5py.File(path, "a") as f:
            f.attrs[attr] = value
        if attr == "provenance" or value != "null":  # a null reference_scores is "none stored"
            with pytest.raises(DatasetFileError, match=f"'{attr}' is not a JSON object"):
                load_source(path)
        consume(path, tmp_path)


def test_fuzz_ran_every_planned_case():
    """Runs last in this module: hypothesis ran the planned number of cases (none skipped)."""
    if not CASES:
        pytest.skip("run with the fuzz tests of this module")
    assert CASES["byte_damage"] >= BYTE_CASES and CASES["structural_damage"] >= STRUCTURE_CASES, dict(CASES)
