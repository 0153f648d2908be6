"""Logical-axis rules -> PartitionSpecs on the (data, fsdp) mesh."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from ftp1_jax.training import sharding as _sharding
from ftp1_jax.training.config import ShardingConfig

SHAPES = {
    "llm": {
        "layers": {
            "mlp": {"w": jax.ShapeDtypeStruct((4, 64, 256), np.float32)},
            "norm": jax.ShapeDtypeStruct((4, 64), np.float32),
        }
    },
    "tactile": {"encoders": {"gel": {"k": jax.ShapeDtypeStruct((6, 512), np.float32)}}},
    "bias": jax.ShapeDtypeStruct((7,), np.float32),
}
RULES = (
    ("llm/layers/mlp/w", "layers,embed,mlp"),
    ("llm/layers/norm", "layers,_"),
    (".*", "auto"),
)


def test_rules_map_logical_axes_to_mesh_axes():
    mesh = _sharding.make_mesh(ShardingConfig(fsdp=2))
    assert dict(mesh.shape) == {"data": 4, "fsdp": 2}
    specs = _sharding.param_specs(
        SHAPES, mesh, ShardingConfig(fsdp=2, param_rules=RULES, min_shard_bytes=1024)
    )
    # embed and mlp both map to fsdp: the first dim wins, an axis is used once
    assert specs["llm"]["layers"]["mlp"]["w"] == P(None, "fsdp", None)
    assert specs["llm"]["layers"]["norm"] == P(None, None)
    assert specs["tactile"]["encoders"]["gel"]["k"] == P(None, "fsdp")  # auto: largest divisible dim
    assert specs["bias"] == P()  # auto: below min_shard_bytes
    frac = _sharding.unsharded_fraction(SHAPES, specs)
    assert frac == pytest.approx((4 * 64 + 7) / (4 * 64 * 256 + 4 * 64 + 6 * 512 + 7))


def test_one_device_mesh_replicates_everything():
    mesh = _sharding.make_mesh(ShardingConfig(fsdp=1), devices=jax.devices()[:1])
    specs = _sharding.param_specs(SHAPES, mesh, ShardingConfig(param_rules=RULES, min_shard_bytes=0))
    assert all(all(a is None for a in s) for s in jax.tree.leaves(specs, is_leaf=lambda x: isinstance(x, P)))


def test_rule_errors_name_the_parameter():
    mesh = _sharding.make_mesh(ShardingConfig(fsdp=8))
    with pytest.raises(ValueError, match=r"'bias'.*divisible by fsdp=8"):
        _sharding.param_specs(SHAPES, mesh, ShardingConfig(fsdp=8, min_shard_bytes=0))
    with pytest.raises(ValueError, match=r"name 2 dims but parameter 'llm/layers/mlp/w' has shape"):
        _sharding.param_specs(
            SHAPES, mesh, ShardingConfig(fsdp=8, param_rules=(("mlp/w", "embed,mlp"), (".*", "replicated")))
        )
    with pytest.raises(ValueError, match=r"matches no sharding\.param_rules"):
        _sharding.param_specs(SHAPES, mesh, ShardingConfig(fsdp=8, param_rules=(("^llm/", "replicated"),)))
    with pytest.raises(ValueError, match=r"sharding\.fsdp=3"):
        _sharding.make_mesh(ShardingConfig(fsdp=3))
