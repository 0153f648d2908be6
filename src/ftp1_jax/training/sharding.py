"""The (data, fsdp) mesh and MaxText-style logical-axis rules that place parameters on it.

Each parameter gets logical axis names from `ShardingConfig.param_rules` (path regex -> axes), and each
logical name maps to a mesh axis through `ShardingConfig.logical_rules`. Mesh axes of size 1 are dropped, so
one table works on 1 device and on a pod. Batches are split over all devices on their leading axis.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType
from jax.sharding import Mesh
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from ftp1_jax.shared import params_io
from ftp1_jax.training import paths as _paths
from ftp1_jax.training.config import ShardingConfig

MESH_AXES = ("data", "fsdp")
BATCH_AXES = ("data", "fsdp")  # a batch's leading axis is split over every device


def make_mesh(cfg: ShardingConfig, devices: list[jax.Device] | None = None) -> Mesh:
    """A (data, fsdp) mesh over `devices` (default: all); `cfg.data == -1` takes what fsdp leaves."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if cfg.fsdp <= 0 or n % cfg.fsdp:
        raise ValueError(f"sharding.fsdp={cfg.fsdp} must be positive and divide the device count {n}")
    data = n // cfg.fsdp if cfg.data == -1 else cfg.data
    if data * cfg.fsdp != n:
        raise ValueError(f"sharding.data x sharding.fsdp = {data} x {cfg.fsdp} != {n} devices")
    grid = np.asarray(devices, dtype=object).reshape(data, cfg.fsdp)
    return Mesh(grid, MESH_AXES, axis_types=(AxisType.Auto,) * 2)


def batch_spec() -> P:
    """The PartitionSpec of every batch array: leading axis over all devices."""
    return P(BATCH_AXES)


def _auto_spec(path: str, shape: tuple[int, ...], itemsize: int, mesh: Mesh, cfg: ShardingConfig) -> P:
    fsdp = mesh.shape["fsdp"]
    if fsdp == 1 or math.prod(shape) * itemsize < cfg.min_shard_bytes:
        return P()
    order = sorted(range(len(shape)), key=lambda i: -shape[i])
    for dim in order:
        if shape[dim] % fsdp == 0:
            spec = [None] * len(shape)
            spec[dim] = "fsdp"
            return P(*spec)
    raise ValueError(
        f"parameter {path!r} of shape {shape} has no dim divisible by fsdp={fsdp}; add a sharding.param_rules "
        f"entry for it (e.g. [{path!r}, 'replicated'])"
    )


def _rule_spec(path: str, shape: tuple[int, ...], axes: str, mesh: Mesh, cfg: ShardingConfig) -> P:
    names = [a.strip() for a in axes.split(",")]
    if len(names) != len(shape):
        raise ValueError(
            f"sharding rule axes {axes!r} name {len(names)} dims but parameter {path!r} has shape {shape}"
        )
    logical = dict(cfg.logical_rules)
    spec: list[str | None] = []
    used: set[str] = set()
    for dim, name in zip(shape, names):
        if name in ("", "_"):
            spec.append(None)
            continue
        if name not in logical:
            raise ValueError(
                f"logical axis {name!r} (parameter {path!r}) has no entry in sharding.logical_rules"
            )
        axis = logical[name] or None
        if axis is None or mesh.shape[axis] == 1 or axis in used:
            spec.append(None)
            continue
        if dim % mesh.shape[axis]:
            raise ValueError(
                f"parameter {path!r}: dim of size {dim} (logical {name!r}) does not divide mesh axis "
                f"{axis!r} of size {mesh.shape[axis]}"
            )
        used.add(axis)
        spec.append(axis)
    return P(*spec)


def param_specs(params: Mapping[str, Any], mesh: Mesh, cfg: ShardingConfig) -> dict[str, Any]:
    """PartitionSpec per leaf of a nested param dict (leaves: arrays or ShapeDtypeStructs)."""
    patterns = _paths.compile_patterns([r[0] for r in cfg.param_rules], "sharding.param_rules")
    rules = list(zip(patterns, [r[1] for r in cfg.param_rules]))

    def spec_of(path: str, leaf: Any) -> P:
        shape, itemsize = tuple(leaf.shape), np.dtype(leaf.dtype).itemsize
        for pattern, axes in rules:
            if pattern.search(path):
                if axes == "auto":
                    return _auto_spec(path, shape, itemsize, mesh, cfg)
                if axes == "replicated":
                    return P()
                return _rule_spec(path, shape, axes, mesh, cfg)
        raise ValueError(
            f"parameter {path!r} matches no sharding.param_rules entry; end the table with ['.*', 'auto']"
        )

    return _paths.map_with_path(spec_of, params)


def named(mesh: Mesh, specs: Any) -> Any:
    """PartitionSpec tree -> NamedSharding tree."""
    return jax.tree.map(lambda s: NamedSharding(mesh, s), specs, is_leaf=lambda x: isinstance(x, P))


def unsharded_fraction(params: Mapping[str, Any], specs: Mapping[str, Any]) -> float:
    """Fraction of parameter bytes kept whole on every device (a MaxText-style guard rail)."""
    flat_p, flat_s = params_io.flatten(params, sep="/"), params_io.flatten(specs, sep="/")
    total = sum(math.prod(v.shape) * np.dtype(v.dtype).itemsize for v in flat_p.values())
    whole = sum(
        math.prod(v.shape) * np.dtype(v.dtype).itemsize
        for k, v in flat_p.items()
        if all(a is None for a in flat_s[k])
    )
    return whole / max(total, 1)
