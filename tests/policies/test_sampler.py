"""The compiled sampler (policies/sampler.py): one function for the plain and the real-time-chunking paths."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.models import observation
from ftp1_jax.models import rtc as rtc_lib
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import random_model
from ftp1_jax.policies.sampler import Sampler
from ftp1_jax.testing.fakes import fake_batch


def test_the_plain_path_is_the_rtc_function_without_a_previous_chunk_and_traces_no_vjp():
    """``prev`` None traces exactly ``sample_actions`` without real-time chunking (no VJP of the action expert:
    fewer equations than the guided path), and both paths sample through one compiled cache."""
    cfg = get_model_config("pi05_debug")
    model = random_model(cfg, seed=1)
    sampler = Sampler(model, num_steps=3, unroll=False, precompute=True, seed=0)
    drop = ("actions", "action_mask", "prompt", "domain")
    batch = {k: v for k, v in fake_batch(cfg, rows=1).items() if k not in drop}
    h, a = cfg.action_horizon, cfg.action_dim
    noise = np.random.default_rng(0).standard_normal((1, h, a)).astype(np.float32)
    prev = rtc_lib.PrevChunk(
        actions=np.zeros((1, h, a), np.float32),
        delay=np.ones((1,), np.int32),
        overlap=np.full((1,), h, np.int32),
        dim_mask=np.ones((1, a), np.float32),
    )

    def plain(state, batch, noise):
        obs = observation.batch_observation(batch, cfg)
        return nnx.merge(sampler.graphdef, state).sample_actions(
            jax.random.key(0), obs, num_steps=3, noise=noise, unroll=False, precompute=True
        )

    trace = jax.make_jaxpr(sampler._sample, static_argnums=(4,))
    no_prev = trace(sampler.state, batch, noise, None, None)
    guided = trace(sampler.state, batch, noise, prev, rtc_lib.RTCSettings())
    assert str(no_prev) == str(jax.make_jaxpr(plain)(sampler.state, batch, noise))
    assert len(no_prev.eqns) < len(guided.eqns)

    out, ms = sampler(batch, noise)
    assert ms > 0 and sampler.num_compiled == 1
    want = jax.jit(plain)(sampler.state, batch, jnp.asarray(noise))
    np.testing.assert_array_equal(out, np.asarray(want))
    cont, _ = sampler(batch, noise, prev)  # default RTCSettings: the delay row (1) is the previous chunk's
    assert sampler.num_compiled == 2
    np.testing.assert_allclose(cont[:, :1], 0.0, atol=1e-5)
    assert np.abs(out[:, :1]).max() > 1e-3
    assert sampler(batch, noise)[1] == 0.0 and sampler.num_compiled == 2  # cached
