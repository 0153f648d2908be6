"""module_from_params, the one builder of a module from a parameter tree: values land where named, keys in any of
the spellings the project produces, and a tree that does not fit is a clear error."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ftp1_jax.models.loading import abstract_params
from ftp1_jax.models.loading import module_from_params


class _Two(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.layers = nnx.List([nnx.Linear(3, 2, rngs=rngs), nnx.Linear(2, 1, use_bias=False, rngs=rngs)])


def _params(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "layers": {
            "0": {"kernel": rng.standard_normal((3, 2)), "bias": rng.standard_normal(2)},
            "1": {"kernel": rng.standard_normal((2, 1))},
        }
    }


def _make():
    return _Two(nnx.Rngs(0))


def test_abstract_params_are_shapes_only():
    shapes = abstract_params(_make)
    assert shapes["layers"][0]["kernel"].shape == (3, 2) and shapes["layers"][1]["kernel"].shape == (2, 1)


def test_values_fill_the_module_from_nested_or_flat_trees():
    params = _params()
    model = module_from_params(_make, params)
    assert model.layers[0].kernel[...].dtype == jnp.float32
    np.testing.assert_allclose(model.layers[0].kernel[...], params["layers"]["0"]["kernel"], rtol=1e-6)
    np.testing.assert_allclose(model.layers[1].kernel[...], params["layers"]["1"]["kernel"], rtol=1e-6)
    flat = {
        ("layers", 0, "kernel"): params["layers"]["0"]["kernel"]
    }  # int list index, as nnx pure dicts have
    flat |= {("layers", "0", "bias"): params["layers"]["0"]["bias"]}  # str, as Orbax restores it
    flat |= {("layers", "1", "kernel"): params["layers"]["1"]["kernel"]}
    again = module_from_params(_make, flat, dtype=jnp.bfloat16)
    assert again.layers[0].bias[...].dtype == jnp.bfloat16
    np.testing.assert_allclose(
        np.asarray(again.layers[0].bias[...], np.float32), params["layers"]["0"]["bias"], rtol=1e-2
    )


def test_a_tree_that_does_not_fit_names_the_paths():
    params = _params()
    del params["layers"]["1"]["kernel"]
    params["layers"]["1"]["bias"] = np.zeros(1)
    with pytest.raises(
        ValueError,
        match=r"does not match the _Two: missing \['layers/1/kernel'\], unexpected \['layers/1/bias'\]",
    ):
        module_from_params(_make, params)
    bad = _params()
    bad["layers"]["0"]["kernel"] = np.zeros((2, 3))
    with pytest.raises(
        ValueError, match=r"parameter layers/0/kernel: expected shape \(3, 2\), found \(2, 3\)"
    ):
        module_from_params(_make, bad)
