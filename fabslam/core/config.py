"""Frozen configuration dataclasses to and from plain dicts and YAML files.

One mechanism for every command (as kiss-icp's `config/parser.py`): a configuration file is
YAML with one section per command, each section the command's config dataclass nested by
field name, e.g.

    run:
      loops:
        min_probability: 0.2
        fabmap: {match_threshold: 0.95}
    optimize:
      robust: pcm

A section may give any subset of the fields; the others keep the defaults of the config the
file is applied to (so nested defaults such as `RunConfig.backend.robust = "pcm"` survive a
file that only sets `backend.max_iters`). Unknown keys and values of the wrong type are a
`ConfigError` naming the file and the key path (`cfg.yaml: run.loops.min_probability:
expected a number, found 'abc'`); the dataclasses' own `__post_init__` checks run as well and
their messages get the same prefix.

The field types understood are those the configs use: bool, int, float, str, Path, None and
`X | None`, `Literal[...]`, `Enum`, `tuple[X, ...]`, `tuple[X, Y]` and nested dataclasses.
Pure: no file is written here; `load_config` reads one.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from fabslam.core.errors import ConfigError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


def to_dict(config: object) -> dict[str, Any]:
    """A config dataclass as plain YAML/JSON types (tuples as lists, enums by value, paths
    as strings), nested by field name in declaration order."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"expected a dataclass instance, found {type(config).__name__}")
    return {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config)}


def _plain(value: object) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_dict(value)
    if isinstance(value, enum.Enum):
        return _plain(value.value)
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, PathLike):
        return str(value)
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    raise TypeError(f"cannot store a {type(value).__name__} in a configuration")


def apply_dict(base: T, data: object, where: str = "") -> T:
    """`base` with the fields given in `data` replaced, recursively.

    Args:
        base: a config dataclass instance; fields absent from `data` keep its values.
        data: a mapping from field names to values (nested mappings for nested configs).
        where: prefix for error messages, e.g. "cfg.yaml: run".

    Returns:
        A new instance of `type(base)`, validated by its `__post_init__`.

    Raises:
        ConfigError: an unknown key, a value of the wrong type, or a value the config's own
            validation refuses; the message names `where` and the key path.
    """
    cls = type(base)
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping of {cls.__name__} fields, "
                          f"found {_show(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(base) if f.init}
    changes: dict[str, Any] = {}
    for key, value in data.items():
        path = _join(where, str(key))
        if key not in fields:
            known = ", ".join(fields)
            raise ConfigError(f"{path}: unknown key (known keys of {cls.__name__}: {known})")
        changes[key] = _convert(hints[key], value, path, getattr(base, key))
    try:
        return dataclasses.replace(base, **changes)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}" if where else str(exc)) from None


def _join(where: str, key: str) -> str:
    # "cfg.yaml: run" + "loops" -> "cfg.yaml: run.loops"
    return f"{where}.{key}" if where else key


def _show(value: object) -> str:
    return repr(value) if isinstance(value, str) else (
        "null" if value is None else f"{type(value).__name__} {value!r}")


def _convert(tp: Any, value: object, path: str, current: object) -> Any:
    """`value` checked (and where needed converted) against the type hint `tp`."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        base = current if isinstance(current, tp) else tp()
        return apply_dict(base, value, path)
    if origin is typing.Union or origin is types.UnionType:
        options = typing.get_args(tp)
        if value is None:
            if type(None) in options:
                return None
            raise ConfigError(f"{path}: expected {_describe(tp)}, found null")
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(option, value, path, current)
            except ConfigError as exc:
                errors.append(exc)
        if len(errors) == 1:
            raise errors[0]
        raise ConfigError(f"{path}: expected {_describe(tp)}, found {_show(value)}")
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        # Compared with the type too: True == 1 in Python, not in a configuration.
        if any(type(value) is type(a) and value == a for a in allowed):
            return value
        raise ConfigError(f"{path}: expected one of {', '.join(map(repr, allowed))}, "
                          f"found {_show(value)}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, found {_show(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]", None) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected a list of {len(args)} values, "
                              f"found {len(value)}")
        return tuple(_convert(a, v, f"{path}[{i}]", None)
                     for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            members = ", ".join(repr(m.value) for m in tp)
            raise ConfigError(f"{path}: expected one of {members}, found {_show(value)}") from None
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{path}: expected true or false, found {_show(value)}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{path}: expected an integer, found {_show(value)}")
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            # YAML 1.1 (PyYAML) reads 1e-5 -- no dot -- as a string; accept what reads as one.
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{path}: expected a number, found {_show(value)}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{path}: expected a string, found {_show(value)}")
    if tp is Path:
        if isinstance(value, str):
            return Path(value)
        raise ConfigError(f"{path}: expected a path, found {_show(value)}")
    if tp is type(None):
        if value is None:
            return None
        raise ConfigError(f"{path}: expected null, found {_show(value)}")
    raise TypeError(f"{path}: unsupported configuration field type {tp!r}")


def _describe(tp: Any) -> str:
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
             Path: "a path", type(None): "null"}
    if tp in names:
        return names[tp]
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if typing.get_origin(tp) is typing.Literal:
        return "one of " + ", ".join(map(repr, args))
    if typing.get_origin(tp) is tuple:
        return "a list"
    return getattr(tp, "__name__", str(tp))


def dump_yaml(sections: Mapping[str, object]) -> str:
    """YAML text of named config sections (`{"run": RunConfig(), ...}`) that `load_config`
    reads back to equal configs."""
    import yaml

    return yaml.safe_dump({name: to_dict(c) for name, c in sections.items()},
                          sort_keys=False, default_flow_style=False)


def read_sections(path: str | PathLike[str], known: tuple[str, ...]) -> dict[str, Any]:
    """The sections of a configuration file (YAML, or JSON, which is YAML too), or of the
    "config" block of a report (report.json or a command's saved JSON output).

    Args:
        path: the file.
        known: section names the file may hold (one per command).

    Raises:
        ConfigError: unreadable file, invalid YAML, or a top level that is not a mapping of
            known sections.
    """
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the configuration file ({exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{path}{line}: invalid YAML ({problem})") from None
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping of sections ({', '.join(known)}), "
                          f"found {_show(data)}")
    if isinstance(data.get("config"), Mapping) and "config" not in known:
        # A report (report.json, a command's JSON output): its resolved configuration.
        data = data["config"]
    for key in data:
        if key not in known:
            raise ConfigError(f"{path}: {key}: unknown section (known: {', '.join(known)})")
    return dict(data)


def load_config(
    path: str | PathLike[str] | None, section: str, base: T, known: tuple[str, ...]
) -> T:
    """`base` with the file's `section` applied (no file, or no such section: `base`).

    Args:
        path: the configuration file, or None.
        section: the section this command reads, e.g. "run".
        base: the command's default config.
        known: every section name a file may hold.

    Raises:
        ConfigError: naming the file and the key path.
    """
    if path is None:
        return base
    data = read_sections(path, known).get(section)
    if data is None:
        return base
    return apply_dict(base, data, f"{Path(path)}: {section}")
