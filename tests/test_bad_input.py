"""Bad input of every kind (issue #13): exit 2, one ``error:`` line, no traceback, no half file,
no temp file or lock left, inputs unchanged.

* A real full disk (a 2 MB tmpfs, where this process may mount one) under ``record`` and
  ``export hdf5``, at several amounts of free space, and injected write errors at every write
  h5py makes (both of :func:`pplkit.storage.writer.h5_writer`'s paths).
* Recipe values of the wrong type and cross-stage constraints, refused before any work.
* Sizes with no sane bound, outputs that are inputs, non-finite values, Ctrl-C.
"""

from __future__ import annotations

import errno
import hashlib
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pplkit.cli.app import app
from tests.fixtures_zoo import record_and_label

pytestmark = pytest.mark.slow  # real recordings, a tmpfs and subprocesses

runner = CliRunner()


def error_lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("error:")]


def assert_one_error(result, *fragments: str) -> str:
    lines = error_lines(result.output)
    assert result.exit_code == 2, result.output
    assert len(lines) == 1, result.output
    assert "Traceback" not in result.output and "internal error" not in lines[0], result.output
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in Path(folder).rglob("*") if ".tmp-" in p.name or p.name.endswith(".lock"))


def digest_tree(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(folder).rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad-input")
    record_and_label(folder, ["--policies", "0.2,oracle", "--episodes", "2", "--max-episode-steps", "20", "--seed", "0"],
                     ["--score", "reward", "--segments", "6", "--segment-length", "4"])
    return folder


# --------------------------------------------------------------------------- a full disk


@pytest.fixture(scope="module")
def tmpfs(tmp_path_factory):
    """A 2 MB tmpfs (mounted for real; skipped, with the reason, where mounting is not allowed)."""
    point = tmp_path_factory.mktemp("tmpfs")
    if shutil.which("mount") is None:
        pytest.skip("no mount command here: the real full-disk cases need a tmpfs")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(point)], capture_output=True, text=True)
    if proc.returncode != 0:
        reason = f"cannot mount a tmpfs here ({proc.stderr.strip() or proc.returncode}): the real full-disk cases are skipped"
        print(reason)
        pytest.skip(reason)
    yield point
    subprocess.run(["umount", str(point)], check=False)


def fill_to(folder: Path, free_kb: int) -> None:
    for p in list(folder.iterdir()):
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    avail = shutil.disk_usage(folder).free
    with open(folder / "ballast", "wb") as fh:
        fh.write(b"\0" * max(0, avail - free_kb * 1024))


@pytest.mark.parametrize("free_kb", [200, 60, 30, 8, 2])
def test_export_on_a_full_tmpfs(inputs, tmpfs, free_kb):
    fill_to(tmpfs, free_kb)
    before = digest_tree(inputs)
    result = runner.invoke(app, ["export", "hdf5", str(inputs / "labels.h5"), str(tmpfs / "d.h5")])
    if result.exit_code == 0:  # it fitted
        assert (tmpfs / "d.h5").is_file()
    else:
        assert_one_error(result, "no space left on device writing", "d.h5")
        assert not (tmpfs / "d.h5").exists()
    assert leftovers(tmpfs) == [] and digest_tree(inputs) == before


@pytest.mark.parametrize("free_kb", [60, 40, 10])
def test_record_on_a_full_tmpfs_then_resume(inputs, tmpfs, free_kb):
    fill_to(tmpfs, free_kb)
    args = ["record", "--zoo", str(inputs / "zoo"), "--policies", "0.2", "--episodes", "3", "--max-episode-steps", "200",
            "--out", str(tmpfs / "r.h5")]
    result = runner.invoke(app, args)
    line = assert_one_error(result)
    # refused up front (the estimate does not fit), or the disk filled up in the journal or the final write
    assert any(f in line for f in ("of disk in", "No space left on device", "no space left on device")), line
    kept = (tmpfs / ".r.h5.parts").is_dir()
    assert ("--resume" in line) == kept and not (tmpfs / "r.h5").exists() and leftovers(tmpfs) == []
    (tmpfs / "ballast").unlink()
    assert runner.invoke(app, [*args, "--resume"] if kept else args).exit_code == 0
    assert (tmpfs / "r.h5").is_file() and leftovers(tmpfs) == []


class _Failing:
    """Stands for the raw file under :class:`pplkit.storage.writer._FullDiskSink`: the n-th write fails with ENOSPC."""

    def __init__(self, raw, n: int) -> None:
        self.raw, self.n, self.writes = raw, n, 0

    def write(self, data):
        self.writes += 1
        if self.writes >= self.n:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.raw.write(data)

    def __getattr__(self, name):
        return getattr(self.raw, name)


@pytest.mark.parametrize("nth", [1, 3, 10, 30, 60])
def test_injected_h5py_write_errors_on_the_direct_path(inputs, tmp_path, monkeypatch, nth):
    """Files too large to build in memory are written through a sink that keeps h5py's first error."""
    import builtins

    import pplkit.storage.writer as writer

    monkeypatch.setattr(writer, "IN_MEMORY_MAX_BYTES", 0)
    real_open = builtins.open

    def failing_open(file, mode="r", *args, **kwargs):
        handle = real_open(file, mode, *args, **kwargs)
        return _Failing(handle, nth) if mode == "w+b" and ".d.h5.tmp-" in str(file) else handle

    monkeypatch.setattr(writer, "open", failing_open, raising=False)
    result = runner.invoke(app, ["export", "hdf5", str(inputs / "labels.h5"), str(tmp_path / "d.h5")])
    assert_one_error(result, "no space left on device writing", "d.h5")
    assert not (tmp_path / "d.h5").exists() and leftovers(tmp_path) == []
    monkeypatch.undo()
    assert runner.invoke(app, ["export", "hdf5", str(inputs / "labels.h5"), str(tmp_path / "d.h5")]).exit_code == 0
    assert runner.invoke(app, ["validate", str(tmp_path / "d.h5")]).exit_code == 0


def test_injected_write_error_on_the_in_memory_path(inputs, tmp_path, monkeypatch):
    real = Path.write_bytes

    def write_bytes(self, data):
        if ".d.h5.tmp-" in self.name:
            real(self, data[: len(data) // 3])
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", write_bytes)
    (tmp_path / "d.h5").write_bytes(b"previous")
    result = runner.invoke(app, ["export", "hdf5", str(inputs / "labels.h5"), str(tmp_path / "d.h5")])
    assert_one_error(result, "no space left on device writing", "d.h5")
    assert (tmp_path / "d.h5").read_bytes() == b"previous" and leftovers(tmp_path) == []


# --------------------------------------------------------------------------- the CLI cases

RECIPE = {
    "recipe": {"name": "'r'", "env": "'Pendulum-v1'"},
    "oracle": {"zoo": "'{zoo}'"},
    "record": {"policies": "['0.2']", "episodes": "1", "max_episode_steps": "20"},
    "label": {"scores": "['reward']", "segments": "4", "segment_length": "4"},
}


def recipe_text(zoo: Path, section: str, key: str, value: str | None) -> str:
    sections = {name: dict(body) for name, body in RECIPE.items()}
    if section == "oracle" and key != "zoo":
        sections["oracle"] = {}
    if value is None:
        sections[section].pop(key, None)
    else:
        sections.setdefault(section, {})[key] = value
    text = "".join(f"[{name}]\n" + "".join(f"{k} = {v}\n" for k, v in body.items()) for name, body in sections.items())
    return text.replace("{zoo}", str(zoo))


# (section, key, TOML value, fragment of the error line)
RECIPE_CASES = [
    ("record", "episodes", '"ten"', "episodes = 'ten'"),
    ("record", "episodes", "2.5", "episodes = 2.5 is not an integer"),
    ("record", "num_envs", '"8"', "num_envs"),
    ("record", "max_episode_steps", "1.5", "max_episode_steps"),
    ("record", "policies", '"0.2"', "policies"),
    ("record", "noise", '"some"', "noise"),
    ("record", "kind", "3", "kind"),
    ("label", "segments", '"many"', "segments = 'many'"),
    ("label", "gamma", '"high"', "gamma = 'high'"),
    ("label", "segment_length", "4.5", "segment_length"),
    ("label", "scores", "3", "scores"),
    ("label", "temperature", "nan", "temperature"),
    ("label", "policies", '{ "0.2" = "lots" }', "policies"),
    ("label", "seed", '"0"', "seed"),
    ("label", "segment_length", "30", "longer than an episode"),
    ("export", "formats", "5", "formats = 5 is not a list of strings"),
    ("export", "formats", '"parquet"', "formats must be one of hdf5, cpl, pt, minari, got 'parquet'"),
    ("images", "size", '"64"', "size = '64' is not an integer"),
    ("images", "hide_goal", '"yes"', "hide_goal = 'yes' is not true or false"),
    ("export", "reference_episodes", '"ten"', "reference_episodes"),
    ("recipe", "description", "3", "description"),
    ("recipe", "seed", "1.5", "seed"),
    ("oracle", "zoo", "5", "zoo = 5"),
    ("oracle", "steps", '"ten"', "steps"),
]


@pytest.mark.parametrize("section, key, value, fragment", RECIPE_CASES, ids=[f"{s}.{k}={v}" for s, k, v, _ in RECIPE_CASES])
def test_recipe_values_are_type_checked_before_any_work(inputs, tmp_path, section, key, value, fragment):
    recipe = tmp_path / "r.toml"
    recipe.write_text(recipe_text(inputs / "zoo", section, key, value))
    before = digest_tree(inputs)
    result = runner.invoke(app, ["build", str(recipe), "--out", str(tmp_path / "b")])
    assert_one_error(result, fragment)
    assert not (tmp_path / "b").exists() and leftovers(tmp_path) == [] and digest_tree(inputs) == before


def test_the_recipe_template_builds(inputs, tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text(recipe_text(inputs / "zoo", "record", "episodes", "1"))
    from pplkit.build.recipe import load_recipe

    assert load_recipe(recipe).record["episodes"] == 1


SIZE_CASES = [
    (["record", "--zoo", "{zoo}", "--policies", "0.2", "--episodes", "1000000000000", "--out", "{out}/r.h5"], "of memory"),
    (["record", "--zoo", "{zoo}", "--policies", "0.2", "--steps", "1000000000000000", "--out", "{out}/r.h5"], "of memory"),
    (["record", "--zoo", "{zoo}", "--policies", "0.2", "--episodes", "10000000", "--num-envs", "100000", "--max-episode-steps", "1",
      "--out", "{out}/r.h5"], "environments together"),
    (["oracle", "train", "--env", "Pendulum-v1", "--steps", "1000", "--buffer-size", "1000000000000", "--out", "{out}/run"],
     "replay buffer of 1,000,000,000,000"),
]

OUTPUT_IS_INPUT_CASES = [
    (["export", "hdf5", "{labels}", "{labels}"], "would overwrite the labels file"),
    (["export", "hdf5", "{labels}", "{rollouts}"], "would overwrite the rollouts file the labels were made from"),
    (["export", "hdf5", "{labels}", "{rollouts}", "--rollouts", "{rollouts}"], "would overwrite the rollouts file"),
    (["export", "cpl", "{labels}", "{labels}"], "would overwrite the labels file"),
    (["export", "pt", "{labels}", "{rollouts}"], "would overwrite the rollouts file"),
    (["label", "{rollouts}", "--score", "reward", "--segments", "4", "--segment-length", "4", "--out", "{rollouts}"],
     "would overwrite the rollouts file"),
]


@pytest.mark.parametrize("argv, fragment", SIZE_CASES + OUTPUT_IS_INPUT_CASES,
                         ids=[" ".join(a)[:70] for a, _ in SIZE_CASES + OUTPUT_IS_INPUT_CASES])
def test_sizes_and_outputs_that_are_inputs(inputs, tmp_path, argv, fragment):
    out = tmp_path / "out"
    out.mkdir()
    work = inputs  # the labels' provenance names these rollouts: exporting onto them must be refused
    names = {"zoo": str(work / "zoo"), "labels": str(work / "labels.h5"), "rollouts": str(work / "rollouts.h5"), "out": str(out)}
    before = digest_tree(work)
    result = runner.invoke(app, [a.format(**names) for a in argv])
    assert_one_error(result, fragment)
    assert sorted(p.name for p in out.rglob("*")) == [] and leftovers(work) == [] and digest_tree(work) == before


# --------------------------------------------------------------------------- non-finite values


def _damaged(inputs: Path, folder: Path, name: str, edit) -> Path:
    """A dataset file whose array ``name`` was edited by ``edit`` and written back consistently (checksums fit)."""
    from pplkit.storage.h5 import read_arrays, write_h5

    dataset = folder / "dataset.h5"
    if not dataset.exists():
        assert runner.invoke(app, ["export", "hdf5", str(inputs / "labels.h5"), str(dataset)]).exit_code == 0
    arrays, attrs = read_arrays(dataset)
    arrays[name] = edit(np.array(arrays[name]))
    header = ("schema_version", "kind", "pplkit_version", "created_utc", "command", "content_sha256")
    keep = {k: v for k, v in attrs.items() if k not in header}
    out = folder / f"bad-{name.replace('/', '_')}.h5"
    write_h5(out, "dataset", arrays, keep)
    return out


def _set(value):
    def edit(a):
        a.reshape(-1)[a.size // 2] = value
        return a
    return edit


NONFINITE = [
    ("steps/observations", np.nan), ("steps/observations", np.inf), ("steps/rewards", np.nan), ("steps/actions", -np.inf),
    ("steps/log_prob", np.inf), ("scores/reward", np.inf), ("scores/reward", np.nan), ("pairs/label", np.nan),
    ("episodes/return", np.nan),
]


@pytest.mark.parametrize("name, value", NONFINITE, ids=[f"{n}={v}" for n, v in NONFINITE])
def test_nonfinite_values_fail_validation_and_load(inputs, tmp_path, name, value):
    import pplkit
    from pplkit.errors import DatasetFileError

    bad = _damaged(inputs, tmp_path, name, _set(value))
    result = runner.invoke(app, ["validate", str(bad)])
    assert_one_error(result, "failed validation")
    assert name in result.output and "finite" in result.output
    with pytest.raises(DatasetFileError, match="finite"):
        pplkit.load(bad)
    with pytest.raises(DatasetFileError, match="finite"):
        pplkit.load(bad, lazy=True)


def test_nan_log_probs_of_deterministic_policies_are_allowed(inputs, tmp_path):
    import pplkit

    ok = _damaged(inputs, tmp_path, "steps/log_prob", lambda a: np.full_like(a, np.nan))
    assert runner.invoke(app, ["validate", str(ok)]).exit_code == 0
    assert len(pplkit.load(ok)) > 0


def test_plot_checks_scores_before_writing(inputs, tmp_path):
    from pplkit.storage.h5 import read_arrays, write_h5

    arrays, attrs = read_arrays(inputs / "labels.h5")
    arrays["scores/reward"] = np.array(arrays["scores/reward"])
    unpaired = sorted(set(range(len(arrays["scores/reward"]))) - set(arrays["pairs/a"]) - set(arrays["pairs/b"]))
    arrays["scores/reward"][unpaired[0] if unpaired else 0] = np.inf
    arrays["pairs/score_a"] = arrays["scores/reward"][arrays["pairs/a"]]
    arrays["pairs/score_b"] = arrays["scores/reward"][arrays["pairs/b"]]
    header = ("schema_version", "kind", "pplkit_version", "created_utc", "command", "content_sha256")
    keep = {k: v for k, v in attrs.items() if k not in header}
    write_h5(tmp_path / "l.h5", "labels", arrays, keep)
    result = runner.invoke(app, ["plot", str(tmp_path / "l.h5"), "--out", str(tmp_path / "plots")])
    assert_one_error(result, "cannot plot", "scores/reward")
    assert not list(tmp_path.rglob("*.png"))


@pytest.mark.parametrize("command", ["info", "validate"])
def test_kind_attribute_stored_as_an_array(inputs, tmp_path, command):
    import h5py

    bad = tmp_path / "kind.h5"
    shutil.copy(inputs / "labels.h5", bad)
    with h5py.File(bad, "r+") as f:
        f.attrs["kind"] = np.array([1, 2, 3])
    result = runner.invoke(app, [command, str(bad)])
    assert_one_error(result)
    assert "malformed kind" in result.output


# --------------------------------------------------------------------------- Ctrl-C


def test_ctrl_c_says_what_is_kept_and_how_to_resume(inputs, tmp_path):
    import signal
    import sys
    import time

    out = tmp_path / "r.h5"
    proc = subprocess.Popen([sys.executable, "-m", "pplkit.cli.app", "record", "--zoo", str(inputs / "zoo"), "--policies", "0.2",
                             "--episodes", "100000", "--max-episode-steps", "200", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            # a shell's background job inherits SIGINT ignored (and Python then installs no
                            # KeyboardInterrupt handler): give the child the default, as a terminal would
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    journal = tmp_path / ".r.h5.parts"
    deadline = time.time() + 120
    while time.time() < deadline and not any(journal.glob("p*-e*.npz")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    lines = error_lines(err)
    assert proc.returncode == 130, err
    assert len(lines) == 1 and "interrupted" in lines[0] and str(journal) in lines[0], err
    assert "--resume" in lines[0] and "Traceback" not in err
    assert not out.exists() and leftovers(tmp_path) == []
