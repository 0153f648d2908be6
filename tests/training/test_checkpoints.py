"""Checkpoint round trip (bit for bit, sharded), retention, crash mid-save, params-only export."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from ftp1_jax.testing.toy_model import ToyDataConfig
from ftp1_jax.testing.toy_model import ToyModelConfig
from ftp1_jax.training import checkpoints as _checkpoints
from ftp1_jax.training import config as _config
from ftp1_jax.training import init as _init
from ftp1_jax.training import sharding as _sharding
from ftp1_jax.training.config import CheckpointConfig

MODEL = ToyModelConfig(action_dim=5, action_horizon=2, width=16)


@pytest.fixture(scope="module")
def built():
    cfg = _config.get_config(
        "ftp1_toy",
        {"sharding.fsdp": "2", "sharding.min_shard_bytes": "256", "optimizer.ema_decay": "0.9"},
        section_types={"model": ToyModelConfig, "data": ToyDataConfig},
    )
    mesh = _sharding.make_mesh(cfg.sharding)
    spec, state = _init.create_state(MODEL.create, cfg, mesh)
    return spec, mesh, state


def _bumped(state, step):
    """A distinct state at `step` (params shifted by step) to tell checkpoints apart."""
    return state.__class__(
        step=jax.numpy.asarray(step, jax.numpy.int32),
        params=jax.tree.map(lambda p: p + step, state.params),
        opt_state=jax.tree.map(lambda m: m + step, state.opt_state),
        ema=jax.tree.map(lambda e: e * 2 + step, state.ema),
        rng=state.rng + step,
    )


def _same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def test_round_trip_is_bit_exact_and_keeps_sharding(built, tmp_path):
    _, _, state = built
    ck = _checkpoints.Checkpointer(tmp_path / "ck", CheckpointConfig(max_to_keep=3, keep_period=None))
    s3 = _bumped(state, 3)
    ck.save(s3, {"served": 3}, {"config": {"name": "x"}, "norm_stats": {"a": [1.0]}})
    ck.close()
    ck2 = _checkpoints.Checkpointer(tmp_path / "ck", CheckpointConfig())
    restored, data_state, assets = ck2.restore(state)
    _same(restored, s3)
    assert data_state == {"served": 3} and assets["norm_stats"] == {"a": [1.0]}
    kernel = restored.params["hidden"]["kernel"]
    assert (
        kernel.sharding.spec == state.params["hidden"]["kernel"].sharding.spec != jax.sharding.PartitionSpec()
    )
    ck2.close()


def test_keep_last_k_plus_every_n(built, tmp_path):
    _, _, state = built
    ck = _checkpoints.Checkpointer(tmp_path / "ck", CheckpointConfig(max_to_keep=2, keep_period=3))
    for step in range(1, 6):
        ck.save(_bumped(state, step), {"served": step}, {})
    ck.close()
    assert _checkpoints.Checkpointer(tmp_path / "ck", CheckpointConfig()).all_steps() == [3, 4, 5]


def test_crash_mid_save_leaves_previous_checkpoint_usable(built, tmp_path):
    _, _, state = built
    ck = _checkpoints.Checkpointer(tmp_path / "ck", CheckpointConfig(max_to_keep=3))
    ck.save(_bumped(state, 2), {"served": 2}, {})
    ck.close()
    # what a process killed while writing step 3 leaves behind: orbax's uncommitted temp directory
    partial = tmp_path / "ck" / "3.orbax-checkpoint-tmp-1234567"
    (partial / "params").mkdir(parents=True)
    (partial / "params" / "manifest.ocdbt").write_bytes(b"\x00" * 7)
    ck2 = _checkpoints.Checkpointer(tmp_path / "ck", CheckpointConfig(max_to_keep=3))
    assert ck2.latest_step() == 2
    restored, data_state, _ = ck2.restore(state)
    _same(restored, _bumped(state, 2))
    assert data_state == {"served": 2}
    ck2.save(_bumped(state, 3), {"served": 3}, {})  # and the run can go on saving step 3
    ck2.close()
    assert _checkpoints.Checkpointer(tmp_path / "ck", CheckpointConfig()).latest_step() == 3
    assert not partial.exists()
    assert sorted(x.name for x in (tmp_path / "ck").iterdir()) == ["2", "3"]


def test_params_export_loads_on_host_and_sharded(built, tmp_path):
    _, _, state = built
    assets = {"config": {"name": "toy"}, "norm_stats": {"s": {"mean": [0.5]}}}
    path = _checkpoints.export_params(tmp_path / "export", state.params, assets, step=7)
    path = _checkpoints.export_params(tmp_path / "export", state.params, assets, step=8)  # atomic replace
    host, got_assets = _checkpoints.load_exported_params(path)
    assert got_assets == assets
    assert json.loads((path / "export.json").read_text())["step"] == 8
    assert isinstance(host["head"]["kernel"], np.ndarray)
    _same(host, state.params)
    sharded, _ = _checkpoints.load_exported_params(path, like=state.params)
    _same(sharded, state.params)
    assert sharded["hidden"]["kernel"].sharding == state.params["hidden"]["kernel"].sharding
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export"]
    with pytest.raises(FileNotFoundError, match="not a params export"):
        _checkpoints.load_exported_params(tmp_path)


def test_failed_export_keeps_the_previous_one_and_leftovers_are_removed(built, tmp_path, monkeypatch):
    import errno
    import os

    from ftp1_jax.shared import files as _files

    _, _, state = built
    assets = {"config": {"name": "toy"}, "norm_stats": {}}
    path = _checkpoints.export_params(tmp_path / "export", state.params, assets, step=7)
    (tmp_path / "export.tmp-step3").mkdir()  # what exports killed mid-way leave
    (tmp_path / "export.old-12-34").mkdir()

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(_files.os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        _checkpoints.export_params(tmp_path / "export", _bumped(state, 1).params, assets, step=8)
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export"]  # leftovers and the failed temp dir gone
    host, got = _checkpoints.load_exported_params(path)
    assert got == assets and json.loads((path / "export.json").read_text())["step"] == 7
    _same(host, state.params)


def test_uncommitted_and_half_deleted_steps_are_never_picked_up(built, tmp_path):
    _, _, state = built
    ck = _checkpoints.Checkpointer(tmp_path / "ck", CheckpointConfig(max_to_keep=5))
    for step in (2, 4):
        ck.save(_bumped(state, step), {"served": step}, {})
    ck.close()
    root = tmp_path / "ck"
    (root / "4" / _checkpoints.COMMIT_FILE).unlink()  # as if step 4 never committed
    (root / "2").rename(root / f"2{_checkpoints.DELETING_MARKER}99-1")  # a retention killed mid-delete
    ck2 = _checkpoints.Checkpointer(root, CheckpointConfig(max_to_keep=5))
    assert ck2.all_steps() == [] and ck2.latest_step() is None
    from ftp1_jax.policies.checkpoint import _latest_step  # what serving a run directory picks

    assert _latest_step(root) is None
    assert sorted(p.name for p in root.iterdir()) == ["4"]  # the half-deleted one is removed
    with pytest.raises(FileNotFoundError, match="not a committed checkpoint"):
        ck2.restore(state, 4)
    ck2.save(_bumped(state, 4), {"served": 4}, {})  # the incomplete directory is replaced
    ck2.close()
    restored, data_state, _ = _checkpoints.Checkpointer(root, CheckpointConfig()).restore(state)
    _same(restored, _bumped(state, 4))
    assert data_state == {"served": 4}
