"""Layers stacked on a leading axis: built with ``nnx.vmap``, run with ``jax.lax.scan`` (+ remat)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
from flax import nnx

REMAT_POLICIES = {
    "nothing_saveable": jax.checkpoint_policies.nothing_saveable,
    "dots_saveable": jax.checkpoint_policies.dots_saveable,
    "dots_with_no_batch_dims_saveable": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
    "everything_saveable": jax.checkpoint_policies.everything_saveable,
}


def make_stacked(factory: Callable[[nnx.Rngs], nnx.Module], depth: int, rngs: nnx.Rngs) -> nnx.Module:
    """Build ``depth`` independent copies of ``factory(rngs)`` whose parameters share a leading axis of size depth."""

    @nnx.split_rngs(splits=depth)
    @nnx.vmap(in_axes=(0,), out_axes=0, transform_metadata={nnx.PARTITION_NAME: None})
    def build(rngs: nnx.Rngs) -> nnx.Module:
        return factory(rngs)

    return build(rngs)


def scan_stacked(
    layers: nnx.Module,
    step: Callable[[nnx.Module, Any, Any], tuple[Any, Any]],
    carry: Any,
    xs: Any = None,
    *,
    remat_policy: str = "nothing_saveable",
) -> tuple[Any, Any]:
    """Run ``step(layer, carry, x) -> (carry, y)`` over the stacked layers (and per-layer ``xs``), rematerialised.

    Returns the final carry and the per-layer outputs stacked on a leading axis.
    """
    if remat_policy not in REMAT_POLICIES:
        raise ValueError(f"unknown remat_policy {remat_policy!r}; expected one of {sorted(REMAT_POLICIES)}")
    graphdef, state = nnx.split(layers)

    def body(carry, scanned):
        layer_state, x = scanned
        return step(nnx.merge(graphdef, layer_state), carry, x)

    body = jax.checkpoint(body, policy=REMAT_POLICIES[remat_policy], prevent_cse=False)
    return jax.lax.scan(body, carry, (state, xs))
