"""The domain-parallel train step: one domain per device, FTP-1's DDP gradient rule, FSDP at rest.

Per device (inside `jax.shard_map` over the whole (data, fsdp) mesh):
  1. all-gather the device's parameter shards over the mesh axes they are split on, cast to the compute dtype;
  2. loss and gradients of `model.compute_loss(rng_d, local_batch, train=True)` on the device's own
     one-domain rows (B_local); encoders of sensors absent there are skipped by the model's `lax.cond`;
  3. reduce the gradients back to the at-rest layout: psum_scatter over the sharded axes, psum over the rest,
     divided by the device count. That is the mean of per-device gradients (DDP averaging); a device that did
     not use an encoder contributes zeros ("average over devices, zero where unused").
Outside shard_map (GSPMD, same jit): `touched` from the presence flags (a sensor's encoder is touched when any
row of the global batch has it), clipping + AdamW over the trainable params, EMA, metrics.

Batch layout (global arrays): every array has leading dim num_devices * B_local, device d (mesh order,
data-major then fsdp) owns rows [d*B_local, (d+1)*B_local), all from one domain. Required keys besides the
model's: `domain_id` int32[N*B]; `tactile_present/<key>` bool[N*B] for every sensor whose encoder exists.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from ftp1_jax.training import ema as _ema
from ftp1_jax.training import optimizer as _optimizer
from ftp1_jax.training import paths as _paths
from ftp1_jax.training import sharding as _sharding
from ftp1_jax.training import state as _state

PRESENT_PREFIX = "tactile_present/"

LossFn = Callable[[Any, jax.Array, dict[str, jax.Array]], jax.Array]


def default_loss(model: Any, rng: jax.Array, batch: dict[str, jax.Array]) -> jax.Array:
    """The model interface the step calls by default: `model.compute_loss(rng, batch, train=True)`, the
    scalar masked MSE of the (one-device, one-domain) batch. `rng` is uint32[2] raw key data."""
    return model.compute_loss(rng, batch, train=True)


def device_rng(step_rng: jax.Array, device_index: jax.Array | int) -> jax.Array:
    """The rng key a device's loss gets: fold_in(step key, device index). Key data uint32[2] in and out."""
    key = jax.random.wrap_key_data(step_rng)
    return jax.random.key_data(jax.random.fold_in(key, device_index))


def step_rng(rng: jax.Array, step: jax.Array | int) -> jax.Array:
    """The step's key: fold_in(run key, step). Key data uint32[2] in and out."""
    return jax.random.key_data(jax.random.fold_in(jax.random.wrap_key_data(rng), step))


@dataclasses.dataclass(frozen=True)
class StepSpec:
    """Static description of a train step: model structure, parameter layout and optimizer."""

    graphdef: Any
    rest: Any  # non-Param model state (replicated, not trained)
    trainable: dict[str, Any]  # nested bools
    specs: dict[str, Any]  # nested PartitionSpecs of params at rest
    tx: optax.GradientTransformationExtraArgs
    schedule: optax.Schedule
    compute_dtype: Any = jnp.float32
    ema_decay: float | None = None
    loss_fn: LossFn = default_loss  # (model, rng, local batch) -> scalar loss


def sensor_touched(trainable_params: Mapping[str, Any], batch: Mapping[str, jax.Array]) -> dict[str, Any]:
    """Nested bool[] per trainable leaf: shared leaves True, encoder leaves True iff their sensor is present
    in some row of the global batch."""
    cache: dict[str, jax.Array] = {}

    def leaf(path: str, _: Any) -> jax.Array:
        key = _paths.sensor_key(path)
        if key is None:
            return jnp.asarray(True)
        if key not in cache:
            flag = PRESENT_PREFIX + key
            if flag not in batch:
                have = sorted(k for k in batch if k.startswith(PRESENT_PREFIX))
                raise KeyError(
                    f"parameter {path!r} belongs to sensor {key!r} but the batch has no {flag!r} (has {have})"
                )
            cache[key] = jnp.any(batch[flag])
        return cache[key]

    return _paths.map_with_path(leaf, trainable_params)


def _gather(x: jax.Array, spec: P, dtype: Any) -> jax.Array:
    x = x.astype(dtype)
    for dim, axis in enumerate(spec):
        if axis is not None:
            x = jax.lax.all_gather(x, axis, axis=dim, tiled=True)
    return x


def _reduce(g: jax.Array, spec: P, num_devices: int) -> jax.Array:
    g = g.astype(jnp.float32)
    sharded: list[str] = []
    for dim, axis in enumerate(spec):
        if axis is not None:
            g = jax.lax.psum_scatter(g, axis, scatter_dimension=dim, tiled=True)
            sharded.extend([axis] if isinstance(axis, str) else list(axis))
    rest = tuple(a for a in _sharding.MESH_AXES if a not in sharded)
    if rest:
        g = jax.lax.psum(g, rest)
    return g / num_devices


def _local_grads(spec: StepSpec, mesh: Mesh, batch_keys: tuple[str, ...]) -> Callable:
    t_specs, f_specs = _state.split_trainable(spec.specs, spec.trainable)
    num_devices = mesh.size

    def local(trainable: Any, frozen: Any, batch: dict[str, jax.Array], rng: jax.Array):
        device = jax.lax.axis_index(_sharding.BATCH_AXES)
        full_t = jax.tree.map(lambda x, s: _gather(x, s, spec.compute_dtype), trainable, t_specs)
        full_f = jax.tree.map(lambda x, s: _gather(x, s, spec.compute_dtype), frozen, f_specs)

        def loss_fn(t: Any) -> jax.Array:
            model = nnx.merge(spec.graphdef, _state.join(t, full_f), spec.rest, copy=True)
            return spec.loss_fn(model, device_rng(rng, device), batch)

        loss, grads = jax.value_and_grad(loss_fn)(full_t)
        grads = jax.tree.map(lambda g, s: _reduce(g, s, num_devices), grads, t_specs)
        return grads, loss.astype(jnp.float32)[None]

    batch_specs = {k: _sharding.batch_spec() for k in batch_keys}
    return jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(t_specs, f_specs, batch_specs, P()),
        out_specs=(t_specs, P(_sharding.BATCH_AXES)),
        # The model is plain per-device code (lax.cond on presence, no pcast), so varying-axis checks are off;
        # every collective is written out explicitly above.
        check_vma=False,
    )


def mean_grads(
    spec: StepSpec, mesh: Mesh, state: _state.TrainState, batch: dict[str, jax.Array]
) -> tuple[dict[str, Any], jax.Array]:
    """Device-averaged gradients of the trainable params (at-rest sharding, float32) and the per-device
    losses f32[N] of `state`'s step on a global batch."""
    trainable, frozen = _state.split_trainable(state.params, spec.trainable)
    rng = step_rng(state.rng, state.step)
    return _local_grads(spec, mesh, tuple(sorted(batch)))(trainable, frozen, batch, rng)


def train_step(
    spec: StepSpec, mesh: Mesh, state: _state.TrainState, batch: dict[str, jax.Array]
) -> tuple[_state.TrainState, dict[str, jax.Array]]:
    """One optimizer step on a global mixed-domain batch. Returns the new state and metrics:
    loss f32[] (mean of per-device losses), device_loss f32[N], grad_norm f32[] (before clipping), lr f32[],
    device_domain int32[N] (the domain of each device's rows)."""
    trainable, frozen = _state.split_trainable(state.params, spec.trainable)
    grads, device_loss = mean_grads(spec, mesh, state, batch)
    touched = sensor_touched(trainable, batch)
    updates, opt_state = spec.tx.update(grads, state.opt_state, trainable, touched=touched)
    new_trainable = _optimizer.apply_updates(trainable, updates, touched)
    ema = None if state.ema is None else _ema.ema_update(state.ema, new_trainable, spec.ema_decay)
    new_state = _state.TrainState(
        step=state.step + 1,
        params=_state.join(new_trainable, frozen),
        opt_state=opt_state,
        ema=ema,
        rng=state.rng,
    )
    metrics = {
        "loss": jnp.mean(device_loss),
        "device_loss": device_loss,
        "grad_norm": _optimizer.global_norm(grads),
        "lr": jnp.asarray(spec.schedule(state.step), jnp.float32),
        "device_domain": batch["domain_id"].reshape(mesh.size, -1)[:, 0],
    }
    return new_state, metrics


def state_shardings(spec: StepSpec, mesh: Mesh, state: _state.TrainState) -> _state.TrainState:
    """NamedShardings for a TrainState: params/opt moments/EMA follow the param specs, scalars replicated."""
    t_specs, _ = _state.split_trainable(spec.specs, spec.trainable)
    rep = P()
    opt = {
        "step": rep,
        "count": jax.tree.map(lambda _: rep, state.opt_state["count"]),
        "mu": t_specs,
        "nu": t_specs,
    }
    specs = _state.TrainState(
        step=rep, params=spec.specs, opt_state=opt, ema=None if state.ema is None else t_specs, rng=rep
    )
    return _sharding.named(mesh, specs)


def jit_train_step(
    spec: StepSpec, mesh: Mesh, state: _state.TrainState, batch: Mapping[str, Any]
) -> Callable:
    """jit of `train_step` with the state donated and kept in its at-rest sharding."""
    st_sh = state_shardings(spec, mesh, state)
    batch_sh = {k: jax.sharding.NamedSharding(mesh, _sharding.batch_spec()) for k in batch}
    rep = jax.sharding.NamedSharding(mesh, P())
    out_metrics = {k: rep for k in ("loss", "device_loss", "grad_norm", "lr", "device_domain")}
    return jax.jit(
        lambda s, b: train_step(spec, mesh, s, b),
        in_shardings=(st_sh, batch_sh),
        out_shardings=(st_sh, out_metrics),
        donate_argnums=(0,),
    )
