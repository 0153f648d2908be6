"""Build models from configs and parameter trees (abstractly first, so nothing is allocated twice)."""

from __future__ import annotations

from collections.abc import Callable
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.models.config import ModelConfig
from ftp1_jax.shared import params_io


def abstract_module(make: Callable[[], nnx.Module]) -> nnx.Module:
    """The module ``make()`` builds, with ShapeDtypeStruct leaves (``nnx.eval_shape``; no memory, no compile)."""
    with nnx.use_eager_sharding(False):
        return nnx.eval_shape(make)


def abstract_params(make: Callable[[], nnx.Module]) -> dict:
    """Pure dict of ``jax.ShapeDtypeStruct`` for the params of the module ``make()`` builds."""
    return nnx.to_pure_dict(nnx.state(abstract_module(make), nnx.Param))


def abstract_model(cfg: ModelConfig) -> nnx.Module:
    """The model of ``cfg`` with ShapeDtypeStruct leaves."""
    return abstract_module(lambda: cfg.create(nnx.Rngs(0)))


def param_shapes(cfg: ModelConfig) -> dict[tuple[str, ...], jax.ShapeDtypeStruct]:
    """Flat {path: ShapeDtypeStruct} of every parameter of the model built from ``cfg``."""
    return params_io.flatten(abstract_params(lambda: cfg.create(nnx.Rngs(0))))


def init_params(cfg: ModelConfig, seed: int = 0) -> dict[tuple[str, ...], np.ndarray]:
    """Freshly initialised parameters (the modules' own initialisers; flat, numpy)."""
    model = create_model(cfg, seed)
    return {
        p: np.asarray(v) for p, v in params_io.flatten(nnx.to_pure_dict(nnx.state(model, nnx.Param))).items()
    }


def module_from_params(make: Callable[[], nnx.Module], params: Mapping, *, dtype=None) -> nnx.Module:
    """The one builder of a module from a parameter tree: build ``make()`` abstractly (no random init, so no
    eager compile cost) and fill every parameter from ``params`` (nested pure dict or flat {path tuple: array}).

    Every parameter must be given once with the model's shape; a missing, unexpected or mis-shaped leaf is a
    ValueError naming the paths. ``dtype`` casts every parameter (e.g. jnp.bfloat16, as openpi's inference
    loader does); by default they become float32.
    """
    flat = (
        {tuple(str(k) for k in p): v for p, v in params.items()}
        if params and isinstance(next(iter(params)), tuple)
        else params_io.flatten(params)
    )
    abstract = abstract_module(make)
    graphdef, state = nnx.split(abstract)
    expected = params_io.flatten(nnx.to_pure_dict(nnx.state(abstract, nnx.Param)))
    missing = sorted("/".join(p) for p in expected if p not in flat)
    extra = sorted("/".join(p) for p in flat if p not in expected)
    if missing or extra:
        raise ValueError(
            f"parameter tree does not match the {type(abstract).__name__}: missing {missing[:8]}"
            f"{' ...' if len(missing) > 8 else ''}, unexpected {extra[:8]}{' ...' if len(extra) > 8 else ''}"
        )
    for p, sds in expected.items():
        if tuple(np.shape(flat[p])) != tuple(sds.shape):
            raise ValueError(
                f"parameter {'/'.join(p)}: expected shape {tuple(sds.shape)}, found {np.shape(flat[p])}"
            )
    cast_to = jnp.float32 if dtype is None else dtype
    nnx.replace_by_pure_dict(
        state, params_io.unflatten({p: jnp.asarray(v, cast_to) for p, v in flat.items()})
    )
    return nnx.merge(graphdef, state)


def model_from_params(cfg: ModelConfig, params: Mapping, *, dtype=None) -> nnx.Module:
    """The model of ``cfg`` filled with ``params`` (``module_from_params``: shapes checked, ``dtype`` cast)."""
    return module_from_params(lambda: cfg.create(nnx.Rngs(0)), params, dtype=dtype)


def create_model(cfg: ModelConfig, seed: int = 0) -> nnx.Module:
    """Build a freshly initialised model with one jitted init (eager NNX init of many small arrays is slow on CPU)."""
    graphdef, _ = nnx.split(abstract_model(cfg))
    state = jax.jit(lambda: nnx.state(cfg.create(nnx.Rngs(seed))))()
    return nnx.merge(graphdef, state)


def random_params(cfg: ModelConfig, seed: int = 0) -> dict[tuple[str, ...], np.ndarray]:
    """Random parameters for every leaf, drawn with numpy (no JAX compilation): N(0, 1/fan_in) for matrices, N(0, 0.1)
    for vectors (norm scales, biases), so that every path, adaRMS gates included, is numerically alive.

    For tests and benchmarks; real training starts from ``create_model`` (the modules' own initialisers).
    """
    rng = np.random.default_rng(seed)
    out = {}
    for path, sds in param_shapes(cfg).items():
        shape = tuple(sds.shape)
        std = (
            0.1
            if len(shape) <= 1 or (len(shape) == 2 and path[-1] in ("scale", "bias"))
            else shape[-2] ** -0.5
        )
        out[path] = (std * rng.standard_normal(shape)).astype(np.float32)
    return out


def random_model(cfg: ModelConfig, seed: int = 0) -> nnx.Module:
    """``model_from_params(cfg, random_params(cfg, seed))``: a model with random weights, built without init cost."""
    return model_from_params(cfg, random_params(cfg, seed))
