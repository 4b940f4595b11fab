"""Every ``--help`` read in an 80-column terminal: whole flag names, nothing wider, paragraphs that wrap.

The layout is :mod:`pplkit.cli.help`'s (options in three columns, paragraphs joined), the
defaults :func:`pplkit.cli.options.default_text`'s (``[default: …]``, one way).
"""

from __future__ import annotations

import re

import pytest
import typer
from rich.cells import cell_len
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.cli.options import default_text
from tests.test_cli_help import command_tree

runner = CliRunner()
WIDTH = 80
PATHS = ["", "oracle", "export", *sorted(command_tree())]


def _command(path: str):
    cmd = typer.main.get_command(app)
    for name in path.split():
        cmd = cmd.commands[name]
    return cmd


def _help(path: str) -> str:
    result = runner.invoke(app, [*path.split(), "--help"], env={"COLUMNS": str(WIDTH)})
    assert result.exit_code == 0, result.output
    return result.output


@pytest.mark.parametrize("path", PATHS)
def test_help_fits_80_columns_with_every_flag_whole(path):
    text = _help(path)
    wide = [line for line in text.splitlines() if cell_len(line) > WIDTH]
    assert not wide, wide
    assert not re.search(r"--[\w-]*…", text), "a flag name is cut"
    for param in _command(path).params:
        for flag in [*param.opts, *getattr(param, "secondary_opts", [])]:
            if flag.startswith("-"):
                assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", text), f"{flag} is not shown whole"
    usage = next(line for line in text.splitlines() if "Usage:" in line)
    assert "{" not in usage and "}" not in usage, usage


@pytest.mark.parametrize("path", PATHS)
def test_defaults_are_said_one_way(path):
    text = " ".join(_help(path).split())
    text = re.sub(r"[│╭╮╰╯─]", " ", text)
    assert not re.search(r"\((?:default|Default)\b", text), "a default said as (default …)"
    assert not re.search(r"[;.] [Dd]efault: ", text), "a default said as '; default: …'"
    assert "none (default)" not in text


def test_help_paragraphs_wrap_at_the_width_not_at_the_docstring_line_breaks():
    text = _help("oracle train")
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip().startswith("A checkpoint is saved"))
    block = []
    for line in lines[start:]:
        if not line.strip():
            break
        block.append(line.strip())
    assert block[-1].endswith("--oracle-bar."), block
    for line, following in zip(block, block[1:]):  # a line ends only where the next word would not fit
        assert cell_len(line) + 1 + cell_len(following.split()[0]) > WIDTH - 2, (line, following)
    assert "stops at its first success. At the end the candidates" in " ".join(block)


def test_a_flag_and_its_type_stay_beside_the_help_column():
    text = _help("oracle train")
    row = next(line for line in text.splitlines() if "--learning-starts" in line)
    assert "<int>" in row and "Random-action steps before learning" in row and "[default: 100]" in " ".join(text.split())
    record = _help("record")
    assert re.search(r"--policy, --policies", record) and re.search(r"--sim-state\s.*\n.*--no-sim-state", record)


@pytest.mark.parametrize("text, default, said", [
    ("Seed of every random draw.", 0, "Seed of every random draw. \\[default: 0]"),
    ("σ of the scripted expert (default 0.3, CPL's).", None, "σ of the scripted expert. \\[default: 0.3, CPL's]"),
    ("Minibatch size [256].", 256, "Minibatch size. \\[default: 256]"),
    ("HDF5 compression: none (default), gzip or lzf.", None, "HDF5 compression: none, gzip or lzf. \\[default: none]"),
    ("Do not draw the goal site; default: drawn.", False, "Do not draw the goal site. \\[default: drawn]"),
    ("Steps the tail averages (default round(1/(1 − γ))).", None, "Steps the tail averages. \\[default: round(1/(1 − γ))]"),
    ("Episodes per policy.", None, "Episodes per policy."),
    ("Hidden sizes.", (256, 256), "Hidden sizes. \\[default: 256,256]"),
])
def test_default_text_says_a_default_as_typer_does(text, default, said):
    assert default_text(text, default) == said
    assert default_text(said, default) == said  # said once
