"""The schema engine on its own (shared/cli.py), with a schema that is not the training config."""

from __future__ import annotations

import dataclasses
from typing import Literal

import pytest

from ftp1_jax.shared import cli


@dataclasses.dataclass(frozen=True)
class Inner:
    size: tuple[int, ...] = (1,)
    mode: Literal["a", "b"] = "a"


@dataclasses.dataclass(frozen=True)
class Outer:
    rate: float = 0.5
    note: str | None = None
    inner: Inner = Inner()


SCHEMA = {"run": Outer}


def test_build_coerces_nested_tables():
    built = cli.build_dataclass(Outer, {"rate": 2, "inner": {"size": [3, 4], "mode": "b"}}, "")
    assert built == Outer(rate=2.0, note=None, inner=Inner(size=(3, 4), mode="b"))
    assert isinstance(built.rate, float)
    with pytest.raises(cli.ConfigError, match=r"inner\.mode: expected one of \('a', 'b'\), found 'c'"):
        cli.build_dataclass(Outer, {"inner": {"mode": "c"}}, "")
    with pytest.raises(cli.ConfigError, match=r"unknown config field 'inner\.sise'.*Did you mean 'size'"):
        cli.build_dataclass(Outer, {"inner": {"sise": [1]}}, "")


def test_overrides_parse_by_type_and_round_trip():
    raw = cli.apply_overrides(
        {}, cli.parse_overrides(["--run.inner.size=5,6", "--run.note=none", "--run.rate=1e-3"]), SCHEMA
    )
    assert raw == {"run": {"inner": {"size": [5, 6]}, "note": None, "rate": 1e-3}}
    built = cli.build_dataclass(Outer, raw["run"], "run.")
    assert cli.to_jsonable(built) == {"rate": 1e-3, "note": None, "inner": {"size": [5, 6], "mode": "a"}}
    assert cli.field_type_at(["run", "inner", "mode"], SCHEMA) == Literal["a", "b"]
    with pytest.raises(cli.ConfigError, match=r"--run\.rate=fast: expected a number"):
        cli.apply_overrides({}, {"run.rate": "fast"}, SCHEMA)
    with pytest.raises(cli.ConfigError, match=r"--run\.inner\.size\[1\]=x: expected an integer"):
        cli.apply_overrides({}, {"run.inner.size": "5,x"}, SCHEMA)
    with pytest.raises(cli.ConfigError, match="is a section"):
        cli.field_type_at(["run", "inner"], SCHEMA)
