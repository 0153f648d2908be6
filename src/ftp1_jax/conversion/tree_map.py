"""The one rule engine of every importer: checked conversion of a foreign flat parameter dict into our tree.

``convert_tree(source, target, decide)`` is the engine. ``decide`` maps one source key to a ``Target`` (target path
and value transform), to ``Skip(reason)``, or to None (an unexpected key, an error). It is written one of two ways:

- ``regex_decide(table)``: (regex, match -> Target | Skip) pairs, as the openpi and FTP-1 importers describe their
  mapping;
- ``convert_by_rules(source, rules, target)``: declarative ``Rule`` rows (source key, target path, transform
  ``Kind``), as the T3 and tactile importers do; each row's source key must exist and its torch shape is checked
  per kind before the transform.

``convert_tree`` enforces the completeness rule: every target leaf is filled exactly once (or explicitly left to
fresh initialisation), every source key is used or reported as skipped, and every shape matches, each failure
naming the key, the expected and the found shape.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable
from collections.abc import Iterable
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any
from typing import Literal

import numpy as np
from flax import traverse_util

PathTuple = tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Skip:
    """A source key deliberately not converted, with the reason (shown in the report)."""

    reason: str


@dataclasses.dataclass(frozen=True)
class Target:
    """Where a source array goes, and how its values are transformed (transpose, reshape, ...)."""

    path: PathTuple
    transform: Callable[[np.ndarray], np.ndarray] | None = None


# What a source key becomes: a target leaf, a deliberate skip, or None (unexpected: an error).
Decide = Callable[[str], "Target | Skip | None"]


class ConversionError(ValueError):
    """A conversion that would leave a leaf unfilled, fill it twice, drop a source key or mismatch a shape."""


@dataclasses.dataclass
class ConversionReport:
    loaded: dict[str, str] = dataclasses.field(default_factory=dict)  # target path -> source key
    skipped: dict[str, str] = dataclasses.field(default_factory=dict)  # source key -> reason
    initialised: list[str] = dataclasses.field(default_factory=list)  # target paths kept from fresh init
    notes: list[str] = dataclasses.field(default_factory=list)

    def summary(self) -> str:
        lines = [
            f"loaded {len(self.loaded)} target leaves, skipped {len(self.skipped)} source keys, "
            f"freshly initialised {len(self.initialised)} target leaves"
        ]
        lines += [f"  skipped {k}: {why}" for k, why in sorted(self.skipped.items())]
        lines += [f"  initialised {p}" for p in self.initialised]
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def path_str(path: tuple) -> str:
    """``("a", "blocks", 0, "kernel")`` -> ``"a/blocks/0/kernel"``."""
    return "/".join(str(p) for p in path)


def convert_tree(
    source: dict[str, np.ndarray],
    target: dict[PathTuple, Any],
    decide: Decide,
    *,
    init: dict[PathTuple, np.ndarray] | None = None,
    allow_init: tuple[str, ...] = (),
    where: str = "source",
) -> tuple[dict[PathTuple, np.ndarray], ConversionReport]:
    """Map ``source`` (flat key -> array) onto ``target`` (path -> anything with .shape/.dtype).

    Target leaves not filled from the source are taken from ``init`` only when their path matches one of the
    ``allow_init`` regexes (full match); anything else missing is an error. Returns (flat result, report).
    """
    report = ConversionReport()
    out: dict[PathTuple, np.ndarray] = {}
    unmapped = []
    for key in sorted(source):
        decision = decide(key)
        if decision is None:
            unmapped.append(key)
            continue
        if isinstance(decision, Skip):
            report.skipped[key] = decision.reason
            continue
        path = decision.path
        if path not in target:
            raise ConversionError(
                f"{where} key {key!r} maps to {path_str(path)!r}, which is not a parameter of the target model"
            )
        if path in out:
            raise ConversionError(
                f"target leaf {path_str(path)!r} filled twice: by {report.loaded[path_str(path)]!r} and by {key!r}"
            )
        value = np.asarray(source[key])
        if decision.transform is not None:
            value = decision.transform(value)
        expected = tuple(target[path].shape)
        if tuple(value.shape) != expected:
            raise ConversionError(
                f"{where} key {key!r} -> {path_str(path)!r}: expected shape {expected}, found {tuple(value.shape)}"
            )
        out[path] = value.astype(np.dtype(target[path].dtype))
        report.loaded[path_str(path)] = key
    if unmapped:
        raise ConversionError(
            f"{where}: unexpected keys ({len(unmapped)}), neither converted nor explicitly skipped: "
            f"{unmapped[:10]}" + (" ..." if len(unmapped) > 10 else "")
        )
    missing = [p for p in target if p not in out]
    patterns = [re.compile(p) for p in allow_init]
    not_allowed = [p for p in missing if not any(r.fullmatch(path_str(p)) for r in patterns)]
    if not_allowed:
        raise ConversionError(
            f"{len(not_allowed)} target leaf/leaves not filled from the {where}: "
            f"{[path_str(p) for p in not_allowed[:10]]}" + (" ..." if len(not_allowed) > 10 else "")
        )
    for p in missing:
        if init is None or p not in init:
            raise ConversionError(
                f"target leaf {path_str(p)!r} must be initialised but no init value was given"
            )
        out[p] = np.asarray(init[p])
        report.initialised.append(path_str(p))
    return out, report


def regex_decide(table: list[tuple[str, Callable[[re.Match], Target | Skip]]]) -> Decide:
    """A ``Decide`` from (regex, match -> Target|Skip) pairs; the first full match wins."""
    compiled = [(re.compile(p), f) for p, f in table]

    def decide(key: str) -> Target | Skip | None:
        for regex, fn in compiled:
            m = regex.fullmatch(key)
            if m:
                return fn(m)
        return None

    return decide


# ---- declarative rows: (source key, target path, transform kind) ----------------------------------------------

Kind = Literal["copy", "linear", "conv", "qkv", "qkv_bias", "attn_out"]


@dataclasses.dataclass(frozen=True)
class Rule:
    """Fill target leaf ``dst`` (a param path) from source key ``src`` with transform ``kind``."""

    src: str
    dst: tuple[str | int, ...]
    kind: Kind = "copy"


def source_shape(kind: Kind, target: tuple[int, ...]) -> tuple[int, ...]:
    """The torch shape a source tensor must have to become a target leaf of shape ``target``."""
    if kind == "copy":
        return target
    if kind == "linear":  # (in, out) <- (out, in)
        return (target[1], target[0])
    if kind == "conv":  # (kh, kw, in, out) <- (out, in, kh, kw)
        return (target[3], target[2], target[0], target[1])
    if kind == "qkv":  # (D, 3, N, H) <- (3*N*H, D)
        return (target[1] * target[2] * target[3], target[0])
    if kind == "qkv_bias":  # (3, N, H) <- (3*N*H,)
        return (math.prod(target),)
    if kind == "attn_out":  # (N, H, D) <- (D, N*H)
        return (target[2], target[0] * target[1])
    raise ValueError(f"unknown rule kind {kind!r}")


def apply_kind(kind: Kind, x: np.ndarray, target: tuple[int, ...]) -> np.ndarray:
    """A torch tensor ``x`` -> the target leaf of shape ``target`` by transform ``kind`` (float32, contiguous)."""
    if kind == "copy":
        y = x
    elif kind == "linear":
        y = x.T
    elif kind == "conv":
        y = x.transpose(2, 3, 1, 0)
    elif kind in ("qkv", "attn_out"):
        y = x.T.reshape(target)
    elif kind == "qkv_bias":
        y = x.reshape(target)
    else:
        raise ValueError(f"unknown rule kind {kind!r}")
    return np.ascontiguousarray(y, dtype=np.float32)


@dataclasses.dataclass
class ConversionResult:
    """Converted params plus the completeness bookkeeping."""

    params: dict
    used: list[str]
    skipped: list[str]


def convert_by_rules(
    source: Mapping[str, np.ndarray],
    rules: Iterable[Rule],
    target: Mapping,
    *,
    where: str,
    skip: Sequence[str] = (),
) -> ConversionResult:
    """Apply ``rules`` to ``source`` to fill every leaf of ``target`` (a pure dict of shapes) once.

    ``skip`` lists regexes of source keys that are allowed to remain unused (reported as skipped). The
    completeness rule is :func:`convert_tree`'s; this adds the declarative rows, the missing-key check (a rule's
    source key must exist) and the source-shape check per kind.
    """
    rules = list(rules)
    flat_target = traverse_util.flatten_dict(dict(target))
    by_str = {path_str(p): p for p in flat_target}
    table: dict[str, Target] = {}
    for rule in rules:
        dst_s = path_str(rule.dst)
        if dst_s not in by_str:
            raise ConversionError(
                f"{where}: rule for {rule.src!r} targets {dst_s}, which the model does not have"
            )
        tshape = tuple(int(s) for s in flat_target[by_str[dst_s]].shape)
        if rule.src not in source:
            raise ConversionError(
                f"{where}: missing key {rule.src!r} (needed for {dst_s}, shape {source_shape(rule.kind, tshape)})"
            )
        if rule.src in table:
            raise ConversionError(
                f"{where}: two rules read {rule.src!r} ({path_str(table[rule.src].path)} and {dst_s})"
            )
        table[rule.src] = Target(by_str[dst_s], _checked_transform(rule, tshape, dst_s, where))
    skip_res = [re.compile(s) for s in skip]

    def decide(key: str) -> Target | Skip | None:
        if key in table:
            return table[key]
        if any(r.fullmatch(key) for r in skip_res):
            return Skip("matches the skip list")
        return None

    flat, report = convert_tree(dict(source), flat_target, decide, where=where)
    return ConversionResult(
        traverse_util.unflatten_dict(flat), [r.src for r in rules], sorted(report.skipped)
    )


def _checked_transform(rule: Rule, tshape: tuple[int, ...], dst_s: str, where: str):
    """The value transform of one rule, checking the source tensor's dtype and (torch) shape first."""

    def transform(x: np.ndarray) -> np.ndarray:
        expected = source_shape(rule.kind, tshape)
        if tuple(x.shape) != expected:
            raise ConversionError(
                f"{where}: key {rule.src!r}: expected shape {expected}, found {tuple(x.shape)} (for {dst_s})"
            )
        if not np.issubdtype(x.dtype, np.floating) and x.dtype.name != "bfloat16":
            raise ConversionError(f"{where}: key {rule.src!r}: expected a float tensor, found {x.dtype}")
        return apply_kind(rule.kind, x.astype(np.float32), tshape)

    return transform
