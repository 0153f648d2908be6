"""The policy contract shared by in-process inference, the websocket server and its client.

A policy maps one observation dict to one output dict (``infer``), carries free-form ``metadata`` that the
server sends to every client on connect, and exposes an ``input_spec``: a frozen description of the
observation it accepts. ``validate_observation(obs, spec)`` checks an observation against that spec and is
used both by the server (before calling ``infer``) and in-process.

Observation keys may be nested dicts; the spec names leaves by their ``/``-joined path, so
``{"images": {"main": x}}`` and ``{"images/main": x}`` both match the spec key ``"images/main"``.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping
from typing import Any
from typing import Protocol
from typing import runtime_checkable

import numpy as np


@dataclasses.dataclass(frozen=True, slots=True)
class ArraySpec:
    """One numpy-array leaf of an observation.

    Attributes:
      shape: expected shape; ``None`` entries are free (any size). ``()`` means a scalar (0-d array or
        numpy scalar).
      dtypes: accepted numpy dtype names, e.g. ``("uint8",)`` or ``("float32", "float64")``.
      required: whether the key must be present.
    """

    shape: tuple[int | None, ...]
    dtypes: tuple[str, ...]
    required: bool = True

    def __post_init__(self) -> None:
        shape = tuple(self.shape)
        for dim in shape:
            if dim is not None and (not isinstance(dim, int) or isinstance(dim, bool) or dim < 0):
                raise ValueError(f"ArraySpec.shape: expected non-negative ints or None, found {shape!r}")
        dtypes = (self.dtypes,) if isinstance(self.dtypes, str) else tuple(self.dtypes)
        if not dtypes:
            raise ValueError("ArraySpec.dtypes: expected at least one dtype name, found none")
        names = []
        for name in dtypes:
            try:
                dtype = np.dtype(name)
            except TypeError as exc:
                raise ValueError(f"ArraySpec.dtypes: {name!r} is not a numpy dtype name") from exc
            if dtype.kind in "OVc":
                raise ValueError(
                    f"ArraySpec.dtypes: dtype {dtype.name} cannot cross the wire (object/void/complex)"
                )
            names.append(dtype.name)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "dtypes", tuple(names))

    def describe_shape(self) -> str:
        """The shape as text, with ``*`` for free dimensions, e.g. ``(*, *, 3)``."""
        dims = ["*" if d is None else str(d) for d in self.shape]
        return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


@dataclasses.dataclass(frozen=True, slots=True)
class StringSpec:
    """One string leaf of an observation (a prompt, a tactile sensor name, ...).

    Attributes:
      choices: the accepted values (e.g. the sensors the policy has encoders for); ``None`` accepts any
        string.
      label: what the string names, used in error messages (``"unknown sensor 'X'"``).
      required: whether the key must be present.

    The value may be a ``str`` or a numpy array of strings (dtype kind ``U``), e.g. one name per time step;
    every element must then be one of ``choices``.
    """

    choices: frozenset[str] | None = None
    label: str = "value"
    required: bool = True

    def __post_init__(self) -> None:
        if self.choices is not None:
            if isinstance(self.choices, str):
                raise ValueError(
                    f"StringSpec.choices: expected a collection of strings, found str {self.choices!r}"
                )
            choices = frozenset(self.choices)
            bad = [c for c in choices if not isinstance(c, str)]
            if bad:
                raise ValueError(f"StringSpec.choices: expected strings, found {bad!r}")
            object.__setattr__(self, "choices", choices)


FieldSpec = ArraySpec | StringSpec


@dataclasses.dataclass(frozen=True, slots=True)
class PolicyInputSpec:
    """What a policy's ``infer`` accepts: one spec per ``/``-joined observation key.

    Attributes:
      fields: maps each observation key path to an ``ArraySpec`` or ``StringSpec``.
      allow_extra: whether keys absent from ``fields`` are let through (unchecked) instead of rejected.

    Example (FTP-1 style)::

        PolicyInputSpec(
            fields={
                "images/camera_main_rgb": ArraySpec((None, None, 3), ("uint8",)),
                "state": ArraySpec((120,), ("float32",)),
                "prompt": StringSpec(required=False),
                "tactile/right_gripper/data": ArraySpec((2, None, None, 3), ("uint8",)),
                "tactile/right_gripper/sensor": StringSpec(frozenset({"GelSightMini"}), label="sensor"),
            }
        )
    """

    fields: Mapping[str, FieldSpec]
    allow_extra: bool = False

    def __post_init__(self) -> None:
        fields = dict(self.fields)
        for key, spec in fields.items():
            if not isinstance(key, str) or not key or key.startswith("/") or key.endswith("/"):
                raise ValueError(
                    f"PolicyInputSpec.fields: expected non-empty '/'-joined str keys, found {key!r}"
                )
            if not isinstance(spec, ArraySpec | StringSpec):
                raise ValueError(
                    f"PolicyInputSpec.fields[{key!r}]: expected ArraySpec or StringSpec, found {type(spec).__name__}"
                )
        for key in fields:
            for other in fields:
                if other.startswith(key + "/"):
                    raise ValueError(f"PolicyInputSpec.fields: key {key!r} is a prefix of key {other!r}")
        object.__setattr__(self, "fields", types.MappingProxyType(fields))

    def to_dict(self) -> dict[str, Any]:
        """A plain, msgpack-friendly description (sent to clients inside the server metadata)."""
        out: dict[str, Any] = {}
        for key, spec in self.fields.items():
            if isinstance(spec, ArraySpec):
                out[key] = {
                    "kind": "array",
                    "shape": list(spec.shape),
                    "dtypes": list(spec.dtypes),
                    "required": spec.required,
                }
            else:
                choices = None if spec.choices is None else sorted(spec.choices)
                out[key] = {
                    "kind": "string",
                    "choices": choices,
                    "label": spec.label,
                    "required": spec.required,
                }
        return {"fields": out, "allow_extra": self.allow_extra}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicyInputSpec:
        """Inverse of ``to_dict``; raises ``ValueError`` naming the offending key on malformed input."""
        if not isinstance(data, Mapping) or "fields" not in data:
            raise ValueError(
                f"PolicyInputSpec.from_dict: expected a mapping with 'fields', found {data!r:.200}"
            )
        fields: dict[str, FieldSpec] = {}
        for key, item in data["fields"].items():
            kind = item.get("kind") if isinstance(item, Mapping) else None
            if kind == "array":
                fields[key] = ArraySpec(tuple(item["shape"]), tuple(item["dtypes"]), bool(item["required"]))
            elif kind == "string":
                choices = item.get("choices")
                fields[key] = StringSpec(
                    None if choices is None else frozenset(choices),
                    str(item.get("label", "value")),
                    bool(item["required"]),
                )
            else:
                raise ValueError(f"PolicyInputSpec.from_dict: field {key!r} has unknown kind {kind!r}")
        return cls(fields=fields, allow_extra=bool(data.get("allow_extra", False)))


@dataclasses.dataclass(frozen=True, slots=True)
class Problem:
    """One mismatch between an observation and a spec: the key path and what is wrong there."""

    key: str
    message: str


class InputValidationError(ValueError):
    """An observation does not match a ``PolicyInputSpec``; ``problems`` lists every mismatch found."""

    def __init__(self, problems: list[Problem]):
        self.problems = tuple(problems)
        lines = "; ".join(f"key {p.key!r}: {p.message}" for p in self.problems)
        super().__init__(f"observation does not match the policy input spec: {lines}")

    @property
    def key(self) -> str | None:
        """The key path of the first problem (``None`` if the problem concerns the whole observation)."""
        return self.problems[0].key if self.problems else None


def flatten_observation(obs: Mapping[str, Any]) -> dict[str, Any]:
    """Flatten nested dicts into ``{"a/b": leaf}``; raises ``InputValidationError`` on non-str keys or clashes."""
    if not isinstance(obs, Mapping):
        raise InputValidationError(
            [Problem("", f"expected the observation to be a dict, found {type(obs).__name__}")]
        )
    flat: dict[str, Any] = {}
    problems: list[Problem] = []

    def visit(node: Mapping[Any, Any], prefix: str) -> None:
        for key, value in node.items():
            if not isinstance(key, str):
                problems.append(
                    Problem(prefix + repr(key), f"expected a str key, found {type(key).__name__}")
                )
                continue
            path = prefix + key
            if isinstance(value, Mapping):
                visit(value, path + "/")
            elif path in flat:
                problems.append(Problem(path, "given twice (once nested, once as a '/'-joined key)"))
            else:
                flat[path] = value

    visit(obs, "")
    if problems:
        raise InputValidationError(problems)
    return flat


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray | np.generic):
        return f"{value.dtype.name} array of shape {tuple(np.shape(value))}"
    return type(value).__name__


def _check_array(key: str, spec: ArraySpec, value: Any) -> Problem | None:
    if not isinstance(value, np.ndarray | np.generic):
        return Problem(
            key,
            f"expected a numpy array of shape {spec.describe_shape()} and dtype {'|'.join(spec.dtypes)}, "
            f"found {_describe(value)}",
        )
    shape = tuple(np.shape(value))
    ok_shape = len(shape) == len(spec.shape) and all(w is None or w == s for w, s in zip(spec.shape, shape))
    ok_dtype = value.dtype.name in spec.dtypes
    if ok_shape and ok_dtype:
        return _check_finite(key, value)
    wrong = []
    if not ok_shape:
        wrong.append(f"expected shape {spec.describe_shape()}, found {shape}")
    if not ok_dtype:
        wrong.append(f"expected dtype {'|'.join(spec.dtypes)}, found {value.dtype.name}")
    return Problem(key, "; ".join(wrong) + f" ({_describe(value)})")


def _check_finite(key: str, value: np.ndarray | np.generic) -> Problem | None:
    """NaN or inf in a float array is a problem naming how many and where (the first few flat indices)."""
    if value.dtype.kind != "f":
        return None
    bad = ~np.isfinite(value)
    if not bad.any():
        return None
    where = np.flatnonzero(bad)
    n_nan = int(np.isnan(value).sum())
    if np.ndim(value) == 1:
        at = [int(i) for i in where[:5]]
    else:
        at = [tuple(int(i) for i in np.unravel_index(flat, np.shape(value))) for flat in where[:5]]
    listed = ", ".join(map(str, at)) + (", ..." if where.size > 5 else "")
    return Problem(
        key,
        f"non-finite values at [{listed}] ({n_nan} NaN, {where.size - n_nan} inf; expected finite values; "
        f"{_describe(value)})",
    )


def _check_string(key: str, spec: StringSpec, value: Any) -> Problem | None:
    if isinstance(value, str):
        values = [value]
    elif isinstance(value, np.ndarray) and value.dtype.kind == "U":
        values = [str(v) for v in value.reshape(-1)]
    else:
        return Problem(key, f"expected a str {spec.label} (or a numpy str array), found {_describe(value)}")
    if spec.choices is not None:
        unknown = sorted({v for v in values if v not in spec.choices})
        if unknown:
            return Problem(
                key,
                f"unknown {spec.label} {', '.join(map(repr, unknown))}; known: {sorted(spec.choices)}",
            )
    return None


def validate_observation(obs: Mapping[str, Any], spec: PolicyInputSpec) -> None:
    """Check ``obs`` against ``spec``; raise ``InputValidationError`` listing every problem, else return None.

    Checks: the observation is a dict with str keys; every required key is present; no unknown keys unless
    ``spec.allow_extra``; arrays have the expected rank, fixed dims and dtype; float arrays hold no NaN or
    inf; strings are among ``choices``.
    """
    flat = flatten_observation(obs)
    problems: list[Problem] = []
    for key, field in spec.fields.items():
        if key not in flat:
            if field.required:
                problems.append(Problem(key, "missing (required by the policy input spec)"))
            continue
        check = _check_array if isinstance(field, ArraySpec) else _check_string
        problem = check(key, field, flat[key])
        if problem is not None:
            problems.append(problem)
    if not spec.allow_extra:
        for key in flat:
            if key not in spec.fields:
                problems.append(Problem(key, f"unexpected key; expected keys: {sorted(spec.fields)}"))
    if problems:
        raise InputValidationError(problems)


@runtime_checkable
class BasePolicy(Protocol):
    """What the server (and any caller) needs from a policy.

    ``infer`` is synchronous and need not be re-entrant (the server calls it from one worker thread).
    ``input_spec`` may be ``None`` to skip validation, which is only meant for ad-hoc tools.
    """

    def infer(self, obs: dict) -> dict:
        """Map one observation dict (numpy leaves, no batch axis) to an output dict with ``"actions"``."""
        ...

    @property
    def metadata(self) -> dict:
        """Free-form, msgpack-serialisable facts about the policy (sent to clients on connect)."""
        ...

    @property
    def input_spec(self) -> PolicyInputSpec | None:
        """The observation this policy accepts."""
        ...
