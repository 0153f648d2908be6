"""The train state pytree: every leaf is an array, so it jits, shards and checkpoints as one tree."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

from ftp1_jax.shared import params_io


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrainState:
    """step: int32[]; params: nested dict (all parameters, float32); opt_state: optimizer dict over the
    trainable subset; ema: nested dict over the trainable subset, or None; rng: uint32[2] key data."""

    step: jax.Array
    params: dict[str, Any]
    opt_state: dict[str, Any]
    ema: dict[str, Any] | None
    rng: jax.Array


def split_trainable(params: dict[str, Any], trainable: dict[str, bool]) -> tuple[dict, dict]:
    """Nested params -> (trainable subtree, frozen subtree) by a nested bool mask."""
    flat, mask = params_io.flatten(params, sep="/"), params_io.flatten(trainable, sep="/")
    return (
        params_io.unflatten({k: v for k, v in flat.items() if mask[k]}, sep="/"),
        params_io.unflatten({k: v for k, v in flat.items() if not mask[k]}, sep="/"),
    )


def join(trainable: dict[str, Any], frozen: dict[str, Any]) -> dict[str, Any]:
    """Inverse of `split_trainable`."""
    return params_io.unflatten(
        {**params_io.flatten(trainable, sep="/"), **params_io.flatten(frozen, sep="/")}, sep="/"
    )
