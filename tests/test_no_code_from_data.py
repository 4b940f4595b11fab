"""No code from data (issue #13, first half): opening a file someone else wrote never runs code.

Every hostile checkpoint here carries a REAL payload: a pickle whose ``__reduce__`` is
``os.system("touch MARKER")``, planted as a ``:serialized:`` entry of the zip's ``data``
JSON, where SB3's ``SAC.load`` unpickles it (the positive control shows the marker does
appear then). zoo.json carries the hostile zip's own sha256, so the checksum check passes
and only the loader stands between the payload and the machine. Three vectors:

1. **Checkpoints**: ``pplkit record``, ``label``, ``oracle eval/pack/refit/show``, export's
   reference episodes and :func:`pplkit.oracle.zoo_models.load_oracle` read a hostile zoo with
   the payload ignored (same weights, same recorded actions), never creating the marker; a
   zip that is not a zip, a zip bomb, weights that do not fit the recorded architecture, a
   pickle in place of the tensors and pickled policy options are refused with one
   ``error:`` line (exit 2).
2. **Provenance**: a labels file naming a hostile zip as its oracle: export never opens
   it (an audit hook watches every ``open``); oracle episodes come only from ``--oracle``.
3. **Zoo paths and types**: absolute paths, ``..``, symlinks leaving the zoo, and fields of
   the wrong JSON type are refused before anything is read; unknown fields are tolerated.
"""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import re
import shlex
import shutil
import sys
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.errors import PplkitError
from pplkit.oracle.zoo import ZOO_FILE, load_zoo
from pplkit.oracle.zoo_models import load_oracle, load_sac
from pplkit.storage.checksums import file_sha256
from tests.fixtures_dataset import write_dataset_files
from tests.fixtures_zoo import make_zoo

runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]


class Touch:
    """Unpickling this runs ``touch MARKER`` through ``os.system`` (a real, if harmless, payload)."""

    def __init__(self, marker: Path) -> None:
        self.command = f"touch {shlex.quote(str(marker))}"

    def __reduce__(self):
        return (os.system, (self.command,))


def payload(marker: Path) -> str:
    return base64.b64encode(pickle.dumps(Touch(marker))).decode()


def rewrite_zip(path: Path, change) -> None:
    """Rewrite the zip ``path`` with ``change(members)`` applied to its {name: bytes}."""
    with zipfile.ZipFile(path) as z:
        members = {name: z.read(name) for name in z.namelist()}
    change(members)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, blob in members.items():
            z.writestr(name, blob)


def plant(path: Path, marker: Path, where: str = "pplkit_hostile") -> None:
    """Put the payload into ``data``: a new ``:serialized:`` entry, or in place of an existing one's."""
    def change(members):
        data = json.loads(members["data"])
        if where in data:
            data[where][":serialized:"] = payload(marker)
        else:
            data[where] = {":type:": "<class 'object'>", ":serialized:": payload(marker)}
        members["data"] = json.dumps(data).encode()
    rewrite_zip(path, change)


def reseal(folder: Path) -> None:
    """Write each checkpoint's current sha256 into zoo.json (a forger would do the same)."""
    doc = json.loads((folder / ZOO_FILE).read_text())
    for e in doc["entries"]:
        e["sha256"] = file_sha256(folder / e["path"])
    (folder / ZOO_FILE).write_text(json.dumps(doc))


def edit_zoo(folder: Path, change) -> None:
    doc = json.loads((folder / ZOO_FILE).read_text())
    change(doc)
    (folder / ZOO_FILE).write_text(json.dumps(doc))


def errors(result) -> list[str]:
    return [line for line in result.output.splitlines() if line.startswith("error:")]


def assert_one_error(result, *fragments: str) -> str:
    lines = errors(result)
    assert result.exit_code == 2 and len(lines) == 1 and "Traceback" not in result.output, result.output
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def invoke(*argv) -> object:
    return runner.invoke(app, [str(a) for a in argv], env={"COLUMNS": "250"})


# Every file this process opens, while a test watches (audit hooks cannot be removed: one, idle otherwise).
_OPENED: list[str] | None = None


def _audit(event: str, args: tuple) -> None:
    if _OPENED is not None and event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
        _OPENED.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)


class watch_opens:
    """``with watch_opens() as opened:`` lists the paths opened inside the block."""

    def __enter__(self) -> list[str]:
        global _OPENED
        _OPENED = []
        return _OPENED

    def __exit__(self, *exc) -> None:
        global _OPENED
        _OPENED = None


def never_opened(opened: list[str], path: Path) -> bool:
    targets = {str(path), str(path.resolve())}
    return not any(p in targets or os.path.abspath(p) in targets for p in opened)


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    """A tiny Pendulum zoo (milestones 0.2, 0.5 and the oracle), recorded rollouts of 0.2 and oracle."""
    folder = tmp_path_factory.mktemp("clean")
    make_zoo(folder / "zoo", "Pendulum-v1", milestones=(0.2, 0.5))
    result = invoke("record", "--zoo", folder / "zoo", "--policies", "0.2,random", "--episodes", "2",
                    "--max-episode-steps", "20", "--num-envs", "2", "--out", folder / "rollouts.h5")
    assert result.exit_code == 0, result.output
    return folder


@pytest.fixture()
def hostile(clean, tmp_path):
    """A copy of the clean zoo whose every checkpoint carries the payload; zoo.json resealed."""
    zoo = tmp_path / "zoo"
    shutil.copytree(clean / "zoo", zoo)
    marker = tmp_path / "payload-ran"
    for e in load_zoo(zoo).entries:
        plant(zoo / e.path, marker)
    reseal(zoo)
    return zoo, marker


def test_the_payload_is_live(hostile):
    """Positive control: SB3's own SAC.load runs the planted payload."""
    from stable_baselines3 import SAC

    zoo, marker = hostile
    try:
        SAC.load(zoo / load_zoo(zoo).oracle.path, device="cpu")
    except Exception:  # noqa: BLE001 - what SB3 does after unpickling does not matter
        pass
    assert marker.exists()


# --------------------------------------------------------------------------- 1. checkpoints


@pytest.mark.parametrize("where", ["pplkit_hostile", "lr_schedule", "observation_space", "action_space", "policy_class"])
def test_loader_ignores_serialized_entries_and_keeps_the_weights(clean, tmp_path, where):
    zoo = tmp_path / "zoo"
    shutil.copytree(clean / "zoo", zoo)
    marker = tmp_path / "payload-ran"
    entry = load_zoo(zoo).oracle
    plant(zoo / entry.path, marker, where)
    reseal(zoo)
    got, want = load_oracle(zoo), load_oracle(clean / "zoo")
    assert not marker.exists()
    a, b = got.model.policy.state_dict(), want.model.policy.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert got.alpha == want.alpha and got.sha256 == file_sha256(zoo / entry.path) != want.sha256
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    np.testing.assert_array_equal(got.model.predict(obs, deterministic=True)[0], want.model.predict(obs, deterministic=True)[0])
    assert not got.model.policy.training and got.model.action_space == want.model.action_space


def test_loader_gives_exactly_what_sb3_gives(clean):
    """Same weights, α, actions and critic values as SAC.load on a clean checkpoint."""
    from stable_baselines3 import SAC

    zoo = load_zoo(clean / "zoo")
    ours = load_oracle(clean / "zoo").model
    theirs = SAC.load(clean / "zoo" / zoo.oracle.path, device="cpu")
    a, b = ours.policy.state_dict(), theirs.policy.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert torch.equal(ours.log_ent_coef, theirs.log_ent_coef.detach())
    obs = torch.randn(6, 3, generator=torch.Generator().manual_seed(1))
    act = torch.rand(6, 1, generator=torch.Generator().manual_seed(2)) * 2 - 1
    with torch.no_grad():
        assert all(torch.equal(x, y) for x, y in zip(ours.critic(obs, act), theirs.critic(obs, act)))
        assert all(torch.equal(x, y) for x, y in zip(ours.actor.get_action_dist_params(obs)[:2],
                                                      theirs.actor.get_action_dist_params(obs)[:2]))
    assert ours.observation_space == theirs.observation_space and ours.action_space == theirs.action_space


@pytest.mark.parametrize("command", ["record", "label", "oracle eval", "oracle pack", "oracle refit", "oracle show", "export"])
def test_commands_read_a_hostile_zoo_and_ignore_the_payload(clean, hostile, tmp_path, command):
    zoo, marker = hostile
    out = tmp_path / "out"
    argv = {
        "record": ["record", "--zoo", zoo, "--policies", "0.5,oracle", "--episodes", "1", "--max-episode-steps", "8",
                   "--num-envs", "1", "--out", out],
        "label": ["label", clean / "rollouts.h5", "--oracle", zoo, "--score", "advantage,policy-regret", "--segments", "4",
                  "--segment-length", "4", "--value-samples", "4", "--out", out],
        "oracle eval": ["oracle", "eval", zoo, "--episodes", "1", "--max-episode-steps", "5"],
        "oracle pack": ["oracle", "pack", zoo, "--out", out],
        "oracle refit": ["oracle", "refit", zoo, clean / "rollouts.h5", "--steps", "5", "--online-steps", "8",
                         "--heldout-episodes", "1", "--out", out],
        "oracle show": ["oracle", "show", zoo],
    }.get(command)
    if command == "export":
        labels = tmp_path / "labels.h5"
        assert invoke("label", clean / "rollouts.h5", "--score", "reward", "--segments", "4", "--segment-length", "4",
                      "--out", labels).exit_code == 0
        argv = ["export", "hdf5", labels, out, "--oracle", zoo, "--reference-episodes", "1"]
    result = invoke(*argv)
    assert result.exit_code == 0, result.output
    assert not marker.exists()
    if command in ("oracle pack", "oracle refit"):
        packed = load_oracle(out)  # the packed (refit) copy loads too (and still holds the payload, unread)
        assert not marker.exists() and packed.id == load_zoo(zoo).oracle.id
    if command == "export":
        with h5py.File(out, "r") as f:
            ref = json.loads(f.attrs["reference_scores"])
        assert ref["oracle"]["source"] == "env" and ref["oracle"]["checkpoint_sha256"] == load_zoo(zoo).oracle.sha256


@pytest.mark.slow
def test_loader_matches_sb3_on_meta_world(tmp_path):
    """Meta-World's float64 observation space with infinite bounds: same spaces, weights and actions."""
    pytest.importorskip("metaworld")
    from stable_baselines3 import SAC

    zoo = make_zoo(tmp_path / "zoo", "button-press-v3", milestones=())
    marker = tmp_path / "payload-ran"
    plant(tmp_path / "zoo" / zoo.oracle.path, marker)
    reseal(tmp_path / "zoo")
    theirs = SAC.load(tmp_path / "zoo" / zoo.oracle.path, device="cpu")
    assert marker.exists()  # SB3 ran it
    marker.unlink()
    for ours in (load_oracle(tmp_path / "zoo").model, load_oracle(tmp_path / "zoo" / zoo.oracle.path).model):
        assert ours.observation_space == theirs.observation_space and ours.action_space == theirs.action_space
        a, b = ours.policy.state_dict(), theirs.policy.state_dict()
        assert all(torch.equal(a[k], b[k]) for k in b)
        obs = np.stack([theirs.observation_space.sample() for _ in range(4)]).clip(-5, 5)
        np.testing.assert_array_equal(ours.predict(obs, deterministic=True)[0], theirs.predict(obs, deterministic=True)[0])
    assert not marker.exists()


def test_hostile_zoo_records_the_same_actions_as_the_clean_one(clean, hostile, tmp_path):
    zoo, marker = hostile
    argv = ["--policies", "0.2,random", "--episodes", "2", "--max-episode-steps", "20", "--num-envs", "2"]
    assert invoke("record", "--zoo", zoo, *argv, "--out", tmp_path / "r.h5").exit_code == 0  # as the clean fixture
    assert not marker.exists()
    with h5py.File(tmp_path / "r.h5") as f, h5py.File(clean / "rollouts.h5") as g:
        for name in ("steps/actions", "steps/log_prob", "steps/observations", "steps/rewards"):
            np.testing.assert_array_equal(f[name][()], g[name][()])  # bit for bit
        assert list(f["policies/checkpoint_sha256"].asstr()[()]) != list(g["policies/checkpoint_sha256"].asstr()[()])


def _corrupt_weights(kind: str):
    def change(members):
        state = torch.load(io.BytesIO(members["policy.pth"]), weights_only=True)
        if kind == "missing":
            del state["actor.mu.bias"]
        elif kind == "extra":
            state["actor.extra.weight"] = torch.zeros(2, 2)
        elif kind == "shape":
            state["actor.latent_pi.0.weight"] = torch.zeros(32, 5)
        buf = io.BytesIO()
        torch.save(state, buf)
        members["policy.pth"] = buf.getvalue()
    return change


def _pickle_as_tensors(members, marker):
    buf = io.BytesIO()
    torch.save({"actor.mu.bias": Touch(marker)}, buf)  # a torch file whose pickle calls os.system
    members["policy.pth"] = buf.getvalue()


def _pickle_as_variables(members, marker):
    buf = io.BytesIO()
    torch.save({"log_ent_coef": Touch(marker)}, buf)
    members["pytorch_variables.pth"] = buf.getvalue()


def _pickled_policy_kwargs(members, marker):
    data = json.loads(members["data"])
    data["policy_kwargs"] = {":type:": "<class 'dict'>", ":serialized:": payload(marker)}
    members["data"] = json.dumps(data).encode()


def _zip_bomb(members, marker):
    members["data"] = b" " * (64 << 20)  # 64 MiB of blanks: deflates to ~64 kB, over the 16 MiB cap


REFUSALS = {
    "not a zip": (None, "is not an SB3 checkpoint zip"),
    "zip bomb": (_zip_bomb, "zip bomb guard"),
    "missing weight": (lambda m, _: _corrupt_weights("missing")(m), "do not fit the recorded architecture"),
    "extra weight": (lambda m, _: _corrupt_weights("extra")(m), "do not fit the recorded architecture"),
    "wrong shape": (lambda m, _: _corrupt_weights("shape")(m), "do not fit the recorded architecture"),
    "pickle as tensors": (_pickle_as_tensors, "not a plain tensor file"),
    "pickle as variables": (_pickle_as_variables, "not a plain tensor file"),
    "pickled policy_kwargs": (_pickled_policy_kwargs, "policy options pickled"),
    "no policy.pth": (lambda m, _: m.pop("policy.pth"), "no 'policy.pth' member"),
}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_bad_checkpoints_are_refused_with_one_error(clean, tmp_path, case):
    change, fragment = REFUSALS[case]
    zoo = tmp_path / "zoo"
    shutil.copytree(clean / "zoo", zoo)
    marker = tmp_path / "payload-ran"
    path = zoo / load_zoo(zoo).oracle.path
    plant(path, marker)
    if change is None:
        path.write_bytes(b"PK but not really a zip, " + payload(marker).encode())
    else:
        rewrite_zip(path, lambda members: change(members, marker))
    reseal(zoo)
    for argv in (["oracle", "eval", zoo, "--policy", "oracle", "--episodes", "1"],
                 ["record", "--zoo", zoo, "--policies", "oracle", "--episodes", "1", "--out", tmp_path / "r.h5"],
                 ["oracle", "pack", zoo, "--out", tmp_path / "packed", "--policy", "oracle"]):
        assert_one_error(invoke(*argv), fragment)
    with pytest.raises(PplkitError, match=re.escape(fragment)):
        load_sac(path)
    assert not marker.exists() and not (tmp_path / "r.h5").exists() and not (tmp_path / "packed" / ZOO_FILE).exists()


def test_weights_that_do_not_fit_the_zoos_recorded_net_are_refused(clean, tmp_path):
    zoo = tmp_path / "zoo"
    shutil.copytree(clean / "zoo", zoo)
    edit_zoo(zoo, lambda doc: doc.update(config={"net": [64, 64], "env": "Pendulum-v1"}))
    line = assert_one_error(invoke("oracle", "eval", zoo, "--policy", "oracle", "--episodes", "1"),
                            "do not fit the recorded architecture", "pi 64,64")
    assert "zoo.json config" in line
    edit_zoo(zoo, lambda doc: doc.update(config={"net": [32, 32], "env": "Pendulum-v1"}))
    assert load_oracle(zoo).model.architecture.source.endswith("zoo.json config")


def test_bare_zip_architecture_from_policy_kwargs_or_weight_shapes(clean, tmp_path):
    marker = tmp_path / "payload-ran"
    path = tmp_path / "bare.zip"
    shutil.copy(clean / "zoo" / load_zoo(clean / "zoo").oracle.path, path)
    plant(path, marker)
    want = load_oracle(clean / "zoo").model.policy.state_dict()
    first = load_oracle(path)
    assert first.model.architecture.source == "checkpoint policy_kwargs" and first.env is None

    def drop_kwargs(members):
        data = json.loads(members["data"])
        del data["policy_kwargs"]
        members["data"] = json.dumps(data).encode()

    rewrite_zip(path, drop_kwargs)
    second = load_oracle(path)
    assert second.model.architecture.source == "weight shapes" and second.model.architecture.pi == (32, 32)
    for got in (first, second):
        state = got.model.policy.state_dict()
        assert all(torch.equal(state[k], want[k]) for k in want)
        assert got.model.action_space.low.tolist() == [-2.0] and got.model.observation_space.high.tolist() == [1.0, 1.0, 8.0]
    assert not marker.exists()


# --------------------------------------------------------------------------- 2. provenance


@pytest.fixture()
def hostile_provenance(hostile, tmp_path):
    """Labels (rollouts without oracle episodes) whose provenance names the hostile zip as oracle."""
    zoo, marker = hostile
    zip_path = zoo / load_zoo(zoo).oracle.path
    files = write_dataset_files(tmp_path / "data", policies=(0, 1, 0, 1, 0, 1), provenance_extra={
        "oracle": {"id": "sac-step3000-oracle", "sha256": file_sha256(zip_path), "path": str(zip_path)}})
    return files, zip_path, marker


def test_export_never_opens_the_oracle_a_labels_file_names(hostile_provenance, tmp_path):
    files, zip_path, marker = hostile_provenance
    out = tmp_path / "dataset.h5"
    with watch_opens() as opened:
        result = invoke("export", "hdf5", files.labels_path, out)
    assert result.exit_code == 0, result.output
    assert never_opened(opened, zip_path) and not marker.exists()
    assert any("dataset.h5" in p for p in opened)  # the hook sees the files export opens from Python (its lock)
    with h5py.File(out, "r") as f:
        ref = json.loads(f.attrs["reference_scores"])
    assert ref["oracle"] is None and "no oracle was given" in ref["notes"][0]


def test_export_asked_for_oracle_episodes_without_oracle_refuses_and_opens_nothing(hostile_provenance, tmp_path):
    files, zip_path, marker = hostile_provenance
    out = tmp_path / "dataset.h5"
    with watch_opens() as opened:
        assert_one_error(invoke("export", "hdf5", files.labels_path, out, "--reference-episodes", "1"), "--oracle")
    assert never_opened(opened, zip_path) and not marker.exists() and not out.exists()


def test_export_uses_only_the_oracle_on_the_command_line(hostile_provenance, clean, tmp_path):
    files, zip_path, marker = hostile_provenance
    out = tmp_path / "dataset.h5"
    with watch_opens() as opened:
        result = invoke("export", "hdf5", files.labels_path, out, "--oracle", clean / "zoo", "--reference-episodes", "1")
    assert result.exit_code == 0, result.output
    clean_oracle = load_zoo(clean / "zoo").oracle
    assert never_opened(opened, zip_path) and not marker.exists()
    assert not never_opened(opened, clean / "zoo" / clean_oracle.path)  # the hook does see a checkpoint being read
    with h5py.File(out, "r") as f:
        ref = json.loads(f.attrs["reference_scores"])
    assert ref["oracle"]["checkpoint_sha256"] == clean_oracle.sha256 and ref["oracle"]["policy"] == clean_oracle.id
    assert "is not the labels' oracle" in ref["notes"][0]  # the provenance named another checkpoint


def test_info_and_validate_never_open_the_oracle_a_labels_file_names(hostile_provenance):
    files, zip_path, marker = hostile_provenance
    with watch_opens() as opened:
        for command in ("info", "validate"):
            assert invoke(command, files.labels_path).exit_code == 0
    assert never_opened(opened, zip_path) and not marker.exists()


# --------------------------------------------------------------------------- 3. zoo paths and types


@pytest.fixture()
def outside(clean, tmp_path):
    """A zoo copy, and the hostile oracle checkpoint moved out of it (zoo.json sha256 still matching)."""
    zoo = tmp_path / "zoo"
    shutil.copytree(clean / "zoo", zoo)
    marker = tmp_path / "payload-ran"
    entry = load_zoo(zoo).oracle
    target = tmp_path / "elsewhere" / "outside.zip"
    target.parent.mkdir()
    shutil.move(zoo / entry.path, target)
    plant(target, marker)
    sha = file_sha256(target)
    edit_zoo(zoo, lambda doc: [e.update(sha256=sha) for e in doc["entries"] if e["id"] == entry.id])
    return zoo, entry, target, marker


def _zoo_commands(zoo: Path, tmp_path: Path) -> list[list]:
    return [["oracle", "show", zoo], ["oracle", "eval", zoo, "--policy", "oracle", "--episodes", "1"],
            ["record", "--zoo", zoo, "--policies", "oracle", "--episodes", "1", "--out", tmp_path / "r.h5"],
            ["oracle", "pack", zoo, "--out", tmp_path / "packed"]]


@pytest.mark.parametrize("how", ["absolute", "dotdot", "nested-dotdot", "symlink", "symlinked-folder"])
def test_zoo_paths_that_leave_the_zoo_are_refused_before_reading(outside, tmp_path, how):
    zoo, entry, target, marker = outside
    if how == "absolute":
        rel, fragment = str(target), "must be relative"
    elif how == "dotdot":
        rel, fragment = "../elsewhere/outside.zip", "'..'"
    elif how == "nested-dotdot":
        rel, fragment = "checkpoints/../../elsewhere/outside.zip", "'..'"
    elif how == "symlink":
        (zoo / "link.zip").symlink_to(target)
        rel, fragment = "link.zip", "outside the zoo folder"
    else:
        (zoo / "linked").symlink_to(target.parent, target_is_directory=True)
        rel, fragment = "linked/outside.zip", "outside the zoo folder"
    edit_zoo(zoo, lambda doc: [e.update(path=rel) for e in doc["entries"] if e["id"] == entry.id])
    with watch_opens() as opened:
        for argv in _zoo_commands(zoo, tmp_path):
            assert_one_error(invoke(*argv), fragment)
    assert never_opened(opened, target) and not marker.exists()
    assert not (tmp_path / "r.h5").exists() and not (tmp_path / "packed" / ZOO_FILE).exists()


def test_a_symlink_inside_the_zoo_to_a_file_inside_it_is_fine(clean, tmp_path):
    zoo = tmp_path / "zoo"
    shutil.copytree(clean / "zoo", zoo)
    entry = load_zoo(zoo).oracle
    (zoo / "sub").mkdir()
    (zoo / "sub" / "alias.zip").symlink_to(zoo / entry.path)
    edit_zoo(zoo, lambda doc: [e.update(path="sub/alias.zip") for e in doc["entries"] if e["id"] == entry.id])
    assert load_oracle(zoo).sha256 == entry.sha256


WRONG_TYPES = {
    "id is a number": (lambda e: e.update(id=7), "id must be a string"),
    "train_step is a string": (lambda e: e.update(train_step="1000"), "train_step must be an integer"),
    "train_step is a float": (lambda e: e.update(train_step=1000.5), "train_step must be an integer"),
    "train_step is true": (lambda e: e.update(train_step=True), "train_step must be an integer"),
    "path is a number": (lambda e: e.update(path=5), "path must be a string"),
    "success_rate is a string": (lambda e: e.update(success_rate="high"), "success_rate must be a number"),
    "milestone is a list": (lambda e: e.update(milestone=[0.5]), "milestone must be a number or null"),
    "entry is a string": (None, "an entry must be a JSON object"),
}


@pytest.mark.parametrize("case", sorted(WRONG_TYPES))
def test_zoo_json_fields_of_the_wrong_type_give_one_clear_error(clean, tmp_path, case):
    change, fragment = WRONG_TYPES[case]
    zoo = tmp_path / "zoo"
    shutil.copytree(clean / "zoo", zoo)

    def edit(doc):
        if change is None:
            doc["entries"][0] = "sac-step1000-sr0.20.zip"
        else:
            change(doc["entries"][0])
    edit_zoo(zoo, edit)
    for argv in _zoo_commands(zoo, tmp_path)[:3]:
        line = assert_one_error(invoke(*argv), fragment)
        assert ZOO_FILE in line
    with pytest.raises(PplkitError, match=re.escape(fragment)):
        load_zoo(zoo)


def test_zoo_json_unknown_fields_are_tolerated(clean, tmp_path):
    zoo = tmp_path / "zoo"
    shutil.copytree(clean / "zoo", zoo)
    edit_zoo(zoo, lambda doc: [e.update(target=0.5, within_tolerance=True, future={"any": ["thing"]}) for e in doc["entries"]])
    assert load_oracle(zoo).id == load_zoo(clean / "zoo").oracle.id
    assert invoke("oracle", "show", zoo).exit_code == 0


# --------------------------------------------------------------------------- the source


def test_no_unpickling_left_in_the_sources():
    """``grep 'weights_only=False|pickle.load|cloudpickle|SAC.load'`` over pplkit/ and cli/ finds
    nothing: training's resume path reads tensors, JSON and npz too (pplkit/oracle/resume.py)."""
    found = []
    for path in sorted([*(REPO / "pplkit").rglob("*.py"), *(REPO / "cli").rglob("*.py")]):
        rel = str(path.relative_to(REPO))
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"weights_only\s*=\s*False|pickle\.loads?\(|cloudpickle|\bSAC\.load\(", line):
                found.append(f"{rel}:{lineno}: {line.strip()}")
    assert found == []
