"""Typed construction from TOML/JSON tables and `--a.b=value` command-line overrides, by a frozen-dataclass
schema's annotations: the engine behind `ftp1_jax.training.config` (which holds the schema, the named configs and
their `base` chains).

Written here rather than taken from tyro (openpi's choice) for a measured reason: the configs are TOML data with
`base` inheritance and owner-typed sections (`ModelConfig.from_dict`), overridden by dotted `--a.b=value` flags
that are checked against the schema before any file is merged; tyro builds the CLI from the dataclasses
themselves and would still need the TOML merge, so it would add a dependency without removing this code.
Types understood: bool, int, float, str, pathlib.Path, Literal, unions with None, tuples (fixed or `...`),
nested dataclasses, and any dataclass with a `from_dict` classmethod (it parses its own table).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import pathlib
import types
import typing
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any


class ConfigError(ValueError):
    """A config name, field, value or file that the schema rejects."""


def is_dataclass_type(tp: Any) -> bool:
    """Whether `tp` is a dataclass type (a schema section), not an instance."""
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def field_types(cls: type) -> dict[str, Any]:
    """`{field name: resolved annotation}` of the dataclass `cls`."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def unknown_field(where: str, key: str, known: Sequence[str]) -> ConfigError:
    """The error for `key` not among `known` fields at `where`, with the closest known name as a hint."""
    close = difflib.get_close_matches(key, list(known), n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    return ConfigError(f"unknown config field {where + key!r} (known here: {', '.join(known)}).{hint}")


def coerce(value: Any, tp: Any, where: str) -> Any:
    """Check/convert a TOML or JSON value to the annotated type `tp`."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{where}: expected one of {typing.get_args(tp)}, found {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(value, arg, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(f"{where}: {value!r} fits none of {tp} ({'; '.join(errors)})")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list for {tp}, found {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} items for {tp}, found {value!r}")
        return tuple(coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if is_dataclass_type(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table for {tp.__name__}, found {value!r}")
        return build_dataclass(tp, value, where + ".")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, found {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, found {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, found {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, found {value!r}")
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {tp.__name__}, found {value!r}")
    return value


def build_dataclass(cls: type, values: Mapping[str, Any], where: str) -> Any:
    """`cls(**values)` with every value coerced to its field's type (or `cls.from_dict(values)` where `cls` has one);
    an unknown key is a ConfigError naming `where`."""
    fields = field_types(cls)
    unknown = [k for k in values if k not in fields]
    if unknown:
        raise unknown_field(where, unknown[0], list(fields))
    from_dict = getattr(cls, "from_dict", None)
    if callable(from_dict):  # the owner parses and validates its own values (e.g. variant tables)
        try:
            return from_dict(dict(values))
        except (TypeError, ValueError, KeyError) as err:
            raise ConfigError(f"{where.rstrip('.') or cls.__name__}: {err}") from err
    return cls(**{k: coerce(v, fields[k], where + k) for k, v in values.items()})


def parse_cli_value(text: str, tp: Any, where: str) -> Any:
    """Parse the text of `--where=text` as the annotated type `tp`."""
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        for choice in typing.get_args(tp):
            if str(choice) == text:
                return choice
        raise ConfigError(f"--{where}={text}: expected one of {typing.get_args(tp)}")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if text.lower() in ("none", "null") and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return parse_cli_value(text, arg, where)
            except ConfigError:
                continue
        raise ConfigError(f"--{where}={text}: not a valid {tp}")
    if tp is bool:
        low = text.lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"--{where}={text}: expected true or false")
    if tp is int:
        try:
            return int(text.replace("_", ""))
        except ValueError:
            raise ConfigError(f"--{where}={text}: expected an integer") from None
    if tp is float:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"--{where}={text}: expected a number") from None
    if origin is tuple:
        if text.startswith("["):
            try:
                return json.loads(text)
            except json.JSONDecodeError as err:
                raise ConfigError(f"--{where}={text}: invalid JSON list ({err})") from err
        items = [t for t in text.split(",") if t] if text else []
        args = typing.get_args(tp)
        item_types = [args[0]] * len(items) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(item_types) != len(items):  # a fixed-length tuple given the wrong count: coerce() names it
            return items
        return [parse_cli_value(t, a, f"{where}[{i}]") for i, (t, a) in enumerate(zip(items, item_types))]
    if tp is str or tp is Any or tp is pathlib.Path:
        return text
    raise ConfigError(f"--{where}: fields of type {tp} cannot be set from the command line")


def field_type_at(path: Sequence[str], schema: Mapping[str, Any]) -> Any:
    """The annotation of the value field at `path` (`["checkpoint", "save_interval"]`) in `schema` (`{top-level
    field: type}`); an unknown name, a value used as a section, or a section itself is a ConfigError."""
    fields: Mapping[str, Any] = schema
    tp: Any = None
    for i, key in enumerate(path):
        if key not in fields:
            raise unknown_field(".".join(path[:i]) + ("." if i else ""), key, list(fields))
        tp = fields[key]
        if i < len(path) - 1:
            if not is_dataclass_type(tp):
                raise ConfigError(f"config field {'.'.join(path[: i + 1])!r} is a value, not a section")
            fields = field_types(tp)
    if is_dataclass_type(tp):
        raise ConfigError(f"config field {'.'.join(path)!r} is a section; set its fields one by one")
    return tp


def parse_overrides(args: Sequence[str]) -> dict[str, str | None]:
    """`["--a.b=1", "--flag", ...]` -> `{"a.b": "1", "flag": None}`; None marks a bare flag (a boolean field
    set to true, checked against the schema when applied). Rejects anything else."""
    out: dict[str, str | None] = {}
    for arg in args:
        key, eq, value = arg[2:].partition("=")
        if not arg.startswith("--") or not key:
            raise ConfigError(
                f"expected an override of the form --field=value (or --flag for a boolean field), found {arg!r}"
            )
        if key in out:
            given = "a bare flag" if out[key] is None else repr(out[key])
            raise ConfigError(f"--{key} given twice ({given} and {repr(value) if eq else 'a bare flag'})")
        out[key] = value if eq else None
    return out


def is_bool_field(tp: Any) -> bool:
    """Whether `tp` is `bool` or `bool | None` (a field a bare `--flag` may set)."""
    if tp is bool:
        return True
    args = typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else ()
    return bool(args) and all(a in (bool, type(None)) for a in args)


def apply_overrides(
    raw: dict[str, Any], overrides: Mapping[str, str | None], schema: Mapping[str, Any]
) -> dict[str, Any]:
    """`raw` (nested tables) with each `{"a.b": text}` override parsed by its field type in `schema` and set in
    place; a None text sets a boolean field to true and is a ConfigError on any other field."""
    for dotted, text in overrides.items():
        path = dotted.split(".")
        tp = field_type_at(path, schema)
        if text is None and not is_bool_field(tp):
            raise ConfigError(
                f"--{dotted} has no value, but {dotted!r} is a {getattr(tp, '__name__', tp)} field, not a "
                f"boolean; write --{dotted}=VALUE"
            )
        node = raw
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = True if text is None else parse_cli_value(text, tp, dotted)
    return raw


def to_jsonable(obj: Any) -> Any:
    """Dataclasses (or objects with `to_dict`), mappings and sequences as nested JSON-able dicts and lists."""
    to_dict = getattr(obj, "to_dict", None)
    if callable(to_dict) and not isinstance(obj, type):
        return to_jsonable(to_dict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    return obj
