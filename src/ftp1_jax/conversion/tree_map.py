"""Checked conversion of a foreign flat parameter dict into our parameter tree.

Every conversion is a pure function ``source -> (our pure dict, report)`` built from a *rule*: a function that maps
one source key to ``(target path, value transform)`` or to ``Skip(reason)`` (``regex_rule`` builds one from a
regex table, as the openpi and FTP-1 importers do; ``conversion.t3.convert_by_rules`` from a list of
declarative (source key, target path, transform kind) rows, as the T3 and tactile importers do). ``convert_tree`` then enforces the
completeness rule: every target leaf is filled exactly once (or explicitly left to fresh initialisation), every
source key is used or reported as skipped, and every shape matches, each failure naming the key, the expected and
the found shape.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from typing import Any

import numpy as np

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


Rule = Callable[[str], "Target | Skip | None"]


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
    rule: Rule,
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
        decision = rule(key)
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


def regex_rule(table: list[tuple[str, Callable[[re.Match], Target | Skip]]]) -> Rule:
    """A rule from (regex, match -> Target|Skip) pairs; the first full match wins."""
    compiled = [(re.compile(p), f) for p, f in table]

    def rule(key: str) -> Target | Skip | None:
        for regex, fn in compiled:
            m = regex.fullmatch(key)
            if m:
                return fn(m)
        return None

    return rule
