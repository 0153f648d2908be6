"""Building the train state: abstract model, trainable mask, at-rest shardings, sharded creation."""

from __future__ import annotations

from collections.abc import Callable
from collections.abc import Collection
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx
from jax.sharding import Mesh
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from ftp1_jax.models import lora as _lora
from ftp1_jax.shared import params_io
from ftp1_jax.training import domain_step as _domain_step
from ftp1_jax.training import optimizer as _optimizer
from ftp1_jax.training import paths as _paths
from ftp1_jax.training import sharding as _sharding
from ftp1_jax.training import state as _state
from ftp1_jax.training.config import TrainConfig

ModelFactory = Callable[[nnx.Rngs], nnx.Module]


def _split(model: nnx.Module) -> tuple[Any, dict[str, Any], Any]:
    """(graphdef, params as a nested dict with string keys, the other state). nnx.List indices become
    "0", "1", ... (nnx.merge maps them back), so params, specs and checkpoints share one tree structure."""
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    return graphdef, params_io.unflatten(params_io.flatten(nnx.to_pure_dict(params), sep="/"), sep="/"), rest


def abstract_params(factory: ModelFactory, seed: int) -> tuple[Any, dict[str, Any]]:
    """(graphdef, nested dict of ShapeDtypeStruct) without allocating the model."""
    graphdef, params, _ = _split(nnx.eval_shape(lambda: factory(nnx.Rngs(seed))))
    return graphdef, params


def trainable_mask(
    params: Mapping[str, Any],
    freeze: tuple[str, ...],
    trainable: tuple[str, ...] = (),
    adapters: Collection[str] = (),
) -> dict[str, Any]:
    """Nested bools over `params`: which parameters train (each pattern must match something).

    With `adapters` (slash paths of LoRA factors) or `trainable` patterns, only those train; otherwise all do.
    `freeze` patterns then take parameters out of that set."""
    flat = params_io.flatten(params, sep="/")
    frozen = _paths.compile_patterns(freeze, "init.freeze")
    _paths.check_patterns_used(flat, frozen, "init.freeze")
    wanted = _paths.compile_patterns(trainable, "init.trainable")
    _paths.check_patterns_used(flat, wanted, "init.trainable")
    unknown = sorted(set(adapters) - set(flat))
    if unknown:
        raise ValueError(f"LoRA adapter paths {unknown[:4]} are not parameters of the model")
    adapters = set(adapters)
    selective = bool(adapters or wanted)

    def train(path: str, _: Any) -> bool:
        chosen = not selective or path in adapters or _paths.matches_any(path, wanted)
        return chosen and not _paths.matches_any(path, frozen)

    return _paths.map_with_path(train, params)


def store_frozen(params: dict[str, Any], trainable: Mapping[str, Any], dtype: Any) -> dict[str, Any]:
    """Frozen leaves cast to their storage dtype (`sharding.frozen_dtype`); trainable leaves as they are."""
    dtype = jnp.dtype(dtype)
    flat, mask = params_io.flatten(params, sep="/"), params_io.flatten(trainable, sep="/")
    return params_io.unflatten({k: v if mask[k] else v.astype(dtype) for k, v in flat.items()}, sep="/")


# given(params) -> {"a/b/c": array}: parameters taken as they are instead of initialised (see create_state).
GivenParams = Callable[[dict[str, Any]], Mapping[str, Any]]


def create_state(
    factory: ModelFactory,
    config: TrainConfig,
    mesh: Mesh,
    loss_fn: _domain_step.LossFn = _domain_step.default_loss,
    given: GivenParams | None = None,
) -> tuple[_domain_step.StepSpec, _state.TrainState]:
    """Create the model's parameters directly in their at-rest sharding and the optimizer/EMA state.
    `loss_fn(model, rng, local_batch) -> scalar` is what each device differentiates.

    `given(params)` (optional; params: the nested ShapeDtypeStructs of the parameters in their storage dtypes)
    returns {slash path: array of that shape and dtype} for parameters to take as they are (the `init`
    checkpoints'); only the others are initialised: the jitted init returns just those, so XLA drops the given
    ones' initialisers (on CPU most of the init's compile time, when a checkpoint gives most of the model). The
    initialised ones get the values that initialising the whole model gives them."""
    abstract = nnx.eval_shape(lambda: factory(nnx.Rngs(config.seed)))
    graphdef, abs_params, abs_rest = _split(abstract)
    specs = _sharding.param_specs(abs_params, mesh, config.sharding)
    trainable = trainable_mask(
        abs_params, config.init.freeze, config.init.trainable, _lora.adapter_paths(abstract)
    )
    frozen_dtype = _frozen_dtype(config.sharding.frozen_dtype)
    abs_trainable, _ = _state.split_trainable(abs_params, trainable)
    schedule = _optimizer.make_schedule(config.schedule, config.num_train_steps)
    decay = _optimizer.weight_decay_mask(abs_trainable, config.optimizer)
    tx = _optimizer.adamw(config.optimizer, schedule, decay)
    stored = jax.eval_shape(lambda p: store_frozen(p, trainable, frozen_dtype), abs_params)
    taken = dict(given(stored)) if given is not None else {}
    flat_shardings = params_io.flatten(_sharding.named(mesh, specs), sep="/")

    def init_params(key: jax.Array):
        _, params, rest = _split(factory(nnx.Rngs(key)))
        flat = params_io.flatten(store_frozen(params, trainable, frozen_dtype), sep="/")
        return {p: v for p, v in flat.items() if p not in taken}, rest

    with jax.set_mesh(mesh):
        rest_sh = jax.tree.map(lambda _: NamedSharding(mesh, P()), abs_rest)
        fresh_sh = {p: sh for p, sh in flat_shardings.items() if p not in taken}
        # The seed's key is an argument, not a constant of the program: runs that differ only in their seed
        # share one compiled init (nnx.Rngs(seed) makes this same key, so the parameters are the same bits).
        key = jax.random.key(config.seed)
        fresh, rest = jax.jit(init_params, out_shardings=(fresh_sh, rest_sh))(key)
    params = params_io.unflatten(
        fresh | {p: jax.device_put(v, flat_shardings[p]) for p, v in taken.items()}, sep="/"
    )
    spec = _domain_step.StepSpec(
        graphdef=graphdef,
        rest=rest,
        trainable=trainable,
        specs=specs,
        tx=tx,
        schedule=schedule,
        compute_dtype=jnp.dtype(config.sharding.compute_dtype),
        ema_decay=config.optimizer.ema_decay,
        loss_fn=loss_fn,
    )
    state = init_optimizer(spec, mesh, params, jax.random.key_data(jax.random.key(config.seed)))
    return spec, state


def _frozen_dtype(name: str) -> Any:
    if name not in ("float32", "bfloat16"):
        raise ValueError(f"sharding.frozen_dtype must be 'float32' or 'bfloat16', found {name!r}")
    return jnp.dtype(name)


def init_optimizer(
    spec: _domain_step.StepSpec, mesh: Mesh, params: dict[str, Any], rng: jax.Array
) -> _state.TrainState:
    """A step-0 TrainState around existing (sharded) params: fresh moments, EMA = params; created sharded."""

    def make(params: dict[str, Any], rng: jax.Array) -> _state.TrainState:
        trainable, _ = _state.split_trainable(params, spec.trainable)
        ema = None if spec.ema_decay is None else jax.tree.map(jnp.copy, trainable)
        return _state.TrainState(
            step=jnp.zeros((), jnp.int32), params=params, opt_state=spec.tx.init(trainable), ema=ema, rng=rng
        )

    abstract = jax.eval_shape(make, params, rng)
    return jax.jit(make, out_shardings=_domain_step.state_shardings(spec, mesh, abstract))(params, rng)
