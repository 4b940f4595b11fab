"""How ``--help`` reads in an 80-column terminal: whole flag names, paragraphs that wrap, plain usage.

Typer's own layout gives each option row seven columns (required mark, long flags, short flags,
``--no-…`` flags, short ``--no`` flags, type, help). At 80 columns the help column takes the
width, the flag column is cut (``--learning-star…``) and the ``--no-…`` column stays empty for
most rows. :func:`print_options_panel` lays a row out in three: the required mark; the flags
(``--out, -o``), the type after them, the off flag of an on/off option on a second line, in a
column as wide as its longest name; the help, which wraps in what is left. :func:`install`
puts it in place of Typer's (``typer.rich_utils`` is pinned with Typer's minor version in
setup.cfg; ``tests/test_cli_help80.py`` renders every command at 80 columns and fails if a
name is cut).

:func:`tidy_help` prepares a command (and every subcommand imported so far): help paragraphs
written over several lines in a docstring become one paragraph each, which the terminal
wraps (Typer's rich mode keeps their line breaks); a default said in prose (``(default: the
run's)``) is said as Typer says its own, ``[default: …]`` at the end
(:func:`pplkit.cli.options.default_text`); on/off flags show no type; arguments show as
``LABELS`` in the usage line (Typer 0.29 writes ``{labels}``).
"""

from __future__ import annotations

import re
import types
from typing import Any

from rich.panel import Panel
from rich.table import Table
from rich.text import Text
from typer import rich_utils
from typer.core import TyperArgument

from pplkit.cli.options import default_text

HELP_OPTION_NAMES = ["-h", "--help"]
# A flag name with its type stays on one line up to this share of the width; past it the type
# goes on the next line, so that one long name does not take the help column's width.
_NAME_SHARE = 0.34


class _Argument(TyperArgument):
    """An argument shown as ``NAME`` (``[NAME]`` when optional, ``NAME...`` when repeated) in usage and help."""

    def _display(self) -> str:
        return self.metavar if self.metavar is not None else (self.name or "").upper()

    def _usage_display_name(self) -> str:
        name = self._display() if self.required else f"[{self._display()}]"
        return name + ("..." if self.nargs != 1 else "")

    def _rich_display_name(self) -> str:
        return self._display() + ("..." if self.nargs != 1 and self.metavar is None else "")


def _join_lines(text: str | None) -> str | None:
    """Each paragraph on one line (blank lines kept between them); a ``\\b`` paragraph keeps its lines."""
    if not text:
        return text
    paragraphs = re.split(r"\n\s*\n", text.strip())
    return "\n\n".join(p if p.startswith("\b") else " ".join(line.strip() for line in p.splitlines())
                       for p in paragraphs)


def tidy_help(command: Any) -> None:
    """Prepare ``command``'s help, and that of every subcommand imported so far, for :func:`print_options_panel`."""
    command.help = _join_lines(command.help)
    # click (Typer's own copy) makes the -h/--help option once per command, on first use, from the
    # context's help_option_names alone: make it now to reach it
    help_option = command.get_help_option(types.SimpleNamespace(help_option_names=HELP_OPTION_NAMES))
    for param in [*getattr(command, "params", []), *([help_option] if help_option is not None else [])]:
        if getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""  # Typer prints <bool> for on/off flags
        if type(param) is TyperArgument:
            param.__class__ = _Argument
        if getattr(param, "help", None):
            said = default_text(_join_lines(param.help) or "")
            if said != param.help and "[default: " in said:
                param.show_default = False  # said once, in the text
            param.help = said
    subcommands = getattr(command, "commands", {})
    # a lazy group's (pplkit.cli.lazy): only those imported so far; each is tidied as it is imported
    for sub in subcommands.loaded() if hasattr(subcommands, "loaded") else subcommands.values():
        tidy_help(sub)


def _names(param: Any, ctx: Any, limit: int) -> Text:
    """The flags of ``param`` with its type after them, and an on/off option's off flag on a line of its own."""
    if isinstance(param, TyperArgument):
        first, off = param._rich_display_name(), []
    else:
        longs = [o for o in param.opts if o.startswith("--")]
        first = ", ".join(longs + [o for o in param.opts if not o.startswith("--")])
        off = list(param.secondary_opts)
    kind = param.display_type_rich(ctx=ctx) or ""
    ranged = param._get_number_range_help_str()
    if ranged:
        kind += rich_utils.RANGE_STRING.format(ranged)
    text = rich_utils.highlighter(Text(first))
    if kind:
        text.append("\n" if len(first) + 1 + len(kind) > limit else " ")
        text.append(kind, style=rich_utils.STYLE_TYPES)
    for name in off:
        text.append("\n")
        text.append(rich_utils.negative_highlighter(Text(name)))
    return text


def print_options_panel(*, name: str, params: list[Any], ctx: Any, markup_mode: Any, console: Any) -> None:
    """One panel of ``--help`` (Options, Arguments, …) in three columns: required mark, names, help."""
    if not params:
        return
    limit = max(16, int(console.width * _NAME_SHARE))
    required = any(p.required for p in params)
    rows = []
    for param in params:
        mark = Text(rich_utils.REQUIRED_SHORT_STRING, style=rich_utils.STYLE_REQUIRED_SHORT) if param.required else Text("")
        help_text = rich_utils._get_parameter_help(param=param, ctx=ctx, markup_mode=markup_mode)
        rows.append(([mark] if required else []) + [_names(param, ctx, limit), help_text])
    width = max(max(len(line) for line in row[-2].plain.split("\n")) for row in rows)
    table = Table(show_header=False, expand=True, box=None, pad_edge=False, padding=(0, 1), highlight=True)
    if required:
        table.add_column(width=1, no_wrap=True)
    table.add_column(min_width=min(width, limit + 8), max_width=limit + 8, no_wrap=False, overflow="fold")
    table.add_column(ratio=1, overflow="fold")
    for row in rows:
        table.add_row(*row)
    console.print(Panel(table, border_style=rich_utils.STYLE_OPTIONS_PANEL_BORDER, title=name,
                        title_align=rich_utils.ALIGN_OPTIONS_PANEL))


def install() -> None:
    """Use :func:`print_options_panel` for every ``--help`` of this process (idempotent)."""
    rich_utils._print_options_panel = print_options_panel


__all__ = ["HELP_OPTION_NAMES", "install", "print_options_panel", "tidy_help"]
