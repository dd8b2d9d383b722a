"""Typed dataclass configuration loaded from TOML, with errors that name the bad option.

Every configurable part of the project is a frozen-free dataclass with defaults; a TOML file
only needs the keys it changes. Unknown keys and wrong types are rejected with a
:class:`ConfigError` that names the file, the option and what it accepts, so a typo in an
ablation grid never silently falls back to a default.
"""
from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from .files import unreadable_reason

T = TypeVar("T")
REPO_ROOT = Path(__file__).resolve().parents[1]   # where a checkout keeps configs/ (not in an installed wheel)


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the option."""


def _type_ok(value: Any, annotation: Any) -> bool:
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return value in typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, arg) for arg in typing.get_args(annotation))
    if annotation is type(None):
        return value is None
    if annotation is float:   # nan and inf are never a sensible option value
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin in (tuple, list):
        args = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            return False
        if origin is tuple and args and args[-1] is not Ellipsis:
            return len(value) == len(args) and all(_type_ok(v, a) for v, a in zip(value, args))
        inner = args[0] if args else Any
        return all(_type_ok(v, inner) for v in value)
    if annotation is Any:
        return True
    if isinstance(annotation, type):
        return isinstance(value, annotation)
    return True


def _describe(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(annotation))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(annotation))
    if annotation is type(None):
        return "none"
    return getattr(annotation, "__name__", str(annotation))


# field metadata of an option that names a file or folder (see resolve_path_option)
PATH_OPTION = {"path": True}


def resolve_path_option(cls: type, name: str, value: Any, folder: str | Path | None) -> Any:
    """``value`` of option ``name`` of dataclass ``cls`` as read from a file in ``folder``: a relative
    path option (PATH_OPTION) is taken from that folder, as the file's author sees it, not from
    wherever the program runs. Absolute and ``~`` paths, "", other options and ``folder`` None
    (not from a file) stay as given."""
    if folder is None or not isinstance(value, str) or not value or value.startswith("~") or os.path.isabs(value):
        return value
    if not any(f.name == name and f.metadata.get("path") for f in dataclasses.fields(cls)):
        return value
    return os.path.abspath(os.path.join(folder, value))


def _refuse_empty_path(f: dataclasses.Field, value: Any, option: str) -> None:
    """An empty path option ("" from an unset variable in a generated file) is refused rather than
    taken for the default, as the command lines refuse an empty path flag."""
    if f.metadata.get("path") and isinstance(value, str) and not value.strip():
        raise ConfigError(f"{option} is an empty path; leave the option out for the default")


def from_dict(cls: type[T], data: dict[str, Any], source: str = "config", table: str = "",
              folder: str | Path | None = None) -> T:
    """Build dataclass ``cls`` from ``data``; nested dataclasses come from nested tables. Errors
    name ``source`` (the file) and the TOML table (``table``, as "[matching]"). ``folder``: the
    file's folder, which relative path options resolve against (resolve_path_option)."""
    place = f"{source}: [{table}]" if table else source
    if not isinstance(data, dict):
        raise ConfigError(f"{place}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        # an option of a nested table written outside it (`method = ...` above `[matching]`)
        homes = [f"[{f'{table}.' if table else ''}{name}] {key}" for key in unknown for name in fields
                 if dataclasses.is_dataclass(hints[name]) and key in {g.name for g in dataclasses.fields(hints[name])}]
        hint = f" (did you mean {' or '.join(homes)}?)" if homes else ""
        raise ConfigError(
            f"{place}: unknown option(s) {', '.join(unknown)}{hint}; accepted: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        annotation = hints[name]
        if dataclasses.is_dataclass(annotation):
            kwargs[name] = from_dict(annotation, value, source, f"{table}.{name}" if table else name, folder)
            continue
        value = _check_value(value, annotation, _option(place, table, name))
        _refuse_empty_path(fields[name], value, _option(place, table, name))
        if typing.get_origin(annotation) is tuple:
            value = tuple(value)
        kwargs[name] = resolve_path_option(cls, name, value, folder)
    obj = cls(**kwargs)
    _validate(obj, place, table)
    return obj


def check(obj: Any, source: str = "config", table: str = "") -> None:
    """Check a config dataclass built in Python as :func:`from_dict` checks a file's: every
    option's type and allowed values, nested configs, then ``validate()``; ConfigError names
    the option. (A dataclass does not check what it is constructed with, so
    ``CropConfig(equalize=True)`` would otherwise be taken silently.) A numpy scalar is taken as
    the Python value it holds and stored as that."""
    place = f"{source}: [{table}]" if table else source
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value, annotation = getattr(obj, f.name), hints[f.name]
        if dataclasses.is_dataclass(annotation):
            if not isinstance(value, annotation):
                raise ConfigError(f"{_option(place, table, f.name)} must be a {annotation.__name__}, "
                                  f"got {type(value).__name__}")
            check(value, source, f"{table}.{f.name}" if table else f.name)
        else:
            plain = _check_value(value, annotation, _option(place, table, f.name))
            _refuse_empty_path(f, plain, _option(place, table, f.name))
            if plain is not value:   # a numpy scalar: kept as the Python value, as a file gives it
                setattr(obj, f.name, plain)
    _validate(obj, place, table)


def _option(place: str, table: str, name: str) -> str:
    return f"{place} option '{name}'" if table else f"{place}: option '{name}'"


def _check_value(value: Any, annotation: Any, where: str) -> Any:
    """``value``, a numpy scalar as the Python number or bool it holds (what a value computed with
    numpy is), after checking it fits ``annotation``."""
    if isinstance(value, (np.bool_, np.integer, np.floating)):
        value = value.item()   # then typed as that: np.float64 stays refused for an int option
    if not _type_ok(value, annotation):
        raise ConfigError(f"{where} = {value!r} is invalid; expected {_describe(annotation)}")
    return value


def _validate(obj: Any, place: str, table: str) -> None:
    validate = getattr(obj, "validate", None)
    if validate is not None:
        try:
            validate()
        except ValueError as exc:
            raise ConfigError(f"{place}: {exc}" if not table else f"{place} {exc}") from None


MAX_TOML_BYTES = 4 * 2**20   # a config is a few hundred bytes; anything near this is not one


def read_toml(path: str | Path, what: str = "config") -> dict[str, Any]:
    """The parsed TOML file; a missing or unreadable file, a folder, a FIFO or device, an oversized
    or non-UTF-8 file and bad TOML each raise ConfigError naming it."""
    path = Path(path)
    try:
        problem = unreadable_reason(path, MAX_TOML_BYTES)
        if problem:
            raise ConfigError(f"{what} file {path} is {problem}")
        # utf-8-sig: Windows Notepad starts a UTF-8 file with a byte-order mark, which tomllib refuses
        return tomllib.loads(path.read_bytes().decode("utf-8-sig"))
    except FileNotFoundError:
        # `--config configs/realtime.toml` from outside the checkout: name the shipped file
        shipped = REPO_ROOT / path
        hint = f" (relative to the current folder; the repository's is {shipped})" \
            if not path.is_absolute() and shipped.is_file() else ""
        raise ConfigError(f"{what} file not found: {path}{hint}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text (TOML files are UTF-8)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:   # an I/O error, a path through a file, a link loop: the file named, not a bare errno
        raise ConfigError(f"{what} file {path}: cannot read it ({exc.strerror or exc})") from None


def load_toml(cls: type[T], path: str | Path, table: str | None = None) -> T:
    """Load dataclass ``cls`` from a TOML file (optionally from one of its tables); relative path
    options resolve against the file's folder."""
    path = Path(path)
    data = read_toml(path)
    if table is not None:
        data = data.get(table, {})
    return from_dict(cls, data, str(path), table or "", path.parent)


def to_dict(obj: Any) -> dict[str, Any]:
    """A JSON/TOML-friendly dict of a config dataclass (tuples become lists)."""
    def convert(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: convert(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [convert(x) for x in v]
        return v
    return convert(obj)


def whole_number_at_least(minimum: int):
    """An argparse ``type`` for a whole-number flag of at least ``minimum`` (one message for all)."""
    import argparse

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def finite_number(above: float | None = None):
    """An argparse ``type`` for a number flag: nan and inf are refused as the arguments are read
    (a nan threshold never matches, an inf one matches nothing or everything), and with ``above``
    so is any value not greater than it."""
    import argparse

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not math.isfinite(value) or (above is not None and not value > above):
            bound = "" if above is None else f" > {above:g}"
            raise argparse.ArgumentTypeError(f"must be a finite number{bound}, got {text!r}")
        return value

    return parse
