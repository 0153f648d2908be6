"""FTP-1 on a toy config: attention layout properties, absent sensors, caches, variants, parameter counts."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from sampler_reference import sampler_variants

from ftp1_jax.models import attention
from ftp1_jax.models import ftp1_parts
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import param_shapes
from ftp1_jax.models.loading import random_model
from ftp1_jax.testing.fakes import fake_obs
from ftp1_jax.tools.param_count import count_params


@pytest.fixture(scope="module")
def ftp1():
    cfg = get_model_config("ftp1_debug")
    return random_model(cfg), cfg


def _all_outputs(model, obs, x_t, t):
    prefix = model.embed_prefix(obs)
    tactile = model.embed_tactile(obs)
    suffix, cond = model.embed_suffix(obs, x_t, t)
    full = attention.concat_layouts([prefix, tactile, suffix])
    mask = attention.make_attention_mask(
        full.blocks, full.blocks, full.valid, full.valid, model.block_table()
    )
    outs, _ = model.llm(
        [prefix.tokens, tactile.tokens, suffix.tokens],
        attention.positions_from_valid(full.valid),
        mask,
        [None, None, cond],
    )
    return outs, prefix.valid, tactile.valid


def test_layout_properties(ftp1):
    """Perturb suffix -> tactile and prefix unchanged; perturb tactile -> prefix unchanged, suffix changed."""
    model, cfg = ftp1
    f = jax.jit(lambda o, x, t: _all_outputs(model, o, x, t))
    obs = fake_obs(cfg)
    x = jnp.zeros((2, cfg.action_horizon, cfg.action_dim))
    t = jnp.full((2,), 0.4)
    (p0, t0, s0), pv, tv = f(obs, x, t)
    (p1, t1, s1), _, _ = f(obs, x + 1.0, t)
    pv, tv = np.asarray(pv), np.asarray(tv)
    assert tv.sum() == 2 * 6  # 6 areas per example
    np.testing.assert_array_equal(np.asarray(p1)[pv], np.asarray(p0)[pv])
    np.testing.assert_array_equal(np.asarray(t1)[tv], np.asarray(t0)[tv])
    assert float(jnp.abs(s1 - s0).max()) > 1e-4
    obs2 = fake_obs(cfg, tactile_scale=3.0)
    (p2, t2, s2), _, _ = f(obs2, x, t)
    np.testing.assert_array_equal(np.asarray(p2)[pv], np.asarray(p0)[pv])
    assert float(jnp.abs(t2 - t0)[tv].max()) > 1e-4
    assert float(jnp.abs(s2 - s0).max()) > 1e-4


def test_cached_equals_joint_and_sampler(ftp1):
    model, cfg = ftp1
    obs = fake_obs(cfg, seed=3)
    x = jax.random.normal(jax.random.key(1), (2, cfg.action_horizon, cfg.action_dim))
    t = jnp.array([0.2, 0.9])

    @jax.jit
    def both(o, x, t):
        cache, cached = model.fill_cache(o)
        return model.velocity_full(o, x, t), model.velocity_cached(o, cache, cached, x, t)

    full, cached = both(obs, x, t)
    np.testing.assert_allclose(cached, full, atol=2e-5)


def test_absent_sensor_group_does_not_reach_the_output(ftp1):
    model, cfg = ftp1
    obs = fake_obs(cfg, present={"TinyTaxel": [False, False]})
    bad = dataclasses.replace(
        obs,
        tactile={
            **obs.tactile,
            "TinyTaxel": dataclasses.replace(
                obs.tactile["TinyTaxel"], values=jnp.full_like(obs.tactile["TinyTaxel"].values, jnp.nan)
            ),
        },
    )
    x = jnp.zeros((2, cfg.action_horizon, cfg.action_dim))
    v = jax.jit(model.velocity_full)(bad, x, jnp.full((2,), 0.5))
    assert np.all(np.isfinite(np.asarray(v)))
    _tokens, valid = jax.jit(lambda o: model.tactile(o.tactile))(bad)
    assert not np.asarray(valid)[:, 2:4].any()  # the taxel slots are invalid for both examples


def test_masked_loss_counts_only_supervised_dims(ftp1):
    model, cfg = ftp1
    obs = fake_obs(cfg)
    actions = jax.random.normal(jax.random.key(0), (2, cfg.action_horizon, cfg.action_dim))
    mask = jnp.zeros_like(actions).at[..., :9].set(1.0).at[..., 44].set(1.0)
    rng = jax.random.key(1)

    @jax.jit
    def both(rng, obs, actions, mask):
        _, noise_rng, time_rng = jax.random.split(rng, 3)
        noise = jax.random.normal(noise_rng, actions.shape)
        time = jax.random.beta(time_rng, 1.5, 1, (2,)) * 0.999 + 0.001
        sq = model.flow_loss(obs, actions, noise, time)
        return model.masked_loss(rng, obs, actions, mask), sq

    loss, sq = both(rng, obs, actions, mask)
    sq = np.asarray(sq)
    expected = sq[..., [*list(range(9)), 44]].sum() / (2 * cfg.action_horizon * 10)
    assert float(loss) == pytest.approx(float(expected), rel=1e-5)
    assert float(loss) != pytest.approx(float(sq.mean()), rel=1e-3)  # the unsupervised dims would change it


@pytest.mark.parametrize("name", ["tactile_vla_debug", "pi05_ftp1_debug"])
def test_baseline_variants_run(name):
    cfg = get_model_config(name)
    model = random_model(cfg)
    obs = fake_obs(cfg)
    x = jnp.zeros((2, cfg.action_horizon, cfg.action_dim))
    v = jax.jit(model.velocity_full)(obs, x, jnp.full((2,), 0.5))
    assert v.shape == x.shape and np.all(np.isfinite(np.asarray(v)))
    assert ("tactile" in model.llm.expert_names) is False


def test_tactile_parts_own_the_tactile_path():
    """The VLA's ``tactile`` submodule is the encoder bank (parameters at the bank's paths) plus, for tactile_vla,
    the projection into the VLM width at ``tactile/to_vlm``; its tokens are the bank's, projected on valid slots."""
    cfg = get_model_config("tactile_vla_debug")
    model = random_model(cfg, seed=2)
    assert isinstance(model.tactile, ftp1_parts.TactileParts)
    shapes = {"/".join(p): tuple(v.shape) for p, v in param_shapes(cfg).items()}
    assert shapes["tactile/to_vlm/kernel"] == (cfg.tactile_width, cfg.vlm.width)
    assert not any(p.startswith("tactile_to_vlm/") for p in shapes)
    bank_paths = {"/".join(p) for p in param_shapes(cfg.replace(variant="ftp1")) if p[0] == "tactile"}
    assert bank_paths == {
        p for p in shapes if p.startswith("tactile/") and not p.startswith("tactile/to_vlm/")
    }
    obs = fake_obs(cfg, present={"TinyTaxel": [True, False]})
    tokens, valid = jax.jit(model.tactile.tokens)(obs)
    bank_tokens, bank_valid = jax.jit(lambda o: model.tactile(o.tactile))(obs)
    np.testing.assert_array_equal(np.asarray(valid), np.asarray(bank_valid))
    projected = np.asarray(model.tactile.to_vlm(bank_tokens))
    expected = np.where(np.asarray(valid)[..., None], projected, 0)
    np.testing.assert_allclose(np.asarray(tokens), expected, rtol=1e-6, atol=1e-6)
    assert tokens.shape == (2, 48, cfg.vlm.width) and np.abs(expected).max() > 1e-3
    no_touch = dataclasses.replace(obs, tactile={})
    empty, empty_valid = model.tactile.tokens(no_touch)
    assert empty.shape == (2, 48, cfg.vlm.width) and not np.asarray(empty_valid).any()
    assert not np.asarray(empty).any()
    with pytest.raises(ValueError, match="variant 'pi05' has no tactile path"):
        ftp1_parts.TactileParts(get_model_config("pi05_ftp1_debug"), rngs=nnx.Rngs(0))


def test_proprio_condition_is_the_state_half_then_the_time_half(ftp1):
    """[LN(mean_T state_encoder(state)) | LN(time)] with affine-free LayerNorms; a model without it refuses."""
    model, cfg = ftp1
    obs = fake_obs(cfg, seed=4)
    time_cond = jax.random.normal(jax.random.key(3), (3, 2, cfg.action_expert.width))  # [steps, B, W]
    cond = np.asarray(model.proprio_condition(obs, time_cond))
    w = cfg.action_expert.width
    assert cond.shape == (3, 2, 2 * w)

    def layer_norm(x):
        x = np.asarray(x, np.float64)
        return (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-5)

    state = np.asarray(model.state_encoder(obs.state)).mean(axis=1)  # [B, W]
    np.testing.assert_allclose(cond[..., :w], np.broadcast_to(layer_norm(state), (3, 2, w)), atol=1e-4)
    np.testing.assert_allclose(cond[..., w:], layer_norm(time_cond), atol=1e-4)
    with pytest.raises(ValueError, match="no state encoder in its adaRMS condition"):
        random_model(get_model_config("pi05_debug")).proprio_condition(
            fake_obs(get_model_config("pi05_debug")), time_cond
        )


def test_released_parameter_count():
    total, per_module = count_params(get_model_config("ftp1_released"))
    assert total == 3642360936
    assert per_module["state_encoder"] == 8508416


def test_sensor_adds_its_tokenizer_parameters():
    """Each sensor key adds its own tokenizer; the shared T3 trunk comes with the first image sensor."""
    base = get_model_config("ftp1_debug")
    d_t = base.tactile_width
    without_state = base.replace(tactile_sensors=tuple(s for s in base.tactile_sensors if s.type != "state"))
    n_all, n_without_state = count_params(base)[0], count_params(without_state)[0]
    d_in = 6 * (1 + base.fourier_dim)  # raw + Fourier features of the 6-D F/T reading
    assert n_all - n_without_state == (d_in * 2 * d_t + 2 * d_t) + (4 * d_t * d_t + 2 * d_t) + (
        2 * d_t * d_t + d_t
    )
    no_image = base.replace(tactile_sensors=tuple(s for s in base.tactile_sensors if s.type != "image"))
    keep_trunk = no_image.replace(tactile_shared_trunk=True)
    e, m = base.t3["width"], base.t3["mlp_dim"]
    block = 4 * e + (3 * e * e + 3 * e) + (e * e + e) + (e * m + m) + (m * e + e)
    trunk = base.t3["trunk_depth"] * block + 2 * e + (e * d_t + d_t)
    assert count_params(keep_trunk)[0] - count_params(no_image)[0] == trunk


def test_bfloat16_config_computes_the_tactile_path_in_bfloat16(ftp1):
    """cfg.dtype reaches the tactile bank (T3 encoders, trunk, unified_proj): bf16 tokens close to float32's."""
    model32, cfg = ftp1
    cfg16 = cfg.replace(dtype="bfloat16")
    model16 = nnx.merge(nnx.graphdef(random_model(cfg16)), nnx.state(model32))  # same float32 parameters
    obs = fake_obs(cfg)
    tok16, valid16 = model16.embed_tactile(obs).tokens, model16.embed_tactile(obs).valid
    tok32 = model32.embed_tactile(obs).tokens
    assert model16.tactile.dtype == jnp.bfloat16 and tok16.dtype == jnp.bfloat16
    assert tok32.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(valid16), np.asarray(model32.embed_tactile(obs).valid))
    err = np.abs(np.asarray(tok16, np.float32) - np.asarray(tok32))
    assert err.max() <= 0.05 * max(1.0, float(np.abs(np.asarray(tok32)).max()))


def test_sampler_precomputes_proprio_and_time_conditioning(ftp1):
    """FTP-1 (proprioception in the adaRMS condition): the precomputed sampler equals the per-step one of before."""
    model, cfg = ftp1
    obs = fake_obs(cfg, seed=3)
    noise = jax.random.normal(jax.random.key(1), (2, cfg.action_horizon, cfg.action_dim))
    ref, pre, per_step, unrolled, _ = sampler_variants(model, obs, noise, 10)
    scale = float(np.abs(ref).max())
    assert scale > 0.1
    np.testing.assert_allclose(per_step, ref, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(pre, ref, rtol=0, atol=2e-6 * scale)
    np.testing.assert_allclose(unrolled, pre, rtol=0, atol=1e-6 * scale)


def _dot_dtypes(jaxpr, out):
    """Operand dtypes of every dot_general of a jaxpr and its sub-jaxprs (scan bodies, remat, pjit)."""
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            out.append((str(eqn.invars[0].aval.dtype), tuple(eqn.invars[0].aval.shape)))
        for value in eqn.params.values():
            for sub in value if isinstance(value, tuple | list) else (value,):
                if hasattr(sub, "eqns"):
                    _dot_dtypes(sub, out)
                elif hasattr(sub, "jaxpr") and hasattr(sub.jaxpr, "eqns"):
                    _dot_dtypes(sub.jaxpr, out)
    return out


def test_bfloat16_action_step_has_one_float32_matmul(ftp1):
    """With bf16 weights and dtype, a precomputed sampler step multiplies in bf16 everywhere but openpi's action
    input projection (noisy actions stay float32); the per-step conditioning of before added six float32 matmuls."""
    from ftp1_jax.models.loading import model_from_params
    from ftp1_jax.models.loading import random_params

    _, cfg = ftp1
    cfg16 = cfg.replace(dtype="bfloat16")
    model = model_from_params(cfg16, random_params(cfg16), dtype=jnp.bfloat16)
    obs = fake_obs(cfg16)
    x = jnp.zeros((2, cfg.action_horizon, cfg.action_dim))
    cache, cached = jax.eval_shape(model.fill_cache, obs)
    mod = jax.eval_shape(lambda o: model.step_modulations(o, np.ones(10, np.float32)).index(0), obs)
    new = jax.make_jaxpr(lambda c, cd, m: model.velocity_cached(obs, c, cd, x, None, modulation=m))(
        cache, cached, mod
    )
    old = jax.make_jaxpr(lambda c, cd: model.velocity_cached(obs, c, cd, x, jnp.full((2,), 0.5)))(
        cache, cached
    )
    new_f32 = [d for d in _dot_dtypes(new.jaxpr, []) if d[0] == "float32"]
    old_f32 = [d for d in _dot_dtypes(old.jaxpr, []) if d[0] == "float32"]
    assert new_f32 == [("float32", (2, cfg.action_horizon, cfg.action_dim))], new_f32
    assert len(old_f32) == 7, old_f32
    assert any(d[0] == "bfloat16" for d in _dot_dtypes(new.jaxpr, []))
