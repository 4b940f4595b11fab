"""One vocabulary across commands: every output is ``--out`` / ``-o``; tables never cut an id.

``export hdf5 | cpl | pt`` also keep their output as the last argument (the older form).
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from typer.testing import CliRunner

from pplkit.cli.app import app
from tests.fixtures_dataset import ORACLE_ID, write_dataset_files
from tests.test_cli_help import command_tree

runner = CliRunner()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return write_dataset_files(tmp_path_factory.mktemp("vocabulary"))


def test_every_command_that_writes_names_its_output_with_out_and_o():
    tree = command_tree()
    writers = ["oracle train", "oracle pack", "oracle refit", "record", "label", "render", "plot", "export hdf5", "export cpl",
               "export minari", "export pt", "build"]
    for command in writers:
        assert "--out" in tree[command] and "-o" in tree[command], command


@pytest.mark.parametrize("form", ["--out", "-o", "positional"])
def test_export_cpl_takes_its_output_as_out_o_or_the_last_argument(files, tmp_path, form):
    out = tmp_path / "c.npz"
    argv = ["export", "cpl", str(files.labels_path)] + ([str(out)] if form == "positional" else [form, str(out)])
    result = runner.invoke(app, argv)
    assert result.exit_code == 0, result.output
    with np.load(out) as npz:
        assert npz["obs"].shape[0] == 2 * files.labels.n_pairs  # pairs layout: a-halves then b-halves


def test_export_hdf5_and_pt_accept_out(files, tmp_path):
    assert runner.invoke(app, ["export", "hdf5", str(files.labels_path), "-o", str(tmp_path / "d.h5")]).exit_code == 0
    assert (tmp_path / "d.h5").is_file()
    assert runner.invoke(app, ["export", "pt", str(files.labels_path), "--out", str(tmp_path / "q.npz")]).exit_code == 0
    assert (tmp_path / "q.npz").is_file()


@pytest.mark.parametrize("argv, fragment", [
    (["export", "cpl", "{labels}"], "no output given"),
    (["export", "cpl", "{labels}", "{out}/a.npz", "--out", "{out}/b.npz"], "two outputs"),
    (["export", "hdf5", "{labels}"], "no output given"),
])
def test_a_missing_or_doubled_output_is_one_error_line(files, tmp_path, argv, fragment):
    argv = [a.format(labels=files.labels_path, out=tmp_path) for a in argv]
    result = runner.invoke(app, argv)
    assert result.exit_code == 2
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and fragment in errors[0], result.output
    assert "Traceback" not in result.output and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("which", ["rollouts_path", "labels_path"])
def test_info_at_80_columns_keeps_whole_policy_ids(files, which):
    result = runner.invoke(app, ["info", str(getattr(files, which))], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    assert not re.search(r"(sac|random)[-\w.]*…", result.output)  # rich cuts a cell with "…"
    lines = result.output.splitlines()
    assert max(len(line) for line in lines) <= 80
    # every table cell that names a policy names it whole, on one line (no id folded over two rows)
    cells = {c.strip() for line in lines if line.startswith("│") for c in line.split("│")[1:-1]}
    assert {ORACLE_ID, "sac-step500-sr0.50", "random"} <= cells, sorted(cells)


def test_plot_makes_its_own_folder_but_not_missing_parents_like_every_writer(files, tmp_path):
    from pplkit.cli.app import app as cli_app

    result = runner.invoke(cli_app, ["plot", str(files.labels_path), "--out", str(tmp_path / "nope" / "plots")])
    assert result.exit_code == 2
    assert result.output.strip().splitlines()[0].startswith("error: folder") and "does not exist" in result.output
    assert not (tmp_path / "nope").exists()
    record = runner.invoke(cli_app, ["record", "--env", "Pendulum-v1", "--policies", "random", "--episodes", "1", "--out",
                                     str(tmp_path / "nope" / "r.h5")])
    assert record.exit_code == 2 and "does not exist" in record.output  # the same refusal as record's
    result = runner.invoke(cli_app, ["plot", str(files.labels_path), "--out", str(tmp_path / "plots")])
    assert result.exit_code == 0, result.output
    assert sorted(p.suffix for p in (tmp_path / "plots").iterdir()) and all(
        p.suffix == ".png" for p in (tmp_path / "plots").iterdir())


def test_policies_are_named_the_same_way_in_every_command(tmp_path):
    """``--policy`` repeated, or a comma list, or ``--policies``: the same keys, in order, and the same recording."""
    from pplkit.storage.h5 import open_h5

    forms = {"repeated": ["--policy", "random", "--policy", "scripted"], "comma": ["--policy", "random,scripted"],
             "plural": ["--policies", "random,scripted"], "spaced": ["--policies", " random, ,scripted "]}
    for name, form in forms.items():  # parsed, then refused before any env is built: the error names the keys
        result = runner.invoke(app, ["record", "--episodes", "1", *form, "--out", str(tmp_path / f"{name}.h5")])
        assert result.exit_code == 2, (name, result.output)
        assert result.output.startswith("error: --policy random,scripted without --zoo needs an environment"), result.output
    base = ["record", "--env", "Pendulum-v1", "--episodes", "1", "--max-episode-steps", "5", "--seed", "3"]
    digests = {}
    for name, form in {"singular": ["--policy", "random"], "plural": ["--policies", "random"]}.items():
        out = tmp_path / f"{name}.h5"
        result = runner.invoke(app, [*base, *form, "--out", str(out)])
        assert result.exit_code == 0, result.output
        with open_h5(out) as f:
            digests[name] = (str(f.attrs["content_sha256"]), int(f.attrs["n_episodes"]), int(f.attrs["n_steps"]))
    assert digests["singular"] == digests["plural"] and digests["plural"][1:] == (1, 5)
    twice = runner.invoke(app, [*base, "--policy", "random", "--policies", "random", "--out", str(tmp_path / "twice.h5")])
    assert twice.exit_code == 2 and twice.output.startswith("error: policy 'random' is listed twice"), twice.output
    missing = runner.invoke(app, [*base, "--out", str(tmp_path / "none.h5")])
    assert missing.exit_code == 2 and missing.output.startswith("error: no policy given")
    tree = command_tree()
    for command in ("record", "oracle eval", "oracle pack", "oracle show"):
        assert "--policy" in tree[command] and "--policies" in tree[command], command
    assert "--policy-shares" in tree["label"] and "--policies" not in tree["label"]
