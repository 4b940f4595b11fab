"""Files from strangers: pplkit's readers never unpickle or eval, and refuse what reaches outside a file.

* A scan of ``pplkit/`` and ``cli/``: no ``pickle``/``marshal``/``eval``/``exec``; ``np.load``
  always with ``allow_pickle=False``; ``torch.load`` always ``weights_only=True``, training's
  resume path included (pplkit/oracle/resume.py); SB3's ``SAC.load`` (it unpickles) nowhere.
* Crafted HDF5 files — external links, soft links, virtual datasets mapping another file,
  external raw storage, a filter that is not installed — are refused by every reader, the
  loader, the exporters' input reader, ``pplkit info`` and ``pplkit validate``, with a clear
  error. Each crafted file is first shown to be live: plain h5py does follow it.
* Minari dataset ids and roots with ``..`` or absolute paths are refused, nothing written.
* A tampered SB3 checkpoint carrying a pickle payload is refused by ``oracle show``,
  ``oracle eval``, ``record`` and ``label`` (its sha256 differs from zoo.json's); the bare
  zip loads with pplkit's loader without running the payload, which SB3's own ``SAC.load``
  does run (the positive control). tests/test_no_code_from_data.py has the other vectors.
"""

from __future__ import annotations

import base64
import json
import pickle
import re
import shutil
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

import pplkit
from pplkit.cli.app import app
from pplkit.errors import DatasetFileError, PplkitError
from pplkit.export import export_hdf5, load_source
from pplkit.export.config import ExportConfig
from pplkit.record.journal import Journal
from pplkit.storage.labels import read_labels
from pplkit.storage.rollouts import read_rollouts
from pplkit.storage.validate import validate_file
from pplkit.summary import summarize_file
from tests.fixtures_dataset import write_dataset_files
from tests.fixtures_zoo import make_zoo

runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]
SOURCES = sorted([*(REPO / "pplkit").rglob("*.py"), *(REPO / "cli").rglob("*.py")])

# --------------------------------------------------------------------------- source scan

FORBIDDEN = {
    r"\bimport pickle\b|\bfrom pickle\b|\bpickle\.loads?\(": "pickle",
    r"\bcloudpickle\b|\bdill\b|\bjoblib\.load\(": "pickle-based loaders",
    r"\bmarshal\.loads?\(|\bshelve\.": "marshal / shelve",
    r"(?<![\w.])eval\(": "eval()",
    r"(?<![\w.])exec\(": "exec()",
    r"\byaml\.load\(|\bread_pickle\(": "unsafe deserializers",
    r"allow_pickle\s*=\s*True": "allow_pickle=True",
}
# SB3 checkpoints hold pickles: pplkit reads them with pplkit/oracle/checkpoint.py (tensors and
# plain JSON only); training's resume checkpoints are tensors, JSON and npz (pplkit/oracle/resume.py).
SB3_LOADERS: set[str] = set()
TORCH_LOAD_UNSAFE_OK: set[str] = set()


def _code_lines(path: Path) -> list[tuple[int, str]]:
    """Source lines without comments and docstring-only lines (prose may name what code must not do)."""
    out = []
    in_doc = False
    for i, line in enumerate(path.read_text().splitlines(), 1):
        stripped = line.strip()
        quotes = stripped.count('"""') + stripped.count("'''")
        if in_doc or stripped.startswith(('"""', "'''")):
            if quotes == 1:
                in_doc = not in_doc
            continue
        out.append((i, line.split("  #")[0] if not stripped.startswith("#") else ""))
    return out


def test_sources_never_unpickle_or_eval():
    assert len(SOURCES) > 30
    found = []
    for path in SOURCES:
        rel = str(path.relative_to(REPO))
        for lineno, line in _code_lines(path):
            for pattern, what in FORBIDDEN.items():
                if re.search(pattern, line):
                    found.append(f"{rel}:{lineno}: {what}: {line.strip()}")
            if re.search(r"\bnp\.load\(|\bnumpy\.load\(", line) and "allow_pickle=False" not in line:
                found.append(f"{rel}:{lineno}: np.load without allow_pickle=False: {line.strip()}")
            if re.search(r"\btorch\.load\(", line) and "weights_only=True" not in line and rel not in TORCH_LOAD_UNSAFE_OK:
                found.append(f"{rel}:{lineno}: torch.load without weights_only=True: {line.strip()}")
            if re.search(r"\b(SAC|PPO|TD3|BaseAlgorithm)\.load\(", line) and rel not in SB3_LOADERS:
                found.append(f"{rel}:{lineno}: SB3 checkpoint (pickle) loaded outside the checkpoint loaders: {line.strip()}")
    assert found == []


def test_scan_catches_what_it_looks_for(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text('x = eval("1")\nimport pickle\nnp.load(p)\nmodel.eval()\n"""eval( in prose"""\n')
    hits = [(n, what) for n, line in _code_lines(bad) for pat, what in FORBIDDEN.items() if re.search(pat, line)]
    assert hits == [(1, "eval()"), (2, "pickle")]


def test_journal_refuses_a_pickled_chunk(tmp_path):
    """A journal chunk holding a pickled object array is dropped unread (np.load allow_pickle=False)."""
    marker = tmp_path / "unpickled"
    folder = tmp_path / ".r.h5.parts"
    folder.mkdir()
    chunk = folder / "p000-e0000000.npz"
    np.savez(chunk, observations=np.array([Payload(marker)], dtype=object))  # np.savez pickles object arrays
    journal = Journal(folder, {})
    assert journal.load(chunk, {"observations": ((-1, 3), "float32")}) is None
    assert not marker.exists() and not chunk.exists()


class Payload:
    """Unpickling this creates ``marker`` (what a hostile pickle would do, harmlessly)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


# --------------------------------------------------------------------------- crafted HDF5


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hostile")
    made = write_dataset_files(folder, lengths=(20, 16, 24), length=4, n_segments=8)
    export_hdf5(ExportConfig(), made.labels_path, folder / "dataset.h5")
    with h5py.File(folder / "secret.h5", "w") as f:  # data outside the files under test
        for dtype in ("float32", "float64"):
            f[dtype] = np.arange(1000, dtype=dtype) + 0.5
    for dtype in ("float32", "float64"):
        (folder / f"secret-{dtype}.bin").write_bytes(np.full(1000, 7.0, dtype=dtype).tobytes())
    return folder


TARGET = {"rollouts.h5": "steps/rewards", "labels.h5": "scores/reward", "dataset.h5": "steps/rewards"}


def _remove(f: h5py.File, name: str) -> tuple[np.ndarray, dict]:
    data, attrs = f[name][()], dict(f[name].attrs)
    del f[name]
    return data, attrs


def craft(kind: str, path: Path, name: str, secrets: Path) -> None:
    """Damage ``path`` in place: array ``name`` (or a new group) becomes one hostile construct."""
    with h5py.File(path, "a") as f:
        if kind == "external-link-group":
            f["extra"] = h5py.ExternalLink(str(secrets / "secret.h5"), "/")
            return
        data, attrs = _remove(f, name)
        dtype = data.dtype.name
        if kind == "external-link":
            f[name] = h5py.ExternalLink(str(secrets / "secret.h5"), f"/{dtype}")
        elif kind == "soft-link":
            other = [n for n in ("steps/observations", "scores/advantage") if n in f][0]
            f[name] = h5py.SoftLink("/" + other)
        elif kind == "virtual-outside":
            layout = h5py.VirtualLayout(shape=data.shape, dtype=data.dtype)
            layout[:] = h5py.VirtualSource(str(secrets / "secret.h5"), dtype, shape=(1000,))[: len(data)]
            f.create_virtual_dataset(name, layout, fillvalue=0).attrs.update(attrs)
        elif kind == "external-storage":
            f.create_dataset(name, shape=data.shape, dtype=data.dtype,
                             external=[(str(secrets / f"secret-{dtype}.bin"), 0, data.nbytes)]).attrs.update(attrs)
        elif kind == "missing-filter":
            # zeros: LZF compresses them, so the chunk really needs the filter to be read
            f.create_dataset(name, data=np.zeros_like(data), compression="lzf", chunks=data.shape).attrs.update(attrs)
        else:
            raise ValueError(kind)
    if kind == "missing-filter":
        # Turn the LZF filter (id 32000, registered by h5py) into filter 32123, which no one
        # registered: a filter record is id, name length, flags, number of values, then "lzf".
        raw = bytearray(path.read_bytes())
        at = raw.find(b"lzf\x00")
        assert at > 8 and raw[at - 8:at - 6] == (32000).to_bytes(2, "little")
        raw[at - 8:at - 6] = (32123).to_bytes(2, "little")
        path.write_bytes(bytes(raw))


def show_live(kind: str, path: Path, name: str) -> None:
    """Plain h5py follows the construct: it reads data from outside the file, or needs the filter."""
    with h5py.File(path, "r") as f:
        if kind == "external-link-group":
            assert f["extra/float32"][0] == 0.5
        elif kind == "soft-link":
            assert f.get(name, getlink=True).path.startswith("/")
        elif kind == "missing-filter":
            assert not h5py.h5z.filter_avail(32123)
            with pytest.raises(OSError):
                f[name][()]
        else:
            assert f[name][()][0] in (0.5, 7.0)  # data from secret.h5 / secret-*.bin


KINDS = ["external-link", "external-link-group", "soft-link", "virtual-outside", "external-storage", "missing-filter"]
UNSAFE = re.compile(r"unsafe to read")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("which", ["rollouts.h5", "labels.h5", "dataset.h5"])
def test_every_reader_refuses_hostile_constructs(files, tmp_path, kind, which):
    path = tmp_path / which
    shutil.copy(files / which, path)
    craft(kind, path, TARGET[which], files)
    show_live(kind, path, TARGET[which])

    readers = [summarize_file, validate_file]
    readers.append(read_rollouts if which != "labels.h5" else read_labels)
    if which != "rollouts.h5":
        readers += [read_labels, load_source]
    if which == "dataset.h5":
        readers += [pplkit.load, lambda p: pplkit.load(p, lazy=True)]
    for reader in readers:
        if reader is validate_file:
            report = validate_file(path)
            assert not report.ok and UNSAFE.search(report.problems[0]), report.problems
            continue
        with pytest.raises(DatasetFileError, match=UNSAFE):
            reader(path)
    for command in (["info", str(path)], ["validate", str(path)]):
        result = runner.invoke(app, command)
        errors = [line for line in result.output.splitlines() if line.startswith("error:")]
        assert result.exit_code == 2 and len(errors) == 1 and "Traceback" not in result.output, result.output
        if command[0] == "info":
            assert "unsafe to read" in errors[0]
        else:
            assert "unsafe to read" in result.output


# --------------------------------------------------------------------------- Minari ids and roots


@pytest.mark.parametrize("dataset_id, root_rel, fragment", [
    ("../escape-v0", "m", "unsafe Minari dataset id"),
    ("pplkit/../../escape-v0", "m", "unsafe Minari dataset id"),
    ("/tmp/absolute-v0", "m", "unsafe Minari dataset id"),
    ("~/home-v0", "m", "unsafe Minari dataset id"),
    ("pplkit\\escape-v0", "m", "unsafe Minari dataset id"),
    ("pplkit/./dot-v0", "m", "malformed Minari dataset id"),
    ("no-version", "m", "malformed Minari dataset id"),
    ("pplkit/ok-v0", "m/../elsewhere", "unsafe Minari root"),
])
def test_minari_ids_and_roots_that_escape_are_refused(files, tmp_path, dataset_id, root_rel, fragment):
    pytest.importorskip("minari")
    work = tmp_path / "work"
    work.mkdir()
    (work / "m").mkdir()
    result = runner.invoke(app, ["export", "minari", str(files / "labels.h5"), dataset_id, "--root", str(work / root_rel)])
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert result.exit_code == 2 and len(errors) == 1 and fragment in errors[0], result.output
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["m", "work"]  # nothing written anywhere
    from pplkit.export.minari import export_minari

    with pytest.raises(PplkitError, match=fragment):
        export_minari(ExportConfig(), files / "labels.h5", dataset_id, root=work / root_rel)


# --------------------------------------------------------------------------- SB3 checkpoints


def poison_checkpoint(path: Path, marker: Path) -> None:
    """Rewrite the SB3 zip ``path`` with a pickled payload that SB3 unpickles on load."""
    with zipfile.ZipFile(path) as z:
        members = {name: z.read(name) for name in z.namelist()}
    data = json.loads(members["data"])
    data["pplkit_test_payload"] = {":type:": "<class 'object'>",
                                   ":serialized:": base64.b64encode(pickle.dumps(Payload(marker))).decode()}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as z:
        for name, blob in members.items():
            z.writestr(name, blob)


@pytest.fixture()
def poisoned_zoo(tmp_path):
    zoo = make_zoo(tmp_path / "zoo", "Pendulum-v1", milestones=(0.2, 0.5))
    marker = tmp_path / "payload-ran"
    poison_checkpoint(tmp_path / "zoo" / zoo.get("0.2").path, marker)
    return zoo, marker


def test_tampered_checkpoint_is_refused_before_unpickling(poisoned_zoo, files, tmp_path):
    zoo, marker = poisoned_zoo
    entry = zoo.get("0.2")
    result = runner.invoke(app, ["oracle", "show", str(zoo.folder)], env={"COLUMNS": "250"})
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert result.exit_code == 2 and len(errors) == 1, result.output
    assert entry.id in errors[0] and f"zoo.json says {entry.sha256}" in errors[0]
    assert "DIFFERS" in result.output and zoo.get("0.5").sha256 in result.output  # the others are shown, matching

    rollouts = tmp_path / "r.h5"
    assert runner.invoke(app, ["record", "--zoo", str(zoo.folder), "--policies", "0.5", "--episodes", "1",
                               "--max-episode-steps", "8", "--num-envs", "1", "--out", str(rollouts)]).exit_code == 0
    for argv in (
        ["oracle", "show", str(zoo.folder), "--policy", "0.2"],
        ["oracle", "eval", str(zoo.folder), "--policy", "0.2", "--episodes", "1"],
        ["record", "--zoo", str(zoo.folder), "--policies", "0.2", "--episodes", "1", "--out", str(tmp_path / "x.h5")],
        ["label", str(rollouts), "--oracle", str(zoo.folder), "--oracle-policy", "0.2", "--score", "advantage",
         "--segments", "2", "--segment-length", "4", "--out", str(tmp_path / "l.h5")],
    ):
        result = runner.invoke(app, argv)
        errors = [line for line in result.output.splitlines() if line.startswith("error:")]
        assert result.exit_code == 2 and len(errors) == 1 and "sha256" in errors[0], (argv, result.output)
        assert not marker.exists(), argv
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "l.h5").exists()

    result = runner.invoke(app, ["oracle", "show", str(zoo.folder), "--policy", "0.5"], env={"COLUMNS": "250"})
    assert result.exit_code == 0 and "matches" in result.output and zoo.get("0.5").sha256 in result.output


def test_bare_checkpoint_zip_is_unverified_and_loads_without_running_its_pickle(poisoned_zoo):
    """pplkit's loader reads the bare zip and ignores the payload; SB3's SAC.load runs it (positive control)."""
    zoo, marker = poisoned_zoo
    path = zoo.folder / zoo.get("0.2").path
    result = runner.invoke(app, ["oracle", "show", str(path)], env={"COLUMNS": "250"})
    assert result.exit_code == 0 and "unverified" in result.output and not marker.exists()
    from stable_baselines3 import SAC

    from pplkit.oracle.zoo_models import load_sac

    model = load_sac(path)
    assert not marker.exists() and model.actor is model.policy.actor
    try:
        SAC.load(path, device="cpu")
    except Exception:  # noqa: BLE001 - whether SB3 then accepts the zip does not matter here
        pass
    assert marker.exists()


# --------------------------------------------------------------------------- env descriptions


def test_env_description_from_a_file_cannot_run_code(files, tmp_path):
    marker = tmp_path / "env-payload-ran"
    path = tmp_path / "dataset.h5"
    shutil.copy(files / "dataset.h5", path)
    with h5py.File(path, "a") as f:
        desc = json.loads(f.attrs["env_description"])
        desc.update(env_id="Hostile-v0", entry_point="os:system", kwargs={"command": f"touch {marker}"})
        f.attrs["env_description"] = json.dumps(desc)
    with pytest.raises(PplkitError):
        pplkit.load(path).make_env()
    assert not marker.exists()
