"""A mixed-domain step on 8 simulated devices equals a reference computed one domain at a time on one device."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ftp1_jax.shared import params_io
from ftp1_jax.testing.toy_model import ToyDataConfig
from ftp1_jax.testing.toy_model import ToyIterator
from ftp1_jax.testing.toy_model import ToyModelConfig
from ftp1_jax.training import config as _config
from ftp1_jax.training import domain_step as _domain_step
from ftp1_jax.training import init as _init
from ftp1_jax.training import optimizer as _optimizer
from ftp1_jax.training import sharding as _sharding
from ftp1_jax.training import state as _state

SECTIONS = {"model": ToyModelConfig, "data": ToyDataConfig}
MODEL = ToyModelConfig(action_dim=7, action_horizon=3, width=32)
B_LOCAL = 2


def _reference(spec, state0, batch, num_devices):
    """Per device: loss and grads on one device, one domain at a time; then mean, AdamW, apply."""
    params = jax.tree.map(np.asarray, state0.params)
    trainable, frozen = _state.split_trainable(params, spec.trainable)
    rng = _domain_step.step_rng(np.asarray(state0.rng), 0)

    @jax.jit  # on one device; compiled once for all device slices
    def loss_and_grad(t, rows, d):
        def loss_fn(t):
            model = nnx.merge(spec.graphdef, _state.join(t, frozen), spec.rest, copy=True)
            return model.compute_loss(_domain_step.device_rng(rng, d), rows, train=True)

        return jax.value_and_grad(loss_fn)(t)

    losses, grads = [], []
    for d in range(num_devices):
        rows = {k: v[d * B_LOCAL : (d + 1) * B_LOCAL] for k, v in batch.items()}
        loss, g = loss_and_grad(trainable, rows, d)
        losses.append(np.asarray(loss))
        grads.append(g)
    mean = jax.tree.map(lambda *g: sum(np.asarray(x, np.float64) for x in g) / num_devices, *grads)
    mean = jax.tree.map(lambda g: jnp.asarray(g, jnp.float32), mean)
    touched = _domain_step.sensor_touched(trainable, batch)
    opt0 = jax.tree.map(np.asarray, state0.opt_state)
    updates, opt1 = spec.tx.update(mean, opt0, trainable, touched=touched)
    new_trainable = _optimizer.apply_updates(trainable, updates, touched)
    return np.asarray(losses), mean, new_trainable, opt1


@functools.cache
def _built(data: int, fsdp: int):
    cfg = _config.get_config(
        "ftp1_toy",
        {
            "sharding.data": str(data),
            "sharding.fsdp": str(fsdp),
            "sharding.min_shard_bytes": "512",
            "schedule.warmup_steps": "0",
        },
        section_types=SECTIONS,
    )
    mesh = _sharding.make_mesh(cfg.sharding)
    spec, state = _init.create_state(MODEL.create, cfg, mesh)
    batch = next(ToyIterator(B_LOCAL, mesh.size, seed=3, cfg=MODEL))
    return spec, mesh, jax.tree.map(np.asarray, state), batch


def _fresh_state(spec, mesh, host_state):
    return jax.device_put(host_state, _domain_step.state_shardings(spec, mesh, host_state))


@pytest.fixture(scope="module", params=[(4, 2), (8, 1)], ids=["data4_fsdp2", "data8_fsdp1"])
def stepped(request):
    spec, mesh, state0, batch = _built(*request.param)
    state = _fresh_state(spec, mesh, state0)
    grads, device_loss = jax.jit(lambda s, b: _domain_step.mean_grads(spec, mesh, s, b))(state, batch)
    new_state, metrics = _domain_step.jit_train_step(spec, mesh, state, batch)(state, batch)  # donates state
    ref = _reference(spec, state0, batch, mesh.size)
    return spec, mesh, state0, batch, grads, device_loss, new_state, metrics, ref


def _close(a, b, rtol=2e-6, atol=1e-8):
    for (path, x), y in zip(params_io.flatten(a, sep="/").items(), params_io.flatten(b, sep="/").values()):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol, err_msg=path)


def test_batch_is_mixed_domain(stepped):
    _, mesh, _, batch, *_ = stepped
    per_device = batch["domain_id"].reshape(mesh.size, B_LOCAL)
    assert (per_device == per_device[:, :1]).all()
    assert len(np.unique(per_device[:, 0])) == 3


def test_losses_and_grads_match_reference(stepped):
    _, _, _, _, grads, device_loss, _, metrics, (ref_losses, ref_grads, _, _) = stepped
    np.testing.assert_allclose(np.asarray(device_loss), ref_losses, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(metrics["device_loss"]), ref_losses, rtol=1e-6)
    np.testing.assert_allclose(float(metrics["loss"]), ref_losses.mean(), rtol=1e-6)
    _close(grads, ref_grads, rtol=1e-5, atol=1e-9)
    assert float(metrics["grad_norm"]) == pytest.approx(float(_optimizer.global_norm(ref_grads)), rel=1e-6)
    # the encoder of ft_c (only in domain 2) got gradient; the never-present sensor got none
    assert np.abs(np.asarray(grads["tactile"]["encoders"]["ft_c"]["proj"]["kernel"])).max() > 0


def test_updated_params_and_moments_match_reference(stepped):
    spec, _, state0, _, _, _, new_state, _, (_, _, ref_params, ref_opt) = stepped
    trainable, _ = _state.split_trainable(new_state.params, spec.trainable)
    _close(trainable, ref_params, rtol=1e-6, atol=1e-8)
    _close(new_state.opt_state["mu"], ref_opt["mu"], rtol=1e-5, atol=1e-10)
    _close(new_state.opt_state["nu"], ref_opt["nu"], rtol=1e-5, atol=1e-13)
    assert int(new_state.step) == 1 and int(new_state.opt_state["step"]) == 1
    changed = np.asarray(new_state.params["hidden"]["kernel"]) != state0.params["hidden"]["kernel"]
    assert changed.mean() > 0.9


def test_parameter_unused_everywhere_is_untouched(stepped):
    _, mesh, state0, _, _, _, new_state, _, _ = stepped
    old_p = params_io.flatten(state0.params["tactile"]["encoders"]["unused_d"], sep="/")
    new_p = params_io.flatten(
        jax.tree.map(np.asarray, new_state.params["tactile"]["encoders"]["unused_d"]), sep="/"
    )
    for key in old_p:
        assert old_p[key].tobytes() == new_p[key].tobytes(), key  # weight decay (1e-4) not applied either
    for moment in ("mu", "nu", "count"):
        old = params_io.flatten(state0.opt_state[moment]["tactile"]["encoders"]["unused_d"], sep="/")
        new = params_io.flatten(
            jax.tree.map(np.asarray, new_state.opt_state[moment]["tactile"]["encoders"]["unused_d"]), sep="/"
        )
        for key in old:
            assert old[key].tobytes() == new[key].tobytes(), (moment, key)
    assert int(new_state.opt_state["count"]["tactile"]["encoders"]["gel_a"]["proj"]["kernel"]) == 1
    if mesh.shape["fsdp"] == 2:  # the untouched kernel is itself FSDP-sharded at rest
        assert new_state.params["tactile"]["encoders"]["unused_d"]["proj"][
            "kernel"
        ].sharding.spec == jax.sharding.PartitionSpec(None, "fsdp")


@functools.cache
def _f32_grads():
    spec, mesh, state0, batch = _built(4, 2)
    state = _fresh_state(spec, mesh, state0)
    return jax.jit(lambda s, b: _domain_step.mean_grads(spec, mesh, s, b))(state, batch)


def test_bfloat16_compute_copy_keeps_float32_params():
    spec, mesh, state0, batch = _built(4, 2)
    state = _fresh_state(spec, mesh, state0)
    bf16 = dataclasses.replace(spec, compute_dtype=jnp.bfloat16)
    grads_bf16, loss_bf16 = jax.jit(lambda s, b: _domain_step.mean_grads(bf16, mesh, s, b))(state, batch)
    grads_f32, loss_f32 = _f32_grads()
    assert all(g.dtype == jnp.float32 for g in jax.tree.leaves(grads_bf16))
    assert not np.array_equal(np.asarray(loss_bf16), np.asarray(loss_f32))  # the copy really is bf16
    np.testing.assert_allclose(np.asarray(loss_bf16), np.asarray(loss_f32), rtol=3e-2)
    dot = sum(float(jnp.vdot(a, b)) for a, b in zip(jax.tree.leaves(grads_bf16), jax.tree.leaves(grads_f32)))
    cos = dot / float(_optimizer.global_norm(grads_bf16) * _optimizer.global_norm(grads_f32))
    assert cos > 0.99
    assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(state.params))


def test_custom_loss_fn_is_what_each_device_differentiates():
    spec, mesh, state0, batch = _built(4, 2)
    doubled = dataclasses.replace(spec, loss_fn=lambda m, rng, b: 2.0 * m.compute_loss(rng, b, train=True))
    state = _fresh_state(spec, mesh, state0)
    g2, l2 = jax.jit(lambda s, b: _domain_step.mean_grads(doubled, mesh, s, b))(state, batch)
    g1, l1 = _f32_grads()
    np.testing.assert_allclose(np.asarray(l2), 2 * np.asarray(l1), rtol=1e-6)
    _close(g2, jax.tree.map(lambda g: 2 * g, g1), rtol=1e-6)
