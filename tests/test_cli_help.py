"""Every command's --help: an Example line, and a snapshot of the command tree and options.

Typer's internals moved between its 0.2x releases (hence the pin in setup.cfg); the snapshot catches a change of
the CLI's surface — a renamed option or a lost command — whatever its cause. After an
intended change, regenerate with ``PPLKIT_UPDATE_SNAPSHOTS=1 pytest tests/test_cli_help.py``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from pplkit.cli.app import app

SNAPSHOT = Path(__file__).parent / "snapshots" / "cli_help.json"
runner = CliRunner()


def command_tree() -> dict[str, list[str]]:
    """``command path → sorted option flags`` for every command of the app."""
    root = typer.main.get_command(app)
    tree: dict[str, list[str]] = {}

    def walk(cmd, path: list[str]) -> None:
        subcommands = getattr(cmd, "commands", None)
        if subcommands:
            for name, sub in sorted(subcommands.items()):
                walk(sub, path + [name])
            return
        flags = sorted(opt for p in cmd.params for opt in getattr(p, "opts", []) if opt.startswith("-"))
        args = [p.name for p in cmd.params if not any(o.startswith("-") for o in getattr(p, "opts", []))]
        tree[" ".join(path)] = flags + [f"<{a}>" for a in args]

    walk(root, [])
    return tree


def test_cli_surface_matches_snapshot():
    tree = command_tree()
    if os.environ.get("PPLKIT_UPDATE_SNAPSHOTS") == "1":
        SNAPSHOT.write_text(json.dumps(tree, indent=2, sort_keys=True) + "\n")
    assert tree == json.loads(SNAPSHOT.read_text())
    groups = {path.split()[0] for path in tree}
    assert {"oracle", "record", "label", "export", "info", "validate", "build"} <= groups


@pytest.mark.parametrize("path", sorted(command_tree()))
def test_every_command_help_has_an_example(path):
    result = runner.invoke(app, path.split() + ["--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "Example: pplkit" in result.output, f"pplkit {path} --help has no example"
    assert "<bool>" not in result.output, f"pplkit {path} --help shows a type for an on/off flag"
