"""The full-size configs' logical-axis rules place the real FTP-1 parameter tree on an 8-way FSDP mesh."""

from __future__ import annotations

import jax
import numpy as np

from ftp1_jax.models.loading import param_shapes
from ftp1_jax.shared import params_io
from ftp1_jax.training import sharding
from ftp1_jax.training.config import get_config


def test_released_size_tree_is_sharded_by_the_rules():
    cfg = get_config("ftp1_pretrain_small")
    assert cfg.sharding.fsdp == 8 and len(jax.devices()) == 8
    mesh = sharding.make_mesh(cfg.sharding)
    params = params_io.unflatten(param_shapes(cfg.model))
    specs = sharding.param_specs(params, mesh, cfg.sharding)
    flat = params_io.flatten(specs)
    # The einsum weights follow their logical axes: the model width is the sharded dim.
    assert flat[("llm", "layers", "experts", "vlm", "q_einsum", "w")] == jax.sharding.PartitionSpec(
        None, None, "fsdp", None
    )
    assert flat[("llm", "layers", "experts", "action", "mlp", "linear")] == jax.sharding.PartitionSpec(
        None, "fsdp", None
    )
    assert flat[("llm", "embedder", "input_embedding")] == jax.sharding.PartitionSpec("fsdp", None)
    # Almost nothing stays whole on every device (norm scales, biases, small projections).
    fraction = sharding.unsharded_fraction(params, specs)
    assert fraction < 0.002, fraction
    total = sum(int(np.prod(v.shape)) for v in params_io.flatten(params).values())
    assert total > 3.5e9
