"""Wrong invocations of every command: exit 2, exactly one `error:` line, no traceback, no output.

Each row is a command line (``{name}`` placeholders are real input files made once, ``{out}``
a fresh, empty output folder) and a fragment the ``error:`` line must contain, so the message
names the input that is wrong. After the call the output folder must still be empty and the
inputs unchanged.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pplkit.cli.app import app
from tests.fixtures_zoo import record_and_label, run_cli

pytestmark = pytest.mark.slow  # 72 command lines through the CLI, several recording or training

runner = CliRunner()

RECORD = ["--zoo", "{zoo}", "--policies", "0.2", "--episodes", "1", "--max-episode-steps", "10"]
LABEL = ["{rollouts}", "--score", "reward", "--segments", "4", "--segment-length", "4"]

CASES = [
    # oracle train / eval / show
    (["oracle", "train", "--out", "{out}/run"], "no environment given"),
    (["oracle", "train", "--env", "Pendulum-v1", "--out", "{out}/run"], "no step budget"),
    (["oracle", "train", "--task", "Pendulm-v1", "--steps", "100", "--out", "{out}/run"], "did you mean Pendulum-v1"),
    (["oracle", "train", "--env", "Pendulm-v1", "--steps", "100", "--out", "{out}/run"], "did you mean Pendulum-v1"),
    (["oracle", "train", "--env", "Pendulum-v1", "--task", "button-press-v3", "--steps", "9", "--out", "{out}/r"],
     "two environments given"),
    (["oracle", "train", "--env", "Pendulum-v1", "--steps", "lots", "--out", "{out}/run"], "Invalid value for '--steps'"),
    (["oracle", "eval", "{out}/missing"], "does not exist"),
    (["oracle", "eval", "{zoo}", "--episodes", "0"], "--episodes must be positive"),
    (["oracle", "eval", "{zoo}", "--policy", "sr0.99"], "no policy 'sr0.99'"),
    (["oracle", "eval", "{text}"], "is not a checkpoint (not a zip) nor a zoo"),
    (["oracle", "show", "{out}/missing"], "does not exist"),
    (["oracle", "show", "{zoo}", "--policy", "nope"], "no policy 'nope'"),
    # record
    (["record", "--zoo", "{zoo}", "--policies", "0.2", "--episodes", "1"], "Missing option '--out'"),
    (["record", "--policies", "0.5", "--episodes", "1", "--out", "{out}/r.h5"], "needs a zoo"),
    (["record", *RECORD[:3], "nope", *RECORD[4:], "--out", "{out}/r.h5"], "no policy 'nope'"),
    (["record", "--zoo", "{zoo}", "--policies", "0.2", "--episodes", "0", "--out", "{out}/r.h5"], "--episodes"),
    (["record", "--zoo", "{zoo}", "--policies", "0.2", "--episodes", "1", "--steps", "5", "--out", "{out}/r.h5"], "--steps"),
    (["record", *RECORD, "--kind", "greedy", "--out", "{out}/r.h5"], "--kind must be one of sac, gaussian-noise, "
     "random, deterministic, scripted, got 'greedy'"),
    (["record", *RECORD, "--noise", "0.3", "--out", "{out}/r.h5"], "--noise applies to --kind gaussian-noise"),
    (["record", "--zoo", "{out}/nozoo", "--policies", "0.2", "--episodes", "1", "--out", "{out}/r.h5"], "does not exist"),
    (["record", "--policies", "random", "--env", "Nope-v9", "--episodes", "1", "--out", "{out}/r.h5"], "unknown environment"),
    (["record", *RECORD, "--out", "{out}/no/such/folder/r.h5"], "does not exist"),
    (["record", *RECORD, "--num-envs", "0", "--out", "{out}/r.h5"], "--num-envs"),
    (["record", *RECORD, "--compression", "zstd", "--out", "{out}/r.h5"], "--compression must be one of none, gzip, lzf, got 'zstd'"),
    (["record", *RECORD, "--out", "{out}"], "is a folder"),
    (["record", "--zoo", "{zoo}", "--policies", "0.2", "--episodes", "many", "--out", "{out}/r.h5"], "Invalid value for '--episodes'"),
    # label
    (["label", "{out}/missing.h5", "--score", "reward", "--out", "{out}/l.h5"], "does not exist"),
    (["label", "{labels}", "--score", "reward", "--out", "{out}/l.h5"], "is a labels file"),
    (["label", "{rollouts}", "--score", "advantage", "--out", "{out}/l.h5"], "need an oracle"),
    (["label", "{rollouts}", "--score", "happiness", "--out", "{out}/l.h5"], "happiness"),
    (["label", "{rollouts}", "--score", "reward", "--segment-length", "10000", "--out", "{out}/l.h5"], "10000"),
    (["label", *LABEL, "--pairing", "triangular", "--out", "{out}/l.h5"], "--pairing must be one of dense, sparse, got 'triangular'"),
    (["label", "{rollouts}", "--score", "reward", "--segments", "1", "--out", "{out}/l.h5"], "--segments must be ≥ 2, got 1"),
    (["label", *LABEL, "--policy-labels", "maybe", "--out", "{out}/l.h5"], "maybe"),
    (["label", *LABEL, "--policy-shares", "nobody=1.0", "--out", "{out}/l.h5"], "nobody"),
    (["label", "{rollouts}", "--oracle", "{out}/nozoo", "--score", "advantage", "--out", "{out}/l.h5"], "does not exist"),
    (["label", *LABEL, "--gamma", "1.5", "--out", "{out}/l.h5"], "--gamma must be in (0, 1], got 1.5"),
    (["label", "{text}", "--score", "reward", "--out", "{out}/l.h5"], "not an HDF5 file"),
    (["label", *LABEL], "Missing option '--out'"),
    # plot
    (["plot", "{out}/missing.h5", "--out", "{out}/plots"], "does not exist"),
    (["plot", "{labels}", "--out", "{out}/plots", "--bins", "0"], "--bins must be in (0, 10000], got 0"),
    (["plot", "{rollouts}", "--out", "{out}/plots"], "is a rollouts file"),
    # export
    (["export", "hdf5", "{rollouts}", "{out}/d.h5"], "exporting needs labels"),
    (["export", "hdf5", "{labels}", "{out}/d.h5", "--compression", "zstd"], "--compression must be one of none, gzip, lzf, got 'zstd'"),
    (["export", "hdf5", "{labels}", "{out}/no/such/d.h5"], "does not exist"),
    (["export", "hdf5", "{labels}", "{out}/d.h5", "--rollouts", "{out}/missing.h5"], "does not exist"),
    (["export", "hdf5", "{labels}", "{out}/d.h5", "--rollouts", "{other_rollouts}"], "content checksum"),
    (["export", "hdf5", "{labels}", "{out}/d.h5", "--reference-episodes", "0"], "--reference-episodes"),
    (["export", "minari", "{labels}", "../escape-v0", "--root", "{out}/m"], "unsafe Minari dataset id"),
    (["export", "minari", "{labels}", "/abs/path-v0", "--root", "{out}/m"], "unsafe Minari dataset id"),
    (["export", "minari", "{labels}", "no-version", "--root", "{out}/m"], "malformed Minari dataset id"),
    (["export", "cpl", "{labels}", "{out}/c.npz", "--layout", "rows"], "--layout must be one of pairs, segments, got 'rows'"),
    (["export", "cpl", "{truncated}", "{out}/c.npz"], "truncated"),
    (["export", "pt", "{labels}", "{out}/p.pkl"], "'.pkl'"),
    (["export", "parquet", "{labels}", "{out}/x"], "No such command 'parquet'"),
    # build
    (["build", "{out}/missing.toml"], "no recipe"),
    (["build"], "no recipe given"),
    (["build", "{bad_toml}", "--out", "{out}/b"], "is not valid TOML"),
    (["build", "{recipe}", "--only", "deploy", "--out", "{out}/b"], "unknown stage 'deploy'"),
    # info / validate / the root
    (["info", "{out}/missing.h5"], "does not exist"),
    (["info", "{text}"], "not an HDF5 file"),
    (["info", "{truncated}"], "truncated"),
    (["validate", "{out}/missing.h5"], "failed validation"),
    (["validate", "{truncated}"], "failed validation"),
    (["validate"], "Missing argument"),
    (["frobnicate"], "No such command 'frobnicate'"),
    (["record", "--bogus-option"], "No such option: --bogus-option"),
    # outputs that are inputs, sizes that cannot fit (issue #13; more in tests/test_bad_input.py)
    (["export", "hdf5", "{labels}", "{labels}"], "would overwrite the labels file"),
    (["export", "hdf5", "{labels}", "{rollouts}"], "would overwrite the rollouts file the labels were made from"),
    (["label", *LABEL, "--out", "{rollouts}"], "would overwrite the rollouts file"),
    # render (no backend needed: each is refused before rendering; more in tests/test_render_rollouts.py)
    (["render", "{rollouts}", "--out", "{out}/i.h5"], "has no simulator states (steps/sim_state)"),
    (["render", "{labels}", "--out", "{out}/i.h5"], "is a labels file"),
    (["render", "{rollouts}", "--out", "{rollouts}"], "would overwrite the rollouts file it renders"),
    (["render", "{rollouts}", "--size", "0", "--out", "{out}/i.h5"], "--size must be in [1, 1024], got 0"),
    (["render", "{rollouts}", "--labels", "{out}/missing.h5", "--out", "{out}/i.h5"], "has no simulator states"),
    (["render", "{out}/missing.h5", "--out", "{out}/i.h5"], "does not exist"),
    (["record", "--zoo", "{zoo}", "--policies", "0.2", "--episodes", "1000000000000", "--out", "{out}/r.h5"], "of memory"),
    (["oracle", "train", "--env", "Pendulum-v1", "--steps", "1000", "--buffer-size", "1000000000000", "--out", "{out}/run"],
     "replay buffer"),
]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad-cli-inputs")
    record = ["--policies", "0.2,oracle", "--episodes", "2", "--max-episode-steps", "20"]
    record_and_label(folder, [*record, "--seed", "0"], ["--score", "reward", "--segments", "6", "--segment-length", "4"])
    run_cli(["record", "--zoo", str(folder / "zoo"), *record, "--seed", "1", "--out", str(folder / "other_rollouts.h5")])
    (folder / "text.txt").write_text("not a pplkit file\n")
    raw = (folder / "labels.h5").read_bytes()
    (folder / "truncated.h5").write_bytes(raw[: len(raw) // 2])
    (folder / "bad.toml").write_text("[recipe\nname = 'x'\n")
    (folder / "recipe.toml").write_text(
        f"[recipe]\nname='r'\nenv='Pendulum-v1'\n[oracle]\nzoo='{folder / 'zoo'}'\n[record]\npolicies=['0.2']\nepisodes=1\n"
        "[label]\nscores=['reward']\nsegments=4\nsegment_length=4\n")
    return folder


def digest_tree(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_the_table_covers_every_command():
    assert len(CASES) >= 30
    commands = {" ".join(argv[:2]) if argv[0] in ("oracle", "export") else argv[0] for argv, _ in CASES}
    assert {"oracle train", "oracle eval", "oracle show", "record", "label", "render", "plot", "export hdf5", "export minari",
            "export cpl", "export pt", "build", "info", "validate"} <= commands


@pytest.mark.parametrize("argv, fragment", CASES, ids=[" ".join(a)[:60] for a, _ in CASES])
def test_wrong_invocation(inputs, tmp_path, argv, fragment):
    if "minari" in argv:
        pytest.importorskip("minari")
    out = tmp_path / "out"
    out.mkdir()
    names = {p.stem: str(p) for p in inputs.iterdir()}
    names.update(text=str(inputs / "text.txt"), bad_toml=str(inputs / "bad.toml"), out=str(out))
    before = digest_tree(inputs)
    result = runner.invoke(app, [a.format(**names) for a in argv], env={"COLUMNS": "200"})
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert result.exit_code == 2, result.output
    assert len(errors) == 1, result.output
    assert fragment in errors[0], errors[0]
    assert "Traceback" not in result.output and "internal error" not in errors[0]
    assert sorted(p.name for p in out.rglob("*")) == [], "an output was created"
    assert digest_tree(inputs) == before, "an input changed"
    shutil.rmtree(out)
