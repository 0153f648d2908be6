"""Trainer batch dicts -> model inputs: keys, tokenisation, absent sensors, and the masked loss on them."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from ftp1_jax.models.batch import ByteTokenizer
from ftp1_jax.models.batch import numeric_only
from ftp1_jax.models.batch import tokenize_batch
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import random_model
from ftp1_jax.models.observation import observation_from_batch
from ftp1_jax.testing.fakes import fake_batch


def _batch(cfg):
    """A raw trainer batch (prompt and domain strings), a third of the action dims supervised."""
    return fake_batch(cfg, image_size=40, mask_fraction=0.3, tokenize=False)


def test_tokenize_and_filter():
    tok = ByteTokenizer(vocab_size=128, max_len=8)
    ids, mask = tok.tokenize("ab")
    assert list(ids[:3]) == [2, 3 + ord("a") % 125, 3 + ord("b") % 125] and mask.sum() == 3
    cfg = get_model_config("ftp1_debug")
    b = numeric_only(tokenize_batch(_batch(cfg), tok))
    assert "prompt" not in b and "domain" not in b
    assert b["tokenized_prompt"].shape == (2, 8) and b["tokenized_prompt_mask"].dtype == bool


def test_observation_from_batch_and_loss():
    cfg = get_model_config("ftp1_debug")
    raw = numeric_only(tokenize_batch(_batch(cfg), ByteTokenizer(cfg.vocab_size, cfg.token_len)))
    obs, _actions, _mask = observation_from_batch(raw, cfg)
    assert set(obs.tactile) == {s.key for s in cfg.tactile_sensors}
    assert obs.tactile[cfg.tactile_sensors[0].key].values.shape == (2, 2, *cfg.tactile_sensors[0].shape)
    model = random_model(cfg)
    # Without the binary sensor's group the batch still works (that sensor is simply absent).
    partial = {k: v for k, v in raw.items() if "Contact" not in k}
    loss_fn = jax.jit(lambda b: model.compute_loss(jax.random.key_data(jax.random.key(0)), b))
    full_loss, partial_loss = float(loss_fn(raw)), float(loss_fn(partial))
    assert np.isfinite(full_loss) and np.isfinite(partial_loss) and full_loss != partial_loss
    with pytest.raises(KeyError, match="camera"):
        observation_from_batch({k: v for k, v in raw.items() if not k.startswith("images/")}, cfg)
    with pytest.raises(KeyError, match="tokenize_batch"):
        observation_from_batch({k: v for k, v in raw.items() if k != "tokenized_prompt"}, cfg)
