"""Configuration files (TOML) and configuration objects that double as the CLI.

A configuration is a frozen ``msgspec.Struct`` deriving from :class:`Config`: unknown keys
are errors, types are checked, and ``__post_init__`` checks ranges. Errors name the file,
the key and what was expected, in one line, e.g.::

    deploy/local.toml: key 'process[2].restart': expected one of 'always', 'on-failure', 'never', got 'sometimes'

The simple fields of a configuration (numbers, strings, booleans, lists of strings) are
also command-line flags (``--field-name``); flags override the file.
"""

from __future__ import annotations

import argparse
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Iterable, TypeVar

import msgspec

C = TypeVar("C", bound="Config")


class ConfigError(Exception):
    """A configuration that cannot be used; ``str()`` is one line naming file, key, problem."""


class Config(msgspec.Struct, kw_only=True, forbid_unknown_fields=True, frozen=True):
    """Base of every configuration object."""


def check_choice(key: str, value: str, choices: Iterable[str]) -> None:
    choices = list(choices)
    if value not in choices:
        raise ValueError(
            f"{key}: expected one of {', '.join(repr(c) for c in choices)}, got {value!r}")


def check_range(key: str, value: float, low: float | None = None, high: float | None = None) -> None:
    # NaN compares false with every bound, so it is named here, not left to pass as "in range"
    # (TOML and --set both spell it ``nan``); an infinity is held to the bounds like any value.
    if value != value:
        raise ValueError(f"{key}: expected a number, got nan")
    if (low is not None and value < low) or (high is not None and value > high):
        lo = "-inf" if low is None else low
        hi = "inf" if high is None else high
        raise ValueError(f"{key}: expected a value in [{lo}, {hi}], got {value!r}")


_AT = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)
_UNKNOWN = re.compile(r"Object contains unknown field `(?P<field>[^`]+)`")
_MISSING = re.compile(r"Object missing required field `(?P<field>[^`]+)`")


def _join(path: str, field: str) -> str:
    return f"{path}.{field}" if path else field


def _literal_choices(schema: Any, path: str) -> tuple | None:
    """The allowed values of the Literal field at ``path`` (``a.b[0].c``) of ``schema``."""
    tp = schema
    for part in re.findall(r"[A-Za-z_]\w*|\[\d+\]", path):
        while typing.get_origin(tp) in (list, tuple, typing.Union, types.UnionType):
            args = [a for a in typing.get_args(tp) if a is not type(None) and a is not Ellipsis]
            tp = args[0] if args else tp
        if part.startswith("["):
            continue
        try:
            tp = typing.get_type_hints(tp).get(part)
        except TypeError:
            return None
        if tp is None:
            return None
    return typing.get_args(tp) if typing.get_origin(tp) is typing.Literal else None


def describe(exc: msgspec.ValidationError, schema: Any = None) -> str:
    """msgspec's message -> "key 'a.b': problem" with the key written as in the file."""
    m = _AT.match(str(exc))
    msg, path = m.group("msg"), (m.group("path") or "").lstrip(".")
    if msg.startswith("Invalid enum value") and schema is not None:
        choices = _literal_choices(schema, path)
        if choices:
            got = msg.removeprefix("Invalid enum value").strip()
            return f"key '{path}': expected one of {', '.join(map(str, choices))}, got {got}"
    if u := _UNKNOWN.match(msg):
        return f"key '{_join(path, u.group('field'))}': unknown key"
    if u := _MISSING.match(msg):
        return f"key '{_join(path, u.group('field'))}': required key is missing"
    # A __post_init__ check reports "field: problem"; put the field under its path.
    field, sep, problem = msg.partition(": ")
    if sep and re.match(r"^[A-Za-z_][\w\[\]'\".]*$", field):
        return f"key '{_join(path, field)}': {problem}"
    msg = msg[0].lower() + msg[1:] if msg else msg
    return f"key '{path}': {msg.replace('`', '')}" if path else msg.replace("`", "")


def convert(data: Any, schema: type[C], source: str) -> C:
    """Validate plain data (a parsed file, merged flags) into ``schema``."""
    try:
        return msgspec.convert(data, schema, strict=False)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"{source}: {describe(exc, schema)}") from None


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def load(path: str | Path, schema: type[C], section: str | None = None,
         overrides: dict[str, Any] | None = None, shared: tuple[str, ...] = ()) -> C:
    """Load ``schema`` from a TOML file (optionally one ``[section]``), flags on top.

    ``shared`` names top-level tables several sections use (``[division]``, for the memory
    and the behaviour): each is taken into the section, which must not also give it."""
    data = read_toml(path)
    source = str(path)
    if section is not None:
        sub = data.get(section, {})
        if not isinstance(sub, dict):
            raise ConfigError(f"{path}: key '{section}': expected a table")
        top = data
        data, source = dict(sub), f"{path} [{section}]"
        for name in shared:
            if name in top:
                if name in data:
                    raise ConfigError(f"{path}: key '{section}.{name}': the file's [{name}] table is shared by "
                                      f"every service; give it once, not also in [{section}]")
                data[name] = top[name]
    data = {**data, **(overrides or {})}
    return convert(data, schema, source)


# --- configuration as command line -------------------------------------------------------


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _simple_type(tp: Any) -> tuple[Any, bool] | None:
    """(scalar type, is_list) for a field type the CLI can express, else None."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _simple_type(args[0]) if len(args) == 1 else None
    if origin is list:
        (arg,) = typing.get_args(tp) or (str,)
        return (arg, True) if arg in (str, int, float) else None
    if tp in (str, int, float, bool):
        return tp, False
    return None


def add_arguments(parser: argparse.ArgumentParser, schema: type[Config],
                  skip: Iterable[str] = ()) -> None:
    """Add a ``--flag`` for every simple field of ``schema``; defaults stay in the schema."""
    hints = typing.get_type_hints(schema)
    defaults = {f.name: f.default for f in msgspec.structs.fields(schema)}
    # A schema may explain its fields for --help: ``FLAG_HELP = {"port": "..."}`` (a plain
    # class attribute, not a field).
    explained: dict[str, str] = getattr(schema, "FLAG_HELP", {})
    for name in schema.__struct_fields__:
        if name in skip:
            continue
        simple = _simple_type(hints[name])
        if simple is None:
            continue
        tp, is_list = simple
        default = defaults.get(name, msgspec.NODEFAULT)
        shown = "" if default is msgspec.NODEFAULT else f" (default: {default!r})"
        if name in explained:
            shown = f": {explained[name]}{shown}"
        if tp is bool:
            parser.add_argument(_flag(name), dest=name, default=None,
                                action=argparse.BooleanOptionalAction, help=f"{name}{shown}")
        elif is_list:
            parser.add_argument(_flag(name), dest=name, default=None, type=tp, action="append",
                                help=f"{name}, repeat for several{shown}")
        else:
            parser.add_argument(_flag(name), dest=name, default=None, type=tp,
                                help=f"{name}{shown}")


def overrides(ns: argparse.Namespace, schema: type[Config]) -> dict[str, Any]:
    """The fields of ``schema`` that were given on the command line."""
    return {name: getattr(ns, name) for name in schema.__struct_fields__
            if getattr(ns, name, None) is not None}


def from_args(ns: argparse.Namespace, schema: type[C], path: str | Path | None = None,
              section: str | None = None, shared: tuple[str, ...] = ()) -> C:
    given = overrides(ns, schema)
    if path is not None:
        return load(path, schema, section, given, shared)
    return convert(given, schema, "command line")


def resolve_path(path: str | Path) -> str:
    """``path`` as given when it exists (or is absolute), else relative to the checkout.

    Deployment and robot files name shipped files like ``deploy/robots/aibo.toml``; this
    lets them work from any working directory.
    """
    p = Path(path)
    if p.is_absolute() or p.exists():
        return str(p)
    repo = Path(__file__).resolve().parents[1]
    return str(repo / p) if (repo / p).exists() else str(p)
