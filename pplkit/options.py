"""One schema for a stage's options: declared once on its frozen config dataclass.

A stage's config (e.g. :class:`pplkit.oracle.train.TrainConfig`) declares each field with
:func:`option`: its help text, its command-line flag(s), and the range or choices it must lie
in. From that one declaration

* :func:`options_from_mapping` turns a mapping (a recipe section, a TOML config file, the
  parsed command line) into checked keyword arguments: unknown keys get a "did you mean",
  values are converted by the field's type (``int``, ``float``, ``str``, ``bool``, ``X | None``,
  ``tuple[int, ...]``/``tuple[float, ...]`` from a list or a comma string) and refused when
  out of range, with the same message wherever they came from;
* :func:`check_options` re-checks a built config (the Python API builds configs directly);
* the CLI (``pplkit.cli.options``) generates the command's options, their ``--help`` and the
  canonical command line stored in provenance.

So a value means the same and is refused the same way on the command line and in a recipe.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import typing
from collections.abc import Mapping
from typing import Any

from pplkit.errors import PplkitError

_KEY = "pplkit_option"


@dataclasses.dataclass(frozen=True)
class OptionInfo:
    """What :func:`option` declares about a field (see there)."""

    help: str
    flag: str | None = None
    off_flag: str | None = None
    low: float | None = None
    low_open: bool = False
    high: float | None = None
    high_open: bool = False
    choices: tuple[str, ...] | None = None
    hint: str = ""
    cli: bool = True
    aliases: tuple[str, ...] = ()

    def flags(self, name: str) -> str:
        """The click declaration of the flag: ``--name`` or, for a bool, ``--name/--no-name``."""
        return self.flag or "--" + name.replace("_", "-")

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is out of range (``None`` if it is fine); tuples are checked item by item."""
        items = value if isinstance(value, tuple) else (value,)
        for item in items:
            if item is None or isinstance(item, bool):
                continue
            if self.choices is not None and item not in self.choices:
                return f"must be one of {', '.join(self.choices)}, got {item!r}"
            if isinstance(item, (int, float)):
                if isinstance(item, float) and not math.isfinite(item):
                    return f"must be a finite number, got {item}"
                if self.low is not None and (item < self.low or (self.low_open and item == self.low)):
                    return f"must be {_range_text(self)}, got {item:g}"
                if self.high is not None and (item > self.high or (self.high_open and item == self.high)):
                    return f"must be {_range_text(self)}, got {item:g}"
        return None


def _range_text(info: OptionInfo) -> str:
    if info.low == 0 and info.low_open and info.high is None:
        return "positive"
    if info.high is None:
        return f"{'>' if info.low_open else '≥'} {info.low:g}"
    if info.low is None:
        return f"{'<' if info.high_open else '≤'} {info.high:g}"
    return f"in {'(' if info.low_open else '['}{info.low:g}, {info.high:g}{')' if info.high_open else ']'}"


def option(default: Any = dataclasses.MISSING, *, help: str, flag: str | None = None, off_flag: str | None = None,
           low: float | None = None, low_open: bool = False, high: float | None = None, high_open: bool = False,
           positive: bool = False, choices: tuple[str, ...] | None = None, hint: str = "", cli: bool = True,
           aliases: tuple[str, ...] = ()) -> Any:
    """A config field with its option schema.

    Args:
        default: the default (omit for a required option).
        help: one line for ``--help`` (the dataclass docstring holds the long form).
        flag: the command-line flag when not ``--<name-with-dashes>``.
        off_flag: for a bool, the flag that turns it off (default ``--no-<name>``).
        low, high: the range (inclusive unless ``low_open``/``high_open``); ``positive`` = > 0.
        choices: the allowed strings.
        hint: what to do about a bad value (the error's second half).
        cli: whether the command line has it (some options live only in config files).
        aliases: other keys a mapping may use for it (``task`` for ``env``).
    """
    if positive:
        low, low_open = 0, True
    info = OptionInfo(help=help, flag=flag, off_flag=off_flag, low=low, low_open=low_open, high=high, high_open=high_open,
                      choices=choices, hint=hint, cli=cli, aliases=aliases)
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata={_KEY: info})
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple (immutable) as a default")
    return dataclasses.field(default=default, metadata={_KEY: info})


@dataclasses.dataclass(frozen=True)
class OptionField:
    """One declared option of a config class: its name, type, default and :class:`OptionInfo`."""

    name: str
    kind: type
    optional: bool
    item: type | None
    default: Any
    info: OptionInfo

    @property
    def key(self) -> str:
        """The name as users write it (dashes)."""
        return self.name.replace("_", "-")

    @property
    def required(self) -> bool:
        return self.default is dataclasses.MISSING


def option_fields(cls: type) -> list[OptionField]:
    """The declared options of config class ``cls``, in field order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        info = f.metadata.get(_KEY)
        if info is None:
            continue
        kind, optional, item = _unpack(hints[f.name])
        out.append(OptionField(f.name, kind, optional, item, f.default, info))
    return out


def _unpack(hint: Any) -> tuple[type, bool, type | None]:
    """(base type, optional, tuple item type) of an annotation such as ``tuple[int, ...] | None``."""
    args = typing.get_args(hint)
    optional = False
    if type(None) in args:
        optional = True
        rest = [a for a in args if a is not type(None)]
        hint = rest[0]
        args = typing.get_args(hint)
    origin = typing.get_origin(hint)
    if origin is tuple:
        return tuple, optional, args[0]
    return hint, optional, None


def _convert(field: OptionField, value: Any) -> Any:
    """``value`` as the field's type; raises ``TypeError``/``ValueError`` saying what was expected."""
    if value is None:
        if field.optional:
            return None
        raise TypeError("a value is required")
    if field.kind is tuple:
        items = value.split(",") if isinstance(value, str) else value
        if not isinstance(items, (list, tuple)):
            raise TypeError(f"expected a list of {field.item.__name__}s")  # type: ignore[union-attr]
        out = tuple(_scalar(field.item, v) for v in items if not (isinstance(v, str) and not v.strip()))  # type: ignore[arg-type]
        if not out:
            raise ValueError("expected at least one value")
        return out
    return _scalar(field.kind, value)


def _scalar(kind: type, value: Any) -> Any:
    if kind is bool:
        if not isinstance(value, bool):
            raise TypeError("expected true or false")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise TypeError("expected a string")
        return value
    if isinstance(value, bool):
        raise TypeError(f"expected {'an integer' if kind is int else 'a number'}, not true/false")
    if kind not in (int, float):
        raise TypeError(f"unsupported option type {kind}")
    what = "an integer" if kind is int else "a number"
    try:
        number = float(value.strip()) if isinstance(value, str) else float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{value!r} is not {what}") from None
    if kind is float:
        return number
    if not number.is_integer():
        raise ValueError(f"{value!r} is not {what}")
    return int(number)


def _refuse(field: OptionField, why: str, where: str) -> PplkitError:
    """``<key> must be …, got …`` or ``<key> has a bad value …``, then where it came from."""
    at = f" ({where})" if where else ""
    hint = field.info.hint or (f"use one of {', '.join(field.info.choices)}" if field.info.choices else field.info.help)
    return PplkitError(f"{field.key} {why}{at}", hint)


def options_from_mapping(cls: type, data: Mapping[str, Any], where: str = "", *, help_hint: str = "") -> dict[str, Any]:
    """Checked keyword arguments of ``cls`` from ``data`` (keys with ``-`` or ``_``; ``None`` values skipped).

    Raises :class:`PplkitError` on an unknown key (with the closest known one), a value of the
    wrong type, or a value out of range; ``where`` names the source in the message.
    """
    fields = {f.name: f for f in option_fields(cls)}
    aliases = {a: f.name for f in fields.values() for a in f.info.aliases}
    out: dict[str, Any] = {}
    for raw_key, value in data.items():
        key = raw_key.replace("-", "_")
        key = aliases.get(key, key)
        if key not in fields:
            known = [k.replace("_", "-") for k in list(fields) + list(aliases)]
            close = difflib.get_close_matches(raw_key.replace("_", "-"), known, n=1)
            at = f" in {where}" if where else ""
            raise PplkitError(f"unknown option {raw_key!r}{at}",
                              f"did you mean {close[0]!r}?" if close else help_hint or f"known keys: {', '.join(known)}")
        if value is None:
            continue
        field = fields[key]
        try:
            converted = _convert(field, value)
        except (TypeError, ValueError) as exc:
            raise _refuse(field, f"has a bad value {value!r} ({exc})", where) from exc
        why = field.info.problem(converted)
        if why is not None:
            raise _refuse(field, why, where)
        out[key] = converted
    return out


def check_options(config: Any) -> None:
    """Refuse a built config whose declared options are out of range (the Python API's path)."""
    for field in option_fields(type(config)):
        value = getattr(config, field.name)
        if value is None and not field.optional:
            raise _refuse(field, "needs a value", "")
        why = field.info.problem(value)
        if why is not None:
            raise _refuse(field, why, "")


__all__ = ["OptionField", "OptionInfo", "check_options", "option", "option_fields", "options_from_mapping"]
