"""``ftp1_jax.testing``: the fake inputs are what the model and the trainer accept, with the values asked for, and
``time_train_steps`` times real steps."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from ftp1_jax.models.batch import check_batch_fits_model
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.observation import batch_observation
from ftp1_jax.testing.fakes import default_areas
from ftp1_jax.testing.fakes import fake_batch
from ftp1_jax.testing.fakes import fake_obs
from ftp1_jax.testing.fakes import synthetic_norm_stats
from ftp1_jax.testing.timing import time_train_steps
from ftp1_jax.testing.toy_model import ToyDataConfig
from ftp1_jax.testing.toy_model import ToyIterator
from ftp1_jax.testing.toy_model import ToyModelConfig
from ftp1_jax.training import config as _config

CFG = get_model_config("ftp1_debug")


def test_default_areas_give_each_sensor_its_own_slots():
    assert default_areas(CFG) == {
        "GelSightMini": (0, 1),
        "TinyTaxel": (2, 3),
        "WristFT6": (15,),
        "Contact": (28,),
    }


def test_fake_obs_holds_the_requested_values():
    obs = fake_obs(
        CFG, 3, seed=1, prompt_lengths=(2, 4, 1), present={"TinyTaxel": [True, False, True]},
        camera_masks={CFG.image_keys[0]: [True, False, False]}, tactile_scale=0.0,
    )  # fmt: skip
    assert obs.state.shape == (3, 1, CFG.action_dim)
    assert np.asarray(obs.tokenized_prompt_mask).sum(axis=1).tolist() == [2, 4, 1]
    assert not np.asarray(obs.tokenized_prompt)[~np.asarray(obs.tokenized_prompt_mask)].any()
    assert np.asarray(obs.image_masks[CFG.image_keys[0]]).tolist() == [True, False, False]
    assert np.asarray(obs.tactile["TinyTaxel"].present).tolist() == [True, False, True]
    assert np.asarray(obs.tactile["WristFT6"].areas).tolist() == [[15]] * 3
    assert not np.asarray(obs.tactile["GelSightMini"].values).any()  # tactile_scale 0
    assert set(np.unique(np.asarray(obs.tactile["Contact"].values)).tolist()) <= {0.0, 1.0}
    pi05 = fake_obs(get_model_config("pi05_debug"))
    assert pi05.state.ndim == 2 and not pi05.tactile


def test_fake_batch_is_a_trainer_batch_the_model_reads():
    raw = fake_batch(CFG, 4, seed=2, image_size=40, mask_fraction=0.3, tokenize=False)
    assert raw["prompt"].tolist() == ["pick up the cube.", "wipe the board."] * 2
    assert 0.2 < raw["action_mask"].mean() < 0.4
    batch = fake_batch(CFG, 4, seed=2)
    assert "prompt" not in batch and batch["tokenized_prompt"].shape == (4, CFG.token_len)
    check_batch_fits_model(batch, CFG)
    obs = batch_observation(batch, CFG)
    for s in CFG.tactile_sensors:
        assert np.asarray(obs.tactile[s.key].areas).tolist() == [list(default_areas(CFG)[s.sensor])] * 4
    np.testing.assert_array_equal(fake_batch(CFG, 4, seed=2)["actions"], batch["actions"])  # seeded


def test_time_train_steps_times_real_steps(tmp_path):
    cfg = _config.get_config(
        "ftp1_toy",
        {"checkpoint_dir": str(tmp_path), "model.width": "8", "batch_size": str(jax.device_count())},
        section_types={"model": ToyModelConfig, "data": ToyDataConfig},
    )
    host = next(ToyIterator(1, jax.device_count(), 0, cfg=cfg.model))  # one row a device
    timing = time_train_steps(cfg, host, warmup=1, iters=2)
    assert len(timing.times) == 2 and all(t > 0 for t in timing.times)
    assert timing.median_ms == pytest.approx(np.median(timing.times) * 1e3)
    assert np.isfinite(float(np.asarray(timing.metrics["loss"])))
    with pytest.raises(ValueError, match="iters must be >= 1, found 0"):
        time_train_steps(cfg, host, iters=0)


def test_synthetic_norm_stats_cover_every_encoder():
    domain, shared = synthetic_norm_stats(CFG, seed=3)
    tactile = domain.params["tactile"]
    assert set(tactile) == {s.key for s in CFG.tactile_sensors}
    assert tactile["Contact_binary_1"] == "ignore"
    assert tactile["GelSightMini_image_16_16_3"]["input_preprocess"] == "div255_mul2_minus1"
    std = np.asarray(domain.params["state"]["std"])
    assert std.shape == (CFG.action_dim,) and std.min() >= 0.5 and std.max() <= 2.0
    assert shared == type(shared).empty()
