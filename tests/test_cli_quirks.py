"""The CLI's small promises: a closed pipe is a quiet exit 0, ``info`` reads zoo folders and shows a
dataset's reference scores, export says when it records reference episodes, one compression option,
one environment option, and progress as plain lines when stderr is not a terminal."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import h5py
import pytest
from rich.console import Console
from rich.progress import Progress
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.cli.progress import PlainProgress, progress_bar
from tests.fixtures_dataset import write_dataset_files
from tests.fixtures_zoo import make_zoo

runner = CliRunner()
SHIPPED_ZOO = Path(__file__).resolve().parent.parent / "datasets" / "oracles" / "button-press-v3"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return write_dataset_files(tmp_path_factory.mktemp("quirks"))


def test_a_reader_that_stops_early_is_a_quiet_exit_0():
    """``pplkit info ZOO | head -1``: the pipe closes before the table is written."""
    proc = subprocess.Popen([sys.executable, "-m", "pplkit.cli.app", "info", str(SHIPPED_ZOO)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin", "COLUMNS": "80"})
    proc.stdout.close()  # the reader is gone before the program writes a byte
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err.decode()
    assert err.decode() == ""


def test_info_describes_a_zoo_folder():
    result = runner.invoke(app, ["info", str(SHIPPED_ZOO)], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    zoo = json.loads((SHIPPED_ZOO / "zoo.json").read_text())
    ids = [e["id"] for e in zoo["entries"]]
    assert "policy zoo" in result.output and all(i in result.output for i in ids)
    assert "pplkit record --zoo" in result.output and "pplkit label --oracle" in result.output
    as_json = json.loads(runner.invoke(app, ["info", str(SHIPPED_ZOO), "--json"]).output)
    assert as_json["kind"] == "zoo" and [e["id"] for e in as_json["entries"]] == ids


def test_export_says_it_records_reference_episodes_and_info_shows_them(files, tmp_path):
    zoo = make_zoo(tmp_path / "zoo")
    out = tmp_path / "d.h5"
    result = runner.invoke(app, ["export", "hdf5", str(files.labels_path), "--out", str(out), "--reference-episodes", "2",
                                 "--oracle", str(zoo.folder)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    oracle_id = next(e.id for e in zoo.entries if e.role == "oracle")
    lines = result.output.splitlines()
    said = [lines.index("recording 2 reference episodes of uniform random actions (--reference-episodes)"),
            lines.index(f"recording 2 reference episodes of the oracle {oracle_id} (its deterministic action; "
                        "--reference-episodes)")]
    table = next(i for i, line in enumerate(lines) if "exported hdf5" in line)
    assert said == sorted(said) and said[-1] < table  # said before the work, in order
    assert f"reference scores: recorded 2 episodes each of uniform-random and {oracle_id}" in result.output
    with h5py.File(out, "r") as f:
        ref = json.loads(f.attrs["reference_scores"])
    info = runner.invoke(app, ["info", str(out)], env={"COLUMNS": "300"})
    assert info.exit_code == 0, info.output
    lines = info.output.splitlines()
    at = next(i for i, x in enumerate(lines) if x.startswith("reference scores"))
    assert "of 2 episodes each" in lines[at]  # then one line per reference, each whole
    shown = [x.strip() for x in lines[at + 1:]]
    assert f"random {ref['random']['return_mean']:.2f} (recorded at export)" in shown
    assert f"oracle {ref['oracle']['return_mean']:.2f} (recorded at export)" in shown


def test_export_from_the_rollouts_own_reference_episodes_says_nothing_was_recorded(files, tmp_path):
    result = runner.invoke(app, ["export", "hdf5", str(files.labels_path), "--out", str(tmp_path / "d.h5")],
                           env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "from the rollouts' own random/oracle episodes" in result.output and "nothing recorded" in result.output


@pytest.mark.parametrize("value, stored", [("gzip", zipfile.ZIP_DEFLATED), ("none", zipfile.ZIP_STORED)])
def test_export_cpl_takes_the_one_compression_option(files, tmp_path, value, stored):
    out = tmp_path / "c.npz"
    result = runner.invoke(app, ["export", "cpl", str(files.labels_path), "--compression", value, "--out", str(out)])
    assert result.exit_code == 0, result.output
    with zipfile.ZipFile(out) as z:
        assert {i.compress_type for i in z.infolist()} == {stored}


def test_export_cpl_refuses_a_compression_an_npz_cannot_hold(files, tmp_path):
    result = runner.invoke(app, ["export", "cpl", str(files.labels_path), "--compression", "lzf", "--out",
                                 str(tmp_path / "c.npz")])
    assert result.exit_code == 2 and result.output.startswith("error: --compression lzf"), result.output
    assert "--compress" not in runner.invoke(app, ["export", "cpl", "--help"], env={"COLUMNS": "200"}).output.replace(
        "--compression", "")
    assert list(tmp_path.iterdir()) == []


def test_oracle_train_names_its_environment_with_one_option(tmp_path):
    for flag in ("--env", "--task"):  # the same option: the same check of the name
        result = runner.invoke(app, ["oracle", "train", flag, "Pendulm-v1", "--steps", "10", "--out", str(tmp_path / "r")])
        assert result.exit_code == 2 and "did you mean Pendulum-v1" in result.output, result.output
    result = runner.invoke(app, ["oracle", "train", "--env", "Pendulum-v1", "--task", "Pendulum-v1", "--out",
                                 str(tmp_path / "r")])
    assert result.exit_code == 2 and "no step budget" in result.output, result.output  # the same name twice is one
    assert not (tmp_path / "r").exists()


def test_plain_progress_says_a_line_every_tenth_and_every_30_seconds():
    now = [0.0]
    buffer = io.StringIO()
    bar = PlainProgress(Console(file=buffer, width=200), clock=lambda: now[0])
    task = bar.add_task("record (episodes)", total=20, rate="")
    for done in range(1, 21):
        now[0] += 1.0
        bar.update(task, completed=done, rate=f"{done * 10} steps/s")
    lines = buffer.getvalue().splitlines()
    assert lines[0] == "record (episodes): 2 of 20 (10%), 2 s; 20 steps/s"
    assert lines[-1] == "record (episodes): 20 of 20 (100%), 20 s; 200 steps/s" and len(lines) == 10
    other = bar.add_task("critic pass (states)", total=None)
    now[0] += 31.0
    bar.update(other, completed=7)  # no total: a line every 30 s
    bar.stop()  # nothing moved since: no repeated line
    assert buffer.getvalue().splitlines()[10:] == ["critic pass (states): 7, 31 s"]


def test_progress_bar_is_rich_on_a_terminal_and_plain_elsewhere():
    assert isinstance(progress_bar(console=Console(file=io.StringIO(), force_terminal=True)), Progress)
    assert isinstance(progress_bar(console=Console(file=io.StringIO())), PlainProgress)


def test_record_without_a_terminal_prints_progress_lines(tmp_path):
    result = runner.invoke(app, ["record", "--env", "Pendulum-v1", "--policy", "random", "--episodes", "3",
                                 "--max-episode-steps", "20", "--num-envs", "1", "--out", str(tmp_path / "r.h5")])
    assert result.exit_code == 0, result.output
    lines = [x for x in result.output.splitlines() if x.startswith("record (episodes): ")]
    assert lines and lines[-1].startswith("record (episodes): 3 of 3 (100%)"), result.output


@pytest.mark.parametrize("argv", [[], ["export"], ["oracle"]])
def test_a_group_without_a_command_shows_its_help_and_no_empty_error_line(argv):
    result = runner.invoke(app, argv, env={"COLUMNS": "80"})
    assert result.exit_code == 2
    assert "Usage: " in result.output and "Commands" in result.output
    assert not [line for line in result.output.splitlines() if line.startswith("error:")], result.output
