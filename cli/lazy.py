"""The root command group, whose commands are imported when they run, not when ``pplkit --help`` lists them.

Each command's module (``cli/record.py`` …) imports its stage's config, and through it numpy,
h5py and so on; some import torch. ``pplkit --help`` needs only each command's name and the
first line of its help, so :class:`LazyGroup` lists them from a table (:class:`LazyCommand`:
name, module, that line) and imports a command's module only when the command is resolved —
run, or asked for its own ``--help``. Code that reads ``group.commands[name]`` (tests walking
the command tree) gets the real command, imported then.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Iterator, MutableMapping
from typing import Any

import typer
from typer.core import TyperCommand

from pplkit.cli.errors import PplkitGroup
from pplkit.cli.help import tidy_help


@dataclasses.dataclass(frozen=True)
class LazyCommand:
    """A command of the root group: its name, the module whose ``register(app)`` adds it, and its help line."""

    name: str
    module: str
    help: str


def load_command(entry: LazyCommand) -> Any:
    """The click command ``entry`` names: its module imported, registered on a Typer of its own, converted."""
    module = importlib.import_module(entry.module)
    holder = typer.Typer()
    module.register(holder)
    command = typer.main.get_group(holder).commands[entry.name]
    tidy_help(command)
    return command


class LazyCommands(MutableMapping[str, Any]):
    """``name → command`` of a :class:`LazyGroup`: a listed command is imported on first access."""

    def __init__(self, loaded: dict[str, Any], table: tuple[LazyCommand, ...]) -> None:
        self._loaded = dict(loaded)
        self._table = {entry.name: entry for entry in table}

    def loaded(self) -> list[Any]:
        """The commands imported so far (no import)."""
        return list(self._loaded.values())

    def peek(self, name: str) -> Any:
        """The command if imported, else a stand-in that carries only its name and help line (no import)."""
        if name in self._loaded:
            return self._loaded[name]
        entry = self._table.get(name)
        return None if entry is None else TyperCommand(name=entry.name, callback=None, help=entry.help)

    def __getitem__(self, name: str) -> Any:
        if name not in self._loaded:
            if name not in self._table:
                raise KeyError(name)
            self._loaded[name] = load_command(self._table[name])
        return self._loaded[name]

    def __setitem__(self, name: str, command: Any) -> None:
        self._loaded[name] = command

    def __delitem__(self, name: str) -> None:
        self._loaded.pop(name, None)
        self._table.pop(name, None)

    def __iter__(self) -> Iterator[str]:
        return iter(dict.fromkeys([*self._table, *self._loaded]))

    def __len__(self) -> int:
        return len(set(self._table) | set(self._loaded))


class LazyGroup(PplkitGroup):
    """:class:`~pplkit.cli.errors.PplkitGroup` whose commands come from :attr:`table`, imported when resolved."""

    table: tuple[LazyCommand, ...] = ()

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.commands = LazyCommands(dict(self.commands), self.table)  # type: ignore[assignment]

    def list_commands(self, ctx: Any) -> list[str]:
        return list(self.commands)  # the names, in table order (no import)

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        # Listing (``pplkit --help``) reads only the name and help line: no import.
        return self.commands.peek(cmd_name)  # type: ignore[attr-defined]

    def resolve_command(self, ctx: Any, args: list[str]) -> Any:
        if args and args[0] in self.commands:
            self.commands[args[0]]  # noqa: B018 - import it: the command is about to run (or show its help)
        return super().resolve_command(ctx, args)


__all__ = ["LazyCommand", "LazyCommands", "LazyGroup", "load_command"]
