"""Command-line options generated from a stage's option schema (:mod:`pplkit.options`).

:func:`with_config_options` adds one ``--flag`` per declared field of a config dataclass to
a Typer command, with the field's help text; every generated option defaults to ``None``
(not given), so a command can layer the command line over a config file or a stored run.
The command receives the given values as one dict, checked by the same
:func:`pplkit.options.options_from_mapping` a recipe goes through. :func:`command_line`
writes the canonical command line back from such a dict (for provenance).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import re
import shlex
from collections.abc import Callable
from typing import Any

import typer

from pplkit.options import OptionField, option_fields


def _cli_type(field: OptionField) -> Any:
    """What Typer parses the option as: a list is the flag repeated (each may be a comma list), a
    table one text, a number with its own parser (``--kl-log-std-min none``) one text too; the
    schema converts and checks them."""
    if field.kind is tuple:
        return list[str] | None
    if field.kind is dict or (field.info.parse is not None and field.kind in (int, float)):
        return str | None  # its own parser reads the text (a number, or a word such as none)
    return field.kind | None


_PROSE_DEFAULT = re.compile(r"\s*\((?:default:?|defaults? to)\s+((?:[^()]|\((?:[^()]|\([^()]*\))*\))*)\)")
_TAIL_DEFAULT = re.compile(r"[;.]\s*[Dd]efault:?\s+([^()]+?)\.?$")
_INNER_DEFAULT = re.compile(r";\s*default:?\s+([^()]+)(?=\)\.?$)")
_BRACKET_DEFAULT = re.compile(r"\s*\[([^\[\]]+)\]\.?$")
_NONE_DEFAULT = re.compile(r"\bnone \(default\)")
_SAID = re.compile(r"\\\[default: [^\]]*\]$")


def shown_default(value: Any) -> str:
    """A default as ``--help`` shows it: ``0.3``, ``256,256`` (a list as its comma form)."""
    return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value) if isinstance(value, tuple) \
        else (f"{value:g}" if isinstance(value, float) else str(value))


def default_text(text: str, default: Any = None) -> str:
    """``text`` with its default said one way, Typer's: ``… [default: X]`` at the end (markup-escaped).

    Schema help texts say a default in prose where it is computed or explained — ``(default 0.3,
    CPL's)``, ``…; default: drawn``, ``[256,256]``, ``none (default), gzip or lzf`` — and the
    declared default, if any, is otherwise appended: each becomes ``[default: …]`` at the end.
    """
    said: str | None = None
    if _SAID.search(text):
        return text  # said already
    if _NONE_DEFAULT.search(text):
        text, said = _NONE_DEFAULT.sub("none", text), "none"
    elif (m := _PROSE_DEFAULT.search(text)) is not None:
        text, said = (text[:m.start()] + text[m.end():]).strip(), m.group(1).strip()
    elif (m := _BRACKET_DEFAULT.search(text)) is not None:
        text, said = text[:m.start()], m.group(1).strip()
    elif (m := _TAIL_DEFAULT.search(text)) is not None:
        text, said = text[:m.start()], m.group(1).strip()
    elif (m := _INNER_DEFAULT.search(text)) is not None:
        text, said = text[:m.start()] + text[m.end():], m.group(1).strip()
    elif default is not None and default is not dataclasses.MISSING and not isinstance(default, bool):
        said = shown_default(default)
    if said is None:
        return text
    text = text.rstrip()
    # "\\[": Typer reads help as rich markup, where a bare [default: …] is a style tag and vanishes
    return f"{text if text.endswith(('.', ')', ']')) else text + '.'} \\[default: {said}]"


def _help(field: OptionField) -> str:
    """The field's help, its default said as ``[default: …]`` (:func:`default_text`)."""
    return default_text(field.info.help, field.default)


def _flags(field: OptionField) -> tuple[str, ...]:
    flag = field.info.flags(field.name)
    if field.kind is bool:
        off = field.info.off_flag or "--no-" + flag.removeprefix("--")
        return (f"{flag}/{off}",)
    return (flag, *field.info.extra_flags)


def with_config_options(cls: type, *, values: str = "options", only: tuple[str, ...] | None = None,
                        helps: dict[str, str] | None = None) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a Typer command so that it also takes every CLI option of ``cls`` (or those named in ``only``).

    ``helps`` replaces the help text of some fields for this command (``export cpl``'s
    ``--compression`` is the npz's, not HDF5's).

    The command's own parameters stay first (in their order); the generated ones follow in
    field order. The command is called with ``values`` = ``{name: value}`` of the generated
    options that were given (``None`` = not given), unchecked: pass them through
    :func:`pplkit.options.options_from_mapping`.
    """
    fields = [f for f in option_fields(cls) if f.info.cli and (only is None or f.name in only)]
    if only is not None and len(fields) != len(only):
        raise TypeError(f"{cls.__name__} has no CLI options {sorted(set(only) - {f.name for f in fields})}")

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        own = [p for p in inspect.signature(fn, eval_str=True).parameters.values() if p.name != values]
        names = {p.name for p in own}
        clash = [f.name for f in fields if f.name in names]
        if clash:
            raise TypeError(f"{fn.__name__} declares {clash} itself and through {cls.__name__}")
        generated = [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, annotation=_cli_type(f),
                                       default=typer.Option(None, *_flags(f), help=(helps or {}).get(f.name) or _help(f),
                                                           show_default=False))
                     for f in fields]
        own = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own]

        @functools.wraps(fn)
        def command(**kwargs: Any) -> Any:
            given = {f.name: kwargs.pop(f.name) for f in fields}
            for f in fields:  # a repeated list flag: one comma list, as a recipe may write it
                if f.kind is tuple and given[f.name] is not None:
                    given[f.name] = ",".join(given[f.name]) if given[f.name] else None
            return fn(**kwargs, **{values: {k: v for k, v in given.items() if v is not None}})

        params = own + generated
        command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in params}
        del command.__wrapped__  # Typer must read the new signature, not fn's
        return command

    return wrap


def command_line(prefix: list[str], cls: type, given: dict[str, Any], *, before: list[str] = (), after: list[str] = ()) -> str:  # type: ignore[assignment]
    """The command as typed, in canonical order: ``prefix``, ``before``, the given options of ``cls``, ``after``."""
    parts = [*prefix, *before]
    for field in option_fields(cls):
        if not field.info.cli or given.get(field.name) is None:
            continue
        value = given[field.name]
        flag, *_ = _flags(field)
        if field.kind is bool:
            on, _, off = flag.partition("/")
            parts.append(on if value else off)
        else:
            parts += [flag, ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
                      if isinstance(value, (tuple, list)) else str(value)]
    parts += list(after)
    return " ".join(shlex.quote(p) for p in parts)


__all__ = ["command_line", "with_config_options"]
