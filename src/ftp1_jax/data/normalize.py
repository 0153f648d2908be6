"""Normalisation statistics in FTP-1's JSON format, and the pure functions that apply them.

A stats file (``independent_norm_stats_<mode>_t<0|1>_<type>.json`` per norm domain, ``share_norm_stats_...``
beside the domain folders) holds::

    {"norm_time_dim": bool, "norm_type": "zscore" | "quantile",
     "params":   {"state": {"mean"|"q01": [...], "std"|"q99": [...]}, "actions": {...},
                  "tactile": {"<sensor>_<type>_<shape>": {"mean": nested, "std": nested}
                              | {"mean": [3], "std": [3], "input_preprocess": "div255_mul2_minus1"}
                              | "ignore" | "image_norm"}},
     "norm_dim": {"state": [dims], "actions": [dims], "tactile": {key: [last-axis dims]}},
     "data_dim": {"state": 120, "actions": 120, "tactile": {key: size of the last axis}}}

FTP-1 files load unchanged. Applying follows FTP-1: only ``norm_dim`` of the last axis is transformed;
z-score ``clip((x - mean) / std', -10, 10)`` with std' = 1 where |std| < 1e-8, quantile
``clip((x - q01) / (q99 - q01 + 1e-6) * 2 - 1, -2, 2)``; results are rounded to float32 (written back into
float64 arrays for state/actions); per-domain stats first, then the shared ones.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import pathlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from ftp1_jax.data.errors import DataError
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.shared.files import atomic_write_text

EPS = 1e-8
IMAGE_PREPROCESS = "div255_mul2_minus1"
NORM_TYPES = ("zscore", "quantile")
_CORRUPT_STD = 1000.0
_CORRUPT_MEAN = 1e6


@dataclasses.dataclass(frozen=True, eq=False)
class NormStats:
    """One stats file. ``params`` values are float64 arrays (or the strings ``ignore`` / ``image_norm``).

    Two are equal when their statistics are (``source``, where they were read from, does not count), so transforms
    holding them compare by value (``data.transforms``)."""

    norm_type: str
    norm_time_dim: bool
    params: dict[str, Any]
    norm_dim: dict[str, Any]
    data_dim: dict[str, Any]
    source: str = ""

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, NormStats):
            return NotImplemented
        return (
            (self.norm_type, self.norm_time_dim, self.norm_dim, self.data_dim)
            == (other.norm_type, other.norm_time_dim, other.norm_dim, other.data_dim)
        ) and _tree_equal(self.params, other.params)

    @classmethod
    def from_json(cls, payload: dict, *, source: str = "", sanitize: bool = True) -> NormStats:
        """Parse FTP-1's JSON dict; ``sanitize`` resets corrupt state/action dims as FTP-1's loader does."""
        for field in ("norm_type", "params", "norm_dim", "data_dim"):
            if field not in payload:
                raise DataError(f"norm stats {source}: missing field {field!r}")
        if payload["norm_type"] not in NORM_TYPES:
            raise DataError(
                f"norm stats {source}: norm_type must be one of {NORM_TYPES}, found {payload['norm_type']!r}"
            )
        params = _to_arrays(payload["params"])
        if sanitize:
            params = _sanitize(params)
        return cls(
            norm_type=payload["norm_type"],
            norm_time_dim=bool(payload.get("norm_time_dim", False)),
            params=params,
            norm_dim=payload["norm_dim"],
            data_dim=payload["data_dim"],
            source=source,
        )

    def to_json(self) -> dict:
        """The JSON-able dict (arrays as nested lists)."""
        return {
            "norm_time_dim": self.norm_time_dim,
            "norm_type": self.norm_type,
            "params": _to_lists(self.params),
            "norm_dim": self.norm_dim,
            "data_dim": self.data_dim,
        }

    @classmethod
    def load(cls, path: str | os.PathLike) -> NormStats:
        path = pathlib.Path(path)
        try:
            payload = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise DataError(f"cannot read norm stats file {path}: {err}") from err
        return cls.from_json(payload, source=str(path))

    def save(self, path: str | os.PathLike) -> None:
        """Write in FTP-1's layout (indent 4, numeric lists inline), atomically (temporary file + rename)."""
        atomic_write_text(path, _dump_inline_lists(self.to_json()))

    @classmethod
    def empty(cls, norm_type: str = "zscore", norm_time_dim: bool = False) -> NormStats:
        return cls(norm_type, norm_time_dim, {}, {}, {})


def _tree_equal(a: Any, b: Any) -> bool:
    """Nested dicts of arrays / strings, compared leaf by leaf (arrays: same shape and values)."""
    if isinstance(a, dict) or isinstance(b, dict):
        return (
            isinstance(a, dict)
            and isinstance(b, dict)
            and a.keys() == b.keys()
            and all(_tree_equal(a[k], b[k]) for k in a)
        )
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    return a == b


def _to_arrays(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: (v if k == "input_preprocess" else _to_arrays(v)) for k, v in value.items()}
    if isinstance(value, list):
        return np.asarray(value, dtype=np.float64)
    return value


def _to_lists(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _to_lists(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _sanitize(params: dict) -> dict:
    out = dict(params)
    for key in ("state", "actions"):
        p = params.get(key)
        if not isinstance(p, dict) or "mean" not in p or "std" not in p:
            continue
        mean, std = np.array(p["mean"], dtype=np.float64), np.array(p["std"], dtype=np.float64)
        bad = (
            ~np.isfinite(std)
            | (np.abs(std) > _CORRUPT_STD)
            | ~np.isfinite(mean)
            | (np.abs(mean) > _CORRUPT_MEAN)
        )
        if np.any(bad):
            mean[bad], std[bad] = 0.0, 1.0
            out[key] = {**p, "mean": mean, "std": std}
    return out


def _dump_inline_lists(obj: Any, indent: int = 0) -> str:
    pad = " " * indent
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{pad}    {json.dumps(k)}: {_dump_inline_lists(v, indent + 4)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    return json.dumps(obj)


# ------------------------------------------------------------------ single arrays
def normalize_array(x: np.ndarray, params: Any, norm_type: str, dtype: Any = np.float32) -> np.ndarray:
    """Normalise ``x`` (..., D) with one params entry; returns ``dtype`` (``ignore`` returns ``x`` as is)."""
    if isinstance(params, str):
        if params == "ignore":
            return x
        if params == "image_norm":
            return (np.asarray(x) / 255.0 * 2.0 - 1.0).astype(dtype)
        raise DataError(f"unknown norm params string {params!r}")
    x = np.asarray(x)
    if x.dtype == np.uint8 and x.ndim >= 1 and x.size > 4096:
        return _normalize_uint8_lut(x, params, norm_type, dtype)
    return _direct(x, params, norm_type, dtype)


def _normalize_uint8_lut(x: np.ndarray, params: dict, norm_type: str, dtype: Any) -> np.ndarray:
    """uint8 input: the result depends only on (value, last-axis index), so normalise the 256 values once
    (same float64 arithmetic, hence bitwise the same result) and gather."""
    shape = np.broadcast_shapes(*(np.shape(v) for k, v in params.items() if k != "input_preprocess"))
    if len(shape) > 1:  # per-element stats over more than the last axis: no small table
        return _direct(x, params, norm_type, dtype)
    c = x.shape[-1]
    table = _uint8_table(params, norm_type, np.dtype(dtype), c)  # (C, 256), read-only
    pairs = c if c % 2 else c // 2  # byte pairs per period of the channel pattern
    if table.dtype.itemsize == 4 and pairs <= 4 and x.size % (2 * pairs) == 0 and x.size >= 1 << 16:
        return _gather_byte_pairs(np.ascontiguousarray(x), table, pairs)
    flat = x.reshape(-1, c)
    out = np.empty(flat.shape, dtype=table.dtype)
    for j in range(c):
        # uint8 indices are always in 0..255: mode="clip" changes nothing but skips numpy's buffered check.
        out[:, j] = np.take(table[j], flat[:, j], mode="clip")
    return out.reshape(x.shape)


def _gather_byte_pairs(x: np.ndarray, table: np.ndarray, pairs: int) -> np.ndarray:
    """The table gather two bytes at a time: the flat uint8 data read as 16-bit values, each mapped to the
    two 4-byte table entries of its two bytes (a 65536-entry table per position of the byte pair in the
    channel pattern). Half the gathers, and the same values as the byte-wise gather."""
    tables = _pair_tables(table, pairs)
    src = x.reshape(-1).view("<u2").reshape(-1, pairs)
    out = np.empty(x.shape, dtype=table.dtype)
    dst = out.reshape(-1).view(np.uint64).reshape(-1, pairs)
    for j in range(pairs):
        dst[:, j] = np.take(tables[j], src[:, j], mode="clip")
    return out


_PAIR_CACHE: collections.OrderedDict[tuple, list[np.ndarray]] = collections.OrderedDict()
_PAIR_CACHE_SIZE = 8  # each entry is pairs * 512 KiB


def _pair_tables(table: np.ndarray, pairs: int) -> list[np.ndarray]:
    """For pair position j: a (65536,) 8-byte table whose entry v holds (table[c0][v & 255], table[c1][v >> 8])
    with c0, c1 = 2j mod C, 2j + 1 mod C (little-endian 16-bit reads: the first byte is the low one)."""
    key = (table.dtype.str, table.shape, table.tobytes())
    hit = _PAIR_CACHE.get(key)
    if hit is not None:
        _PAIR_CACHE.move_to_end(key)
        return hit
    c = table.shape[0]
    v = np.arange(1 << 16)
    lo, hi = v & 0xFF, v >> 8
    out = []
    for j in range(pairs):
        t = np.empty((1 << 16, 2), dtype=table.dtype)
        t[:, 0] = table[(2 * j) % c][lo]
        t[:, 1] = table[(2 * j + 1) % c][hi]
        t = t.view(np.uint64).reshape(-1)
        t.flags.writeable = False
        out.append(t)
    _PAIR_CACHE[key] = out
    if len(_PAIR_CACHE) > _PAIR_CACHE_SIZE:
        _PAIR_CACHE.popitem(last=False)
    return out


_LUT_CACHE: collections.OrderedDict[tuple, np.ndarray] = collections.OrderedDict()
_LUT_CACHE_SIZE = 64


def _uint8_table(params: dict, norm_type: str, dtype: np.dtype, channels: int) -> np.ndarray:
    """(C, 256) table of ``_direct`` over every uint8 value, cached by the parameter values (bounded LRU)."""
    key = (
        norm_type,
        dtype.str,
        channels,
        tuple(
            (k, v)
            if isinstance(v, str) or v is None
            else (k, np.shape(v), np.asarray(v).dtype.str, np.asarray(v).tobytes())
            for k, v in sorted(params.items(), key=lambda kv: kv[0])
        ),
    )
    table = _LUT_CACHE.get(key)
    if table is not None:
        _LUT_CACHE.move_to_end(key)
        return table
    values = np.broadcast_to(np.arange(256, dtype=np.uint8)[:, None], (256, channels))
    table = np.ascontiguousarray(_direct(values, params, norm_type, dtype).T)
    table.flags.writeable = False
    _LUT_CACHE[key] = table
    if len(_LUT_CACHE) > _LUT_CACHE_SIZE:
        _LUT_CACHE.popitem(last=False)
    return table


def _direct(x: np.ndarray, params: dict, norm_type: str, dtype: Any) -> np.ndarray:
    if params.get("input_preprocess") == IMAGE_PREPROCESS:
        x = x / 255.0 * 2.0 - 1.0
    elif params.get("input_preprocess") is not None:
        raise DataError(f"unknown input_preprocess {params['input_preprocess']!r}")
    if norm_type == "zscore":
        std = np.asarray(params["std"])
        safe = np.where(np.abs(std) < EPS, 1.0, std)
        y = np.clip((x - params["mean"]) / safe, -10.0, 10.0)
    elif norm_type == "quantile":
        q01, q99 = params["q01"], params["q99"]
        y = np.clip((x - q01) / (q99 - q01 + 1e-6) * 2.0 - 1.0, -2.0, 2.0)
    else:
        raise DataError(f"unknown norm_type {norm_type!r}")
    return y.astype(dtype)


def unnormalize_array(y: np.ndarray, params: Any, norm_type: str) -> np.ndarray:
    """Inverse of ``normalize_array`` (without the clip; the same |std| < 1e-8 -> 1 guard), float64."""
    if isinstance(params, str):
        if params == "ignore":
            return y
        if params == "image_norm":
            return (np.asarray(y, dtype=np.float64) + 1.0) / 2.0 * 255.0
        raise DataError(f"unknown norm params string {params!r}")
    y = np.asarray(y, dtype=np.float64)
    if norm_type == "zscore":
        std = np.asarray(params["std"])
        x = y * np.where(np.abs(std) < EPS, 1.0, std) + params["mean"]
    elif norm_type == "quantile":
        x = (y + 1.0) / 2.0 * (params["q99"] - params["q01"]) + params["q01"]
    else:
        raise DataError(f"unknown norm_type {norm_type!r}")
    if isinstance(params, dict) and params.get("input_preprocess") == IMAGE_PREPROCESS:
        x = (x + 1.0) / 2.0 * 255.0
    return x


# ------------------------------------------------------------------ examples
def group_names(example: dict[str, Any]) -> list[str]:
    """The tactile group names of a flat example (its ``tactile/<group>`` keys), sorted."""
    return sorted(k.split("/", 1)[1] for k in example if k.startswith("tactile/"))


def tactile_stats_key(name: str, example: dict, stats: NormStats) -> str | None:
    """Key of ``stats.params['tactile']`` for tactile group ``name`` of a flat example (``data.transforms``):
    the name itself, else ``<sensor>_<type>_<per-area shape>`` (from ``tactile_sensor/<name>``,
    ``tactile_type/<name>`` and the shape of ``tactile/<name>`` (T, N, *D), or (B, T, N, *D) when
    ``tactile_area/<name>`` is (B, N)); None if neither is present."""
    tac = stats.params.get("tactile", {})
    if name in tac:
        return name
    sensor = example.get(f"tactile_sensor/{name}")
    ttype = example.get(f"tactile_type/{name}")
    areas = example.get(f"tactile_area/{name}")
    if sensor is None or ttype is None:
        return None
    arr = np.asarray(example[f"tactile/{name}"])
    lead = 1 + (np.asarray(areas).ndim if areas is not None else 1)
    key = TactileSensor(str(sensor), str(ttype), arr.shape[lead:]).key
    return key if key in tac else None


def _apply(example: dict, stats: NormStats, inverse: bool) -> dict:
    out = dict(example)
    for key in stats.data_dim:
        if key == "tactile":
            for name in group_names(example):
                arr = example[f"tactile/{name}"]
                skey = tactile_stats_key(name, example, stats)
                if skey is None:
                    raise DataError(
                        f"no tactile norm stats for {name!r} (sensor {example.get(f'tactile_sensor/{name}')!r}, "
                        f"type {example.get(f'tactile_type/{name}')!r}, shape {np.shape(arr)}) in {stats.source}; "
                        f"have {sorted(stats.params.get('tactile', {}))}"
                    )
                out[f"tactile/{name}"] = _apply_one(
                    arr,
                    stats.params["tactile"][skey],
                    stats.norm_dim["tactile"][skey],
                    stats.data_dim["tactile"][skey],
                    stats.norm_type,
                    inverse,
                    f"tactile/{name}",
                    stats.source,
                )
        elif key in example and key in stats.params:
            out[key] = _apply_one(
                example[key],
                stats.params[key],
                stats.norm_dim[key],
                stats.data_dim[key],
                stats.norm_type,
                inverse,
                key,
                stats.source,
            )
    return out


def _apply_one(
    arr: np.ndarray,
    params: Any,
    norm_dim: Sequence[int],
    data_dim: int,
    norm_type: str,
    inverse: bool,
    name: str,
    source: str,
) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape[-1] != int(data_dim):
        raise DataError(f"{name}: last axis {arr.shape[-1]} != data_dim {data_dim} of {source}")
    if isinstance(params, str) and params == "ignore":
        return arr
    dims = np.asarray(norm_dim, dtype=np.int64)
    if not inverse and 0 < dims.size == arr.shape[-1] and np.array_equal(dims, np.arange(dims.size)):
        # Every dim, in order: ``new`` is already the whole result (no gather, copy and scatter).
        new = normalize_array(arr, params, norm_type)
        return new.astype(arr.dtype, copy=False) if arr.dtype.kind == "f" else new
    part = arr[..., dims]
    if inverse:
        out = arr.astype(np.float64, copy=True)
        out[..., dims] = unnormalize_array(part, params, norm_type)
        return out
    new = normalize_array(part, params, norm_type)
    out = arr.astype(arr.dtype if arr.dtype.kind == "f" else new.dtype, copy=True)
    out[..., dims] = new
    return out


def normalize(example: dict, stats: Sequence[NormStats]) -> dict:
    """Normalise ``state`` (T, 120), ``actions`` (H, 120) and every ``tactile/<group>`` (T, N, *D) of a flat
    example (``data.transforms``) with ``stats`` applied in order.

    A group's stats are found by its name or by ``tactile_sensor/<group>``, ``tactile_type/<group>`` and its
    per-area shape (``tactile_stats_key``); other keys pass through. Pure: returns a new dict.
    """
    for s in stats:
        example = _apply(example, s, inverse=False)
    return example


def unnormalize(example: dict, stats: Sequence[NormStats]) -> dict:
    """Inverse of ``normalize`` (stats applied in reverse order); e.g. model ``actions`` (H, 120) back to raw
    units, float64."""
    for s in reversed(list(stats)):
        example = _apply(example, s, inverse=True)
    return example


def image_affine(params: Any, norm_type: str, channels: int) -> tuple[np.ndarray, float]:
    """For uint8 image tactile: (``scale_offset`` (2, C) float32, clip) with
    ``normalize_array(x) ~= clip(x * scale + offset, -clip, clip)`` (float32 rounding), for on-device use."""
    if isinstance(params, str):
        if params == "image_norm":
            return np.array([[2.0 / 255.0] * channels, [-1.0] * channels], dtype=np.float32), np.inf
        raise DataError(f"image tactile params {params!r} have no affine form")
    pre = params.get("input_preprocess") == IMAGE_PREPROCESS
    a, b = (2.0 / 255.0, -1.0) if pre else (1.0, 0.0)
    if norm_type == "zscore":
        std = np.asarray(params["std"], dtype=np.float64)
        std = np.where(np.abs(std) < EPS, 1.0, std)
        scale, offset, clip = a / std, (b - np.asarray(params["mean"])) / std, 10.0
    else:
        d = np.asarray(params["q99"], dtype=np.float64) - np.asarray(params["q01"]) + 1e-6
        scale, offset, clip = 2.0 * a / d, 2.0 * (b - np.asarray(params["q01"])) / d - 1.0, 2.0
    out = np.stack([np.broadcast_to(scale, (channels,)), np.broadcast_to(offset, (channels,))]).astype(
        np.float32
    )
    return out, clip


def stats_file_names(
    mode: str = "all", norm_time_dim: bool = False, norm_type: str = "zscore"
) -> tuple[str, str]:
    """(per-domain file name, shared file name) as FTP-1 names them."""
    suffix = f"{mode}_t{int(bool(norm_time_dim))}_{norm_type}.json"
    return f"independent_norm_stats_{suffix}", f"share_norm_stats_{suffix}"


def load_domain_stats(
    stats_dir: str | os.PathLike,
    norm_domain: str,
    *,
    mode: str = "all",
    norm_time_dim: bool = False,
    norm_type: str = "zscore",
) -> list[NormStats]:
    """[per-domain stats, shared stats] from ``stats_dir`` (FTP-1's ``assets/<config>/<repo_id>/`` or a
    checkpoint's ``normalization/``). A missing shared file counts as empty; a missing domain file is an error."""
    stats_dir = pathlib.Path(stats_dir)
    ind_name, share_name = stats_file_names(mode, norm_time_dim, norm_type)
    ind = stats_dir / norm_domain / ind_name
    if not ind.is_file():
        raise DataError(
            f"missing norm stats for domain {norm_domain!r}: {ind} does not exist; compute them with "
            f"`python scripts/compute_norm_stats.py --config=<your config>` (it writes {stats_dir}/<domain>/)"
        )
    out = [NormStats.load(ind)]
    share = stats_dir / share_name
    out.append(NormStats.load(share) if share.is_file() else NormStats.empty(norm_type, norm_time_dim))
    return out
