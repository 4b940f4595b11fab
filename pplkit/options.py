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
from collections.abc import Callable, Mapping
from typing import Any

from pplkit.errors import PplkitError

_KEY = "pplkit_option"
C = typing.TypeVar("C")
# numpy's seeds (``np.random.default_rng``, ``SeedSequence`` entropy of one word, SB3's
# ``set_random_seed``) are 32-bit: a seed is an integer in [0, 2**32 − 1].
SEED_MAX = 2**32 - 1
SEED_HINT = "pass a seed from 0 to 4294967295 (numpy's 32-bit seeds)"
# Every integer option fits a signed 64-bit integer (numpy's int64, HDF5's attributes) unless
# it declares a narrower range.
INT_MIN, INT_MAX = -(2**63), 2**63 - 1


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
    parse: Callable[[Any], Any] | None = None
    extra_flags: tuple[str, ...] = ()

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
                if isinstance(item, int) and not INT_MIN <= item <= INT_MAX:
                    return f"must fit a 64-bit integer, got {item}"
                if self.low is not None and (item < self.low or (self.low_open and item == self.low)):
                    return f"must be {_range_text(self)}, got {_num(item)}"
                if self.high is not None and (item > self.high or (self.high_open and item == self.high)):
                    return f"must be {_range_text(self)}, got {_num(item)}"
        return None


def _num(x: float) -> str:
    """A bound or value as users write it: integers in full (4294967295), floats short (0.5, 1e+12)."""
    return str(x) if isinstance(x, int) else f"{x:g}"


def _range_text(info: OptionInfo) -> str:
    if info.low is not None and info.low == info.high:
        return _num(info.low)
    if info.low == 0 and info.low_open and info.high is None:
        return "positive"
    if info.high is None:
        assert info.low is not None  # an option declares at least one bound to be called here
        return f"{'>' if info.low_open else '≥'} {_num(info.low)}"
    if info.low is None:
        return f"{'<' if info.high_open else '≤'} {_num(info.high)}"
    return f"in {'(' if info.low_open else '['}{_num(info.low)}, {_num(info.high)}{')' if info.high_open else ']'}"


def option(default: Any = dataclasses.MISSING, *, help: str, flag: str | None = None, off_flag: str | None = None,
           low: float | None = None, low_open: bool = False, high: float | None = None, high_open: bool = False,
           positive: bool = False, seed: bool = False, choices: tuple[str, ...] | None = None, hint: str = "",
           cli: bool = True, aliases: tuple[str, ...] = (), parse: Callable[[Any], Any] | None = None,
           extra_flags: tuple[str, ...] = ()) -> Any:
    """A config field with its option schema.

    Args:
        default: the default (omit for a required option).
        help: one line for ``--help`` (the dataclass docstring holds the long form).
        flag: the command-line flag when not ``--<name-with-dashes>``.
        off_flag: for a bool, the flag that turns it off (default ``--no-<name>``).
        low, high: the range (inclusive unless ``low_open``/``high_open``); ``positive`` = > 0;
            ``seed`` = numpy's seed range [0, :data:`SEED_MAX`] (with its hint unless one is given).
        choices: the allowed strings.
        hint: what to do about a bad value (the error's second half).
        cli: whether the command line has it (some options live only in config files).
        aliases: other keys a mapping may use for it (``task`` for ``env``).
        parse: converts a value where the field's type alone does not say how (a table of
            policy shares from ``ID=share,…`` or a mapping); may raise :class:`PplkitError`.
        extra_flags: other command-line names of the option (``--policies`` beside ``--policy``).
    """
    if positive:
        low, low_open = 0, True
    if seed:
        low, high, hint = 0, SEED_MAX, hint or SEED_HINT
    info = OptionInfo(help=help, flag=flag, off_flag=off_flag, low=low, low_open=low_open, high=high, high_open=high_open,
                      choices=choices, hint=hint, cli=cli, aliases=aliases, parse=parse,
                      extra_flags=extra_flags)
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
    if origin is dict:
        return dict, optional, None
    return hint, optional, None


_WORDS = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def comma_items(text: str) -> list[str]:
    """The items of a comma list as users write it: ``"0.2, 0.5,,oracle"`` → ``["0.2", "0.5", "oracle"]``.

    The one parser of a list given as text: a tuple option's value (``--policy 0.2,0.5``, each
    repeat of the flag joined into one list first) and the policy keys of the commands that take
    ``--policy`` without a config (``pplkit.cli.policies``).
    """
    return [v.strip() for v in text.split(",") if v.strip()]


def _convert(field: OptionField, value: Any) -> Any:
    """``value`` as the field's type; raises ``ValueError`` saying what was expected (``is not …``).

    Scalars must already have their type (a TOML file types its values; Typer parses the
    command line's); only a list may come as one comma string (``--net 256,256``), whose
    items are then parsed.
    """
    if field.info.parse is not None:
        return field.info.parse(value)
    if field.kind is tuple:
        item = field.item
        assert item is not None  # _unpack gives every tuple field its item type (tuple[X, ...])
        what = f"a list of {_WORDS[item].removeprefix('an ').removeprefix('a ')}s"
        if isinstance(value, str):
            items: Any = comma_items(value)
            parse = True
        elif isinstance(value, (list, tuple)):
            items, parse = value, False
        else:
            raise ValueError(f"is not {what}")
        try:
            out = tuple(_scalar(item, v, parse=parse) for v in items)
        except ValueError:
            raise ValueError(f"is not {what}") from None
        if not out:
            raise ValueError(f"is not {what} (it is empty)")
        return out
    return _scalar(field.kind, value)


def _scalar(kind: type, value: Any, parse: bool = False) -> Any:
    """``value`` as ``kind``; ``parse``: it may be the text of one (an item of a comma list)."""
    if kind not in _WORDS:
        raise TypeError(f"unsupported option type {kind}")
    fail = ValueError(f"is not {_WORDS[kind]}")
    if kind is str:
        if not isinstance(value, str):
            raise fail
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise fail
        return value
    if isinstance(value, bool):
        raise fail
    if isinstance(value, str):
        if not parse:
            raise fail
        try:
            value = int(value) if kind is int else float(value)
        except ValueError:
            raise fail from None
    if kind is float:
        if not isinstance(value, (int, float)):
            raise fail
        return float(value)
    # An integer is an integer: 1e12 or 2.0 from a TOML file is a float, refused rather than
    # rounded (a float this large has lost its low digits already).
    if not isinstance(value, int):
        raise fail
    return int(value)


def _refuse(field: OptionField, why: str, where: str, shown: Any = dataclasses.MISSING, name: str = "") -> PplkitError:
    """``<name> must be …, got …`` or ``<name> = <value> is not …``, then where it came from.

    ``name`` is the option as the user wrote it (a recipe's key, a command's flag).
    """
    at = f" ({where})" if where else ""
    hint = field.info.hint or (f"use one of {', '.join(field.info.choices)}" if field.info.choices else field.info.help)
    name = name or field.key
    subject = name if shown is dataclasses.MISSING else f"{name} = {shown!r}"
    return PplkitError(f"{subject} {why}{at}", hint)


def options_from_mapping(cls: type, data: Mapping[str, Any], where: str = "", *, help_hint: str = "",
                         flags: bool = False) -> dict[str, Any]:
    """Checked keyword arguments of ``cls`` from ``data`` (keys with ``-`` or ``_``; ``None`` values skipped).

    Raises :class:`PplkitError` on an unknown key (with the closest known one), a value of the
    wrong type, or a value out of range; ``where`` names the source in the message, which
    names the option by its key as written, or with ``flags`` (the parsed command line) by
    its flag.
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
            raise PplkitError(f"unknown {'option' if flags else 'key'} {raw_key!r}{at}",
                              f"did you mean {close[0]!r}?" if close else help_hint or f"known keys: {', '.join(known)}")
        if value is None:
            continue
        field = fields[key]
        name = field.info.flags(field.name) if flags else raw_key
        try:
            converted = _convert(field, value)
        except ValueError as exc:
            raise _refuse(field, str(exc), where, shown=value, name=name) from exc
        except PplkitError as exc:  # a field's own parser: say which option and where
            raise PplkitError(f"{name}: {exc.what}" + (f" ({where})" if where else ""), exc.hint) from exc
        why = field.info.problem(converted)
        if why is not None:
            raise _refuse(field, why, where, name=name)
        out[key] = converted
    return out


def config_from_mapping(cls: type[C], data: Mapping[str, Any], where: str = "", *, help_hint: str = "",
                        flags: bool = False) -> C:
    """The config ``cls`` built from ``data``: :func:`options_from_mapping`, then ``cls(**options)``.

    Building a :class:`CheckedConfig` runs its cross-field rules; a refusal from them names
    ``where`` too, as the range checks do."""
    options = options_from_mapping(cls, data, where, help_hint=help_hint, flags=flags)
    try:
        return cls(**options)
    except PplkitError as exc:
        raise PplkitError(exc.what + (f" ({where})" if where and where not in exc.what else ""), exc.hint) from exc


def check_options(config: Any, where: str = "", *, keys: bool = False) -> None:
    """Refuse a built config whose declared options are out of range (the Python API's path, files read
    into dataclasses); ``where`` names the source in the message, ``keys`` names fields as a JSON file
    writes them (``max_episode_steps``, not ``max-episode-steps``)."""
    for field in option_fields(type(config)):
        value = getattr(config, field.name)
        name = field.name if keys else ""
        if value is None and not field.optional:
            raise _refuse(field, "needs a value", where, name=name)
        if value is None:
            continue
        why = field.info.problem(value)
        if why is not None:
            raise _refuse(field, why, where, name=name)


class CheckedConfig:
    """Base of a stage's frozen config dataclass: a config that exists is a valid one.

    It is checked once, when built (``__post_init__``; ``dataclasses.replace`` builds a new one
    and so checks again): first every declared option's range (:func:`check_options`), then
    the stage's cross-field rules (:meth:`check_rules`, e.g. "exactly one of episodes or
    steps"). Code that receives a config therefore never re-checks it.
    """

    def __post_init__(self) -> None:
        check_options(self)
        self.check_rules()

    def check_rules(self) -> None:
        """The rules that tie fields together; raise :class:`PplkitError` (none by default)."""


__all__ = ["INT_MAX", "INT_MIN", "SEED_HINT", "SEED_MAX", "CheckedConfig", "OptionField", "OptionInfo",
           "check_options", "comma_items", "config_from_mapping", "option", "option_fields", "options_from_mapping"]
