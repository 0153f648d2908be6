"""Build models from configs and parameter trees (abstractly first, so nothing is allocated twice)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.models.config import ModelConfig
from ftp1_jax.shared import params_io


def abstract_model(cfg: ModelConfig) -> nnx.Module:
    """The model with ShapeDtypeStruct leaves (``nnx.eval_shape``)."""
    return nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0)))


def param_shapes(cfg: ModelConfig) -> dict[tuple[str, ...], jax.ShapeDtypeStruct]:
    """Flat {path: ShapeDtypeStruct} of every parameter of the model built from ``cfg``."""
    pure = nnx.to_pure_dict(nnx.state(abstract_model(cfg), nnx.Param))
    return params_io.flatten(pure)


def init_params(cfg: ModelConfig, seed: int = 0) -> dict[tuple[str, ...], np.ndarray]:
    """Freshly initialised parameters (the modules' own initialisers; flat, numpy)."""
    model = create_model(cfg, seed)
    return {
        p: np.asarray(v) for p, v in params_io.flatten(nnx.to_pure_dict(nnx.state(model, nnx.Param))).items()
    }


def model_from_params(cfg: ModelConfig, params: dict, *, dtype=None) -> nnx.Module:
    """Build the model and fill it with ``params`` (nested pure dict or flat {path: array}); shapes are checked.

    ``dtype`` (e.g. jnp.bfloat16) casts every parameter, as openpi's inference loader does.
    """
    flat = params if params and isinstance(next(iter(params)), tuple) else params_io.flatten(params)
    abstract = abstract_model(cfg)
    graphdef, state = nnx.split(abstract)
    expected = params_io.flatten(nnx.to_pure_dict(nnx.state(abstract, nnx.Param)))
    missing = sorted("/".join(p) for p in expected if p not in flat)
    extra = sorted("/".join(p) for p in flat if p not in expected)
    if missing or extra:
        raise ValueError(
            f"parameter tree does not match the model: missing {missing[:8]}, unexpected {extra[:8]}"
        )
    for p, sds in expected.items():
        if tuple(np.shape(flat[p])) != tuple(sds.shape):
            raise ValueError(
                f"parameter {'/'.join(p)}: expected shape {tuple(sds.shape)}, found {np.shape(flat[p])}"
            )
    cast = (lambda x: jnp.asarray(x, dtype)) if dtype is not None else (lambda x: jnp.asarray(x, jnp.float32))
    pure = params_io.unflatten({p: cast(v) for p, v in flat.items()})
    nnx.replace_by_pure_dict(state, pure)
    return nnx.merge(graphdef, state)


def randomize_constant_params(model: nnx.Module, seed: int = 0, scale: float = 0.1) -> nnx.Module:
    """Give every constant-initialised parameter (zeros, ones: norms, biases, adaRMS) a random offset, in place.

    Fresh models have silent paths (zero-initialised adaRMS gates switch the action expert's residual branches off);
    tests and benchmarks that want every path numerically alive use this, as the reference fixtures did.
    """
    state = nnx.state(model, nnx.Param)
    leaves, treedef = jax.tree.flatten(state)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    new = [
        x + scale * jax.random.normal(k, x.shape, x.dtype) if float(jnp.std(x)) < 1e-6 else x
        for x, k in zip(leaves, keys)
    ]
    nnx.update(model, jax.tree.unflatten(treedef, new))
    return model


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
