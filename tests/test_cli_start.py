"""``pplkit --help`` and every command's ``--help`` start without torch, Stable-Baselines3 or gymnasium.

Each check runs in a fresh interpreter (a module imported once stays in ``sys.modules``) and
reads which heavy modules the help imported. The root group lists commands from a table
(:data:`pplkit.cli.app.COMMANDS`) and imports a command's module only when it is resolved.
"""

from __future__ import annotations

import json
import subprocess
import sys

import typer

from pplkit.cli.app import COMMANDS, app
from tests.test_cli_help import command_tree

HEAVY = ("torch", "stable_baselines3", "gymnasium", "metaworld", "mujoco", "matplotlib")

_PROBE = """
import json, sys
from typer.testing import CliRunner
from pplkit.cli.app import app
seen = {}
for path in json.loads(sys.argv[1]):
    result = CliRunner().invoke(app, [*path.split(), "--help"], env={"COLUMNS": "80"})
    assert result.exit_code == 0, (path, result.output)
    seen[path] = sorted(m for m in json.loads(sys.argv[2]) if m in sys.modules)
print(json.dumps(seen))
"""


def _imported_by_help(paths: list[str]) -> dict[str, list[str]]:
    """``path → heavy modules in sys.modules after its --help`` (cumulative, in order), in a fresh interpreter."""
    out = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(paths), json.dumps(HEAVY)], capture_output=True,
                         text=True, timeout=300, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _module_of(path: str) -> str:
    return next(c.module for c in COMMANDS if c.name == path.split()[0])


def test_root_help_imports_no_command_module_at_all():
    out = subprocess.run([sys.executable, "-c", "import sys\nfrom typer.testing import CliRunner\n"
                          "from pplkit.cli.app import app\nr = CliRunner().invoke(app, ['--help'])\n"
                          "assert r.exit_code == 0 and 'record' in r.output, r.output\n"
                          "print(sorted(m for m in sys.modules if m.startswith('pplkit.cli.') or m in "
                          "('numpy', 'h5py', 'torch', 'gymnasium', 'stable_baselines3')))"],
                         capture_output=True, text=True, timeout=120, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[0] == str(sorted(["pplkit.cli.app", "pplkit.cli.errors", "pplkit.cli.help",
                                                   "pplkit.cli.interrupt", "pplkit.cli.lazy", "pplkit.cli.options"]))


def test_every_command_help_imports_no_heavy_module():
    paths = sorted(command_tree())
    seen = _imported_by_help(paths)
    first_heavy = next(((p, mods) for p, mods in seen.items() if mods), None)
    assert first_heavy is None, f"pplkit {first_heavy[0]} --help imported {first_heavy[1]}"
    assert len(seen) == len(paths) >= 14
    # every command module is among them: label/plot and the oracle group's subcommands included
    assert {_module_of(p) for p in paths} == {c.module for c in COMMANDS}, paths


def test_the_root_table_lists_each_command_with_its_own_help_line():
    root = typer.main.get_command(app)
    assert [c.name for c in COMMANDS] == list(root.commands)
    for entry in COMMANDS:
        real = root.commands[entry.name]  # imported here
        assert entry.help == (real.help or "").split("\n\n")[0], entry.name


def test_a_lazily_listed_command_runs_and_errors_as_before(tmp_path):
    from typer.testing import CliRunner

    result = CliRunner().invoke(app, ["info", str(tmp_path / "missing.h5")])
    assert result.exit_code == 2 and result.output.startswith("error: "), result.output
    result = CliRunner().invoke(app, ["nosuch"])
    assert result.exit_code == 2 and "No such command 'nosuch'" in result.output
