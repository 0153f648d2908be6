"""Initial weights from checkpoints: merge rules, and fine-tuning from this trainer's own params export."""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from ftp1_jax.testing.toy_model import ToyDataConfig
from ftp1_jax.testing.toy_model import ToyModelConfig
from ftp1_jax.training import checkpoints as _checkpoints
from ftp1_jax.training import config as _config
from ftp1_jax.training import init as _init
from ftp1_jax.training import sharding as _sharding
from ftp1_jax.training import train as _train
from ftp1_jax.training import weights as _weights
from ftp1_jax.training.config import InitConfig

FRESH = {
    "trunk": {"w": jax.ShapeDtypeStruct((2, 3), np.float32)},
    "tactile": {
        "encoders": {
            "old": {"w": jax.ShapeDtypeStruct((4,), np.float32)},
            "new": {"w": jax.ShapeDtypeStruct((4,), np.float32)},
        }
    },
}


def test_merge_rules():
    ckpt = {
        "trunk": {"w": np.ones((2, 3))},
        "tactile": {"encoders": {"old": {"w": np.full(4, 2.0)}}},
        "extra": np.zeros(1),
    }
    taken, fresh = _weights.merge_pretrained(
        FRESH, {"ftp1_checkpoint": ckpt}, InitConfig(allow_missing=("encoders/new/",))
    )
    assert sorted(taken) == ["tactile/encoders/old/w", "trunk/w"] and fresh == ["tactile/encoders/new/w"]
    assert taken["trunk/w"].dtype == np.float32 and (taken["tactile/encoders/old/w"] == 2).all()
    with pytest.raises(
        ValueError, match=r"1 model parameters are in none.*tactile/encoders/new/w.*init\.allow_missing"
    ):
        _weights.merge_pretrained(FRESH, {"ftp1_checkpoint": ckpt}, InitConfig())
    taken, fresh = _weights.merge_pretrained(
        FRESH, {"ftp1_checkpoint": ckpt}, InitConfig(reinit=("^trunk/",), allow_missing=("new/",))
    )
    assert sorted(fresh) == ["tactile/encoders/new/w", "trunk/w"]
    bad = {"trunk": {"w": np.ones((3, 2))}}
    with pytest.raises(
        ValueError, match=r"'trunk/w' has shape \(3, 2\) in the checkpoint, the model expects \(2, 3\)"
    ):
        _weights.merge_pretrained(FRESH, {"pi05_checkpoint": bad}, InitConfig(allow_missing=(".*",)))
    assert _weights.merge_pretrained(FRESH, {}, InitConfig()) == ({}, list(_flat_paths()))


def _flat_paths():
    return ["trunk/w", "tactile/encoders/old/w", "tactile/encoders/new/w"]


def test_finetune_starts_from_a_params_export(tmp_path):
    sections = {"model": ToyModelConfig, "data": ToyDataConfig}
    model = ToyModelConfig(action_dim=5, action_horizon=2, width=16)
    cfg = _config.get_config("ftp1_toy", {"seed": "1"}, section_types=sections)
    mesh = _sharding.make_mesh(cfg.sharding)
    _, donor = _init.create_state(model.create, cfg, mesh)
    shifted = jax.tree.map(lambda p: p + 1.0, donor.params)
    _checkpoints.export_params(tmp_path / "export", shifted, {"config": {}}, step=5)
    ft = _config.get_config(
        "ftp1_toy",
        {"init.ftp1_checkpoint": str(tmp_path / "export"), "init.reinit": "^head/"},
        section_types=sections,
    )
    _, state = _init.create_state(model.create, ft, mesh)  # every parameter initialised
    # as train.main starts a fresh run: the checkpoint's parameters given, only the others initialised
    _, loaded = _init.create_state(
        model.create, ft, mesh, given=functools.partial(_train._pretrained_params, ft)
    )
    assert np.array_equal(
        np.asarray(loaded.params["hidden"]["kernel"]), np.asarray(shifted["hidden"]["kernel"])
    )
    assert np.array_equal(
        np.asarray(loaded.params["head"]["kernel"]), np.asarray(state.params["head"]["kernel"])
    )
    assert loaded.params["hidden"]["kernel"].sharding == state.params["hidden"]["kernel"].sharding
    assert int(loaded.step) == 0 and not np.asarray(loaded.opt_state["mu"]["hidden"]["kernel"]).any()


def test_overwrite_clears_only_the_run_outputs(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints" / "4").mkdir(parents=True)
    (run / "metrics.jsonl").write_text("{}\n")
    (run / "notes.txt").write_text("keep me")
    cfg = _config.get_config(
        "ftp1_toy",
        {"checkpoint_dir": str(run)},
        section_types={"model": ToyModelConfig, "data": ToyDataConfig},
    )
    with pytest.raises(FileExistsError):
        _train.prepare_run_dir(cfg)
    _train.prepare_run_dir(
        _config.get_config(
            "ftp1_toy",
            {"checkpoint_dir": str(run), "overwrite": "true"},
            section_types={"model": ToyModelConfig, "data": ToyDataConfig},
        )
    )
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt"]
