"""AdamW (PyTorch semantics) against optax, the schedule, untouched/frozen parameters, EMA."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ftp1_jax.training import ema as _ema
from ftp1_jax.training import init as _init
from ftp1_jax.training import optimizer as _optimizer
from ftp1_jax.training.config import OptimizerConfig
from ftp1_jax.training.config import ScheduleConfig

CFG = OptimizerConfig(weight_decay=0.01, clip_global_norm=0.5)
SCHED = ScheduleConfig(warmup_steps=2, peak_lr=1e-2, decay_lr=1e-3, decay_steps=10)


def _params():
    rng = np.random.default_rng(0)
    return {
        "a": {"w": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32)},
        "b": jnp.asarray(rng.normal(size=(5,)), jnp.float32),
    }


def _grads(i):
    rng = np.random.default_rng(i + 1)
    return {
        "a": {"w": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32)},
        "b": jnp.asarray(rng.normal(size=(5,)), jnp.float32),
    }


def test_schedule_warmup_then_cosine_to_final_lr():
    lr = _optimizer.make_schedule(SCHED, 100)
    assert float(lr(0)) == pytest.approx(1e-2 / 3)
    assert float(lr(2)) == pytest.approx(1e-2)
    assert float(lr(6)) == pytest.approx(1e-3 + 0.5 * (1e-2 - 1e-3) * (1 + np.cos(np.pi * 4 / 8)))
    assert float(lr(10)) == pytest.approx(1e-3) and float(lr(50)) == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="must exceed"):
        _optimizer.make_schedule(ScheduleConfig(warmup_steps=10, decay_steps=5), 100)


def test_matches_optax_adamw_with_clipping_when_everything_is_touched():
    sched = _optimizer.make_schedule(SCHED, 10)
    params = _params()
    tx = _optimizer.adamw(CFG, sched, jax.tree.map(lambda _: True, params))
    ref = optax.chain(
        optax.clip_by_global_norm(CFG.clip_global_norm),
        optax.adamw(sched, b1=CFG.b1, b2=CFG.b2, eps=CFG.eps, weight_decay=CFG.weight_decay),
    )
    p, s = params, tx.init(params)
    rp, rs = params, ref.init(params)
    touched = jax.tree.map(lambda _: jnp.asarray(True), params)
    for i in range(4):
        u, s = tx.update(_grads(i), s, p, touched=touched)
        p = _optimizer.apply_updates(p, u, touched)
        ru, rs = ref.update(_grads(i), rs, rp)
        rp = optax.apply_updates(rp, ru)
    for x, y in zip(jax.tree.leaves(p), jax.tree.leaves(rp)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(s["mu"]["b"]), np.asarray(rs[1][0].mu["b"]), rtol=1e-6)
    assert int(s["step"]) == 4 and int(s["count"]["a"]["w"]) == 4


def test_bfloat16_first_moment_matches_optax_mu_dtype():
    """mu_dtype="bfloat16" stores mu as optax's adamw(mu_dtype=bfloat16) does; nu and the update stay f32."""
    sched = _optimizer.make_schedule(SCHED, 10)
    params = _params()
    cfg = OptimizerConfig(weight_decay=0.01, clip_global_norm=0.5, mu_dtype="bfloat16")
    tx = _optimizer.adamw(cfg, sched, jax.tree.map(lambda _: True, params))
    ref = optax.chain(
        optax.clip_by_global_norm(cfg.clip_global_norm),
        optax.adamw(
            sched, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay, mu_dtype=jnp.bfloat16
        ),
    )
    p, s, rp, rs = params, tx.init(params), params, ref.init(params)
    touched = jax.tree.map(lambda _: jnp.asarray(True), params)
    for i in range(4):
        u, s = tx.update(_grads(i), s, p, touched=touched)
        p = _optimizer.apply_updates(p, u, touched)
        ru, rs = ref.update(_grads(i), rs, rp)
        rp = optax.apply_updates(rp, ru)
    assert s["mu"]["b"].dtype == jnp.bfloat16 and s["nu"]["b"].dtype == jnp.float32
    assert p["b"].dtype == jnp.float32
    # Equal up to the last bf16 bit (float32 rounding order differs before the cast; 2**-7 relative).
    mu, ref_mu = (np.asarray(x, np.float32) for x in (s["mu"]["b"], rs[1][0].mu["b"]))
    np.testing.assert_allclose(mu, ref_mu, rtol=2**-6)
    # The parameter change over 4 steps agrees to ~1 % (both round mu to bf16, at different points).
    for x, y, x0 in zip(jax.tree.leaves(p), jax.tree.leaves(rp), jax.tree.leaves(params)):
        dx, dy = np.asarray(x) - np.asarray(x0), np.asarray(y) - np.asarray(x0)
        np.testing.assert_allclose(dx, dy, atol=0.02 * np.abs(dy).max())
    with pytest.raises(ValueError, match="mu_dtype"):
        _optimizer.adamw(OptimizerConfig(mu_dtype="float16"), sched, {})


def test_untouched_leaves_keep_value_state_and_own_step_count():
    sched = _optimizer.make_schedule(ScheduleConfig(warmup_steps=0, peak_lr=1e-2, decay_lr=1e-2), 10)
    params = _params()
    tx = _optimizer.adamw(
        OptimizerConfig(weight_decay=0.1, clip_global_norm=1e9), sched, jax.tree.map(lambda _: True, params)
    )
    state = tx.init(params)
    only_a = {"a": {"w": jnp.asarray(True)}, "b": jnp.asarray(False)}
    p = params
    for i in range(2):  # b is not touched in the first two steps
        u, state = tx.update(_grads(i), state, p, touched=only_a)
        p = _optimizer.apply_updates(p, u, only_a)
    assert np.asarray(p["b"]).tobytes() == np.asarray(params["b"]).tobytes()
    assert not np.asarray(state["mu"]["b"]).any() and not np.asarray(state["nu"]["b"]).any()
    assert int(state["count"]["b"]) == 0 and int(state["count"]["a"]["w"]) == 2
    all_on = {"a": {"w": jnp.asarray(True)}, "b": jnp.asarray(True)}
    g = _grads(5)
    u, state = tx.update(g, state, p, touched=all_on)
    # b's first update: bias correction with its own count 1, so mu_hat/sqrt(nu_hat) = sign(g) (up to eps)
    expected = -1e-2 * (np.sign(np.asarray(g["b"])) + 0.1 * np.asarray(p["b"]))
    np.testing.assert_allclose(np.asarray(u["b"]), expected, rtol=1e-5)


def test_weight_decay_mask_and_freeze_patterns():
    params = {"enc": {"w": np.zeros((2, 2)), "scale": np.zeros(2)}, "head": {"w": np.zeros(3)}}
    mask = _optimizer.weight_decay_mask(params, OptimizerConfig(no_weight_decay=("scale$",)))
    assert mask == {"enc": {"w": True, "scale": False}, "head": {"w": True}}
    trainable = _init.trainable_mask(params, ("^enc/",))
    assert trainable == {"enc": {"w": False, "scale": False}, "head": {"w": True}}
    with pytest.raises(ValueError, match="pattern '\\^vlm/' matches no parameter"):
        _init.trainable_mask(params, ("^vlm/",))
    with pytest.raises(ValueError, match="invalid regex"):
        _init.trainable_mask(params, ("(",))


def test_ema_update():
    ema = {"w": jnp.asarray([1.0, 2.0])}
    out = _ema.ema_update(ema, {"w": jnp.asarray([3.0, 4.0])}, 0.9)
    np.testing.assert_allclose(np.asarray(out["w"]), [1.2, 2.2], rtol=1e-6)
