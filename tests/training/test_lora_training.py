"""LoRA in the trainer: which parameters train (adapters + `init.trainable`), frozen ones stay bit-identical in
their storage dtype, gradients reach every adapter, parameters given (by init checkpoints) are taken and only the
others initialised, and the host-side batch check names wrong layouts."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from flax import nnx
from jax.sharding import NamedSharding

from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models import lora
from ftp1_jax.models.batch import check_batch_fits_model
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import random_params
from ftp1_jax.shared import params_io
from ftp1_jax.testing.fakes import fake_batch
from ftp1_jax.testing.toy_model import ToyDataConfig
from ftp1_jax.testing.toy_model import ToyModelConfig
from ftp1_jax.training import config as _config
from ftp1_jax.training import domain_step
from ftp1_jax.training import init as train_init
from ftp1_jax.training import sharding

MODEL = get_model_config("ftp1_debug").replace(
    lora=lora.LoRAConfig(rank=4, experts=("vlm", "action")), max_token_len=8
)
TRAINABLE = ("^tactile/encoders/", "^llm/(.*_norm|final_norms/[^/]+)/scale$")


def test_trainable_mask_selects_adapters_and_patterns_and_freeze_wins():
    params = {"enc": {"a": {"w": 0}, "b": {"w": 0}}, "llm": {"q": {"w": 0, "lora_a": 0, "lora_b": 0}}}
    adapters = {"llm/q/lora_a", "llm/q/lora_b"}
    flat = lambda m: {p for p, v in params_io.flatten(m, sep="/").items() if v}  # noqa: E731
    assert flat(train_init.trainable_mask(params, ())) == {"enc/a/w", "enc/b/w", "llm/q/w", *adapters}
    assert flat(train_init.trainable_mask(params, (), adapters=adapters)) == adapters
    assert flat(train_init.trainable_mask(params, (), ("^enc/",), adapters)) == {
        "enc/a/w",
        "enc/b/w",
        *adapters,
    }
    assert flat(train_init.trainable_mask(params, ("^enc/b/",), ("^enc/",), adapters)) == {
        "enc/a/w",
        *adapters,
    }
    assert flat(train_init.trainable_mask(params, (), ("^enc/a/",))) == {"enc/a/w"}  # patterns alone
    with pytest.raises(ValueError, match=r"init.trainable: pattern '\^img/' matches no parameter"):
        train_init.trainable_mask(params, (), ("^img/",), adapters)


# The base (non-adapter) weights: random, every path alive (numpy draws, models.loading.random_params).
BASE_WEIGHTS = random_params(MODEL.without_lora(), seed=0)


def _live_model(rngs):
    """The LoRA model, its adapters from the modules' own initialisers (A random, B = 0), its base weights
    BASE_WEIGHTS (the trainer's jitted init then drops the base initialisers, most of its compile time), with its
    adaRMS gates opened (a fresh model's are zero, which would cut the action expert off from attention, so no
    gradient could reach the VLM or the tactile branch; a released checkpoint's are not)."""
    model = MODEL.create(rngs)
    params = nnx.state(model, nnx.Param)
    flat = params_io.flatten(nnx.to_pure_dict(params))
    assert set(flat) - set(BASE_WEIGHTS) == {p for p in flat if lora.is_adapter_path(p)}
    nnx.replace_by_pure_dict(
        params,
        params_io.unflatten(
            {p: jax.numpy.asarray(BASE_WEIGHTS[p]) if p in BASE_WEIGHTS else v for p, v in flat.items()}
        ),
    )
    nnx.update(model, params)
    for path, node in nnx.iter_graph(model):
        if isinstance(node, nnx.Linear) and "modulation" in path:
            node.bias[...] = jax.numpy.full(node.bias.shape, 0.5)
    return model


@pytest.fixture(scope="module")
def lora_step():
    base = _config.get_config("ftp1_toy")
    cfg = dataclasses.replace(
        base,
        model=MODEL,
        init=dataclasses.replace(base.init, trainable=TRAINABLE),
        sharding=dataclasses.replace(base.sharding, frozen_dtype="bfloat16"),
        optimizer=dataclasses.replace(base.optimizer, weight_decay=0.0),
    )
    mesh = sharding.make_mesh(cfg.sharding, devices=jax.devices()[:1])
    spec, state = train_init.create_state(_live_model, cfg, mesh)
    host = fake_batch(MODEL, image_size=40)
    batch_sh = NamedSharding(mesh, sharding.batch_spec())
    batch = {k: jax.device_put(v, batch_sh) for k, v in host.items()}
    before = {p: np.asarray(v) for p, v in params_io.flatten(state.params, sep="/").items()}
    step = domain_step.jit_train_step(spec, mesh, state, batch)
    state, metrics = step(state, batch)
    after = {p: np.asarray(v) for p, v in params_io.flatten(state.params, sep="/").items()}
    return spec, before, after, set(params_io.flatten(state.opt_state["mu"], sep="/")), metrics


def test_only_adapters_and_trainable_patterns_train(lora_step):
    spec, before, after, optimized, metrics = lora_step
    trainable = {p for p, t in params_io.flatten(spec.trainable, sep="/").items() if t}
    adapters = {p for p in before if lora.is_adapter_path(p)}
    assert len(adapters) == 2 * 5 * 2  # vlm and action, 5 targets, A and B
    patterns = {p for p in before if p.startswith("tactile/encoders/")}
    patterns |= {p for p in before if p.startswith("llm/layers/") and p.endswith("_norm/scale")}
    patterns |= {"llm/final_norms/vlm/scale", "llm/final_norms/tactile/scale"}
    assert trainable == adapters | patterns
    assert optimized == trainable  # the optimizer's wrt set: moments exist for these and nothing else
    assert np.isfinite(float(metrics["loss"]))
    for p in sorted(before):
        if p in trainable:
            assert after[p].dtype == np.float32, p
        else:  # frozen: stored in bfloat16, bit-identical after the step
            assert after[p].dtype == jax.numpy.bfloat16, p
            np.testing.assert_array_equal(after[p], before[p], err_msg=p)


def test_gradients_reach_every_adapter(lora_step):
    """Adam's first step moves a parameter by about lr·sign(g): it moves exactly when its gradient is non-zero
    (weight decay is off here)."""
    _, before, after, optimized, _ = lora_step
    for p in sorted(p for p in optimized if lora.is_adapter_path(p)):
        if p.endswith("lora_b"):  # B = 0 at init, so B's gradient is (x·A)ᵀ·dy (non-zero) and A's is zero
            # layer 0 of every expert reaches the loss through every weight (the VLM's last-layer outputs do not)
            assert np.all(before[p] == 0) and float(np.abs(after[p][0]).min()) > 0, p
        else:
            np.testing.assert_array_equal(after[p], before[p], err_msg=p)
    moved = [p for p in optimized if p.startswith("tactile/encoders/") and np.any(after[p] != before[p])]
    assert len(moved) > 10, "the trainable tactile encoders did not move"


def test_given_params_are_taken_and_only_the_others_initialised():
    """create_state(given=...) (the trainer's path for init checkpoints): the given parameters as they are, asked
    for in their storage dtype; the others with the values a whole-model init gives them; the optimizer state
    built around the result."""
    base = _config.get_config("ftp1_toy", section_types={"model": ToyModelConfig, "data": ToyDataConfig})
    cfg = dataclasses.replace(
        base,
        init=dataclasses.replace(base.init, trainable=("^head/",)),
        sharding=dataclasses.replace(base.sharding, frozen_dtype="bfloat16"),
    )
    model = ToyModelConfig(action_dim=5, action_horizon=2, width=16)
    mesh = sharding.make_mesh(cfg.sharding)
    _, whole = train_init.create_state(model.create, cfg, mesh)
    asked = {}

    def given(stored):
        asked.update(params_io.flatten(stored, sep="/"))
        return {p: np.full(s.shape, 0.5, s.dtype) for p, s in asked.items() if not p.startswith("head/")}

    _, state = train_init.create_state(model.create, cfg, mesh, given=given)
    flat, whole_flat = (params_io.flatten(s.params, sep="/") for s in (state, whole))
    assert set(flat) == set(whole_flat) == set(asked) and len(flat) > 2
    for p, v in flat.items():
        assert v.dtype == asked[p].dtype == whole_flat[p].dtype, p
        if p.startswith("head/"):  # initialised: trainable, float32, the whole init's values
            assert v.dtype == np.float32
            np.testing.assert_array_equal(v, whole_flat[p], err_msg=p)
        else:  # given: frozen, asked for in bfloat16
            assert v.dtype == jax.numpy.bfloat16
            np.testing.assert_array_equal(v, np.full(v.shape, 0.5, v.dtype), err_msg=p)
    assert float(np.abs(flat["head/kernel"]).max()) > 0
    assert set(params_io.flatten(state.opt_state["mu"], sep="/")) == {
        p for p in flat if p.startswith("head/")
    }
    if state.ema is not None:
        for p, v in params_io.flatten(state.ema, sep="/").items():
            np.testing.assert_array_equal(v, flat[p], err_msg=p)


def test_batch_check_names_layout_and_sensor_mismatches():
    cfg = MODEL.without_lora()
    good = fake_batch(cfg, image_size=40)
    check_batch_fits_model(good, cfg)
    with pytest.raises(
        ValueError, match=r"wrong action layout: the data's actions are 120-D .* model.action_dim is 32"
    ):
        check_batch_fits_model(good, cfg.replace(action_dim=32))
    with pytest.raises(ValueError, match=r"data.action_horizon.*predicts 8 \(model.action_horizon\)"):
        check_batch_fits_model(good, cfg.replace(action_horizon=8))
    taxel = cfg.tactile_sensors[1]
    assert taxel.key == "TinyTaxel_matrix_4_4_3"
    wrong = tuple(
        TactileSensor(s.sensor, s.type, (4, 4, 2)) if s is taxel else s for s in cfg.tactile_sensors
    )
    msg = (
        r"sensor shape mismatch for TinyTaxel: the data has type 'matrix' with per-area shape \[4, 4, 3\] "
        r"\(tokenizer key TinyTaxel_matrix_4_4_3\), model.tactile_sensors has type 'matrix' shape \[4, 4, 2\]; "
        r'use \{ sensor = "TinyTaxel", type = "matrix", shape = \[4, 4, 3\] \}'
    )
    with pytest.raises(ValueError, match=msg):
        check_batch_fits_model(good, cfg.replace(tactile_sensors=wrong))
    fewer = cfg.replace(tactile_sensors=cfg.tactile_sensors[:1])
    with pytest.raises(ValueError, match=r"the data has sensor WristFT6 \(state, per-area shape \[6\]"):
        check_batch_fits_model(good, fewer)
    extra = cfg.replace(tactile_sensors=(*cfg.tactile_sensors, TactileSensor("DIGIT", "image", (16, 16, 3))))
    with pytest.raises(
        ValueError, match=r"lists DIGIT \(image, shape \[16, 16, 3\].*no domain of the data has it"
    ):
        check_batch_fits_model(good, extra)
