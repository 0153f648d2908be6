"""Real-time chunking in the sampler and the loss (models/rtc.py, VLA._denoise_rtc, model.rtc_prefix)."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from test_vla import _obs

from ftp1_jax.models import rtc as rtc_lib
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import param_shapes
from ftp1_jax.models.loading import random_model
from ftp1_jax.models.vla import euler_times
from ftp1_jax.models.vla import masked_mse
from ftp1_jax.models.vla import sample_flow_time


@pytest.fixture(scope="module", params=["pi05_debug", "pi0_debug"])
def model_and_cfg(request):
    cfg = get_model_config(request.param)
    return random_model(cfg, seed=1), cfg


@functools.partial(nnx.jit, static_argnames="num_steps")
def _sample(model, obs, noise, num_steps):
    """The model's sampler without a previous chunk: noise [B, AH, AD] -> actions [B, AH, AD]. The model is an
    argument, so the tests that sample one model config with one step count share the compiled program."""
    return model.sample_actions(None, obs, num_steps=num_steps, noise=noise)


def _plain_sampler(model, obs, noise, num_steps):
    """The sampler as it is without a previous chunk (before issue 28): precomputed conditioning, one fori_loop."""
    b = obs.batch_size
    kv_cache, cached = model.fill_cache(obs)
    times = jnp.asarray(euler_times(num_steps))
    dt = -1.0 / num_steps
    mods = model.step_modulations(obs, euler_times(num_steps)) if model.cfg.uses_adarms else None

    def step(i, x_t):
        if mods is None:
            v = model.velocity_cached(obs, kv_cache, cached, x_t, jnp.broadcast_to(times[i], (b,)))
        else:
            v = model.velocity_cached(obs, kv_cache, cached, x_t, None, modulation=mods.index(i))
        return x_t + dt * v

    return jax.lax.fori_loop(0, num_steps, step, noise.astype(jnp.float32))


def _prev(cfg, b, delay, overlap, seed=7):
    h, a = cfg.action_horizon, cfg.action_dim
    y = jax.random.normal(jax.random.key(seed), (b, h, a))
    return rtc_lib.PrevChunk(
        actions=y,
        delay=jnp.full((b,), delay, jnp.int32),
        overlap=jnp.full((b,), overlap, jnp.int32),
        dim_mask=jnp.ones((b, a), jnp.float32),
    )


def test_no_previous_chunk_is_todays_sampler_bit_for_bit(model_and_cfg):
    model, cfg = model_and_cfg
    obs = _obs(cfg)
    noise = jax.random.normal(jax.random.key(2), (2, cfg.action_horizon, cfg.action_dim))

    @jax.jit
    def both(o, n):
        return model.sample_actions(None, o, num_steps=5, noise=n), _plain_sampler(model, o, n, 5)

    new, old = both(obs, noise)
    assert float(jnp.abs(old).max()) > 0.1
    np.testing.assert_array_equal(np.asarray(new), np.asarray(old))
    # a previous chunk with no frozen rows and no overlap guides nothing: the same numbers to rounding
    guided = jax.jit(lambda o, n, p: model.sample_actions(None, o, num_steps=5, noise=n, prev=p))(
        obs, noise, _prev(cfg, 2, 0, 0)
    )
    np.testing.assert_allclose(np.asarray(guided), np.asarray(old), rtol=0, atol=1e-5)


@pytest.mark.parametrize("schedule", ["exp", "zeros"])
def test_guided_sampling_freezes_the_delay_rows_and_pulls_the_overlap(model_and_cfg, schedule):
    model, cfg = model_and_cfg
    obs = _obs(cfg)
    h = cfg.action_horizon
    delay, overlap = 3, h - 2
    noise = jax.random.normal(jax.random.key(3), (2, h, cfg.action_dim))
    prev = _prev(cfg, 2, delay, overlap)
    settings = rtc_lib.RTCSettings(schedule=schedule)
    sample = jax.jit(
        lambda o, n, p: model.sample_actions(None, o, num_steps=10, noise=n, prev=p, rtc=settings)
    )
    out = np.asarray(sample(obs, noise, prev))
    plain = np.asarray(_sample(model, obs, noise, 10))
    y = np.asarray(prev.actions)
    np.testing.assert_array_equal(out[:, :delay], y[:, :delay])  # frozen rows reproduced exactly
    assert np.all(np.isfinite(out))
    soft = slice(delay, delay + 3)  # the first soft-guided rows
    d_guided = np.abs(out[:, soft] - y[:, soft]).mean()
    d_plain = np.abs(plain[:, soft] - y[:, soft]).mean()
    if schedule == "exp":
        assert d_guided < 0.9 * d_plain, (d_guided, d_plain)
    # per-row frozen count: row b freezes delay[b] rows
    prev2 = dataclasses.replace(prev, delay=jnp.array([1, 5], jnp.int32))
    out2 = np.asarray(sample(obs, noise, prev2))
    np.testing.assert_array_equal(out2[0, :1], y[0, :1])
    np.testing.assert_array_equal(out2[1, :5], y[1, :5])
    assert not np.allclose(out2[0, 1:5], y[0, 1:5])


def test_guidance_weights_and_scale():
    w = np.asarray(rtc_lib.guidance_weights(jnp.array([2]), jnp.array([6]), 8, "exp"))[0]
    assert list(w[:2]) == [1.0, 1.0] and list(w[6:]) == [0.0, 0.0]
    c = (6 - np.arange(2, 6)) / (6 - 2 + 1)
    np.testing.assert_allclose(w[2:6], c * np.expm1(c) / math.expm1(1), rtol=1e-6)
    assert np.all(np.diff(w) <= 0)
    lin = np.asarray(rtc_lib.guidance_weights(jnp.array([0]), jnp.array([4]), 6, "linear"))[0]
    np.testing.assert_allclose(lin, [0.8, 0.6, 0.4, 0.2, 0, 0], rtol=1e-6)
    assert float(rtc_lib.guidance_scale(1.0, 5.0)) == 5.0  # pure noise: the cap
    t = 0.5  # ((1-t)² + t²)/((1-t) t) = 0.5 / 0.25 = 2
    assert float(rtc_lib.guidance_scale(t, 5.0)) == pytest.approx(2.0)
    assert float(rtc_lib.guidance_scale(t, 1.5)) == pytest.approx(1.5)
    with pytest.raises(ValueError, match="RTC mode"):
        rtc_lib.RTCSettings(mode="inpaint")
    with pytest.raises(ValueError, match="schedule"):
        rtc_lib.RTCSettings(schedule="cosine")


def test_prefix_mode_needs_a_prefix_trained_model(model_and_cfg):
    model, cfg = model_and_cfg
    obs = _obs(cfg)
    noise = jnp.zeros((2, cfg.action_horizon, cfg.action_dim))
    with pytest.raises(
        ValueError, match="rtc_prefix"
    ):  # traced only (the check is at trace time): no compile
        jax.eval_shape(
            lambda: model.sample_actions(
                None,
                obs,
                num_steps=2,
                noise=noise,
                prev=_prev(cfg, 2, 2, 4),
                rtc=rtc_lib.RTCSettings(mode="prefix"),
            )
        )


def test_rtc_prefix_config_is_validated():
    cfg = get_model_config("pi05_debug")
    assert cfg.rtc_prefix == 0
    for bad in (-1, True, 1.5, cfg.action_horizon):
        with pytest.raises(ValueError, match="rtc_prefix"):
            dataclasses.replace(cfg, rtc_prefix=bad)


@pytest.mark.parametrize("k", [1, 2])
def test_training_time_prefix_loss_and_sampler(k):
    cfg = dataclasses.replace(get_model_config("pi05_debug"), rtc_prefix=3, train_flow_samples=k)
    model = random_model(cfg, seed=1)
    n_plain = sum(math.prod(s.shape) for s in param_shapes(get_model_config("pi05_debug")).values())
    n_rtc = sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
    assert n_rtc == n_plain + cfg.action_expert.width  # the prefix marker only
    obs, b, h, a = _obs(cfg), 2, cfg.action_horizon, cfg.action_dim
    actions = jax.random.normal(jax.random.key(5), (b, h, a))
    mask = jnp.ones_like(actions)
    rng = jax.random.key(12)  # draws prefixes [2, 0] (k = 1) and [2, 0, 2, 3] (k = 2)
    loss = float(nnx.jit(lambda m: m.masked_loss(rng, obs, actions, mask))(model))
    # the same loss by hand: the documented draws, the prefix rows clean and left out of the mean
    _, noise_rng, time_rng = jax.random.split(rng, 3)
    prefix = jax.random.randint(jax.random.fold_in(rng, 1), (k * b,), 0, 4)
    noise = jax.random.normal(noise_rng, (k, b, h, a)).reshape(k * b, h, a)
    time = sample_flow_time(time_rng, (k, b)).reshape(-1)
    tiled = jax.tree.map(lambda x: jnp.concatenate([x] * k), obs)
    flow_loss = nnx.jit(lambda m, n: m.flow_loss(tiled, jnp.concatenate([actions] * k), n, time, prefix))
    sq = flow_loss(model, noise)
    keep = (jnp.arange(h)[None] >= prefix[:, None])[..., None]
    assert 0 < int(jnp.sum(prefix)) < k * b * 3  # the draw covers a spread of prefix lengths
    assert loss == pytest.approx(float(masked_mse(sq, keep)), rel=2e-4)
    # the prefix rows of x_t are the actions: noise there changes no error of the rows the loss keeps
    noisy = noise.at[:, :1].add(3.0)
    sq2 = flow_loss(model, noisy)  # the same compiled program
    for i in np.flatnonzero(np.asarray(prefix) >= 1):
        p = int(prefix[i])
        np.testing.assert_allclose(np.asarray(sq2)[i, p:], np.asarray(sq)[i, p:], rtol=1e-4, atol=1e-5)
    # inference: the prefix rows are the previous chunk's, exactly, and the marker changes the rest
    prev = _prev(cfg, b, 3, h)
    sample = jax.jit(
        lambda o, n, p: model.sample_actions(
            None, o, num_steps=4, noise=n, prev=p, rtc=rtc_lib.RTCSettings(mode="prefix")
        )
    )
    z = jax.random.normal(jax.random.key(9), (b, h, a))
    out = np.asarray(sample(obs, z, prev))
    np.testing.assert_array_equal(out[:, :3], np.asarray(prev.actions)[:, :3])
    plain = np.asarray(_sample(model, obs, z, 4))
    assert np.abs(out[:, 3:] - plain[:, 3:]).max() > 1e-4
