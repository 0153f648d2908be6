"""Parameter trees as slash paths (``params_io.flatten(tree, sep="/")``): regex selection and the sensor-key
convention.

Convention: every parameter under `.../tactile/encoders/<key>/...` belongs to the tactile sensor `<key>` and
receives gradient in a step only if some device's batch has `tactile_present/<key>` true for some row;
every other parameter is shared and always receives gradient.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from collections.abc import Iterable
from collections.abc import Mapping
from typing import Any

from ftp1_jax.shared import params_io

ENCODER_PATH = re.compile(r"(?:^|/)tactile/encoders/([^/]+)/")


def map_with_path(fn: Callable[[str, Any], Any], tree: Mapping[str, Any]) -> dict[str, Any]:
    """Apply `fn(path, leaf)` to every leaf of a nested dict (slash paths), keeping the structure."""
    return params_io.unflatten({p: fn(p, v) for p, v in params_io.flatten(tree, sep="/").items()}, sep="/")


def compile_patterns(patterns: Iterable[str], what: str) -> list[re.Pattern[str]]:
    """Compile regexes, naming the config field on a syntax error."""
    out = []
    for pattern in patterns:
        try:
            out.append(re.compile(pattern))
        except re.error as err:
            raise ValueError(f"{what}: invalid regex {pattern!r} ({err})") from err
    return out


def matches_any(path: str, patterns: Iterable[re.Pattern[str]]) -> bool:
    """True when any pattern re.search-es the slash path."""
    return any(p.search(path) for p in patterns)


def check_patterns_used(paths: Iterable[str], patterns: Iterable[re.Pattern[str]], what: str) -> None:
    """Raise if a pattern matches no parameter (a typo would silently train or freeze the wrong set)."""
    paths = list(paths)
    for pattern in patterns:
        if not any(pattern.search(p) for p in paths):
            sample = ", ".join(paths[:6])
            raise ValueError(
                f"{what}: pattern {pattern.pattern!r} matches no parameter (paths look like: {sample}, ...)"
            )


def sensor_key(path: str) -> str | None:
    """The tactile sensor key a parameter belongs to, or None for a shared parameter."""
    found = ENCODER_PATH.search(path)
    return found.group(1) if found else None
