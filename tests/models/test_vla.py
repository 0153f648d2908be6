"""Model behaviour on toy configs: cached sampling equals the full forward, layouts as data, loss conventions."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from sampler_reference import sampler_variants

from ftp1_jax.models import attention
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import random_model
from ftp1_jax.models.vla import euler_times
from ftp1_jax.models.vla import masked_mse
from ftp1_jax.testing.fakes import fake_obs


def _obs(cfg, b=2, seed=0):
    """Rows of prompts 5 and 3 tokens long; every camera but the first missing in row 1."""
    missing = {k: [True, False] for k in cfg.image_keys[1:]}
    return fake_obs(cfg, b, seed, prompt_lengths=(5, 3), camera_masks=missing)


# The model is an argument (not closed over), so each of these compiles once per model config and is shared by the
# tests that use it (the fixture's models, and other models of the same config).
@nnx.jit
def _velocity_full(model, obs, x_t, t):
    """The joint forward pass: x_t [B, AH, AD], t [B] -> v [B, AH, AD]."""
    return model.velocity_full(obs, x_t, t)


@nnx.jit
def _velocity_cached(model, obs, x_t, t):
    """The prefix (and tactile) KV cache filled once, then the action expert alone: x_t [B, AH, AD], t [B] -> v."""
    cache, cached = model.fill_cache(obs)
    return model.velocity_cached(obs, cache, cached, x_t, t)


@pytest.fixture(scope="module", params=["pi05_debug", "pi0_debug"])
def model_and_cfg(request):
    cfg = get_model_config(request.param)
    return random_model(cfg, seed=1), cfg


def test_cached_velocity_equals_full_forward(model_and_cfg):
    model, cfg = model_and_cfg
    obs = _obs(cfg)
    x_t = jax.random.normal(jax.random.key(0), (2, cfg.action_horizon, cfg.action_dim))
    t = jnp.array([0.3, 0.8])
    full, cached = _velocity_full(model, obs, x_t, t), _velocity_cached(model, obs, x_t, t)
    np.testing.assert_allclose(cached, full, atol=2e-5)
    assert float(jnp.abs(full).max()) > 1e-3  # not trivially zero


def test_sampler_equals_uncached_euler_loop(model_and_cfg):
    model, cfg = model_and_cfg
    obs = _obs(cfg)
    noise = jax.random.normal(jax.random.key(2), (2, cfg.action_horizon, cfg.action_dim))
    sampled = jax.jit(lambda o, n: model.sample_actions(jax.random.key(0), o, num_steps=4, noise=n))(
        obs, noise
    )
    x, t = noise, 1.0
    for _ in range(4):
        x = x + (-0.25) * _velocity_full(model, obs, x, jnp.full((2,), t, jnp.float32))
        t -= 0.25
    np.testing.assert_allclose(sampled, x, atol=5e-5)


def test_precomputed_conditioning_and_unroll_keep_the_numbers(model_and_cfg):
    """Every step's adaRMS conditioning computed before the loop (the default) equals the per-step sampler of
    before to float32 rounding; the per-step option and any unroll factor give the same numbers."""
    model, cfg = model_and_cfg
    obs = _obs(cfg)
    noise = jax.random.normal(jax.random.key(5), (2, cfg.action_horizon, cfg.action_dim))
    steps = 5  # odd: unroll=2 leaves a remainder step
    ref, pre, per_step, unrolled, unroll2 = sampler_variants(model, obs, noise, steps)
    scale = float(np.abs(ref).max())
    assert scale > 0.1
    np.testing.assert_allclose(per_step, ref, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(pre, ref, rtol=0, atol=2e-6 * scale)
    np.testing.assert_allclose(unrolled, pre, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(unroll2, pre, rtol=0, atol=1e-6 * scale)
    if (
        cfg.uses_adarms
    ):  # the precomputed path really skips the in-loop conditioning: its modulations are used
        times = euler_times(steps)
        mods = jax.jit(lambda o: model.step_modulations(o, times))(obs)
        assert mods.layers.shape == (cfg.action_expert.depth, steps, 2, 2, 3 * cfg.action_expert.width)
        assert mods.final.shape == (steps, 2, 3 * cfg.action_expert.width)
        cond = jax.jit(lambda o: model.time_condition(o, jnp.full((2,), times[3])))(obs)
        norm = model.llm.final_norms["action"]
        np.testing.assert_allclose(
            mods.index(3).final, norm.modulate(cond, jnp.float32), rtol=1e-6, atol=1e-6
        )
        with pytest.raises(ValueError, match="timestep"):
            model.velocity_cached(obs, None, None, noise, None)


def test_euler_times_accumulate_like_the_loop():
    times = euler_times(10)
    assert times.dtype == np.float32 and times.shape == (10,)
    t, expected = np.float32(1.0), []
    for _ in range(10):
        expected.append(t)
        t = np.float32(t + np.float32(-0.1))
    np.testing.assert_array_equal(times, np.asarray(expected, np.float32))
    np.testing.assert_allclose(times, np.linspace(1.0, 0.1, 10), atol=1e-6)
    assert euler_times(1).tolist() == [1.0]
    for bad in (0, -3, 2.0, True):
        with pytest.raises(ValueError, match="num_steps"):
            euler_times(bad)


def test_prefix_output_ignores_suffix_and_padding(model_and_cfg):
    """A token's output does not change when a key it must not see changes (layout as data)."""
    model, cfg = model_and_cfg
    obs = _obs(cfg)

    def prefix_out(obs, x_t):
        prefix = model.embed_prefix(obs)
        suffix, cond = model.embed_suffix(obs, x_t, jnp.full((2,), 0.5))
        full = attention.concat_layouts([prefix, suffix])
        mask = attention.make_attention_mask(
            full.blocks, full.blocks, full.valid, full.valid, model.block_table()
        )
        outs, _ = model.llm(
            [prefix.tokens, suffix.tokens], attention.positions_from_valid(full.valid), mask, [None, cond]
        )
        return outs[0], outs[1], prefix.valid

    f = jax.jit(prefix_out)
    x1 = jnp.zeros((2, cfg.action_horizon, cfg.action_dim))
    x2 = x1 + 3.0
    p1, s1, valid = f(obs, x1)
    p2, s2, _ = f(obs, x2)
    valid = np.asarray(valid)
    assert valid.any() and not valid.all()  # the prompts' padding is in the prefix
    np.testing.assert_allclose(np.asarray(p1)[valid], np.asarray(p2)[valid], atol=1e-6)
    assert float(jnp.abs(s1 - s2).max()) > 1e-3  # the suffix does see its own change
    # Changing padded prompt ids (invalid keys) changes no valid output.
    padded = ~np.asarray(obs.tokenized_prompt_mask)
    other = jnp.where(padded, 7, obs.tokenized_prompt)
    p3, s3, _ = f(dataclasses.replace(obs, tokenized_prompt=other), x1)
    np.testing.assert_allclose(np.asarray(p3)[valid], np.asarray(p1)[valid], atol=1e-6)
    np.testing.assert_allclose(s3, s1, atol=1e-6)


def test_block_table_matches_openpi_cumsum_rule():
    ar = np.array([0, 0, 0, 1, 0, 1, 1, 0])
    valid = jnp.asarray([[1, 1, 0, 1, 1, 1, 1, 1]], bool)
    blocks = attention.blocks_from_ar_mask(ar)
    mask = attention.make_attention_mask(blocks, blocks, valid, valid, attention.causal_block_table(4))
    cumsum = np.cumsum(ar)
    expected = (
        (cumsum[None, :] <= cumsum[:, None]) & np.asarray(valid[0])[None, :] & np.asarray(valid[0])[:, None]
    )
    np.testing.assert_array_equal(np.asarray(mask[0]), expected)
    np.testing.assert_array_equal(
        np.asarray(attention.positions_from_valid(valid))[0], [0, 1, 1, 2, 3, 4, 5, 6]
    )


def test_ftp1_style_table_blocks_prefix_from_tactile():
    table = np.array([[1, 0, 0], [0, 1, 0], [1, 1, 1]], bool)
    blocks = np.array([0, 0, 1, 1, 2, 2])
    valid = jnp.ones((1, 6), bool)
    mask = np.asarray(attention.make_attention_mask(blocks, blocks, valid, valid, table)[0])
    assert mask[:2, 2:].sum() == 0  # prefix sees neither tactile nor suffix
    assert mask[2:4, :2].sum() == 0 and mask[2:4, 4:].sum() == 0  # tactile sees only itself
    assert mask[4:].all()  # suffix sees everything


def test_loss_conventions(model_and_cfg):
    model, cfg = model_and_cfg
    obs = _obs(cfg)
    actions = jax.random.normal(jax.random.key(5), (2, cfg.action_horizon, cfg.action_dim))
    per_step = jax.jit(lambda r, o, a: model.per_step_loss(r, o, a))(jax.random.key(3), obs, actions)
    assert per_step.shape == (2, cfg.action_horizon)
    mask = jnp.zeros_like(actions).at[..., :3].set(1.0)
    sq = jnp.arange(2 * cfg.action_horizon * cfg.action_dim, dtype=jnp.float32).reshape(actions.shape)
    expected = float(jnp.sum(sq[..., :3]) / (2 * cfg.action_horizon * 3))
    assert float(masked_mse(sq, mask)) == pytest.approx(expected)
    assert float(masked_mse(sq, jnp.zeros_like(mask))) == 0.0


def test_flow_samples_share_one_prefix_pass(model_and_cfg):
    """K (noise, t) draws per example through one prefix pass give the joint pass's errors and gradients."""
    model, cfg = model_and_cfg
    obs, b, k = _obs(cfg), 2, 3
    shape = (cfg.action_horizon, cfg.action_dim)
    actions = jax.random.normal(jax.random.key(1), (b, *shape))
    noise = jax.random.normal(jax.random.key(2), (k * b, *shape))
    time = jax.random.uniform(jax.random.key(3), (k * b,), minval=0.05, maxval=0.95)
    tiled = jax.tree.map(lambda x: jnp.concatenate([x] * k), obs)

    def shared(m):
        errors = m.shared_prefix_flow_loss(obs, actions, noise, time)
        return jnp.mean(errors), errors

    def joint(m):
        errors = m.flow_loss(tiled, jnp.concatenate([actions] * k), noise, time)
        return jnp.mean(errors), errors

    @nnx.jit
    def both(m):  # the errors come out of the gradients' forward passes: one compiled program for the test
        return tuple(nnx.value_and_grad(f, has_aux=True)(m) for f in (shared, joint))

    ((loss_s, errors), grad_s), ((loss_j, joint_errors), grad_j) = both(model)
    assert errors.shape == (k, b, *shape)
    np.testing.assert_allclose(errors.reshape(k * b, *shape), joint_errors, rtol=1e-4, atol=1e-5)
    assert float(loss_s) == pytest.approx(float(loss_j), rel=1e-5)
    flat_s, flat_j = jax.tree.leaves(nnx.state(grad_s)), jax.tree.leaves(nnx.state(grad_j))
    assert len(flat_s) == len(flat_j) > 0
    for gs, gj in zip(flat_s, flat_j):
        np.testing.assert_allclose(gs, gj, rtol=1e-3, atol=1e-6)
    assert max(float(jnp.abs(g).max()) for g in flat_s) > 1e-4  # gradients reach the parameters


def test_train_flow_samples_is_validated():
    cfg = get_model_config("pi05_debug")
    with pytest.raises(ValueError, match="train_flow_samples"):
        dataclasses.replace(cfg, train_flow_samples=0)
    model = random_model(dataclasses.replace(cfg, train_flow_samples=2), seed=1)
    obs = _obs(cfg)
    actions = jax.random.normal(jax.random.key(5), (2, cfg.action_horizon, cfg.action_dim))
    loss = nnx.jit(lambda m: m.masked_loss(jax.random.key(0), obs, actions, jnp.ones_like(actions)))(model)
    assert np.isfinite(float(loss)) and float(loss) > 0


def test_flow_time_distribution():
    from ftp1_jax.models.vla import sample_flow_time

    t = np.asarray(sample_flow_time(jax.random.key(0), (20000,)))
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1) has mean 0.6 -> 0.6 * 0.999 + 0.001
    assert abs(t.mean() - (0.6 * 0.999 + 0.001)) < 0.01


def test_uint8_and_resized_images_are_accepted(model_and_cfg):
    model, cfg = model_and_cfg
    obs = _obs(cfg)
    big = {k: jnp.full((2, 2 * cfg.image_size, cfg.image_size, 3), 128, jnp.uint8) for k in cfg.image_keys}
    seg = jax.jit(model.embed_prefix)(dataclasses.replace(obs, images=big))
    assert seg.tokens.shape[1] == len(cfg.image_keys) * cfg.siglip.num_patches + cfg.token_len
    with pytest.raises(ValueError, match="lacks camera"):
        model.embed_prefix(dataclasses.replace(obs, images={}))


def test_fused_attention_path_equals_einsum():
    """jax.nn.dot_product_attention (the path the GPU's cuDNN kernel takes) gives openpi's einsum numbers."""
    from ftp1_jax.models.loading import model_from_params
    from ftp1_jax.models.loading import random_params

    cfg = get_model_config("pi05_debug")
    params = random_params(cfg, seed=4)
    ref = model_from_params(cfg, params)
    fused = model_from_params(cfg.replace(attention_impl="xla"), params)
    obs = _obs(cfg)
    x_t = jax.random.normal(jax.random.key(0), (2, cfg.action_horizon, cfg.action_dim))
    t = jnp.array([0.3, 0.8])
    a = _velocity_full(ref, obs, x_t, t)  # compiled already for pi05_debug by the tests above (when they ran)
    b = _velocity_full(fused, obs, x_t, t)
    np.testing.assert_allclose(b, a, atol=1e-5)
    with pytest.raises(ValueError, match="attention_impl"):
        model_from_params(cfg.replace(attention_impl="flash"), params)


def test_adarms_state_input_gives_pi05_the_ftp1_state_encoder():
    """pi05 with adarms_state_input (the sim's pi05 arm): the Fourier state encoder conditions the action expert,
    so the velocity depends on the state, and the cached path still equals the full forward."""
    base = get_model_config("pi05_debug")
    cfg = dataclasses.replace(base, adarms_state_input=True, discrete_state_input=False)
    assert cfg.proprio_in_adarms and not base.proprio_in_adarms and not cfg.use_discrete_state
    model = random_model(cfg, seed=1)
    assert hasattr(model, "state_encoder") and not hasattr(random_model(base, seed=1), "state_encoder")
    obs = _obs(cfg)
    moved = dataclasses.replace(obs, state=obs.state + 1.0)
    x_t = jax.random.normal(jax.random.key(0), (2, cfg.action_horizon, cfg.action_dim))
    t = jnp.array([0.3, 0.8])
    full, cached = _velocity_full(model, obs, x_t, t), _velocity_cached(model, obs, x_t, t)
    other = _velocity_full(model, moved, x_t, t)
    np.testing.assert_allclose(cached, full, atol=2e-5)
    assert float(jnp.abs(other - full).max()) > 1e-4  # the state reaches the actions


def test_adarms_state_input_is_refused_for_pi0():
    with pytest.raises(ValueError, match="pi0 variant has no adaRMS"):
        dataclasses.replace(get_model_config("pi0_debug"), adarms_state_input=True)
