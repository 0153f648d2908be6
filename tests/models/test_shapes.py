"""jaxtyping shape checks (``shared/array_typing``) on the public model functions: the annotated calls of every variant
pass them, and a wrong shape, dtype or batch size is named at the call instead of failing (or broadcasting) inside."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import TypeCheckError

from ftp1_jax.models import attention
from ftp1_jax.models import gemma
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import random_model
from ftp1_jax.models.vla import masked_mse
from ftp1_jax.shared import array_typing as at
from ftp1_jax.testing.fakes import fake_obs

B = 2


@pytest.fixture(scope="module", params=["pi05_debug", "pi0_debug", "ftp1_debug"])
def model_cfg_obs(request):
    cfg = get_model_config(request.param)
    return random_model(cfg, seed=1), cfg, fake_obs(cfg, B)


def test_checking_is_off_unless_switched_on():
    assert not at.enabled()
    with at.checking():
        assert at.enabled()
        with at.checking(False):
            assert not at.enabled()
        assert at.enabled()
    assert not at.enabled()
    with pytest.raises(ValueError, match="Incompatible types for broadcasting"):  # unchecked: jnp's own error
        masked_mse(jnp.ones((2, 3)), jnp.ones((5,)))
    with at.checking(), pytest.raises(TypeCheckError, match=r"(?s)parameter 'mask'.*f32\[5\]"):
        masked_mse(jnp.ones((2, 3)), jnp.ones((5,)))


def test_annotated_calls_pass_the_checks(model_cfg_obs):
    model, cfg, obs = model_cfg_obs
    shape = (B, cfg.action_horizon, cfg.action_dim)
    noise = jax.random.normal(jax.random.key(0), shape)
    t = jnp.array([0.3, 0.8])
    mask = jnp.ones(shape, bool).at[..., 3:].set(False)

    @jax.jit  # the checks run while tracing: one compile per variant
    def run(obs, noise, t, mask):
        cache, cached = model.fill_cache(obs)
        return (
            model.velocity_full(obs, noise, t),
            model.velocity_cached(obs, cache, cached, noise, t),
            model.sample_actions(None, obs, num_steps=2, noise=noise),
            model.sample_actions(None, obs, num_steps=2, noise=noise, precompute=False),
            model.per_step_loss(jax.random.key(2), obs, noise),
            model.masked_loss(jax.random.key(2), obs, noise, mask),
        )

    with at.checking():
        full, cached, sampled, sampled_per_step, per_step, loss = run(obs, noise, t, mask)
    assert [x.shape for x in (full, cached, sampled, sampled_per_step, per_step, loss)] == [
        shape,
        shape,
        shape,
        shape,
        shape[:2],
        (),
    ]
    np.testing.assert_allclose(cached, full, atol=2e-5)
    np.testing.assert_allclose(sampled, sampled_per_step, atol=2e-5)
    assert float(jnp.abs(full).max()) > 1e-3 and float(loss) > 0 and np.isfinite(np.asarray(per_step)).all()


def test_a_wrong_batch_action_size_or_dtype_is_named_at_the_call(model_cfg_obs):
    model, cfg, obs = model_cfg_obs
    x_t = jnp.zeros((B, cfg.action_horizon, cfg.action_dim))
    velocity = jax.jit(model.velocity_full)
    with at.checking():
        with pytest.raises(TypeCheckError, match=r"(?s)parameter 'timestep'.*b=2"):
            velocity(obs, x_t, jnp.array([0.5]))  # one time for a batch of 2
        with pytest.raises(
            TypeCheckError, match=rf"(?s)parameter 'x_t'.*f32\[2,{cfg.action_horizon},1,{cfg.action_dim}\]"
        ):
            velocity(obs, x_t[:, :, None], jnp.full((B,), 0.5))
        with pytest.raises(TypeCheckError, match=r"(?s)parameter 'noise'.*i32"):
            jax.jit(lambda o, n: model.sample_actions(None, o, num_steps=1, noise=n))(
                obs, x_t.astype(jnp.int32)
            )


def test_gemma_and_siglip_pieces_check_dtype_and_shape():
    q = jnp.zeros((1, 4, 2, 8))
    kv = jnp.zeros((1, 6, 1, 8))
    mask = jnp.ones((1, 4, 6), bool)
    with at.checking():
        assert gemma.attention_weights_einsum(q, kv, kv, mask).shape == (1, 4, 2, 8)
        with pytest.raises(TypeCheckError, match=r"(?s)parameter 'mask'.*f32\[1,4,6\]"):
            gemma.attention_weights_einsum(q, kv, kv, mask.astype(jnp.float32))  # a float mask
        with pytest.raises(TypeCheckError, match=r"(?s)parameter 'mask'"):
            gemma.attention_weights_einsum(q, kv, kv, mask[:, :, :5])  # 5 keys for 6
        with pytest.raises(TypeCheckError, match=r"(?s)parameter 'positions'"):
            gemma.apply_rope(q, jnp.zeros((1, 4)))  # float positions
        assert attention.positions_from_valid(mask[:, 0]).tolist() == [[0, 1, 2, 3, 4, 5]]

    model = random_model(get_model_config("pi05_debug"), seed=0)
    s = model.cfg.image_size
    img, embed = jax.jit(lambda x: model.img(x)), jax.jit(lambda x: model.llm.embed(x))
    with at.checking():
        assert img(jnp.zeros((1, s, s, 3))).shape[:2] == (1, model.cfg.siglip.num_patches)
        assert embed(jnp.zeros((1, 3), jnp.int32)).shape == (1, 3, model.cfg.vlm.width)
        with pytest.raises(TypeCheckError, match=rf"(?s)parameter 'images'.*f32\[1,{s},{s},4\]"):
            img(jnp.zeros((1, s, s, 4)))
        with pytest.raises(TypeCheckError, match=r"(?s)parameter 'tokens'.*f32\[1,3\]"):
            embed(jnp.zeros((1, 3)))  # float token ids
